//! The learner process: gathers transition batches from rollout workers over Zenoh,
//! runs [`Polyc::update`], publishes weights and checkpoints, answers `get`s for them,
//! and keeps the certifier's counterexamples for the critic's risk.

use crate::algo::{Counterexamples, Polyc, PolycConfig, Segment, UpdateStats};
use crate::checkpoint;
use anyhow::{bail, Context, Result};
use nn::{mlp_to_wire, norm_to_wire};
use proto::status::{CounterexampleSet, LearnerMetrics};
use proto::{keys, DecodeError, PolicyWeights, TransitionBatch};
use serde::{Deserialize, Serialize};
use std::collections::{BTreeSet, VecDeque};
use std::io::Write;
use std::path::PathBuf;
use std::sync::{Arc, Mutex};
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
    pub algo: PolycConfig,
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
    pub episodes: u64,
    pub updates: u64,
}

/// What the learner returns when it stops.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct LearnerSummary {
    pub version: u64,
    pub counters: Counters,
    pub last_checkpoint: Option<PathBuf>,
    pub wall_s: f64,
}

/// Called by the learner after every update, before the next one starts, with the
/// metrics and the weights just published; returning `true` stops training at exactly
/// these weights (an early-stopping callback, like Stable-Baselines3's `EvalCallback`).
pub type AfterUpdate = Box<dyn FnMut(&LearnerMetrics, &PolicyWeights) -> bool + Send>;

struct Shared {
    weights: Mutex<Option<ZBytes>>,
    checkpoint: Mutex<Option<ZBytes>>,
}

/// Why an incoming batch was not used.
enum Refused {
    Malformed(String),
    /// Too old; carries its length, since its steps were still simulated.
    Stale(usize),
}

