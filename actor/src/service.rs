//! The rollout-worker process.

use crate::rollout::Rollout;
use anyhow::{bail, Context, Result};
use envs::VecEnv;
use nn::Policy;
use proto::status::ActorMetrics;
use proto::status::{RunPhase, RunStatus};
use proto::{keys, PolicyWeights};
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde::{Deserialize, Serialize};
use std::collections::{BTreeSet, VecDeque};
use std::time::{Duration, Instant};
use tokio::sync::watch;
use zenoh::handlers::RingChannel;
use zenoh::qos::CongestionControl;
use zenoh::Session;

/// What a rollout worker is told.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ActorConfig {
    pub run: String,
    /// Worker id; unique per run (it is the last chunk of the transitions key).
    pub worker: String,
    pub env: String,
    /// Environments simulated in this process.
    pub n_envs: usize,
    /// Steps per environment in one segment, at most: a segment is cut to what is left
    /// of this worker's share of the batch at the policy version in hand.
    pub n_steps: usize,
    pub seed: u64,
    /// Once this worker has sent its share of a batch (the learner's batch size over
    /// the live workers) at one policy version, wait at most this long for newer
    /// weights before collecting another segment with the old ones.
    pub max_wait_ms: u64,
    /// Stop after this many segments (None = until told to stop).
    pub max_segments: Option<u64>,
    /// Also send where the policy mean would have led from each state, for the
    /// Lyapunov critic (one extra simulated step per transition).
    pub mean_transitions: bool,
    /// Fraction of episodes started uniformly over the environment's certification
    /// domain instead of its reset distribution (0 = the task's own starts).
    #[serde(default)]
    pub uniform_start_fraction: f64,
    /// Truncate uniform-start episodes after this many steps (0 = the env's limit).
    #[serde(default)]
    pub uniform_start_steps: u32,
    /// Return once the learner says the run is done (otherwise idle until stopped).
    #[serde(default)]
    pub exit_when_done: bool,
}

/// Steps per environment for the next segment: at most `n_steps`, and no more than
/// `share_left` transitions over `n_envs` environments need (at least one step).
fn segment_steps(n_steps: usize, n_envs: usize, share_left: usize) -> usize {
    n_steps.min(share_left.div_ceil(n_envs.max(1))).max(1)
}

/// The run's status from a sample on `status`, if it is this run's and well formed.
fn parse_status(s: &zenoh::sample::Sample, run: &str) -> Option<RunStatus> {
    match serde_json::from_slice::<RunStatus>(&s.payload().to_bytes()) {
        Ok(st) if st.run == run => Some(st),
        Ok(_) => None,
        Err(e) => {
            tracing::debug!("ignoring a status message: {e}");
            None
        }
    }
}

/// How long a starting worker waits for its claim on its id to reach the other
/// sessions, and then for other claims of the same id to answer.
const CLAIM_SETTLE: Duration = Duration::from_millis(300);
const CLAIM_TIMEOUT: Duration = Duration::from_secs(2);

/// Follows a liveliness sample on `alive/actor/*`: a token appears or goes.
fn track_alive(alive: &mut BTreeSet<String>, s: &zenoh::sample::Sample) {
    let key = s.key_expr().as_str().to_string();
    match s.kind() {
        zenoh::sample::SampleKind::Put => {
            alive.insert(key);
        }
        zenoh::sample::SampleKind::Delete => {
            alive.remove(&key);
        }
    }
}

/// What a worker did, when it stops.
#[derive(Clone, Debug, Serialize, Deserialize)]
pub struct ActorSummary {
    pub env_steps: u64,
    pub batches_sent: u64,
    pub last_policy_version: u64,
}

fn decode_weights(bytes: &[u8], cfg: &ActorConfig, spec: &envs::EnvSpec) -> Result<Policy> {
    let w: PolicyWeights = proto::decode(bytes).context("decoding weights")?;
    if w.env != cfg.env {
        bail!(
            "weights are for env {:?}, this worker runs {:?}",
            w.env,
            cfg.env
        );
    }
    if w.policy.input_dim() as usize != spec.obs_dim
        || w.policy.output_dim() as usize != spec.act_dim
    {
        bail!(
            "weights have policy dims {}→{}, env {} needs {}→{}",
            w.policy.input_dim(),
            w.policy.output_dim(),
            cfg.env,
            spec.obs_dim,
            spec.act_dim
        );
    }
    runfiles::policy_from_weights(&w)
}

