//! A learner fed garbage on its transitions key drops and counts every bad message,
//! trains on exactly the one valid batch, and stays up.

use polyc_tests::*;
use proto::status::LearnerMetrics;
use proto::{PolicyWeights, TransitionBatch};
use std::time::Duration;
use zenoh::qos::CongestionControl;

/// A tiny deterministic generator (xorshift64*), so the test needs no RNG crate.
struct Rng(u64);

impl Rng {
    fn next_u64(&mut self) -> u64 {
        self.0 ^= self.0 >> 12;
        self.0 ^= self.0 << 25;
        self.0 ^= self.0 >> 27;
        self.0.wrapping_mul(0x2545_f491_4f6c_dd1d)
    }
    /// Uniform in [0, 1).
    fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 / (1u64 << 53) as f64
    }
    /// Standard normal (Box–Muller).
    fn normal(&mut self) -> f64 {
        let u = self.uniform().max(1e-12);
        let v = self.uniform();
        (-2.0 * u.ln()).sqrt() * (2.0 * std::f64::consts::PI * v).cos()
    }
}

/// A plausible Pendulum segment built by hand: gymnasium's dynamics under actions
/// drawn from N(0, 1) (the learner's initial policy has log-std 0), time-major,
/// episodes truncated at 200 steps.
fn pendulum_batch(worker: &str, n_envs: usize, n_steps: usize, seed: u64) -> TransitionBatch {
    use std::f64::consts::PI;
    let mut rng = Rng(seed | 1);
    let n = n_envs * n_steps;
    let mut b = TransitionBatch {
        worker: worker.into(),
        seq: 0,
        incarnation: 1,
        policy_version: 0,
        env: "pendulum".into(),
        n_envs: n_envs as u32,
        n_steps: n_steps as u32,
        obs_dim: 3,
        act_dim: 1,
        obs: Vec::with_capacity(3 * n),
        actions: Vec::with_capacity(n),
        log_probs: Vec::with_capacity(n),
        rewards: Vec::with_capacity(n),
        next_obs: Vec::with_capacity(3 * n),
        terminated: Vec::with_capacity(n),
        truncated: Vec::with_capacity(n),
        episode_returns: Vec::new(),
        next_obs_mean: Vec::new(),
    };
    let obs = |th: f64, thd: f64| [th.cos() as f32, th.sin() as f32, thd as f32];
    let reset = |rng: &mut Rng| (PI * (2.0 * rng.uniform() - 1.0), 2.0 * rng.uniform() - 1.0);
    let mut state: Vec<(f64, f64)> = (0..n_envs).map(|_| reset(&mut rng)).collect();
    let mut t_ep = vec![0usize; n_envs];
    let mut ret = vec![0.0f64; n_envs];
    for _ in 0..n_steps {
        for e in 0..n_envs {
            let (th, thd) = state[e];
            let a = rng.normal();
            let u = a.clamp(-2.0, 2.0);
            let wrapped = (th + PI).rem_euclid(2.0 * PI) - PI;
            let r = -(wrapped * wrapped + 0.1 * thd * thd + 0.001 * u * u);
            let nthd = (thd + (15.0 * th.sin() + 3.0 * u) * 0.05).clamp(-8.0, 8.0);
            let nth = th + nthd * 0.05;
            b.obs.extend_from_slice(&obs(th, thd));
            b.actions.push(a as f32);
            b.log_probs
                .push((-0.5 * a * a - 0.5 * (2.0 * PI).ln()) as f32);
            b.rewards.push(r as f32);
            b.next_obs.extend_from_slice(&obs(nth, nthd));
            b.terminated.push(false);
            t_ep[e] += 1;
            ret[e] += r;
            let truncated = t_ep[e] == 200;
            b.truncated.push(truncated);
            if truncated {
                b.episode_returns.push(ret[e] as f32);
                state[e] = reset(&mut rng);
                t_ep[e] = 0;
                ret[e] = 0.0;
            } else {
                state[e] = (nth, nthd);
            }
        }
    }
    b
}

