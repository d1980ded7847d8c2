//! The learner process: gathers transition batches from rollout workers over Zenoh,
//! runs [`Polyc::update`], publishes weights and checkpoints, answers `get`s for them,
//! and keeps the certifier's counterexamples for the critic's risk.

use crate::agent::Agent;
use crate::algo::{Counterexamples, PolycConfig, Segment, UpdateStats};
use crate::checkpoint;
use crate::lac::LacConfig;
use crate::lifecycle::{self, FinalCertificates, LifecycleState, RunPlan};
use crate::sac::SacConfig;
use crate::sequence::SeqFilter;
use anyhow::{bail, Context, Result};
use proto::net::LatestValue;
use proto::status::{
    Certificate, CheckpointPhase, Claim, CounterexampleSet, EvalMetrics, LearnerMetrics, RunPhase,
    RunStatus, RunSummary,
};
use proto::{keys, Checkpoint, DecodeError, PolicyWeights, TransitionBatch};
use runfiles::{mlp_to_wire, norm_to_wire};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeSet, VecDeque};
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;
use tokio::sync::watch;
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;
use zenoh::Session;

/// Everything the learner process is told.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LearnerConfig {
    pub run: String,
    pub env: String,
    /// Learner id (for metrics and liveliness keys).
    pub id: String,
    pub seed: u64,
    /// Transitions per update (gathered across all workers).
    pub batch_size: usize,
    /// Batches collected with a policy more than this many versions old are dropped.
    pub max_policy_lag: u64,
    /// Write and publish a checkpoint every this many updates (and at the end).
    pub checkpoint_every: u64,
    /// Stop after this many env steps received (None = until told to stop).
    pub max_env_steps: Option<u64>,
    pub run_dir: PathBuf,
    /// Continue from the newest checkpoint in `run_dir`.
    pub resume: bool,
    /// When training ends (the after-update hook asks to stop, or — without a hook —
    /// the step budget is spent), this many more updates train only the Lyapunov critic on transitions of
    /// the final, frozen policy, so the critic the certifier checks has caught up with
    /// the controller it certifies (0 = stop at once).
    #[serde(default)]
    pub critic_polish_updates: u64,
    /// Anneal the critic's learning rate linearly to zero over the polish updates, so
    /// the certified critic is a settled function rather than one snapshot of SGD noise
    /// (the last polish update then takes the smallest step).
    #[serde(default)]
    pub critic_polish_anneal: bool,
    /// Counterexample states kept for the critic's risk: the most recent this many
    /// received on `counterexamples/**` (0 = keep none).
    #[serde(default = "default_counterexample_buffer")]
    pub counterexample_buffer: usize,
    /// Evaluation, early stop, the final certificate and the summary.
    #[serde(default)]
    pub plan: RunPlan,
    /// POLYC's hyper-parameters (for SAC and LAC: those of the Lyapunov critic V_θ they
    /// polish).
    pub algo: PolycConfig,
    /// Train with SAC instead of POLYC / PPO (off-policy: `max_policy_lag` does not
    /// apply).
    #[serde(default)]
    pub sac: Option<SacConfig>,
    /// Train with LAC instead (off-policy, as SAC; at most one of `sac`, `lac`).
    #[serde(default)]
    pub lac: Option<LacConfig>,
    /// Transitions per polish update (None: `batch_size`); SAC publishes after a few
    /// hundred transitions, but its critic polish wants POLYC's batches.
    #[serde(default)]
    pub polish_batch_size: Option<usize>,
    /// While the critic polishes, workers sample the Gaussian policy's actions with at
    /// most this standard deviation (the published log-std is capped at its log; the
    /// checkpoints keep the policy's own). The critic is certified for the policy's
    /// mean, so its data should follow the mean's closed loop into the equilibrium,
    /// where the certificate needs V's finest detail; exploration noise left there
    /// by an entropy bonus scatters them (None: the policy's own σ; SAC and LAC sample
    /// their squashed heads unchanged).
    #[serde(default)]
    pub polish_exploration_std: Option<f32>,
}

impl LearnerConfig {
    /// `sac`, `lac`, `polyc` (β > 0) or `ppo` (β = 0: plain PPO with a co-trained
    /// critic).
    pub fn algo_name(&self) -> &'static str {
        if self.sac.is_some() {
            "sac"
        } else if self.lac.is_some() {
            "lac"
        } else if self.algo.beta == 0.0 {
            "ppo"
        } else {
            "polyc"
        }
    }
}

/// Default of [`LearnerConfig::counterexample_buffer`].
pub const DEFAULT_COUNTEREXAMPLE_BUFFER: usize = 4096;

fn default_counterexample_buffer() -> usize {
    DEFAULT_COUNTEREXAMPLE_BUFFER
}

/// Larger counterexample messages are refused before parsing (the certifier sends a few
/// hundred states, tens of kilobytes).
pub const MAX_COUNTEREXAMPLE_BYTES: usize = 4 << 20;
/// Per message: more states or fixed points than this is malformed.
pub const MAX_COUNTEREXAMPLE_STATES: usize = 16384;
pub const MAX_FIXED_POINTS: usize = 256;

/// Counters that survive a resume.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
pub struct Counters {
    pub env_steps: u64,
    pub transitions_trained: u64,
    pub dropped_stale: u64,
    pub dropped_malformed: u64,
    #[serde(default)]
    pub dropped_duplicate: u64,
    pub episodes: u64,
    pub updates: u64,
    /// Failed writes to the run directory (see [`LearnerMetrics::write_errors`]).
    #[serde(default)]
    pub write_errors: u64,
    /// Where the run is in its lifecycle (its phase, polish progress, when it solved):
    /// stored with every checkpoint so a restart continues in the same phase.
    #[serde(flatten)]
    pub lifecycle: LifecycleState,
}

