//! Flags shared by several subcommands.

use clap::Args;
use learner::PolycConfig;
use std::path::PathBuf;

/// Zenoh endpoints.
#[derive(Args, Clone, Debug)]
pub struct NetArgs {
    /// Endpoint to listen on, e.g. tcp/0.0.0.0:7447 (repeatable).
    #[arg(long, value_parser = endpoint)]
    pub listen: Vec<String>,
    /// Endpoint to connect to, e.g. tcp/10.0.0.5:7447 (repeatable).
    #[arg(long, value_parser = endpoint)]
    pub connect: Vec<String>,
    /// Zenoh mode (default: client when only --connect is given, so a worker behind a
    /// router is heard; peer otherwise).
    #[arg(long, value_parser = ["peer", "client"])]
    pub mode: Option<String>,
    /// Enable multicast scouting (off by default so runs never meet by accident).
    #[arg(long)]
    pub scout: bool,
    /// A Zenoh JSON5 config file (TLS, access control, …); flags above override it.
    #[arg(long)]
    pub zenoh_config: Option<PathBuf>,
}

impl NetArgs {
    pub fn endpoints(&self) -> proto::net::Endpoints {
        proto::net::Endpoints {
            listen: self.listen.clone(),
            connect: self.connect.clone(),
            mode: self.mode.clone(),
            multicast_scouting: self.scout,
            config_file: self.zenoh_config.clone(),
        }
    }
}

pub fn endpoint(s: &str) -> Result<String, String> {
    proto::net::check_endpoint(s).map(|_| s.to_string())
}

pub fn run_id(s: &str) -> Result<String, String> {
    proto::keys::check_chunk("run id", s).map(|_| s.to_string())
}

pub fn env_id(s: &str) -> Result<String, String> {
    if envs::ENV_IDS.contains(&s) {
        return Ok(s.to_string());
    }
    // `make` says why: an unknown id, or a MuJoCo one in a build without `--features mujoco`.
    Err(match envs::make(s) {
        Err(e) => e.to_string(),
        Ok(_) => format!("environment {s:?} is missing from envs::ENV_IDS"),
    })
}

pub fn positive_usize(s: &str) -> Result<usize, String> {
    match s.parse::<usize>() {
        Ok(v) if v > 0 => Ok(v),
        _ => Err(format!("{s:?} is not a positive integer")),
    }
}

pub fn positive_u64(s: &str) -> Result<u64, String> {
    match s.parse::<u64>() {
        Ok(v) if v > 0 => Ok(v),
        _ => Err(format!("{s:?} is not a positive integer")),
    }
}

pub fn fraction(s: &str) -> Result<f64, String> {
    match s.parse::<f64>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not a fraction in [0, 1]")),
    }
}

pub fn unit_f32(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if (0.0..=1.0).contains(&v) => Ok(v),
        _ => Err(format!("{s:?} is not a number in [0, 1]")),
    }
}

pub fn positive_f32(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v > 0.0 => Ok(v),
        _ => Err(format!("{s:?} is not a positive number")),
    }
}

pub fn nonneg_f32(s: &str) -> Result<f32, String> {
    match s.parse::<f32>() {
        Ok(v) if v.is_finite() && v >= 0.0 => Ok(v),
        _ => Err(format!("{s:?} is not a non-negative number")),
    }
}

/// A flag's value, or `auto`: the environment's training default ([`crate::defaults`]).
/// Giving `auto` is the same as leaving the flag out; it is there for launchers that
/// always pass the flag (the compose files' `--batch-size=${POLYC_BATCH_SIZE:-auto}`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum OrAuto<T> {
    Auto,
    Set(T),
}

impl<T: Copy> OrAuto<T> {
    /// The value given, or `default` for `auto`.
    pub fn or(self, default: T) -> T {
        match self {
            OrAuto::Auto => default,
            OrAuto::Set(v) => v,
        }
    }
}

