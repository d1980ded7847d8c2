//! `polyc fit-critic`: fit a fresh Lyapunov critic to a trained, frozen policy (the
//! paper's Fig. 1 "PPO, critic fitted afterwards" candidate), then `polyc certify` it.

use crate::args::{fraction, nonneg_f32, positive_f32, positive_u64, positive_usize, AlgoArgs};
use anyhow::{bail, Context, Result};
use rand::SeedableRng;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct FitCriticArgs {
    /// The checkpoint whose policy the critic is fitted to.
    #[arg(long)]
    checkpoint: PathBuf,
    /// Where to write the checkpoint with the fitted critic (everything else is copied).
    #[arg(long)]
    out: PathBuf,
    /// Critic-only updates, each on a fresh batch of the frozen policy's transitions.
    #[arg(long, default_value_t = 80, value_parser = positive_u64)]
    updates: u64,
    /// Environments rolled out per batch.
    #[arg(long, default_value_t = 4, value_parser = positive_usize)]
    n_envs: usize,
    /// Steps per environment per batch.
    #[arg(long, default_value_t = 1024, value_parser = positive_usize)]
    n_steps: usize,
    /// Fraction of episodes started uniformly over the certification domain (as in
    /// `polyc up`, so the critic sees the whole domain).
    #[arg(long, default_value_t = 1.0, value_parser = fraction)]
    uniform_starts: f64,
    /// Truncate uniform-start episodes after this many steps (0 = the env's limit).
    #[arg(long, default_value_t = 50)]
    uniform_start_steps: u32,
    /// Anneal the critic's learning rate linearly to 0 over the updates.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    anneal: bool,
    /// Seed of the rollouts and of the fresh critic.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Critic hyper-parameters to fit with instead of the checkpoint's (only the flags
    /// given; the rest stay the checkpoint's).
    #[command(flatten)]
    algo: AlgoArgs,
    /// What the critic is fitted to: `lyapunov-risk` (critic-only updates of the run's
    /// risk on rollout transitions) or `cost-to-go` (regression on the frozen closed
    /// loop's simulated cost-to-go, see `learner::cost_to_go`; the `--ctg-*` flags).
    #[arg(long, value_enum, default_value_t = Target::LyapunovRisk)]
    target: Target,
    #[command(flatten)]
    ctg: CostToGoArgs,
}

#[derive(Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Target {
    LyapunovRisk,
    CostToGo,
}

/// The cost-to-go fit's settings (`--target cost-to-go`).
#[derive(clap::Args, Clone, Debug)]
pub struct CostToGoArgs {
    /// States drawn uniformly over the certification domain.
    #[arg(long, default_value_t = 131_072, value_parser = positive_usize)]
    pub ctg_samples: usize,
    /// Extra states in a box around the closed loop's equilibrium.
    #[arg(long, default_value_t = 16_384)]
    pub ctg_near_samples: usize,
    /// Half-width of that box, as a fraction of the domain's half-width per axis.
    #[arg(long, default_value_t = 0.05, value_parser = fraction)]
    pub ctg_near_width: f64,
    /// Steps simulated per state (a trajectory not settled by then gets W = ∞).
    #[arg(long, default_value_t = 600, value_parser = positive_usize)]
    pub ctg_horizon: usize,
    /// Rate a of the growing weights (1 − a·Δt)^(−t) of the cost-to-go.
    #[arg(long, default_value_t = 0.25)]
    pub ctg_rate: f64,
    /// Weights w_k of the cost Σ_k w_k (x_k − x*_k)², comma-separated, one per state
    /// coordinate.
    #[arg(long, default_value = "1,0.1", value_delimiter = ',')]
    pub ctg_weights: Vec<f64>,
    /// Height K of cost bumps max(0, 1 − d²/σ²)² at the closed loop's other fixed points
    /// (its saddles), so W has a smooth ridge along their stable manifolds (0 = none).
    #[arg(long, default_value_t = 100.0)]
    pub ctg_bump_height: f64,
    /// Width σ of those bumps (in the cost's weighted distance).
    #[arg(long, default_value_t = 0.1)]
    pub ctg_bump_width: f64,
    /// Cap the targets at this quantile of the cost-to-go over the domain.
    #[arg(long, default_value_t = 0.9, value_parser = fraction)]
    pub ctg_cap_quantile: f64,
    /// Exponent p > 0 of the target (min(W, cap)/cap)^p (Lyapunov at the certifier's
    /// rate 0.1 by construction when p·ctg-rate ≥ 0.1).
    #[arg(long, default_value_t = 0.5)]
    pub ctg_power: f64,
    /// Exponent k of the regression weights 1/(margin + δ)^k (0 = plain least squares).
    #[arg(long, default_value_t = 1.0)]
    pub ctg_relative: f64,
    /// δ of those weights, as a fraction of the target's range.
    #[arg(long, default_value_t = 1e-3)]
    pub ctg_relative_floor: f64,
    /// Weight of the decrease hinge on the (x, F(x)) pairs below the cap.
    #[arg(long, default_value_t = 1.0, value_parser = nonneg_f32)]
    pub ctg_hinge_weight: f32,
    /// Rate a_h of that hinge: max(0, V(F(x)) − (1 − a_h·Δt)·V(x)).
    #[arg(long, default_value_t = 0.2)]
    pub ctg_hinge_rate: f64,
    /// Passes over the samples.
    #[arg(long, default_value_t = 300, value_parser = positive_usize)]
    pub ctg_epochs: usize,
    #[arg(long, default_value_t = 256, value_parser = positive_usize)]
    pub ctg_minibatch: usize,
    /// Adam learning rate, cosine-annealed to 0.
    #[arg(long, default_value_t = 2e-3, value_parser = positive_f32)]
    pub ctg_lr: f32,
    /// Write every sample (state, W, target, V, decrease residual) as CSV here.
    #[arg(long)]
    pub ctg_dump: Option<PathBuf>,
}

