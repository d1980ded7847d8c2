//! `kill -9` of the learner at the two moments that matter, reached on purpose with
//! failpoints (`POLYC_FAILPOINT`, see `proto::failpoint`) rather than hoped for:
//! 1. half-way through writing a checkpoint (half its bytes in the temp file, synced);
//! 2. half-way through an update (the nets in memory changed by one epoch of ten).
//!
//! After each kill every checkpoint on disk decodes and the torn temp file is the only
//! thing out of place; the next life resumes from the last complete checkpoint, removes
//! the temp file, publishes versions above every one published before, and the run
//! keeps improving; at the end the run directory is whole.

use polyc_tests::*;
use proto::status::{EvalMetrics, LearnerMetrics};
use std::time::{Duration, Instant};

const LEARNER: [&str; 7] = KILL_TEST_LEARNER;

type Sub = zenoh::pubsub::Subscriber<zenoh::handlers::FifoChannelHandler<zenoh::sample::Sample>>;

/// Drains learner metrics and evaluations published so far: the versions of the
/// updates, and the evaluations' mean returns (appended to `returns`), in order.
fn drain(metrics: &Sub, evals: &Sub, returns: &mut Vec<f64>) -> Vec<u64> {
    let mut versions = Vec::new();
    while let Ok(Some(s)) = metrics.try_recv() {
        if let Ok(m) = serde_json::from_slice::<LearnerMetrics>(&s.payload().to_bytes()) {
            versions.push(m.policy_version);
        }
    }
    while let Ok(Some(s)) = evals.try_recv() {
        if let Ok(e) = serde_json::from_slice::<EvalMetrics>(&s.payload().to_bytes()) {
            returns.push(e.mean_return);
        }
    }
    versions
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn kills_mid_checkpoint_and_mid_update_lose_nothing() {
    let torn = "ckpt-0000000003.bin";
    let mut c = Cluster::builder("targeted-kills").start().await;
    let run_dir = c.run_dir();
    let ckpt_dir = run_dir.join("checkpoints");
    let fp = format!("torn-write:{torn}");
    c.start_env(
        Role::Learner,
        "learner",
        &LEARNER,
        &[("POLYC_FAILPOINT", &fp)],
    )
    .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    let evals = c.subscribe(&session, "metrics/eval/*").await;
    for (w, seed) in [("a0", "1"), ("a1", "2")] {
        c.start_actor(w, &[&QUICK_ACTOR[..], &["--seed", seed]].concat());
    }
    let mut returns = Vec::new();

    // Life 1 stops dead with half of checkpoint 3 written.
    c.proc("learner")
        .wait_stderr(&format!("failpoint {fp} reached"), Duration::from_secs(120))
        .await
        .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    let pid = c.proc("learner").pid();
    c.kill("learner");
    let life1 = drain(&metrics, &evals, &mut returns);
    let before = *life1.iter().max().expect("life 1 updated");
    let temp = format!(".{torn}.tmp-{pid}");
    let whole = std::fs::metadata(ckpt_dir.join("ckpt-0000000002.bin"))
        .expect("checkpoint 2 before the torn 3")
        .len();
    let half = std::fs::metadata(ckpt_dir.join(&temp))
        .unwrap_or_else(|e| panic!("the torn temp file {temp}: {e}"))
        .len();
    assert!(
        half > 0 && half < whole,
        "{temp}: {half} bytes of about {whole}"
    );
    assert!(
        !ckpt_dir.join(torn).exists(),
        "{torn} appeared before its rename"
    );
    assert_eq!(
        run_dir_problems(&run_dir),
        vec![format!(
            "checkpoints/{temp}: a temp file left by a killed writer"
        )],
        "after the kill mid-checkpoint only the torn temp file is out of place"
    );

    // Life 2 resumes from checkpoint 2 and stops dead in its second update.
    c.start_env(
        Role::Learner,
        "learner-2",
        &[&LEARNER[..], &["--resume"]].concat(),
        &[("POLYC_FAILPOINT", "update@2")],
    )
    .await;
    c.proc("learner-2")
        .wait_stderr("failpoint update reached", Duration::from_secs(120))
        .await
        .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    let log = c.proc("learner-2").stderr();
    assert!(
        log.lines()
            .any(|l| l.contains("resumed from") && l.contains("ckpt-0000000002.bin")),
        "life 2 did not resume from the last complete checkpoint:\n{log}"
    );
    assert!(
        log.lines()
            .any(|l| l.contains("removed") && l.contains(&temp)),
        "life 2 did not remove {temp}:\n{log}"
    );
    let newest_before_kill = newest_checkpoint(&run_dir).expect("life 2 checkpointed");
    c.kill("learner-2");
    // (The test's session may reconnect after life 2's first metrics: its checkpoint
    // says what it trained.)
    let life2 = drain(&metrics, &evals, &mut returns);
    assert!(
        newest_before_kill > before && life2.iter().all(|&v| v > before),
        "life 2 checkpointed {newest_before_kill} and published {life2:?}, not above life 1's {before}"
    );
    let highest = life2.into_iter().max().unwrap_or(0).max(newest_before_kill);
    assert_run_dir_whole(&run_dir, "a kill mid-update");
    assert_eq!(
        newest_checkpoint(&run_dir),
        Some(newest_before_kill),
        "the half-done update reached the disk"
    );

    // Life 3 resumes from the newest checkpoint, above every version published, and
    // keeps improving.
    c.start_learner("learner-3", &[&LEARNER[..], &["--resume"]].concat())
        .await;
    let started = Instant::now();
    // Improving: life 3's evaluation (100 episodes from fixed starts) beats the best
    // one of the lives before by a margin.
    let best_before = returns.iter().copied().fold(f64::NEG_INFINITY, f64::max);
    assert!(best_before.is_finite(), "no evaluation in the first lives");
    let mut life3 = Vec::new();
    let mut versions3 = Vec::new();
    loop {
        versions3.extend(drain(&metrics, &evals, &mut life3));
        if life3.last().is_some_and(|&r| r > best_before + 100.0) {
            break;
        }
        assert!(
            started.elapsed() < Duration::from_secs(240),
            "life 3 did not improve on the best evaluation before, {best_before:.1}, in 240 s: \
             {life3:?}\n{}",
            c.reports()
        );
        c.proc("learner-3").check_alive().unwrap();
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
    let log = c.proc("learner-3").stderr();
    let file = format!("ckpt-{newest_before_kill:010}.bin");
    assert!(
        log.lines()
            .any(|l| l.contains("resumed from") && l.contains(&file)),
        "life 3 did not resume from {file}:\n{log}"
    );
    assert!(
        versions3.iter().all(|&v| v > highest) && versions3.windows(2).all(|w| w[0] < w[1]),
        "life 3 published versions {versions3:?}: not rising from above {highest}"
    );
    eprintln!(
        "evaluations: lives 1-2 {returns:?}, life 3 {life3:?}; versions of life 3 {versions3:?}"
    );
    c.proc("learner-3")
        .stop_cleanly(Duration::from_secs(30))
        .await;
    assert_run_dir_whole(&run_dir, "three lives and two kills");
}