/// A flag left out or given as `auto` takes `default`.
pub fn or_default<T: Copy>(flag: Option<OrAuto<T>>, default: T) -> T {
    flag.map_or(default, |f| f.or(default))
}

fn or_auto<T>(s: &str, parse: fn(&str) -> Result<T, String>) -> Result<OrAuto<T>, String> {
    if s == "auto" {
        Ok(OrAuto::Auto)
    } else {
        parse(s)
            .map(OrAuto::Set)
            .map_err(|e| format!("{e} (or auto: the environment's default)"))
    }
}

pub fn positive_usize_or_auto(s: &str) -> Result<OrAuto<usize>, String> {
    or_auto(s, positive_usize)
}

pub fn positive_u64_or_auto(s: &str) -> Result<OrAuto<u64>, String> {
    or_auto(s, positive_u64)
}

pub fn budget_or_auto(s: &str) -> Result<OrAuto<u64>, String> {
    or_auto(s, budget)
}

/// `301x301` → `[301, 301]`.
/// Cells per axis like `301x301`, or `auto` (empty): the environment's default grid.
pub fn grid(s: &str) -> Result<Vec<usize>, String> {
    if s == "auto" {
        return Ok(Vec::new());
    }
    s.split('x')
        .map(|p| match p.parse::<usize>() {
            // 1: a slice through the domain's centre on that axis, for the sampling
            // method's display grid (the grid method needs 3 or more everywhere).
            Ok(v) if v == 1 || v >= 3 => Ok(v),
            _ => Err(format!(
                "grid {s:?}: {p:?} is neither 1 nor an integer ≥ 3 (write e.g. 301x301, or auto)"
            )),
        })
        .collect()
}

/// POLYC hyper-parameters: a JSON file and/or individual overrides.
#[derive(Args, Clone, Debug)]
pub struct AlgoArgs {
    /// JSON file with any PolycConfig fields (see README); the fields it leaves out keep
    /// the environment's defaults, and the flags below override it.
    #[arg(long)]
    pub algo_config: Option<PathBuf>,
    /// Weight β of the Lyapunov term in the advantage (0 = plain PPO).
    #[arg(long, value_parser = unit_f32, allow_negative_numbers = true)]
    pub beta: Option<f32>,
    /// Learning rate of policy and value nets.
    #[arg(long, value_parser = positive_f32, allow_negative_numbers = true)]
    pub lr: Option<f32>,
    /// Discount γ.
    #[arg(long, value_parser = unit_f32, allow_negative_numbers = true)]
    pub gamma: Option<f32>,
    /// PPO epochs per update.
    #[arg(long, value_parser = positive_usize)]
    pub epochs: Option<usize>,
    /// Minibatch size of policy/value steps.
    #[arg(long, value_parser = positive_usize)]
    pub minibatch: Option<usize>,
    /// Stop an update's policy steps once a minibatch's approximate KL from the
    /// collecting policy passes 1.5 × this (SB3's target_kl; 0 = off).
    #[arg(long, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub target_kl: Option<f32>,
    /// Entropy bonus coefficient.
    #[arg(long, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub ent_coef: Option<f32>,
    /// Critic passes per update.
    #[arg(long, value_parser = positive_usize)]
    pub critic_epochs: Option<usize>,
    /// Margin rate a in the Lyapunov risk (0 = the paper's plain risk).
    #[arg(long, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub risk_rate: Option<f32>,
    /// Weight of the positive-definiteness term in the Lyapunov risk (0 = off).
    #[arg(long, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub risk_pd_weight: Option<f32>,
    /// Lagrangian step size for β (0 = fixed β).
    #[arg(long, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub beta_lr: Option<f32>,
    /// Weight of the certifier's counterexamples in the critic's risk (0 = off).
    #[arg(long, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub counterexample_weight: Option<f32>,
    /// Weight of the hinge that pushes V up at non-equilibrium fixed points (0 = off).
    #[arg(long, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub fixed_point_weight: Option<f32>,
    /// Weight of the successor's gradient in the decrease hinge away from s*
    /// (1 = the true gradient; below 1 lifts V where the closed loop stalls).
    #[arg(long, value_parser = unit_f32, allow_negative_numbers = true)]
    pub risk_successor_weight: Option<f32>,
    /// Radius around s* (normalised observations) inside which that weight blends to 1.
    #[arg(long, value_parser = positive_f32, allow_negative_numbers = true)]
    pub risk_lift_radius: Option<f32>,
    /// Height of the floor V is raised to where the closed loop stalls away from s* (0 = off).
    #[arg(long, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub risk_stall_floor: Option<f32>,
    /// Speed (normalised observation units per second) below which a transition is stalled.
    #[arg(long, value_parser = positive_f32, allow_negative_numbers = true)]
    pub risk_stall_speed: Option<f32>,
    /// Anchor the critic-only updates at the closed loop's own fixed point, read off the
    /// transitions, instead of the nominal equilibrium.
    #[arg(long, action = clap::ArgAction::Set)]
    pub equilibrium_from_data: Option<bool>,
}