/// What the learner returns when it stops.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LearnerSummary {
    pub version: u64,
    pub counters: Counters,
    pub last_checkpoint: Option<PathBuf>,
    pub wall_s: f64,
    /// The phase the learner stopped in (`done` for a finished run; another phase when
    /// it was stopped early and can be resumed).
    pub phase: RunPhase,
    /// The run's summary, once done.
    pub summary: Option<RunSummary>,
}

/// Why an incoming batch was not used.
enum Refused {
    Malformed(String),
    /// Too old; carries its length, since its steps were still simulated.
    Stale(usize),
    /// Applied before (or older than its worker's sequence window).
    Duplicate,
}

struct Learner {
    cfg: LearnerConfig,
    agent: Agent,
    /// Drawn at this start ([`proto::Checkpoint::incarnation`]); never restored.
    incarnation: u64,
    /// The incarnation that trained the current weights, which with `version` names
    /// them: this one's, except for a run resumed after its policy is final (certifying,
    /// done), which serves the checkpoint's weights under their own name.
    weights_incarnation: u64,
    version: u64,
    /// The run's highest published version, as recorded in the run directory
    /// ([`runfiles::high_water_path`]).
    high_water: Option<u64>,
    counters: Counters,
    pending: Vec<TransitionBatch>,
    pending_len: usize,
    /// Which (worker, incarnation, seq) were applied.
    sequences: SeqFilter,
    returns: VecDeque<f32>,
    /// Workers whose batches were accepted.
    workers: BTreeSet<String>,
    /// Workers whose liveliness token (`alive/actor/<worker>`) is up.
    actors_alive: BTreeSet<String>,
    obs_dim: usize,
    act_dim: usize,
    warned: u64,
    env: Arc<dyn envs::Env>,
    /// The most recent counterexample states (state coordinates, canonical).
    cex: VecDeque<Vec<f64>>,
    /// The newest set's non-equilibrium fixed points, and that set's checkpoint version.
    fixed_points: Vec<Vec<f64>>,
    fixed_points_version: Option<u64>,
    cex_sets: u64,
}

impl Learner {
    /// Transitions the next update needs (the polish phase may ask for more).
    fn batch_size(&self) -> usize {
        match (self.counters.lifecycle.phase, self.cfg.polish_batch_size) {
            (RunPhase::Polishing, Some(n)) => n,
            _ => self.cfg.batch_size,
        }
    }

    fn check(&self, bytes: &[u8]) -> Result<TransitionBatch, Refused> {
        let b: TransitionBatch =
            proto::decode(bytes).map_err(|e: DecodeError| Refused::Malformed(e.to_string()))?;
        if b.env != self.cfg.env {
            return Err(Refused::Malformed(format!(
                "batch from {} is for env {:?}, this run trains {:?}",
                b.worker, b.env, self.cfg.env
            )));
        }
        if b.obs_dim as usize != self.obs_dim || b.act_dim as usize != self.act_dim {
            return Err(Refused::Malformed(format!(
                "batch from {} has obs/act dims {}/{}, expected {}/{}",
                b.worker, b.obs_dim, b.act_dim, self.obs_dim, self.act_dim
            )));
        }
        if b.policy_version > self.version {
            return Err(Refused::Malformed(format!(
                "batch from {} claims policy version {} but the newest is {}",
                b.worker, b.policy_version, self.version
            )));
        }
        Ok(b)
    }

    /// Decodes and validates a counterexample set: JSON, this run and env, a version the
    /// learner has published, bounded sizes, and every state of the right dimension,
    /// finite and in the certification domain (angles wrapped).
    fn check_counterexamples(&self, bytes: &[u8]) -> Result<CounterexampleSet, String> {
        if bytes.len() > MAX_COUNTEREXAMPLE_BYTES {
            return Err(format!(
                "counterexample message of {} bytes (limit {MAX_COUNTEREXAMPLE_BYTES})",
                bytes.len()
            ));
        }
        let mut set: CounterexampleSet = serde_json::from_slice(bytes)
            .map_err(|e| format!("counterexample message is not a CounterexampleSet: {e}"))?;
        if set.run != self.cfg.run || set.env != self.cfg.env {
            return Err(format!(
                "counterexamples for run {:?} env {:?}, this is run {:?} env {:?}",
                set.run, set.env, self.cfg.run, self.cfg.env
            ));
        }
        if set.checkpoint_version > self.version {
            return Err(format!(
                "counterexamples claim checkpoint version {} but the newest is {}",
                set.checkpoint_version, self.version
            ));
        }
        if set.states.len() > MAX_COUNTEREXAMPLE_STATES || set.fixed_points.len() > MAX_FIXED_POINTS
        {
            return Err(format!(
                "{} counterexamples and {} fixed points (limits {MAX_COUNTEREXAMPLE_STATES}, \
                 {MAX_FIXED_POINTS})",
                set.states.len(),
                set.fixed_points.len()
            ));
        }
        let spec = self.env.spec();
        for s in set.states.iter_mut().chain(set.fixed_points.iter_mut()) {
            if s.len() != spec.state_dim {
                return Err(format!(
                    "a counterexample state has {} coordinates, {} has {}",
                    s.len(),
                    spec.id,
                    spec.state_dim
                ));
            }
            for (i, (&v, &(lo, hi))) in s.iter().zip(&spec.domain).enumerate() {
                // One period either side for angles; a rounding's slack for the rest.
                let slack = if spec.periodic[i] {
                    hi - lo
                } else {
                    1e-6 * (hi - lo)
                };
                if !(v.is_finite() && v >= lo - slack && v <= hi + slack) {
                    return Err(format!(
                        "counterexample coordinate {} = {v} is outside the domain [{lo}, {hi}]",
                        spec.state_names[i]
                    ));
                }
            }
            self.env.canonicalize(s);
        }
        Ok(set)
    }