/// The bad messages, each with a label: none of them may be trained on.
fn hostile_messages() -> Vec<(&'static str, Vec<u8>)> {
    let good = pendulum_batch("evil", 2, 64, 7);
    let enc = |b: &TransitionBatch| proto::encode(b);
    let mut rng = Rng(0xdead_beef);
    let mut v: Vec<(&'static str, Vec<u8>)> = Vec::new();

    v.push((
        "random garbage",
        (0..1000).map(|_| rng.next_u64() as u8).collect(),
    ));
    v.push(("empty payload", Vec::new()));
    let full = enc(&good);
    v.push(("truncated batch", full[..full.len() / 2].to_vec()));
    v.push(("header only", full[..proto::codec::HEADER_LEN].to_vec()));
    let mut wrong_version = full.clone();
    wrong_version[4..6].copy_from_slice(&(proto::PROTOCOL_VERSION + 1).to_le_bytes());
    v.push(("wrong protocol version", wrong_version));
    let mut wrong_kind = full.clone();
    wrong_kind[6] = proto::MessageKind::PolicyWeights as u8;
    v.push(("wrong message kind", wrong_kind));
    let mut trailing = full.clone();
    trailing.extend_from_slice(b"trailing");
    v.push(("trailing bytes", trailing));

    let mut b = good.clone();
    b.obs[5] = f32::NAN;
    v.push(("NaN observation", enc(&b)));
    let mut b = good.clone();
    b.rewards[3] = f32::INFINITY;
    v.push(("+inf reward", enc(&b)));
    let mut b = good.clone();
    b.obs_dim = 4;
    let n = b.len();
    b.obs = vec![0.1; 4 * n];
    b.next_obs = vec![0.1; 4 * n];
    v.push(("obs_dim 4 (consistent lengths)", enc(&b)));
    let mut b = good.clone();
    b.rewards.pop();
    v.push(("rewards one short", enc(&b)));
    let mut b = good.clone();
    b.n_envs = u32::MAX;
    b.n_steps = u32::MAX;
    v.push(("absurd n_envs × n_steps", enc(&b)));
    let mut b = good.clone();
    b.env = "other".into();
    v.push(("env \"other\"", enc(&b)));
    let mut b = good.clone();
    b.policy_version = 5;
    v.push(("future policy version", enc(&b)));
    v
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn hostile_transitions_are_dropped_and_counted() {
    let mut c = Cluster::builder("hostile")
        .learner(&["--batch-size", "2048"])
        .start()
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    // The learner declares its transitions subscriber before its liveliness token, and
    // both before it answers for its weights: once a weights `get` answers, what we
    // publish reaches the subscriber.
    c.wait_alive(&session, "learner", 1).await;
    let w: Vec<PolicyWeights> = get_messages(&session, &c.key("weights")).await.unwrap();
    assert_eq!(
        w.iter().map(|w| w.version).collect::<Vec<_>>(),
        [0],
        "initial weights"
    );

    // Everything goes through one publisher on one key, so it arrives in order: all bad
    // messages are counted before the valid batch triggers the update.
    let publisher = session
        .declare_publisher(c.key("transitions/evil"))
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    let bad = hostile_messages();
    for (_, bytes) in &bad {
        publisher.put(bytes.clone()).await.unwrap();
    }
    // The good worker is a live one, as a real actor is: `workers_seen` lists only
    // workers whose liveliness token is up.
    let _good_alive = session
        .liveliness()
        .declare_token(c.key("alive/actor/good"))
        .await
        .unwrap();
    c.wait_alive(&session, "actor", 1).await;
    let valid = pendulum_batch("good", 2, 1024, 42);
    assert_eq!(valid.len(), 2048);
    // The batch we built must itself be valid, or the test proves nothing.
    let bytes = proto::encode(&valid);
    proto::decode::<TransitionBatch>(&bytes).expect("the hand-built batch decodes");
    publisher.put(bytes).await.unwrap();

    let (_, m) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(45),
        &mut c.all(),
        "learner metrics after the first update",
        |_, m| m.policy_version >= 1,
    )
    .await
    .unwrap();
    let labels: Vec<&str> = bad.iter().map(|(l, _)| *l).collect();
    assert_eq!(m.policy_version, 1, "{m:?}");
    assert_eq!(
        m.dropped_malformed,
        bad.len() as u64,
        "each of {labels:?} must be dropped as malformed: {m:?}"
    );
    assert_eq!(m.transitions_trained, 2048, "{m:?}");
    assert_eq!(
        m.env_steps, 2048,
        "only the valid batch counts as steps: {m:?}"
    );
    assert_eq!(m.dropped_stale, 0, "{m:?}");
    assert_eq!(m.workers_seen, ["good"], "{m:?}");
    assert_eq!(m.episodes, valid.episode_returns.len() as u64, "{m:?}");
    assert!(
        m.update.policy_loss.is_finite()
            && m.update.value_loss.is_finite()
            && m.update.lyapunov_risk.is_finite(),
        "the update produced non-finite losses: {m:?}"
    );

    // Still up and serving: it answers for version-1 weights, and has not exited.
    let w: Vec<PolicyWeights> = get_messages(&session, &c.key("weights")).await.unwrap();
    assert_eq!(w.iter().map(|w| w.version).collect::<Vec<_>>(), [1]);
    c.proc("learner").check_alive().unwrap();

    // Stale data: with the default --max-policy-lag 1, a batch collected with version 0
    // is dropped once the learner is at version 2, counted, and never trained on.
    let stamped = |version: u64, seq: u64| {
        let mut b = pendulum_batch("good", 2, 1024, 42 + seq);
        b.policy_version = version;
        b.seq = seq;
        proto::encode(&b)
    };
    publisher.put(stamped(1, 1)).await.unwrap();
    wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(45),
        &mut c.all(),
        "version 2",
        |_, m| m.policy_version >= 2,
    )
    .await
    .unwrap();
    publisher.put(stamped(0, 2)).await.unwrap();
    publisher.put(stamped(2, 3)).await.unwrap();
    let (_, m) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(45),
        &mut c.all(),
        "version 3",
        |_, m| m.policy_version >= 3,
    )
    .await
    .unwrap();
    assert_eq!(m.policy_version, 3, "{m:?}");
    assert_eq!(
        m.dropped_stale, 1,
        "the version-0 batch must be dropped as stale: {m:?}"
    );
    assert_eq!(
        m.transitions_trained,
        3 * 2048,
        "the stale batch was trained on: {m:?}"
    );
    assert_eq!(
        m.env_steps,
        4 * 2048,
        "stale steps were still simulated and count: {m:?}"
    );

    let learner = c.proc("learner");
    assert!(
        learner.stderr().contains("dropped a transition message"),
        "the drops are not logged:\n{}",
        learner.report()
    );
    c.stop_and_check_whole("learner", "hostile, stale and malformed transitions")
        .await;
}