impl AlgoArgs {
    /// `base` (an environment's defaults) with the fields of `--algo-config` and then the
    /// flags given applied on top.
    pub fn config_on(&self, base: PolycConfig) -> anyhow::Result<PolycConfig> {
        use anyhow::Context;
        let c = match &self.algo_config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("reading {}", p.display()))?;
                let fields: serde_json::Value = serde_json::from_str(&text)
                    .with_context(|| format!("parsing POLYC config {}", p.display()))?;
                overlay(&base, fields)
                    .with_context(|| format!("parsing POLYC config {}", p.display()))?
            }
            None => base,
        };
        self.with_flags(c)
    }

    /// `--algo-config` (if given, whole: the fields it leaves out take PolycConfig's
    /// defaults; else `base`) with the flags given applied on top.
    pub fn config_over(&self, base: PolycConfig) -> anyhow::Result<PolycConfig> {
        use anyhow::Context;
        let c = match &self.algo_config {
            Some(p) => {
                let text = std::fs::read_to_string(p)
                    .with_context(|| format!("reading {}", p.display()))?;
                serde_json::from_str(&text)
                    .with_context(|| format!("parsing POLYC config {}", p.display()))?
            }
            None => base,
        };
        self.with_flags(c)
    }

    fn with_flags(&self, mut c: PolycConfig) -> anyhow::Result<PolycConfig> {
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = self.$f { c.$f = v; } )* };
        }
        set!(
            beta,
            lr,
            gamma,
            epochs,
            minibatch,
            target_kl,
            ent_coef,
            critic_epochs,
            risk_rate,
            risk_pd_weight,
            beta_lr,
            counterexample_weight,
            fixed_point_weight,
            risk_successor_weight,
            risk_lift_radius,
            risk_stall_floor,
            risk_stall_speed,
            equilibrium_from_data
        );
        c.validate()?;
        Ok(c)
    }
}

/// `base` with the fields of the JSON object `fields` replaced (unknown fields and
/// values of the wrong type are errors, as when parsing a whole config).
fn overlay(base: &PolycConfig, fields: serde_json::Value) -> anyhow::Result<PolycConfig> {
    let serde_json::Value::Object(fields) = fields else {
        anyhow::bail!("a POLYC config is a JSON object of PolycConfig fields");
    };
    let mut merged = serde_json::to_value(base)?;
    let object = merged
        .as_object_mut()
        .expect("PolycConfig is a JSON object");
    for (k, v) in fields {
        object.insert(k, v);
    }
    Ok(serde_json::from_value(merged)?)
}

/// A step budget: a positive number of env steps, or 0 for none.
pub fn budget(s: &str) -> Result<u64, String> {
    s.parse::<u64>()
        .map_err(|_| format!("{s:?} is not a whole number of env steps (0 = no budget)"))
}

