//! An off-policy learner (LAC) killed outright resumes from its newest checkpoint with
//! its whole off-policy state — critic and target, target actor, α, λ, the optimisers,
//! the gradient-step count — and refills its replay buffer from the actors (which the
//! checkpoint does not hold). A learner of another algorithm refuses the checkpoint.

use polyc_tests::*;
use proto::status::LearnerMetrics;
use proto::PolicyWeights;
use std::time::{Duration, Instant};

/// 256 transitions per update, a checkpoint after each, and learning after 512 (the
/// authors' 1000 would take four more updates).
const LEARNER: [&str; 8] = [
    "--algo",
    "lac",
    "--batch-size",
    "256",
    "--checkpoint-every",
    "1",
    "--lac-config",
    "lac.json",
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_lac_learner_resumes_with_its_off_policy_state() {
    let mut c = Cluster::builder("lac-resume").start().await;
    // Roles run in the cluster's directory: the config file goes there.
    std::fs::write(c.dir.path().join("lac.json"), r#"{"learning_starts": 512}"#).unwrap();
    c.start_learner("learner", &LEARNER).await;
    let run_dir = c.run_dir();

    // First life: train until gradient steps have been taken and checkpointed.
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    c.start_actor("a0", &[&QUICK_ACTOR[..], &["--seed", "1"]].concat());
    let started = Instant::now();
    let mut stepped = 0;
    while stepped < 2 {
        let (_, m) = wait_json::<LearnerMetrics>(
            &metrics,
            Duration::from_secs(60).saturating_sub(started.elapsed()),
            &mut c.all(),
            "two updates of the first learner that took gradient steps",
            |_, _| true,
        )
        .await
        .unwrap();
        assert!(m.update.lagrange_multiplier.is_some(), "{m:?}");
        if m.update.gradient_steps.unwrap_or(0) > 0 {
            stepped += 1;
        }
    }
    c.kill("learner");
    c.kill("a0");
    drop(metrics);
    session.close().await.unwrap();

    let k = newest_checkpoint(&run_dir).expect("a checkpoint of the first life");
    let at_k = runfiles::load(&runfiles::checkpoint_path(&run_dir, k)).unwrap();
    let off_k = at_k
        .off_policy
        .clone()
        .expect("LAC state in the checkpoint");
    assert_eq!(off_k.algo, "lac");
    assert!(
        off_k.gradient_steps > 0,
        "checkpoint {k} took no gradient step"
    );
    let high_water = runfiles::read_high_water(&run_dir).unwrap().unwrap();

    // A SAC learner refuses the LAC checkpoint, naming what it holds.
    let other = endpoint(free_port());
    let out = run_polyc(
        c.dir.path(),
        &[
            "learner",
            "--run",
            &c.run,
            "--listen",
            &other,
            "--runs-dir",
            c.runs_str(),
            "--algo",
            "sac",
            "--resume",
        ],
        Duration::from_secs(30),
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success(), "a SAC learner resumed a LAC run");
    assert!(
        stderr.contains("lac"),
        "the refusal does not say why:\n{stderr}"
    );

    // Second life: the same policy, served at a version above every one published.
    c.start_learner("learner-2", &[&LEARNER[..], &["--resume"]].concat())
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    c.wait_alive(&session, "learner", 1).await;
    let w: Vec<PolicyWeights> = get_messages(&session, &c.key("weights")).await.unwrap();
    assert_eq!(w.len(), 1);
    assert_eq!(w[0].version, high_water + 1);
    assert_eq!(
        w[0].policy, at_k.policy,
        "the resumed policy is not checkpoint {k}'s"
    );
    assert_eq!(
        w[0].squashed, at_k.squashed,
        "the resumed log-std head is not checkpoint {k}'s"
    );

    // Its first update refills the buffer (256 < 512 transitions): no gradient step,
    // and λ and α are the checkpoint's.
    c.start_actor("a0", &[&QUICK_ACTOR[..], &["--seed", "2"]].concat());
    let (_, first) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(40),
        &mut c.all(),
        "the resumed learner's first metrics",
        |_, _| true,
    )
    .await
    .unwrap();
    assert_eq!(first.update.gradient_steps, Some(0), "{first:?}");
    // So the checkpoint of that update holds exactly checkpoint k's off-policy state:
    // every net, target, optimiser moment, α, λ and the step count came back.
    // (The learner publishes an update's metrics before it writes its checkpoint.)
    let path = runfiles::checkpoint_path(&run_dir, first.policy_version);
    let waited = Instant::now();
    while !path.exists() && waited.elapsed() < Duration::from_secs(20) {
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let after_first = runfiles::load(&path).unwrap_or_else(|e| {
        panic!(
            "checkpoint {} of the first resumed update: {e:#}",
            first.policy_version
        )
    });
    assert_eq!(
        after_first.off_policy.as_ref(),
        Some(&off_k),
        "the resumed learner's off-policy state differs from checkpoint {k}'s"
    );
    // Then it trains again, and its checkpoints count gradient steps on from k's.
    wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
        "a resumed update that took gradient steps",
        |_, m| m.update.gradient_steps.unwrap_or(0) > 0,
    )
    .await
    .unwrap();
    let learner = c.proc("learner-2");
    learner.stop_cleanly(Duration::from_secs(30)).await;
    c.kill("a0");
    let last = newest_checkpoint(&run_dir).unwrap();
    let off = runfiles::load(&runfiles::checkpoint_path(&run_dir, last))
        .unwrap()
        .off_policy
        .unwrap();
    assert!(
        last > high_water && off.gradient_steps > off_k.gradient_steps,
        "checkpoint {last}: {} gradient steps, checkpoint {k}: {}",
        off.gradient_steps,
        off_k.gradient_steps
    );
    assert_eq!(off.target_actor.len(), 2);
    assert_run_dir_whole(&run_dir, "a LAC learner's kill and resume");
}