struct Learner {
    cfg: LearnerConfig,
    agent: Polyc,
    version: u64,
    counters: Counters,
    pending: Vec<TransitionBatch>,
    pending_len: usize,
    returns: VecDeque<f32>,
    workers: BTreeSet<String>,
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
        if self.version - b.policy_version > self.cfg.max_policy_lag {
            return Err(Refused::Stale(b.len()));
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
        match self.check(bytes) {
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
        let (v, lag) = (self.version, self.cfg.max_policy_lag);
        let before = self.pending.len();
        self.pending.retain(|b| v - b.policy_version <= lag);
        self.counters.dropped_stale += (before - self.pending.len()) as u64;
        self.pending_len = self.pending.iter().map(|b| b.len()).sum();
    }

    fn weights(&self) -> PolicyWeights {
        let a = &self.agent;
        PolicyWeights {
            run: self.cfg.run.clone(),
            env: self.cfg.env.clone(),
            version: self.version,
            policy: mlp_to_wire(&a.policy),
            log_std: a.dist.log_std.as_slice().to_vec(),
            critic: mlp_to_wire(&a.critic),
            normalizer: norm_to_wire(&a.norm),
        }
    }

    fn checkpoint_bytes(&self) -> Vec<u8> {
        let a = &self.agent;
        let c = checkpoint::to_checkpoint(
            a,
            &self.cfg.run,
            &self.cfg.env,
            self.version,
            self.counters.env_steps,
            serde_json::to_string(&self.cfg).unwrap_or_default(),
            serde_json::to_string(&self.counters).unwrap_or_default(),
        );
        proto::encode(&c)
    }

    fn metrics(&self, s: &UpdateStats, wall: f64, update_s: f64) -> LearnerMetrics {
        LearnerMetrics {
            run: self.cfg.run.clone(),
            policy_version: self.version,
            env_steps: self.counters.env_steps,
            transitions_trained: self.counters.transitions_trained,
            dropped_stale: self.counters.dropped_stale,
            dropped_malformed: self.counters.dropped_malformed,
            workers_seen: self.workers.iter().cloned().collect(),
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

/// Runs the learner until `stop` turns true, the step budget is spent, or `after_update`
/// asks to stop.
pub async fn run(
    cfg: LearnerConfig,
    session: Session,
    mut stop: watch::Receiver<bool>,
    mut after_update: Option<AfterUpdate>,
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

    std::fs::create_dir_all(&cfg.run_dir)
        .with_context(|| format!("creating run directory {}", cfg.run_dir.display()))?;
    let mut agent = Polyc::new(cfg.algo.clone(), &spec, eq_obs, cfg.seed);
    let mut version = 0;
    let mut counters = Counters::default();
    let existing = checkpoint::load_latest(&cfg.run_dir)?;
    match (cfg.resume, existing) {
        (true, Some((path, c))) => {
            if c.env != cfg.env {
                bail!("checkpoint {} is for env {:?}, not {:?}", path.display(), c.env, cfg.env);
            }
            checkpoint::restore(&mut agent, &c)?;
            version = c.version;
            counters = serde_json::from_str(&c.counters_json).unwrap_or_default();
            tracing::info!("resumed from {} (version {version}, {} env steps)", path.display(), counters.env_steps);
        }
        (true, None) => tracing::info!("--resume: no checkpoint in {} yet, starting a new run", cfg.run_dir.display()),
        (false, Some((path, _))) => bail!(
            "run directory {} already holds checkpoint {}; pass --resume to continue it or choose another --run",
            cfg.run_dir.display(),
            path.display()
        ),
        (false, None) => {}
    }
    for p in checkpoint::remove_temp_files(&cfg.run_dir) {
        tracing::info!("removed {}, left by a writer that was killed", p.display());
    }
    checkpoint::write_atomic(
        &cfg.run_dir.join("config.json"),
        serde_json::to_string_pretty(&cfg)?.as_bytes(),
    )?;
    let mut metrics_log = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(cfg.run_dir.join("metrics.jsonl"))
        .context("opening metrics.jsonl")?;

    let mut l = Learner {
        obs_dim: spec.obs_dim,
        act_dim: spec.act_dim,
        agent,
        version,
        counters,
        pending: Vec::new(),
        pending_len: 0,
        returns: VecDeque::new(),
        workers: BTreeSet::new(),
        warned: 0,
        env: env.clone(),
        cex: VecDeque::new(),
        fixed_points: Vec::new(),
        fixed_points_version: None,
        cex_sets: 0,
        cfg,
    };
    let run = l.cfg.run.clone();
    let shared = Arc::new(Shared {
        weights: Mutex::new(None),
        checkpoint: Mutex::new(None),
    });

    let subscriber = session
        .declare_subscriber(keys::transitions_all(&run))
        .await
        .map_err(proto::net::zerr)?;
    let cex_subscriber = session
        .declare_subscriber(keys::counterexamples_all(&run))
        .await
        .map_err(proto::net::zerr)?;
    let _token = session
        .liveliness()
        .declare_token(keys::alive(&run, "learner", &l.cfg.id))
        .await
        .map_err(proto::net::zerr)?;
    let weights_pub = session
        .declare_publisher(keys::weights(&run))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(proto::net::zerr)?;
    let ckpt_pub = session
        .declare_publisher(keys::checkpoints(&run))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(proto::net::zerr)?;
    let metrics_key = keys::metrics(&run, "learner", &l.cfg.id);
    spawn_queryable(&session, keys::weights(&run), shared.clone(), |s| {
        &s.weights
    })
    .await?;
    spawn_queryable(&session, keys::checkpoints(&run), shared.clone(), |s| {
        &s.checkpoint
    })
    .await?;

    let publish_weights = |l: &Learner| -> (ZBytes, Arc<PolicyWeights>) {
        let w = l.weights();
        (ZBytes::from(proto::encode(&w)), Arc::new(w))
    };
    let (wb, _) = publish_weights(&l);
    *shared.weights.lock().unwrap() = Some(wb.clone());
    weights_pub.put(wb).await.map_err(proto::net::zerr)?;

    let started = Instant::now();
    let start_steps = l.counters.env_steps;
    let mut last_checkpoint = None;
    let mut updating: Option<tokio::task::JoinHandle<(Polyc, Result<UpdateStats>, f64)>> = None;
    let mut stopping = false;
    // Critic-only updates left once training has ended (None: still training).
    let mut polish_left: Option<u64> = None;
    let polish = |l: &mut Learner, left: &mut Option<u64>| -> bool {
        if left.is_none() && l.cfg.critic_polish_updates > 0 {
            tracing::info!(
                version = l.version,
                updates = l.cfg.critic_polish_updates,
                "policy final; training the critic only"
            );
            l.agent.policy_frozen = true;
            *left = Some(l.cfg.critic_polish_updates);
            true
        } else {
            false
        }
    };
    tracing::info!(run = %run, version = l.version, "learner up; waiting for transitions");

    loop {
        // A stop request wins over an update in flight: its result is discarded (the
        // task finishes in the background), so the last published and checkpointed
        // policy is the one the supervisor saw.
        if stopping {
            break;
        }
        if updating.is_none() {
            // The budget is a hard stop under a supervisor's hook (`polyc up` polishes
            // only once solved); a standalone learner polishes when its budget is spent.
            if polish_left.is_none()
                && l.cfg
                    .max_env_steps
                    .is_some_and(|m| l.counters.env_steps >= m)
                && (after_update.is_some() || !polish(&mut l, &mut polish_left))
            {
                break;
            }
            if polish_left == Some(0) {
                break;
            }
            l.prune_stale();
            if l.pending_len >= l.cfg.batch_size {
                let mut batches = std::mem::take(&mut l.pending);
                // Arrival order depends on timing; training order should not.
                batches.sort_by(|a, b| (&a.worker, a.seq).cmp(&(&b.worker, b.seq)));
                l.pending_len = 0;
                // The update works on a copy; `l.agent` keeps serving weights meanwhile.
                let mut agent = l.agent.clone();
                agent.counterexamples = l.counterexamples();
                agent.anneal(l.counters.env_steps);
                if let (Some(left), true) = (polish_left, l.cfg.critic_polish_anneal) {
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
                let (wb, wa) = publish_weights(&l);
                *shared.weights.lock().unwrap() = Some(wb.clone());
                weights_pub.put(wb).await.map_err(proto::net::zerr)?;
                let wall = started.elapsed().as_secs_f64();
                let mut m = l.metrics(&stats, wall, update_s);
                m.steps_per_s = (l.counters.env_steps - start_steps) as f64 / wall.max(1e-9);
                writeln!(metrics_log, "{}", serde_json::to_string(&m)?).ok();
                proto::net::put_json(&session, &metrics_key, &m).await?;
                tracing::debug!(version = l.version, ?m.mean_return, risk = stats.metrics.lyapunov_risk, "update");
                if l.version.is_multiple_of(l.cfg.checkpoint_every.max(1)) {
                    last_checkpoint = Some(save_and_publish(&l, &shared, &ckpt_pub).await?);
                }
                if let Some(left) = polish_left.as_mut() {
                    *left = left.saturating_sub(1);
                } else if let Some(hook) = after_update.as_mut() {
                    if tokio::task::block_in_place(|| hook(&m, &wa))
                        && !polish(&mut l, &mut polish_left)
                    {
                        stopping = true;
                    }
                }
            }
            _ = stop.changed() => {
                if *stop.borrow() {
                    stopping = true;
                }
            }
        }
    }
    // A final checkpoint, unless the last update just wrote one.
    let path = checkpoint::checkpoint_path(&l.cfg.run_dir, l.version);
    if !path.exists() {
        last_checkpoint = Some(save_and_publish(&l, &shared, &ckpt_pub).await?);
    } else {
        last_checkpoint = last_checkpoint.or(Some(path));
    }
    Ok(LearnerSummary {
        version: l.version,
        counters: l.counters.clone(),
        last_checkpoint,
        wall_s: started.elapsed().as_secs_f64(),
    })
}

async fn save_and_publish(
    l: &Learner,
    shared: &Shared,
    publisher: &zenoh::pubsub::Publisher<'_>,
) -> Result<PathBuf> {
    let bytes = l.checkpoint_bytes();
    let path = checkpoint::checkpoint_path(&l.cfg.run_dir, l.version);
    checkpoint::write_atomic(&path, &bytes)?;
    let z = ZBytes::from(bytes);
    *shared.checkpoint.lock().unwrap() = Some(z.clone());
    publisher.put(z).await.map_err(proto::net::zerr)?;
    Ok(path)
}

/// Answers `get` on `key` with the latest bytes held in `shared`.
async fn spawn_queryable(
    session: &Session,
    key: String,
    shared: Arc<Shared>,
    pick: fn(&Shared) -> &Mutex<Option<ZBytes>>,
) -> Result<()> {
    let q = session
        .declare_queryable(key.clone())
        .await
        .map_err(proto::net::zerr)?;
    tokio::spawn(async move {
        while let Ok(query) = q.recv_async().await {
            let latest = pick(&shared).lock().unwrap().clone();
            if let Some(bytes) = latest {
                if let Err(e) = query.reply(key.clone(), bytes).await {
                    tracing::warn!("replying to get on {key}: {e}");
                }
            }
        }
    });
    Ok(())
}