/// The learner's run settings, the same for `polyc up` and `polyc learner` (so a run of
/// separate processes trains like `up`).
#[derive(clap::Args, Clone)]
pub struct RunArgs {
    /// Random seed (runs are reproducible per seed).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Drop batches collected with a policy more than this many versions old.
    #[arg(long, default_value_t = 1)]
    pub max_policy_lag: u64,
    /// Checkpoint (and so certify) every this many updates (default: the environment's,
    /// 5; the quadrotor's 25).
    #[arg(long, value_parser = positive_u64_or_auto)]
    pub checkpoint_every: Option<OrAuto<u64>>,
    /// End training after this many env steps even if not solved (0 = no budget;
    /// default: the environment's, 300000; the quadrotor's 2000000).
    #[arg(long, value_parser = budget_or_auto)]
    pub max_env_steps: Option<OrAuto<u64>>,
    /// Deterministic evaluation episodes after every update that decide "solved"
    /// (default: the environment's, 100; hopper's and walker2d's 10).
    #[arg(long, value_parser = positive_usize)]
    pub eval_episodes: Option<usize>,
    /// Training updates between those evaluations (the final policy is always
    /// evaluated): the learning curve's resolution against the learner's time, which the
    /// evaluation dominates on MuJoCo.
    #[arg(long, default_value_t = 1, value_parser = positive_u64)]
    pub eval_every: u64,
    /// Held-out evaluation episodes of the final policy (seeds the stop never saw).
    #[arg(long, default_value_t = 100, value_parser = positive_usize)]
    pub heldout_episodes: usize,
    /// Keep training to the step budget even once solved (with `--max-env-steps 0`, for
    /// ever: a cluster that never stops).
    #[arg(long)]
    pub no_early_stop: bool,
    /// Once training ends, train only the Lyapunov critic for this many more updates on
    /// the frozen final policy before the final certificate.
    #[arg(long, default_value_t = 80)]
    pub critic_polish_updates: u64,
    /// While the critic polishes, workers sample POLYC's / PPO's actions with at most
    /// this standard deviation, so the critic's data follow the mean's closed loop into
    /// the equilibrium (0 = the policy's own σ).
    #[arg(long, default_value_t = 0.3, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub polish_exploration_std: f32,
    /// Anneal the critic's learning rate linearly to 0 over the polish updates.
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub critic_polish_anneal: bool,
    /// Seconds to wait for the final checkpoint's certificate (0 = do not wait). The
    /// default covers the certifier's worst case at its default budgets: an intermediate
    /// checkpoint's sound proof at a quarter budget still running, then the final one's
    /// level search and extension at up to 600 s each.
    #[arg(long, default_value_t = 1800)]
    pub certify_timeout_s: u64,
    /// Learning algorithm: polyc (PPO with the Lyapunov-shaped advantage), ppo (the
    /// same with β = 0), sac or lac (off-policy; their controllers' Lyapunov critic V_θ
    /// is fitted in the polish phase, and LAC's own L(s, π(s)) is certified with
    /// `polyc certify --candidate lac`).
    #[arg(long = "algo", default_value = "polyc", value_parser = ["polyc", "ppo", "sac", "lac"])]
    pub algorithm: String,
    /// SAC: JSON file with any SacConfig fields (see README); flags below override it.
    #[arg(long)]
    pub sac_config: Option<PathBuf>,
    /// LAC: JSON file with any LacConfig fields (see README); flags below override it.
    #[arg(long)]
    pub lac_config: Option<PathBuf>,
    /// SAC, LAC: gradient steps per transition received (update-to-data ratio).
    #[arg(long, value_parser = nonneg_f32, allow_negative_numbers = true)]
    pub utd: Option<f32>,
    /// Transitions per polish update (default 4096 for every algorithm: the critic's
    /// final fit sees four times POLYC's training batch, whatever the training batch).
    #[arg(long, value_parser = positive_usize)]
    pub polish_batch_size: Option<usize>,
    #[command(flatten)]
    pub algo: AlgoArgs,
}