/// The newest weights any learner answers with, if one answers within `timeout`.
async fn get_weights(
    session: &Session,
    key: &str,
    timeout: Duration,
    cfg: &ActorConfig,
    spec: &envs::EnvSpec,
) -> Result<Option<Policy>> {
    let replies = session
        .get(key)
        .timeout(timeout)
        .await
        .map_err(proto::net::zerr)?;
    let mut best: Option<Policy> = None;
    while let Ok(reply) = replies.recv_async().await {
        if let Ok(sample) = reply.result() {
            match decode_weights(&sample.payload().to_bytes(), cfg, spec) {
                Ok(p) if best.as_ref().is_none_or(|q| p.version > q.version) => best = Some(p),
                Ok(_) => {}
                Err(e) => tracing::warn!("ignoring weights reply: {e:#}"),
            }
        }
    }
    Ok(best)
}

/// Takes weights from the weights topic. The topic is authoritative: within one learner's
/// life versions only rise, so a *lower* version means the learner restarted from an
/// older checkpoint (`--resume`), and the worker follows it instead of waiting for a
/// version it will never see again.
fn adopt(policy: &mut Option<Policy>, last_sent: &mut Option<u64>, p: Policy, worker: &str) {
    if let Some(q) = policy.as_ref() {
        if p.version < q.version {
            tracing::warn!(
                worker,
                "weights went back from v{} to v{}: the learner restarted; following it",
                q.version,
                p.version
            );
            *last_sent = None;
        }
    }
    *policy = Some(p);
}