    fn ingest_counterexamples(&mut self, bytes: &[u8]) {
        match self.check_counterexamples(bytes) {
            Ok(set) => {
                self.cex_sets += 1;
                let cap = self.cfg.counterexample_buffer;
                for s in set.states {
                    self.cex.push_back(s);
                }
                while self.cex.len() > cap {
                    self.cex.pop_front();
                }
                // Fixed points belong to one policy: keep the newest checkpoint's.
                if self
                    .fixed_points_version
                    .is_none_or(|v| set.checkpoint_version >= v)
                {
                    self.fixed_points = set.fixed_points;
                    self.fixed_points_version = Some(set.checkpoint_version);
                }
                tracing::debug!(
                    version = set.checkpoint_version,
                    buffered = self.cex.len(),
                    fixed_points = self.fixed_points.len(),
                    "counterexamples received"
                );
            }
            Err(why) => {
                self.counters.dropped_malformed += 1;
                self.warned += 1;
                if self.warned <= 10 || self.warned.is_multiple_of(1000) {
                    tracing::warn!(
                        dropped = self.counters.dropped_malformed,
                        "dropped a counterexample message: {why}"
                    );
                }
            }
        }
    }

    /// What the next update adds to the critic's risk.
    fn counterexamples(&self) -> Option<Counterexamples> {
        if self.cex.is_empty() && self.fixed_points.is_empty() {
            return None;
        }
        Some(Counterexamples {
            env: self.env.clone(),
            states: self.cex.iter().cloned().collect(),
            fixed_points: self.fixed_points.clone(),
        })
    }

    fn ingest(&mut self, bytes: &[u8]) {
        // A batch is applied (trained on, or counted as stale) at most once, and only a
        // well-formed one takes a place in the sequence windows.
        let checked = self.check(bytes).and_then(|b| {
            if !self.sequences.first_time(&b.worker, b.incarnation, b.seq) {
                Err(Refused::Duplicate)
            } else if !self.agent.is_off_policy()
                && self.version - b.policy_version > self.cfg.max_policy_lag
            {
                Err(Refused::Stale(b.len()))
            } else {
                Ok(b)
            }
        });
        match checked {
            Ok(b) => {
                self.counters.env_steps += b.len() as u64;
                self.counters.episodes += b.episode_returns.len() as u64;
                for &r in &b.episode_returns {
                    if self.returns.len() == 100 {
                        self.returns.pop_front();
                    }
                    self.returns.push_back(r);
                }
                self.workers.insert(b.worker.clone());
                self.pending_len += b.len();
                self.pending.push(b);
            }
            Err(Refused::Stale(len)) => {
                // Stale data was still simulated: count its steps, do not train on it.
                self.counters.env_steps += len as u64;
                self.counters.dropped_stale += 1;
            }
            Err(Refused::Duplicate) => {
                self.counters.dropped_duplicate += 1;
                tracing::debug!(
                    dropped = self.counters.dropped_duplicate,
                    "dropped a batch already applied (same worker, incarnation and seq)"
                );
            }
            Err(Refused::Malformed(why)) => {
                self.counters.dropped_malformed += 1;
                self.warned += 1;
                if self.warned <= 10 || self.warned.is_multiple_of(1000) {
                    tracing::warn!(
                        dropped = self.counters.dropped_malformed,
                        "dropped a transition message: {why}"
                    );
                }
            }
        }
    }

    /// Drops pending batches that became too old while an update ran.
    fn prune_stale(&mut self) {
        if self.agent.is_off_policy() {
            return;
        }
        let (v, lag) = (self.version, self.cfg.max_policy_lag);
        let before = self.pending.len();
        self.pending.retain(|b| v - b.policy_version <= lag);
        self.counters.dropped_stale += (before - self.pending.len()) as u64;
        self.pending_len = self.pending.iter().map(|b| b.len()).sum();
    }

    fn weights(&self) -> PolicyWeights {
        let a = self.agent.lyapunov();
        PolicyWeights {
            run: self.cfg.run.clone(),
            env: self.cfg.env.clone(),
            incarnation: self.weights_incarnation,
            version: self.version,
            policy: mlp_to_wire(&a.policy),
            log_std: match self.cfg.polish_exploration_std {
                Some(std) if a.policy_frozen && std > 0.0 => {
                    a.dist.log_std.iter().map(|&l| l.min(std.ln())).collect()
                }
                _ => a.dist.log_std.as_slice().to_vec(),
            },
            critic: mlp_to_wire(&a.critic),
            normalizer: norm_to_wire(&a.norm),
            squashed: self.agent.squashed_head(),
        }
    }

    fn checkpoint(&self) -> Checkpoint {
        self.agent.to_checkpoint(
            checkpoint::Stamp {
                run: &self.cfg.run,
                env: &self.cfg.env,
                incarnation: self.weights_incarnation,
                version: self.version,
                env_steps: self.counters.env_steps,
            },
            serde_json::to_string(&self.cfg).unwrap_or_default(),
            serde_json::to_string(&self.counters).unwrap_or_default(),
        )
    }

    fn metrics(&self, s: &UpdateStats, wall: f64, update_s: f64) -> LearnerMetrics {
        LearnerMetrics {
            run: self.cfg.run.clone(),
            incarnation: proto::status::incarnation_hex(self.incarnation),
            policy_version: self.version,
            env_steps: self.counters.env_steps,
            transitions_trained: self.counters.transitions_trained,
            dropped_stale: self.counters.dropped_stale,
            dropped_malformed: self.counters.dropped_malformed,
            dropped_duplicate: self.counters.dropped_duplicate,
            write_errors: self.counters.write_errors,
            // Only the live ones: a dead worker's id is no one's to count.
            workers_seen: self
                .workers
                .intersection(&self.actors_alive)
                .cloned()
                .collect(),
            mean_return: if self.returns.is_empty() {
                None
            } else {
                Some(
                    self.returns.iter().map(|&r| r as f64).sum::<f64>() / self.returns.len() as f64,
                )
            },
            episodes: self.counters.episodes,
            steps_per_s: if wall > 0.0 {
                self.counters.env_steps as f64 / wall
            } else {
                0.0
            },
            wall_s: wall,
            update_s,
            counterexample_sets: self.cex_sets,
            counterexamples_buffered: self.cex.len() as u64,
            fixed_points_buffered: self.fixed_points.len() as u64,
            update: s.metrics.clone(),
        }
    }
}