impl CostToGoArgs {
    pub fn config(&self, seed: u64) -> learner::CostToGoConfig {
        learner::CostToGoConfig {
            samples: self.ctg_samples,
            near_samples: self.ctg_near_samples,
            near_width: self.ctg_near_width,
            horizon: self.ctg_horizon,
            rate: self.ctg_rate,
            weights: self.ctg_weights.clone(),
            bump_height: self.ctg_bump_height,
            bump_width: self.ctg_bump_width,
            cap_quantile: self.ctg_cap_quantile,
            power: self.ctg_power,
            relative: self.ctg_relative,
            relative_floor: self.ctg_relative_floor,
            hinge_weight: self.ctg_hinge_weight,
            hinge_rate: self.ctg_hinge_rate,
            epochs: self.ctg_epochs,
            minibatch: self.ctg_minibatch,
            lr: self.ctg_lr,
            seed,
            dump: self.ctg_dump.clone(),
        }
    }
}

pub async fn run(a: FitCriticArgs) -> Result<()> {
    let same_file = match (a.checkpoint.canonicalize(), a.out.canonicalize()) {
        (Ok(i), Ok(o)) => i == o,
        _ => false,
    };
    if same_file {
        bail!(
            "--out {} is the input checkpoint; write the fitted critic to another file",
            a.out.display()
        );
    }
    let ckpt = runfiles::load(&a.checkpoint)?;
    if a.target == Target::CostToGo {
        let cfg = a.ctg.config(a.seed);
        let path = a.checkpoint.clone();
        let (fitted, r) = tokio::task::spawn_blocking(move || learner::fit_cost_to_go(&ckpt, &cfg))
            .await?
            .with_context(|| {
                format!("fitting the cost-to-go of the policy of {}", path.display())
            })?;
        runfiles::write_atomic(&a.out, &proto::encode(&fitted))?;
        let (l0, l1) = (r.epoch_loss[0], r.epoch_loss[r.epoch_loss.len() - 1]);
        eprintln!(
            "fitted the cost-to-go on {} states (equilibrium {:?}, other fixed points {:?}; {} unsettled; W quartiles \
             {:.3} / {:.3} / {:.3}, cap {:.3}): loss {:.4e} → {:.4e}, hinge {:.4e} → {:.4e}; \
             below the cap RMS error {:.4e}, decrease violated on {:.4} of pairs \
             (rollouts {:.1} s, fit {:.1} s)",
            r.samples,
            r.equilibrium,
            r.fixed_points,
            r.unsettled,
            r.w_quantiles[0],
            r.w_quantiles[1],
            r.w_quantiles[2],
            r.cap,
            l0.0,
            l1.0,
            l0.1,
            l1.1,
            r.rms_error,
            r.violation_fraction,
            r.seconds_rollout,
            r.seconds_fit,
        );
        println!("{}", a.out.display());
        return Ok(());
    }
    let env = envs::make(&ckpt.env)?;
    let envs = envs::VecEnv::new(env, a.n_envs, a.seed)
        .with_uniform_starts(a.uniform_starts, a.uniform_start_steps);
    // Mean-action successors too: the critic trains on the deterministic closed loop.
    let mut rollout = actor::Rollout::new(envs, true);
    let mut rng = rand::rngs::StdRng::seed_from_u64(a.seed);
    let stored: learner::LearnerConfig = serde_json::from_str(&ckpt.config_json)
        .context("reading the learner configuration stored in the checkpoint")?;
    let algo = a.algo.config_over(stored.algo.clone())?;
    let cfg = learner::FitCriticConfig {
        updates: a.updates,
        seed: a.seed,
        anneal_lr: a.anneal,
        algo: (algo != stored.algo).then_some(algo),
    };
    let (n_steps, path) = (a.n_steps, a.checkpoint.clone());
    let fitted = tokio::task::spawn_blocking(move || {
        learner::fit_critic(&ckpt, &cfg, |policy| {
            Ok(rollout.collect(policy, n_steps, &mut rng))
        })
    })
    .await?
    .with_context(|| format!("fitting a critic to the policy of {}", path.display()))?;
    runfiles::write_atomic(&a.out, &proto::encode(&fitted.checkpoint))?;
    let (first, last) = (&fitted.stats[0], &fitted.stats[fitted.stats.len() - 1]);
    eprintln!(
        "fitted a fresh critic in {} updates ({} transitions): Lyapunov risk {:.4} → {:.4}, \
         Lie-violation fraction {:.3} → {:.3}",
        fitted.stats.len(),
        fitted.stats.iter().map(|s| s.transitions).sum::<usize>(),
        first.metrics.lyapunov_risk,
        last.metrics.lyapunov_risk,
        first.metrics.lie_violation_fraction,
        last.metrics.lie_violation_fraction,
    );
    println!("{}", a.out.display());
    Ok(())
}