/// Transitions per polish update when none is given, for every algorithm.
pub const POLISH_BATCH: usize = 4096;
/// POLYC's and PPO's batch (transitions per update, gathered across workers) when none
/// is given, whatever the number of workers: with 20 epochs, target KL 0.05 and entropy
/// bonus 0.005 it solved Pendulum in a median 16–20 k env steps on 2 and 3 workers
/// (README, "Sample efficiency").
pub const POLYC_BATCH: usize = 1024;
/// `polyc up --algo sac|lac`'s batch (transitions per publication) when none is given.
pub const SAC_BATCH: usize = 256;

impl RunArgs {
    /// SAC and LAC train on transitions of any policy version.
    pub fn is_off_policy(&self) -> bool {
        matches!(self.algorithm.as_str(), "sac" | "lac")
    }

    /// `--algo sac`'s configuration, or None for the other algorithms.
    pub fn sac_config(&self) -> anyhow::Result<Option<learner::SacConfig>> {
        if self.algorithm != "sac" {
            if self.sac_config.is_some() {
                anyhow::bail!(
                    "--sac-config is SAC's; pass --algo sac (got --algo {})",
                    self.algorithm
                );
            }
            return Ok(None);
        }
        let mut c: learner::SacConfig = read_config(self.sac_config.as_deref(), "SAC")?;
        if let Some(u) = self.utd {
            c.utd = u;
        }
        c.validate()?;
        Ok(Some(c))
    }

    /// `--algo lac`'s configuration, or None for the other algorithms.
    pub fn lac_config(&self) -> anyhow::Result<Option<learner::LacConfig>> {
        if self.algorithm != "lac" {
            if self.lac_config.is_some() {
                anyhow::bail!(
                    "--lac-config is LAC's; pass --algo lac (got --algo {})",
                    self.algorithm
                );
            }
            return Ok(None);
        }
        let mut c: learner::LacConfig = read_config(self.lac_config.as_deref(), "LAC")?;
        if let Some(u) = self.utd {
            c.utd = u;
        }
        c.validate()?;
        Ok(Some(c))
    }
}

/// A JSON config file of any of `T`'s fields (the rest default), or the defaults.
fn read_config<T: serde::de::DeserializeOwned + Default>(
    path: Option<&std::path::Path>,
    what: &str,
) -> anyhow::Result<T> {
    use anyhow::Context;
    match path {
        Some(p) => {
            let text =
                std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?;
            serde_json::from_str(&text)
                .with_context(|| format!("parsing {what} config {}", p.display()))
        }
        None => Ok(T::default()),
    }
}

impl RunArgs {
    /// The step budget: `--max-env-steps`, or `env`'s default (0 = none).
    pub fn max_env_steps(&self, env: &str) -> u64 {
        or_default(
            self.max_env_steps,
            crate::defaults::for_env(env).max_env_steps,
        )
    }

    /// The batch: `--batch-size`, or `env`'s default for POLYC and PPO, 256 for SAC and
    /// LAC.
    pub fn batch_size(&self, env: &str, flag: Option<OrAuto<usize>>) -> usize {
        let default = if self.is_off_policy() {
            SAC_BATCH
        } else {
            crate::defaults::for_env(env).batch_size
        };
        or_default(flag, default)
    }