/// The Zenoh side of the learner: publishers and the latest-value queryables.
struct Io<'a> {
    session: &'a Session,
    weights_pub: zenoh::pubsub::Publisher<'a>,
    ckpt_pub: zenoh::pubsub::Publisher<'a>,
    weights: LatestValue,
    checkpoint: LatestValue,
    status: LatestValue,
    endpoints: Vec<String>,
}

impl Io<'_> {
    /// Publishes the current weights, after recording their version as the run's
    /// high-water mark when it is a new one (so no later learner reuses it).
    async fn publish_weights(&self, l: &mut Learner) -> Result<PolicyWeights> {
        if l.high_water.is_none_or(|h| l.version > h) {
            runfiles::write_high_water(&l.cfg.run_dir, l.version, l.weights_incarnation)
                .context("recording the published version before publishing it")?;
            l.high_water = Some(l.version);
        }
        let w = l.weights();
        let bytes = ZBytes::from(proto::encode(&w));
        self.weights.set(keys::weights(&l.cfg.run), bytes.clone());
        self.weights_pub
            .put(bytes)
            .await
            .map_err(proto::net::zerr)?;
        Ok(w)
    }

    /// Writes the checkpoint of the current version (temp + fsync + rename) and
    /// publishes it. A file already at its path is kept only when it is this very state
    /// (the same weights, in the same phase: a stop right after a periodic checkpoint),
    /// so a certificate of it stays a certificate of the file; anything else there (a
    /// corrupt file, another state) is replaced.
    async fn checkpoint(&self, l: &Learner) -> Result<PathBuf> {
        let path = runfiles::checkpoint_path(&l.cfg.run_dir, l.version);
        let fresh = l.checkpoint();
        let keep = runfiles::load(&path)
            .ok()
            .is_some_and(|on_disk| same_state(&on_disk, &fresh));
        let bytes = if keep {
            std::fs::read(&path).with_context(|| format!("reading {}", path.display()))?
        } else {
            let bytes = proto::encode(&fresh);
            runfiles::write_atomic(&path, &bytes)?;
            bytes
        };
        let z = ZBytes::from(bytes);
        self.checkpoint
            .set(keys::checkpoints(&l.cfg.run), z.clone());
        self.ckpt_pub.put(z).await.map_err(proto::net::zerr)?;
        Ok(path)
    }

    async fn status(&self, l: &Learner, wall: f64, summary: Option<RunSummary>) -> Result<()> {
        let lc = &l.counters.lifecycle;
        let s = RunStatus {
            schema_version: proto::status::STATUS_SCHEMA_VERSION,
            run: l.cfg.run.clone(),
            env: l.cfg.env.clone(),
            learner: l.cfg.id.clone(),
            incarnation: proto::status::incarnation_hex(l.incarnation),
            phase: lc.phase,
            policy_version: l.version,
            env_steps: l.counters.env_steps,
            updates: l.counters.updates,
            batch_size: l.batch_size(),
            wall_s: wall,
            eval_mean_return: lc.last_eval.map(|e| e.0),
            eval_std_return: lc.last_eval.map(|e| e.1),
            solved_return: l.env.spec().solved_return,
            solved_at_env_steps: lc.solved_at_env_steps,
            polish_updates_left: (lc.phase == RunPhase::Polishing)
                .then(|| l.cfg.critic_polish_updates.saturating_sub(lc.polish_done)),
            final_version: matches!(lc.phase, RunPhase::Certifying | RunPhase::Done)
                .then_some(l.version),
            endpoints: self.endpoints.clone(),
            updated: proto::status::rfc3339_now(),
            summary,
        };
        let key = keys::status(&l.cfg.run);
        let json = serde_json::to_vec(&s)?;
        self.status.set(key.clone(), json.clone());
        self.session
            .put(&key, json)
            .encoding(zenoh::bytes::Encoding::APPLICATION_JSON)
            .await
            .map_err(proto::net::zerr)
            .with_context(|| format!("publishing {key}"))
    }
}