/// Runs a rollout worker until `stop` turns true (or `max_segments` are sent).
pub async fn run(
    cfg: ActorConfig,
    session: Session,
    mut stop: watch::Receiver<bool>,
) -> Result<ActorSummary> {
    keys::check_chunk("run id", &cfg.run).map_err(anyhow::Error::msg)?;
    keys::check_chunk("worker id", &cfg.worker).map_err(anyhow::Error::msg)?;
    if cfg.n_envs == 0 || cfg.n_steps == 0 {
        bail!(
            "n_envs ({}) and n_steps ({}) must be at least 1",
            cfg.n_envs,
            cfg.n_steps
        );
    }
    let joined = Instant::now();
    let env = envs::make(&cfg.env)?;
    let spec = env.spec().clone();
    let wkey = keys::weights(&cfg.run);
    // A worker id names one live process: two with the same id would interleave their
    // sequence numbers on one key. Of two, the older keeps the id.
    // Also stamped on every batch: with `seq` it names each one (see TransitionBatch).
    let incarnation: u64 = {
        use rand::Rng;
        rand::thread_rng().gen_range(1..=u64::MAX)
    };
    let claim = proto::status::Claim::new(&cfg.run, "actor", &cfg.worker, incarnation);
    let (_claim_server, rivals) = proto::net::declare_claim(
        &session,
        &claim,
        &keys::claim(&cfg.run, "actor", &cfg.worker),
        CLAIM_SETTLE,
        CLAIM_TIMEOUT,
    )
    .await?;
    if let Some(older) = rivals.iter().find(|r| r.precedes(&claim)) {
        bail!(
            "worker id {:?} is taken in run {}: {} already uses it. Give this worker \
             (pid {}) another --worker",
            cfg.worker,
            cfg.run,
            older.describe(),
            claim.pid
        );
    }
    for younger in &rivals {
        tracing::warn!(
            "another actor started with worker id {:?}: {}; it is younger and must refuse",
            cfg.worker,
            younger.describe()
        );
    }
    let _token = session
        .liveliness()
        .declare_token(keys::alive(&cfg.run, "actor", &cfg.worker))
        .await
        .map_err(proto::net::zerr)?;
    // Only the newest weights matter: a ring of one.
    let weights_sub = session
        .declare_subscriber(&wkey)
        .with(RingChannel::new(1))
        .await
        .map_err(proto::net::zerr)?;
    let status_sub = session
        .declare_subscriber(keys::status(&cfg.run))
        .with(RingChannel::new(1))
        .await
        .map_err(proto::net::zerr)?;
    let alive_sub = session
        .liveliness()
        .declare_subscriber(keys::alive_role(&cfg.run, "actor"))
        .history(true)
        .await
        .map_err(proto::net::zerr)?;
    let publisher = session
        .declare_publisher(keys::transitions(&cfg.run, &cfg.worker))
        .congestion_control(CongestionControl::Block)
        .await
        .map_err(proto::net::zerr)?;
    let metrics_key = keys::metrics(&cfg.run, "actor", &cfg.worker);

    // Late joiners start at once from the learner's latest weights.
    let mut policy = get_weights(&session, &wkey, Duration::from_secs(3), &cfg, &spec).await?;
    match &policy {
        Some(p) => tracing::info!(
            worker = %cfg.worker,
            version = p.version,
            ms = joined.elapsed().as_millis() as u64,
            "joined the run with its current weights"
        ),
        None => {
            tracing::info!(worker = %cfg.worker, "no learner answered yet; waiting for weights on {wkey}")
        }
    }

    let mut rollout = Some(Rollout::new(
        VecEnv::new(env, cfg.n_envs, cfg.seed)
            .with_uniform_starts(cfg.uniform_start_fraction, cfg.uniform_start_steps),
        cfg.mean_transitions,
    ));
    let mut rng = Some(StdRng::seed_from_u64(cfg.seed ^ 0x9e37_79b9_7f4a_7c15));
    let mut seq = 0u64;
    let mut env_steps = 0u64;
    let mut returns: VecDeque<f32> = VecDeque::new();
    let mut episodes = 0u64;
    let started = Instant::now();
    let mut last_sent_version: Option<u64> = None;
    // Seconds since joining after which a worker still without weights says so (doubling).
    let mut next_no_weights_warning = 10u64;

    // What the learner says of the run (its batch size, its phase), and which workers
    // are alive: together they say how much data one version needs from this worker.
    let mut status: Option<RunStatus> = None;
    if let Ok(replies) = session
        .get(keys::status(&cfg.run))
        .timeout(Duration::from_secs(1))
        .await
    {
        while let Ok(r) = replies.recv_async().await {
            if let Some(st) = r.result().ok().and_then(|s| parse_status(s, &cfg.run)) {
                status = Some(st);
            }
        }
    }
    let mut actors_alive: BTreeSet<String> = BTreeSet::new();
    let segment_len = cfg.n_envs * cfg.n_steps;
    // Transitions sent at `sent_version` (the version of the weights in hand).
    let mut sent_version: Option<u64> = None;
    let mut sent_at_version = 0usize;

    loop {
        if *stop.borrow() || cfg.max_segments.is_some_and(|m| seq >= m) {
            break;
        }
        while let Ok(Some(s)) = status_sub.try_recv() {
            if let Some(st) = parse_status(&s, &cfg.run) {
                status = Some(st);
            }
        }
        while let Ok(Some(s)) = alive_sub.try_recv() {
            track_alive(&mut actors_alive, &s);
        }
        if let Ok(Some(s)) = weights_sub.try_recv() {
            match decode_weights(&s.payload().to_bytes(), &cfg, &spec) {
                Ok(p) => adopt(&mut policy, &mut last_sent_version, p, &cfg.worker),
                Err(e) => tracing::warn!("ignoring weights: {e:#}"),
            }
        }
        let phase = status.as_ref().map(|s| s.phase);
        if phase == Some(RunPhase::Done) && cfg.exit_when_done {
            tracing::info!(worker = %cfg.worker, "the run is done; stopping");
            break;
        }
        // Nothing trains on data while the final checkpoint is certified or after.
        let paused = matches!(phase, Some(RunPhase::Certifying | RunPhase::Done));
        // One version needs about batch_size / (live workers) transitions from each
        // worker: collect that much with the weights in hand, then wait for newer ones
        // (waiting earlier starves the learner when few workers serve a large batch).
        let quota = status
            .as_ref()
            .map(|s| s.batch_size.div_ceil(actors_alive.len().max(1)))
            .unwrap_or(segment_len)
            .max(1);
        let need_new = match &policy {
            None => true,
            Some(p) => sent_version == Some(p.version) && sent_at_version >= quota,
        };
        if paused || need_new {
            // Without weights, ask again every second rather than wait for a publication:
            // the learner publishes its first weights once, and if that put came before
            // our subscription reached it (a peer actor whose session opened before the
            // learner listened), the learner would wait for data and we for weights, for
            // ever — one start in ten of `deploy/zenoh/peer.json5`, every start with the
            // actors first.
            let wait = match &policy {
                _ if paused => None,
                Some(_) => Some(Duration::from_millis(cfg.max_wait_ms)),
                None => Some(Duration::from_secs(1)),
            };
            let deadline = wait.map(|w| tokio::time::Instant::now() + w);
            let timed_out = tokio::select! {
                s = weights_sub.recv_async() => {
                    let s = s.map_err(|e| anyhow::anyhow!("weights subscriber closed: {e}"))?;
                    match decode_weights(&s.payload().to_bytes(), &cfg, &spec) {
                        Ok(p) => adopt(&mut policy, &mut last_sent_version, p, &cfg.worker),
                        Err(e) => tracing::warn!("ignoring weights: {e:#}"),
                    }
                    false
                }
                s = status_sub.recv_async() => {
                    if let Some(st) = s.ok().and_then(|s| parse_status(&s, &cfg.run)) {
                        status = Some(st);
                    }
                    false
                }
                s = alive_sub.recv_async() => {
                    if let Ok(s) = s {
                        track_alive(&mut actors_alive, &s);
                    }
                    false
                }
                _ = async { match deadline { Some(d) => tokio::time::sleep_until(d).await, None => std::future::pending().await } } => true,
                _ = stop.changed() => false,
            };
            if !timed_out {
                continue;
            }
            // Nothing new in time. A publication may have been missed (a learner that
            // restarted while our link was down publishes its first weights once), so ask.
            let timeout = Duration::from_millis(cfg.max_wait_ms.clamp(100, 1000));
            if let Some(p) = get_weights(&session, &wkey, timeout, &cfg, &spec).await? {
                if policy.as_ref().is_none_or(|q| q.version != p.version) {
                    if policy.is_none() {
                        tracing::info!(
                            worker = %cfg.worker,
                            version = p.version,
                            ms = joined.elapsed().as_millis() as u64,
                            "has its first weights"
                        );
                    }
                    adopt(&mut policy, &mut last_sent_version, p, &cfg.worker);
                    continue;
                }
            }
            if policy.is_none() {
                let waited = joined.elapsed().as_secs();
                if waited >= next_no_weights_warning {
                    tracing::warn!(
                        worker = %cfg.worker,
                        "no weights on {wkey} after {waited} s; is a learner of run {} up and reachable?",
                        cfg.run
                    );
                    next_no_weights_warning = waited * 2;
                }
                continue;
            }
            // Still none: the learner waits for data (a worker it counted is gone), so
            // one more share with the weights in hand.
            sent_at_version = sent_at_version.saturating_sub(segment_len.min(quota));
        }
        let p = policy.clone().expect("weights present");
        // A segment never overshoots this worker's share of the version: with many
        // workers (or a large --n-steps) whole segments would give each update several
        // times the batch, spending the env-step budget on data of one policy.
        let share_left = if sent_version == Some(p.version) {
            quota.saturating_sub(sent_at_version)
        } else {
            quota
        };
        let n_steps = segment_steps(cfg.n_steps, cfg.n_envs, share_left);
        let (mut ro, mut r) = (rollout.take().expect("rollout"), rng.take().expect("rng"));
        let (ro, r, mut batch) = tokio::task::spawn_blocking(move || {
            let b = ro.collect(&p, n_steps, &mut r);
            (ro, r, b)
        })
        .await
        .context("rollout task panicked")?;
        rollout = Some(ro);
        rng = Some(r);
        batch.worker = cfg.worker.clone();
        batch.seq = seq;
        batch.incarnation = incarnation;
        env_steps += batch.len() as u64;
        episodes += batch.episode_returns.len() as u64;
        for &x in &batch.episode_returns {
            if returns.len() == 100 {
                returns.pop_front();
            }
            returns.push_back(x);
        }
        last_sent_version = Some(batch.policy_version);
        if sent_version != Some(batch.policy_version) {
            sent_version = Some(batch.policy_version);
            sent_at_version = 0;
        }
        sent_at_version += batch.len();
        publisher
            .put(proto::encode(&batch))
            .await
            .map_err(proto::net::zerr)?;
        seq += 1;
        let m = ActorMetrics {
            run: cfg.run.clone(),
            worker: cfg.worker.clone(),
            policy_version: batch.policy_version,
            env_steps,
            steps_per_s: env_steps as f64 / started.elapsed().as_secs_f64().max(1e-9),
            batches_sent: seq,
            mean_return: (!returns.is_empty())
                .then(|| returns.iter().map(|&x| x as f64).sum::<f64>() / returns.len() as f64),
            episodes,
        };
        proto::net::put_json(&session, &metrics_key, &m).await?;
    }
    Ok(ActorSummary {
        env_steps,
        batches_sent: seq,
        last_policy_version: last_sent_version.unwrap_or(0),
    })
}

#[cfg(test)]
mod tests {
    use super::segment_steps;

    #[test]
    fn a_segment_is_cut_to_the_share_left() {
        // One worker on a 4096 batch: whole 2 × 1024 segments.
        assert_eq!(segment_steps(1024, 2, 4096), 1024);
        // Four workers: 1024 transitions each, 512 steps of 2 envs.
        assert_eq!(segment_steps(1024, 2, 1024), 512);
        // Three: 1366 rounds up to 683 steps (1366 transitions).
        assert_eq!(segment_steps(1024, 2, 4096usize.div_ceil(3)), 683);
        // Never empty, never above --n-steps.
        assert_eq!(segment_steps(1024, 2, 0), 1);
        assert_eq!(segment_steps(64, 3, 1_000_000), 64);
    }
}
