//! The run's lifecycle, which the learner role carries wherever it runs (in `polyc up`,
//! as a separate process, in the compose cluster, across hosts):
//!
//! ```text
//! training ──solved (or the step budget)──▶ polishing ──N critic-only updates──▶
//!   certifying (final checkpoint written, wait for its certificate) ──▶ done (summary.json)
//! ```
//!
//! Training evaluates the policy mean deterministically after every update on a fixed
//! set of episodes (the *stop set*) and stops at the first solved evaluation, as
//! Stable-Baselines3's `EvalCallback` does. Because the same episodes decide every
//! update, the stop favours the luckiest update; the summary therefore also reports a
//! *held-out* evaluation on episodes the decision never saw.
//!
//! The phase is stored in every checkpoint (`counters_json`), so a learner killed while
//! polishing or certifying resumes in that phase, and published on `polyc/<run>/status`
//! ([`proto::status::RunStatus`]) so dashboards and scripts can wait for the end.

use anyhow::{Context, Result};
use proto::status::{Certificate, RunPhase, RunSummary};
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// What the learner does besides training: when to stop, how to evaluate, what to wait
/// for at the end.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RunPlan {
    /// Deterministic evaluation episodes after every training update: the stop set that
    /// decides "solved".
    pub eval_episodes: usize,
    /// Training updates between those evaluations (1: after every update). The final
    /// policy is always evaluated. On MuJoCo, ten evaluation episodes cost several times
    /// the batch they follow, and the learner runs them between updates (BENCHMARKS.md,
    /// "Hopper with 1–8 actors"), so a coarser curve buys collection throughput.
    #[serde(default = "every_update")]
    pub eval_every: u64,
    /// Episodes of the held-out evaluation of the final policy (seeds never used for the
    /// stop decision), reported in the summary beside the stop-set figure.
    pub heldout_episodes: usize,
    /// Stop training at the first solved evaluation; false trains to the step budget
    /// (or for ever, with no budget).
    pub early_stop: bool,
    /// The certificate mode the run waits for at the end (`sound`: a proof).
    pub final_cert_mode: String,
    /// Seconds to wait for that certificate (0: do not wait).
    pub certify_timeout_s: u64,
}

impl Default for RunPlan {
    fn default() -> Self {
        RunPlan {
            eval_episodes: 100,
            eval_every: 1,
            heldout_episodes: 100,
            early_stop: true,
            final_cert_mode: "sound".into(),
            certify_timeout_s: 1800,
        }
    }
}

fn every_update() -> u64 {
    1
}

/// Seed of the stop-set evaluation of a run with `seed` (`polyc eval`'s default for
/// seed 0, so `polyc eval` reproduces the stop decision).
pub fn stop_set_seed(seed: u64) -> u64 {
    1_000_000 + seed
}

/// Seed of the held-out evaluation: a stream the stop decision never drew from.
pub fn heldout_seed(seed: u64) -> u64 {
    7_000_000_000 + seed
}

/// The lifecycle state that survives a restart (stored in the checkpoint's counters).
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct LifecycleState {
    #[serde(default)]
    pub phase: RunPhase,
    /// Critic-only updates done while polishing.
    #[serde(default)]
    pub polish_done: u64,
    /// Env steps and wall seconds (of the run, over all restarts) at the first solved
    /// evaluation.
    #[serde(default)]
    pub solved_at_env_steps: Option<u64>,
    #[serde(default)]
    pub solved_at_wall_s: Option<f64>,
    /// The newest stop-set evaluation (mean, std).
    #[serde(default)]
    pub last_eval: Option<(f64, f64)>,
    /// Wall seconds spent by earlier incarnations of this run's learner.
    #[serde(default)]
    pub wall_s_before: f64,
}

/// Mean and standard deviation of the policy mean's return over `episodes`
/// deterministic episodes from `seed`.
pub fn evaluate(
    env: &Arc<dyn envs::Env>,
    weights: &proto::PolicyWeights,
    episodes: usize,
    seed: u64,
) -> Result<(f64, f64)> {
    let r = evaluate_report(env, weights, episodes, seed)?;
    Ok((r.mean_return, r.std_return))
}

/// [`evaluate`]'s whole report (with a tracking task's errors and test).
pub fn evaluate_report(
    env: &Arc<dyn envs::Env>,
    weights: &proto::PolicyWeights,
    episodes: usize,
    seed: u64,
) -> Result<actor::EvalReport> {
    let policy = runfiles::policy_from_weights(weights)?;
    actor::evaluate(env, &policy, episodes, seed, None)
}

/// The summary's tracking figures of a report, if it has them.
pub fn summary_tracking(r: &actor::EvalReport) -> Option<proto::status::SummaryTracking> {
    r.tracking.as_ref().map(|t| proto::status::SummaryTracking {
        test: t.test.clone(),
        pass_fraction: t.pass_fraction,
        names: t.names.clone(),
        rms: t.rms.clone(),
        max_abs: t.max_abs.clone(),
    })
}

/// The certificates of the final version the learner has seen while it waits.
#[derive(Default)]
pub struct FinalCertificates {
    pub version: u64,
    pub final_mode: String,
    pub final_cert: Option<Certificate>,
    pub almost: Option<Certificate>,
    pub strict: Option<Certificate>,
}

impl FinalCertificates {
    pub fn new(version: u64, final_mode: &str) -> Self {
        FinalCertificates {
            version,
            final_mode: final_mode.to_string(),
            ..Default::default()
        }
    }

    /// Keeps `c` if it certifies the final version; true once the final mode's arrived.
    pub fn offer(&mut self, c: Certificate) -> bool {
        if c.checkpoint_version == self.version {
            if c.mode == self.final_mode {
                self.final_cert = Some(c);
            } else if c.mode == "almost" {
                self.almost = Some(c);
            } else if c.mode == "strict" {
                self.strict = Some(c);
            }
        }
        self.final_cert.is_some()
    }
}

/// `runs/<run>/summary.json`.
pub fn summary_path(run_dir: &Path) -> PathBuf {
    run_dir.join("summary.json")
}

/// The summary of a finished run, if `run_dir` holds one for `version`.
pub fn finished_summary(run_dir: &Path, version: u64) -> Option<RunSummary> {
    let bytes = std::fs::read(summary_path(run_dir)).ok()?;
    let s: RunSummary = serde_json::from_slice(&bytes).ok()?;
    (s.policy_version == version).then_some(s)
}

/// Writes `summary.json` (temp, fsync, rename).
pub fn write_summary(run_dir: &Path, s: &RunSummary) -> Result<PathBuf> {
    let path = summary_path(run_dir);
    let json = serde_json::to_string_pretty(s)?;
    runfiles::write_atomic(&path, json.as_bytes())
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(path)
}