/// Runs the learner through the run's lifecycle — training, polishing, certifying,
/// done ([`crate::lifecycle`]) — or until `stop` turns true, when it writes a checkpoint
/// of the phase it is in (so `--resume` continues there) and returns.
///
/// `listening` are the endpoints the session listens on, published in the status.
pub async fn run(
    cfg: LearnerConfig,
    session: Session,
    listening: Vec<String>,
    mut stop: watch::Receiver<bool>,
) -> Result<LearnerSummary> {
    cfg.algo.validate().context("learner configuration")?;
    if cfg.batch_size == 0 {
        bail!("batch_size must be at least 1");
    }
    proto::keys::check_chunk("run id", &cfg.run).map_err(anyhow::Error::msg)?;
    let env = envs::make(&cfg.env)?;
    let spec = env.spec().clone();
    let mut eq_obs = vec![0.0f32; spec.obs_dim];
    env.observe(&spec.equilibrium, &mut eq_obs);

    let incarnation = new_incarnation();
    tracing::info!(
        incarnation = %proto::status::incarnation_hex(incarnation),
        "learner incarnation"
    );
    // One learner trains a run: claim it before touching the run directory. (Its
    // liveliness token comes later, after its subscribers and queryables, as for every
    // role: a process whose token is up serves `get`s.)
    let claim = Claim::new(&cfg.run, "learner", &cfg.id, incarnation);
    let (_claim_server, rivals) = proto::net::declare_claim(
        &session,
        &claim,
        &keys::claims_role(&cfg.run, "learner"),
        CLAIM_SETTLE,
        CLAIM_TIMEOUT,
    )
    .await?;
    check_rivals(&claim, &rivals, &cfg.run_dir)?;

    let mut agent = Agent::new(&cfg, &spec, eq_obs)?;
    let mut version = 0;
    let mut weights_incarnation = incarnation;
    let mut counters = Counters::default();
    let high_water = runfiles::read_high_water(&cfg.run_dir)?;
    let existing = runfiles::load_latest(&cfg.run_dir)?;
    match (cfg.resume, existing) {
        (true, Some((path, c))) => {
            if c.env != cfg.env {
                bail!("checkpoint {} is for env {:?}, not {:?}", path.display(), c.env, cfg.env);
            }
            agent.restore(&c)?;
            version = c.version;
            weights_incarnation = c.incarnation;
            counters = serde_json::from_str(&c.counters_json).with_context(|| {
                format!("reading the counters (phase, steps) stored in {}", path.display())
            })?;
            tracing::info!(
                "resumed from {} (version {version}, {} env steps, phase {})",
                path.display(),
                counters.env_steps,
                counters.lifecycle.phase.name()
            );
        }
        (true, None) => tracing::info!("--resume: no checkpoint in {} yet, starting a new run", cfg.run_dir.display()),
        (false, Some((path, _))) => bail!(
            "run directory {} already holds checkpoint {}; pass --resume to continue it or choose another --run",
            cfg.run_dir.display(),
            path.display()
        ),
        (false, None) => {}
    }
    // Versions are never reused: a learner that will publish new weights continues
    // above both its checkpoint and every version the run has published (a kill after
    // publishing, before checkpointing, leaves the high-water mark above the
    // checkpoint). A run whose policy is final keeps serving it under its own name.
    if matches!(
        counters.lifecycle.phase,
        RunPhase::Training | RunPhase::Polishing
    ) && (high_water.is_some() || weights_incarnation != incarnation)
    {
        let next = version.max(high_water.unwrap_or(0)) + 1;
        tracing::info!(
            checkpoint_version = version,
            published_high_water = ?high_water,
            "continuing at version {next}: no version is published twice"
        );
        version = next;
        weights_incarnation = incarnation;
    }
    // The first write to the run directory. Before it, the run directory's lock, for a
    // rival the claims cannot reach (another Zenoh network on a shared disk); held
    // until this process ends. (What was read before it is only read.)
    let _run_lock = runfiles::lock_run_dir(&cfg.run_dir, &claim.describe())?;
    for p in runfiles::remove_temp_files(&cfg.run_dir) {
        tracing::info!("removed {}, left by a writer that was killed", p.display());
    }
    runfiles::write_atomic(
        &cfg.run_dir.join("config.json"),
        serde_json::to_string_pretty(&cfg)?.as_bytes(),
    )?;
    let mut metrics_log = runfiles::JsonLines::open(&cfg.run_dir.join("metrics.jsonl"))?;
    // The learning curve on disk: the published evaluations are gone for whoever was not
    // subscribed, and a figure is drawn from the run directory long after.
    let mut eval_log = runfiles::JsonLines::open(&cfg.run_dir.join("eval.jsonl"))?;

    let mut l = Learner {
        incarnation,
        weights_incarnation,
        high_water,
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        agent,
        version,
        counters,
        pending: Vec::new(),
        pending_len: 0,
        sequences: SeqFilter::default(),
        returns: VecDeque::new(),
        workers: BTreeSet::new(),
        actors_alive: BTreeSet::new(),
        warned: 0,
        env: env.clone(),
        cex: VecDeque::new(),
        fixed_points: Vec::new(),
        fixed_points_version: None,
        cex_sets: 0,
        cfg,
    };
    if l.counters.lifecycle.phase != RunPhase::Training {
        // Polishing (or certifying) a policy that is already final.
        l.agent.freeze_policy();
    }
    let run = l.cfg.run.clone();
    let json = zenoh::bytes::Encoding::APPLICATION_JSON;
    let subscriber = session
        .declare_subscriber(keys::transitions_all(&run))
        .await
        .map_err(proto::net::zerr)?;
    let cex_subscriber = session
        .declare_subscriber(keys::counterexamples_all(&run))
        .await
        .map_err(proto::net::zerr)?;
    // Declared now so that no certificate of the final version can slip past.
    let cert_subscriber = session
        .declare_subscriber(keys::certificates_all(&run))
        .await
        .map_err(proto::net::zerr)?;
    let _token = session
        .liveliness()
        .declare_token(keys::alive(&run, "learner", &l.cfg.id))
        .await
        .map_err(proto::net::zerr)?;
    // A learner that appears later (or across a healed partition) is checked again.
    let learners_alive = session
        .liveliness()
        .declare_subscriber(keys::alive_role(&run, "learner"))
        .await
        .map_err(proto::net::zerr)?;
    let actors_alive = session
        .liveliness()
        .declare_subscriber(keys::alive_role(&run, "actor"))
        .history(true)
        .await
        .map_err(proto::net::zerr)?;
    let io = Io {
        session: &session,
        weights_pub: session
            .declare_publisher(keys::weights(&run))
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(proto::net::zerr)?,
        ckpt_pub: session
            .declare_publisher(keys::checkpoints(&run))
            .congestion_control(CongestionControl::Block)
            .await
            .map_err(proto::net::zerr)?,
        weights: LatestValue::declare(&session, keys::weights(&run), Default::default()).await?,
        checkpoint: LatestValue::declare(&session, keys::checkpoints(&run), Default::default())
            .await?,
        status: LatestValue::declare(&session, keys::status(&run), json.clone()).await?,
        endpoints: listening,
    };
    // A finished run is not trained again: say so, and serve its final status.
    if l.counters.lifecycle.phase == RunPhase::Certifying {
        if let Some(summary) = lifecycle::finished_summary(&l.cfg.run_dir, l.version) {
            tracing::info!(
                "run {run} is finished (version {}, {}); nothing to do",
                l.version,
                lifecycle::summary_path(&l.cfg.run_dir).display()
            );
            l.counters.lifecycle.phase = RunPhase::Done;
            io.status(&l, summary.wall_s, Some(summary.clone())).await?;
            return Ok(LearnerSummary {
                version: l.version,
                counters: l.counters.clone(),
                last_checkpoint: Some(runfiles::checkpoint_path(&l.cfg.run_dir, l.version)),
                wall_s: summary.wall_s,
                phase: RunPhase::Done,
                summary: Some(summary),
            });
        }
    }
    let metrics_key = keys::metrics(&run, "learner", &l.cfg.id);
    let eval_key = keys::metrics(&run, "eval", &l.cfg.id);
    let mut weights = io.publish_weights(&mut l).await?;

    let started = Instant::now();
    let wall = |l: &Learner| l.counters.lifecycle.wall_s_before + started.elapsed().as_secs_f64();
    let start_steps = l.counters.env_steps;
    let mut last_checkpoint = None;
    let mut updating: Option<tokio::task::JoinHandle<(Agent, Result<UpdateStats>, f64)>> = None;
    let mut stopping = false;
    io.status(&l, wall(&l), None).await?;
    tracing::info!(run = %run, version = l.version, phase = l.counters.lifecycle.phase.name(), "learner up; waiting for transitions");

    // Training and polishing: one update per batch.
    while matches!(
        l.counters.lifecycle.phase,
        RunPhase::Training | RunPhase::Polishing
    ) {
        // A stop request wins over an update in flight: its result is discarded (the
        // task finishes in the background), so the last published and checkpointed
        // policy is the newest one anyone saw.
        if stopping {
            break;
        }
        if updating.is_none() {
            l.prune_stale();
            if l.pending_len >= l.batch_size() {
                let mut batches = std::mem::take(&mut l.pending);
                // Arrival order depends on timing; training order should not.
                batches.sort_by(|a, b| (&a.worker, a.seq).cmp(&(&b.worker, b.seq)));
                l.pending_len = 0;
                // The update works on a copy; `l.agent` keeps serving weights meanwhile.
                let mut agent = l.agent.clone();
                agent.set_counterexamples(l.counterexamples());
                agent.anneal(l.counters.env_steps);
                if l.counters.lifecycle.phase == RunPhase::Polishing && l.cfg.critic_polish_anneal {
                    let left = l.cfg.critic_polish_updates - l.counters.lifecycle.polish_done;
                    agent.anneal_critic(left as f32 / l.cfg.critic_polish_updates as f32);
                }
                updating = Some(tokio::task::spawn_blocking(move || {
                    let t = Instant::now();
                    let segs: Vec<Segment> = batches.iter().map(Segment::of).collect();
                    let r = agent.update(&segs);
                    (agent, r, t.elapsed().as_secs_f64())
                }));
            }
        }
        tokio::select! {
            sample = subscriber.recv_async() => {
                match sample {
                    Ok(s) => l.ingest(&s.payload().to_bytes()),
                    Err(e) => bail!("transition subscriber closed: {e}"),
                }
            }
            sample = cex_subscriber.recv_async() => {
                match sample {
                    Ok(s) => l.ingest_counterexamples(&s.payload().to_bytes()),
                    Err(e) => bail!("counterexample subscriber closed: {e}"),
                }
            }
            done = async { updating.as_mut().expect("guarded").await }, if updating.is_some() => {
                updating = None;
                let (agent, result, update_s) = done.context("update task panicked")?;
                l.agent = agent;
                let stats = result?;
                l.version += 1;
                l.counters.updates += 1;
                l.counters.transitions_trained += stats.transitions as u64;
                weights = io.publish_weights(&mut l).await?;
                let w = wall(&l);
                let mut m = l.metrics(&stats, w, update_s);
                m.steps_per_s =
                    (l.counters.env_steps - start_steps) as f64 / started.elapsed().as_secs_f64().max(1e-9);
                if let Err(e) = metrics_log.append(&serde_json::to_string(&m)?) {
                    l.counters.write_errors += 1;
                    m.write_errors = l.counters.write_errors;
                    tracing::error!(version = l.version, errors = l.counters.write_errors, "could not append to metrics.jsonl: {e:#}");
                }
                proto::net::put_json(&session, &metrics_key, &m).await?;
                tracing::debug!(version = l.version, ?m.mean_return, risk = stats.metrics.lyapunov_risk, "update");

                let before = l.counters.lifecycle.phase;
                let mut eval_s = 0.0;
                let mut evaluated = false;
                match before {
                    RunPhase::Training => {
                        let budget_spent = l.cfg.max_env_steps.is_some_and(|m| l.counters.env_steps >= m);
                        // Every `eval_every` updates, and always the final policy: the
                        // curve and the stop-set figure end on it.
                        let solved = if budget_spent || l.counters.updates.is_multiple_of(l.cfg.plan.eval_every.max(1)) {
                            evaluated = true;
                            let t = Instant::now();
                            let eval = tokio::task::block_in_place(|| {
                                lifecycle::evaluate(
                                    &l.env,
                                    &weights,
                                    l.cfg.plan.eval_episodes,
                                    lifecycle::stop_set_seed(l.cfg.seed),
                                )
                            });
                            eval_s = t.elapsed().as_secs_f64();
                            match eval {
                                Ok((mean, std)) => {
                                    l.counters.lifecycle.last_eval = Some((mean, std));
                                    mean >= spec.solved_return
                                }
                                Err(e) => {
                                    tracing::warn!("evaluation of version {} failed: {e:#}", l.version);
                                    false
                                }
                            }
                        } else {
                            false
                        };
                        let lc = &mut l.counters.lifecycle;
                        if solved && lc.solved_at_env_steps.is_none() {
                            lc.solved_at_env_steps = Some(l.counters.env_steps);
                            lc.solved_at_wall_s = Some(w);
                            tracing::info!(version = l.version, env_steps = l.counters.env_steps, "solved");
                        }
                        if (solved && l.cfg.plan.early_stop) || budget_spent {
                            lc.phase = if l.cfg.critic_polish_updates > 0 {
                                RunPhase::Polishing
                            } else {
                                RunPhase::Certifying
                            };
                            l.agent.freeze_policy();
                            tracing::info!(
                                version = l.version,
                                why = if solved { "solved" } else { "step budget spent" },
                                polish_updates = l.cfg.critic_polish_updates,
                                "policy final"
                            );
                        }
                    }
                    RunPhase::Polishing => {
                        let lc = &mut l.counters.lifecycle;
                        lc.polish_done += 1;
                        if lc.polish_done >= l.cfg.critic_polish_updates {
                            lc.phase = RunPhase::Certifying;
                        }
                    }
                    RunPhase::Certifying | RunPhase::Done => unreachable!("the loop trains only"),
                }
                // The evaluation of this update, if it had one; while polishing the
                // policy is frozen, so its evaluation is the one it was frozen with.
                let polishing = before == RunPhase::Polishing;
                if let Some((mean, std)) = l.counters.lifecycle.last_eval.filter(|_| evaluated || polishing) {
                    let e = EvalMetrics {
                        run: run.clone(),
                        policy_version: l.version,
                        env_steps: l.counters.env_steps,
                        mean_return: mean,
                        std_return: std,
                        episodes: l.cfg.plan.eval_episodes as u64,
                        eval_s,
                    };
                    // As metrics.jsonl: a full disk costs the curve, not the run. The
                    // error shows in the next update's metrics (this one's are out).
                    if let Err(err) = eval_log.append(&serde_json::to_string(&e)?) {
                        l.counters.write_errors += 1;
                        tracing::error!(version = l.version, errors = l.counters.write_errors, "could not append to eval.jsonl: {err:#}");
                    }
                    proto::net::put_json(&session, &eval_key, &e).await?;
                }
                // A phase change is always checkpointed, so a restart continues in it.
                if l.counters.lifecycle.phase != before {
                    // The final checkpoint and phase changes must be on disk: an error
                    // here stops the learner.
                    last_checkpoint = Some(save_now(&io, &mut l, w).await?);
                } else if l.version.is_multiple_of(l.cfg.checkpoint_every.max(1)) {
                    match save_now(&io, &mut l, w).await {
                        Ok(p) => last_checkpoint = Some(p),
                        Err(e) => {
                            l.counters.write_errors += 1;
                            tracing::error!(version = l.version, errors = l.counters.write_errors, "checkpoint not saved, training goes on: {e:#}");
                        }
                    }
                }
                io.status(&l, w, None).await?;
            }
            _ = stop.changed() => {
                if *stop.borrow() {
                    stopping = true;
                }
            }
            s = actors_alive.recv_async() => {
                let s = s.map_err(|e| anyhow::anyhow!("actor liveliness subscriber closed: {e}"))?;
                let worker = keys::last_chunk(s.key_expr().as_str()).to_string();
                match s.kind() {
                    zenoh::sample::SampleKind::Put => l.actors_alive.insert(worker),
                    zenoh::sample::SampleKind::Delete => l.actors_alive.remove(&worker),
                };
            }
            s = learners_alive.recv_async() => {
                let s = s.map_err(|e| anyhow::anyhow!("learner liveliness subscriber closed: {e}"))?;
                if s.kind() == zenoh::sample::SampleKind::Put {
                    let pattern = keys::claims_role(&run, "learner");
                    let rivals = proto::net::other_claims(&session, &claim, &pattern, CLAIM_TIMEOUT).await?;
                    // An older learner wins: stop at once, writing nothing more.
                    check_rivals(&claim, &rivals, &l.cfg.run_dir)?;
                }
            }
        }
    }
    if l.counters.lifecycle.phase != RunPhase::Certifying {
        // Stopped early: a checkpoint of where we are, for `--resume`.
        // Kept when the file there is this state, written otherwise (even over a
        // corrupt file at the path).
        let w = wall(&l);
        last_checkpoint = Some(save_now(&io, &mut l, w).await?);
        tracing::info!(
            version = l.version,
            phase = l.counters.lifecycle.phase.name(),
            "learner stopped; --resume continues the run"
        );
        return Ok(LearnerSummary {
            version: l.version,
            counters: l.counters.clone(),
            last_checkpoint,
            wall_s: wall(&l),
            phase: l.counters.lifecycle.phase,
            summary: None,
        });
    }

    // Certifying: the final checkpoint is on disk; wait for its certificate.
    let final_path = runfiles::checkpoint_path(&l.cfg.run_dir, l.version);
    if last_checkpoint.as_ref() != Some(&final_path) {
        // Resumed in this phase: written again unless the file there is this state, and
        // published again for the certifier.
        let w = wall(&l);
        save_now(&io, &mut l, w).await?;
    }
    io.status(&l, wall(&l), None).await?;
    let mut finals = FinalCertificates::new(l.version, &l.cfg.plan.final_cert_mode);
    tracing::info!(version = l.version, mode = %finals.final_mode, "final checkpoint written; waiting for its certificate");
    // A certifier that certified it before we subscribed (a resumed run) answers a get.
    if let Ok(replies) = session
        .get(keys::certificate(&run, l.version))
        .timeout(std::time::Duration::from_secs(2))
        .await
    {
        while let Ok(r) = replies.recv_async().await {
            if let Ok(s) = r.result() {
                if let Ok(c) = serde_json::from_slice::<Certificate>(&s.payload().to_bytes()) {
                    finals.offer(c);
                }
            }
        }
    }
    let deadline =
        tokio::time::Instant::now() + std::time::Duration::from_secs(l.cfg.plan.certify_timeout_s);
    while finals.final_cert.is_none() && l.cfg.plan.certify_timeout_s > 0 {
        tokio::select! {
            s = cert_subscriber.recv_async() => {
                let s = s.map_err(|e| anyhow::anyhow!("certificate subscriber closed: {e}"))?;
                match serde_json::from_slice::<Certificate>(&s.payload().to_bytes()) {
                    Ok(c) if c.run == run => { finals.offer(c); }
                    Ok(_) => {}
                    Err(e) => tracing::warn!("ignoring a certificate message: {e}"),
                }
            }
            // Actors may still send; nothing trains on it now.
            _ = subscriber.recv_async() => {}
            _ = tokio::time::sleep_until(deadline) => {
                tracing::warn!(version = l.version, "no {} certificate within {} s", finals.final_mode, l.cfg.plan.certify_timeout_s);
                break;
            }
            _ = stop.changed() => {
                if *stop.borrow() {
                    tracing::info!(version = l.version, "stopped while waiting for the certificate; --resume waits again");
                    return Ok(LearnerSummary {
                        version: l.version,
                        counters: l.counters.clone(),
                        last_checkpoint: Some(final_path),
                        wall_s: wall(&l),
                        phase: RunPhase::Certifying,
                        summary: None,
                    });
                }
            }
        }
    }

    // Done: the summary evaluates the final policy itself, on the stop set and held out.
    let plan = l.cfg.plan.clone();
    let (env2, w2, seed) = (l.env.clone(), weights.clone(), l.cfg.seed);
    let (stop_eval, heldout) = tokio::task::spawn_blocking(move || {
        let a = lifecycle::evaluate(
            &env2,
            &w2,
            plan.eval_episodes,
            lifecycle::stop_set_seed(seed),
        );
        let b = lifecycle::evaluate_report(
            &env2,
            &w2,
            plan.heldout_episodes,
            lifecycle::heldout_seed(seed),
        );
        (a, b)
    })
    .await
    .context("evaluation task panicked")?;
    let (eval_mean, eval_std) = stop_eval.context("evaluating the final policy")?;
    let heldout = heldout.context("held-out evaluation of the final policy")?;
    let (heldout_mean, heldout_std) = (heldout.mean_return, heldout.std_return);
    let lc = &l.counters.lifecycle;
    let mut summary = RunSummary {
        run: run.clone(),
        env: l.cfg.env.clone(),
        algo: l.cfg.algo_name().into(),
        seed: l.cfg.seed,
        solved: eval_mean >= spec.solved_return,
        heldout_solved: heldout_mean >= spec.solved_return,
        eval_mean_return: eval_mean,
        eval_std_return: eval_std,
        eval_episodes: l.cfg.plan.eval_episodes,
        heldout_mean_return: heldout_mean,
        heldout_std_return: heldout_std,
        heldout_episodes: l.cfg.plan.heldout_episodes,
        heldout_tracking: lifecycle::summary_tracking(&heldout),
        env_steps: l.counters.env_steps,
        solved_at_env_steps: lc.solved_at_env_steps,
        wall_s: wall(&l),
        solved_at_wall_s: lc.solved_at_wall_s,
        policy_version: l.version,
        updates: l.counters.updates,
        dropped_stale: l.counters.dropped_stale,
        dropped_malformed: l.counters.dropped_malformed,
        dropped_duplicate: l.counters.dropped_duplicate,
        checkpoint: Some(final_path.display().to_string()),
        ..Default::default()
    };
    summary.set_certificates(
        finals.final_cert.as_ref(),
        finals.almost.as_ref(),
        finals.strict.as_ref(),
    );
    let path = lifecycle::write_summary(&l.cfg.run_dir, &summary)?;
    l.counters.lifecycle.phase = RunPhase::Done;
    io.status(&l, wall(&l), Some(summary.clone())).await?;
    tracing::info!(version = l.version, summary = %path.display(), "run done");
    Ok(LearnerSummary {
        version: l.version,
        counters: l.counters.clone(),
        last_checkpoint: Some(final_path),
        wall_s: wall(&l),
        phase: RunPhase::Done,
        summary: Some(summary),
    })
}