/// The network may deliver a batch twice, late, or out of order, and anyone may replay
/// one: the learner applies each (worker, incarnation, seq) once, counts the rest in
/// `dropped_duplicate`, and a restarted worker (a new incarnation) starts afresh.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn duplicated_reordered_and_replayed_batches_are_applied_once() {
    let mut c = Cluster::builder("duplicates")
        .learner(&["--batch-size", "1024"])
        .start()
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    c.wait_alive(&session, "learner", 1).await;
    let _ = get_messages::<PolicyWeights>(&session, &c.key("weights"))
        .await
        .unwrap();
    let publisher = session
        .declare_publisher(c.key("transitions/w"))
        .congestion_control(CongestionControl::Block)
        .await
        .unwrap();
    // 256 transitions each: the update at version 0 needs four distinct ones.
    let batch = |incarnation: u64, seq: u64| {
        let mut b = pendulum_batch("w", 2, 128, 1000 * incarnation + seq);
        b.incarnation = incarnation;
        b.seq = seq;
        proto::encode(&b)
    };
    // Out of order, with a duplicate of 2 and of 0 in between: four distinct batches.
    for (inc, seq) in [(1, 0), (1, 2), (1, 2), (1, 1), (1, 0), (1, 3)] {
        publisher.put(batch(inc, seq)).await.unwrap();
    }
    let (_, m) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(45),
        &mut c.all(),
        "the first update",
        |_, m| m.policy_version >= 1,
    )
    .await
    .unwrap();
    assert_eq!(m.dropped_duplicate, 2, "{m:?}");
    assert_eq!(m.env_steps, 4 * 256, "{m:?}");
    assert_eq!(m.transitions_trained, 4 * 256, "{m:?}");

    // A replay of all four after the update, then a restarted worker (incarnation 2)
    // whose numbers start at 0 again: only the new worker's four are applied.
    for seq in 0..4 {
        publisher.put(batch(1, seq)).await.unwrap();
    }
    for seq in 0..4 {
        publisher.put(batch(2, seq)).await.unwrap();
    }
    let (_, m) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(45),
        &mut c.all(),
        "the second update",
        |_, m| m.policy_version >= 2,
    )
    .await
    .unwrap();
    assert_eq!(m.policy_version, 2, "{m:?}");
    assert_eq!(
        m.dropped_duplicate,
        2 + 4,
        "the replay must be dropped: {m:?}"
    );
    assert_eq!(m.transitions_trained, 8 * 256, "{m:?}");
    assert_eq!(m.env_steps, 8 * 256, "{m:?}");
    assert_eq!(m.dropped_malformed, 0, "{m:?}");
    c.stop_and_check_whole("learner", "duplicated, reordered and replayed batches")
        .await;
}