    /// The learner's configuration for run `run` in `run_dir`, on `env`'s training
    /// defaults where no flag is given.
    #[allow(clippy::too_many_arguments)]
    pub fn learner_config(
        &self,
        run: String,
        env: String,
        id: String,
        batch_size: Option<OrAuto<usize>>,
        run_dir: std::path::PathBuf,
        resume: bool,
        final_cert_mode: &str,
    ) -> anyhow::Result<learner::LearnerConfig> {
        let defaults = crate::defaults::for_env(&env);
        let batch_size = self.batch_size(&env, batch_size);
        let max_env_steps = self.max_env_steps(&env);
        if self.utd.is_some() && !self.is_off_policy() {
            anyhow::bail!(
                "--utd is the off-policy algorithms'; pass --algo sac or lac (got --algo {})",
                self.algorithm
            );
        }
        Ok(learner::LearnerConfig {
            run,
            env,
            id,
            seed: self.seed,
            batch_size,
            max_policy_lag: self.max_policy_lag,
            checkpoint_every: or_default(self.checkpoint_every, defaults.checkpoint_every),
            max_env_steps: (max_env_steps > 0).then_some(max_env_steps),
            run_dir,
            resume,
            critic_polish_updates: self.critic_polish_updates,
            polish_exploration_std: (self.polish_exploration_std > 0.0)
                .then_some(self.polish_exploration_std),
            critic_polish_anneal: self.critic_polish_anneal,
            counterexample_buffer: learner::DEFAULT_COUNTEREXAMPLE_BUFFER,
            plan: learner::RunPlan {
                eval_episodes: self.eval_episodes.unwrap_or(defaults.eval_episodes),
                eval_every: self.eval_every,
                heldout_episodes: self.heldout_episodes,
                early_stop: !self.no_early_stop,
                final_cert_mode: final_cert_mode.to_string(),
                certify_timeout_s: self.certify_timeout_s,
            },
            algo: {
                let c = self.algo.config_on(defaults.algo.clone())?;
                if self.algorithm == "ppo" {
                    if self.algo.beta.is_some_and(|b| b != 0.0) {
                        anyhow::bail!(
                            "--algo ppo is POLYC with β = 0; drop --beta {}",
                            self.algo.beta.unwrap_or(0.0)
                        );
                    }
                    PolycConfig { beta: 0.0, ..c }
                } else {
                    c
                }
            },
            polish_batch_size: self.polish_batch_size.or(Some(POLISH_BATCH)),
            sac: self.sac_config()?,
            lac: self.lac_config()?,
        })
    }
}

/// A rollout worker's settings, the same for `polyc up`'s workers and `polyc actor`.
#[derive(clap::Args, Clone)]
pub struct WorkerArgs {
    /// Environments simulated by each worker.
    #[arg(long = "n-envs", visible_alias = "envs-per-actor", default_value_t = 2, value_parser = positive_usize)]
    pub n_envs: usize,
    /// Steps per environment in one segment, at most (a segment is cut to the worker's
    /// share of the learner's batch: batch size over live workers).
    #[arg(long, default_value_t = 1024, value_parser = positive_usize)]
    pub n_steps: usize,
    /// Once a worker has sent its share of a batch at one policy version, wait at most
    /// this long (ms) for newer weights before collecting with the old ones.
    #[arg(long, default_value_t = 3000)]
    pub max_wait_ms: u64,
    /// Do not send mean-action successors (saves one simulated step per transition).
    #[arg(long)]
    pub no_mean_transitions: bool,
    /// Fraction of episodes started uniformly over the certification domain (default:
    /// the environment's, 1; the quadrotor's 0).
    #[arg(long, value_parser = fraction)]
    pub uniform_starts: Option<f64>,
    /// Truncate uniform-start episodes after this many steps (0 = the env's limit;
    /// default: the environment's, 50; the quadrotor's 0).
    #[arg(long)]
    pub uniform_start_steps: Option<u32>,
}

impl WorkerArgs {
    pub fn actor_config(
        &self,
        run: String,
        worker: String,
        env: String,
        seed: u64,
    ) -> actor::ActorConfig {
        let defaults = crate::defaults::for_env(&env);
        actor::ActorConfig {
            run,
            worker,
            env,
            n_envs: self.n_envs,
            n_steps: self.n_steps,
            seed,
            max_wait_ms: self.max_wait_ms,
            max_segments: None,
            mean_transitions: !self.no_mean_transitions,
            uniform_start_fraction: self.uniform_starts.unwrap_or(defaults.uniform_starts),
            uniform_start_steps: self
                .uniform_start_steps
                .unwrap_or(defaults.uniform_start_steps),
            exit_when_done: false,
        }
    }
}