/// How long a starting learner waits for its claim to reach the other sessions before
/// it asks who else claims the run, and how long it waits for their answers.
const CLAIM_SETTLE: std::time::Duration = std::time::Duration::from_millis(500);
const CLAIM_TIMEOUT: std::time::Duration = std::time::Duration::from_secs(2);

/// Refuses to go on when an older learner claims the run (it trains, this one must not
/// write to the run directory); a younger one is only reported, as it refuses itself.
fn check_rivals(own: &Claim, rivals: &[Claim], run_dir: &std::path::Path) -> Result<()> {
    // The oldest of them is the one that trains.
    if let Some(older) = rivals
        .iter()
        .filter(|r| r.precedes(own))
        .min_by_key(|r| (r.started_unix_ms, r.incarnation.clone()))
    {
        bail!(
            "another learner already trains run {}: {}. This learner ({}) refuses to train \
             it and writes nothing to {}; stop the other one first, or choose another --run",
            own.run,
            older.describe(),
            own.describe(),
            run_dir.display()
        );
    }
    for younger in rivals {
        tracing::warn!(
            "another learner started on run {}: {}; it is younger than this one ({}) and \
             must refuse to train",
            own.run,
            younger.describe(),
            own.describe()
        );
    }
    Ok(())
}

/// A random nonzero incarnation for this learner start (0 means "none" on the wire).
fn new_incarnation() -> u64 {
    use rand::Rng;
    rand::thread_rng().gen_range(1..=u64::MAX)
}

/// Whether two checkpoints hold the same learner state: version, networks, normaliser
/// and lifecycle phase (timestamps and wall-clock counters may differ).
fn same_state(a: &Checkpoint, b: &Checkpoint) -> bool {
    let phase = |c: &Checkpoint| {
        serde_json::from_str::<CheckpointPhase>(&c.counters_json)
            .ok()
            .map(|p| p.phase)
    };
    a.run == b.run
        && a.version == b.version
        && a.policy == b.policy
        && a.log_std == b.log_std
        && a.value == b.value
        && a.critic == b.critic
        && a.normalizer == b.normalizer
        && a.squashed == b.squashed
        && a.off_policy == b.off_policy
        && phase(a).is_some()
        && phase(a) == phase(b)
}

/// Checkpoints the current version with the run's wall time so far.
async fn save_now(io: &Io<'_>, l: &mut Learner, wall: f64) -> Result<PathBuf> {
    let before = l.counters.lifecycle.wall_s_before;
    l.counters.lifecycle.wall_s_before = wall;
    let r = io.checkpoint(l).await;
    l.counters.lifecycle.wall_s_before = before;
    r
}
