//! `polyc fit-critic`: fit a fresh Lyapunov critic to a trained, frozen policy (the
//! paper's Fig. 1 "PPO, critic fitted afterwards" candidate), then `polyc certify` it.

use crate::args::{fraction, positive_u64, positive_usize, AlgoArgs};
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
