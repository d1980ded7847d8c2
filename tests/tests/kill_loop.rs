//! `kill -9` of the learner at arbitrary moments, again and again, under two running
//! actors. With a checkpoint after every update, kills land while it trains, while it
//! writes a checkpoint and while it waits for data. After every kill each checkpoint
//! file on disk decodes (none is torn); every restart with `--resume` continues from the
//! newest one, never publishes a version at or below one already seen, and the run
//! keeps improving across the lives.

use polyc_tests::*;
use proto::status::{EvalMetrics, LearnerMetrics};
use std::time::{Duration, Instant};

const LEARNER: [&str; 7] = KILL_TEST_LEARNER;
const LIVES: usize = 8;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_learner_killed_again_and_again_loses_nothing() {
    let mut c = Cluster::builder("kill-loop")
        .learner(&LEARNER)
        .start()
        .await;
    let run_dir = c.run_dir();
    let ckpt_dir = run_dir.join("checkpoints");
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    let evals = c.subscribe(&session, "metrics/eval/*").await;
    for (w, seed) in [("a0", "1"), ("a1", "2")] {
        c.start_actor(w, &[&QUICK_ACTOR[..], &["--seed", seed]].concat());
    }

    let mut highest = 0u64;
    // The incarnations of the lives so far: a life's first metrics are the first with
    // a new one (the metrics of a killed life may still be in flight).
    let mut incarnations: Vec<String> = Vec::new();
    let mut evaluations: Vec<f64> = Vec::new();
    // xorshift: the kill times are arbitrary but the same on every run of the test.
    let mut x: u64 = 0x2545_f491_4f6c_dd1d;
    for life in 0..LIVES {
        let (name, newest) = if life == 0 {
            ("learner".to_string(), None)
        } else {
            let newest = newest_checkpoint(&run_dir).expect("a checkpoint before the restart");
            let name = format!("learner-{life}");
            c.start_learner(&name, &[&LEARNER[..], &["--resume"]].concat())
                .await;
            (name, Some(newest))
        };
        // This life trains: its first update is above everything published before.
        let mut late = highest;
        let (_, first) = wait_json::<LearnerMetrics>(
            &metrics,
            Duration::from_secs(60),
            &mut c.all(),
            &format!("the first update of life {life}"),
            |_, m| {
                let new = !incarnations.contains(&m.incarnation);
                if !new {
                    late = late.max(m.policy_version);
                }
                new
            },
        )
        .await
        .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
        assert!(
            first.policy_version > late,
            "life {life} published version {} after {late}",
            first.policy_version
        );
        incarnations.push(first.incarnation.clone());
        highest = first.policy_version;
        if let Some(newest) = newest {
            // From the newest checkpoint the kill left, which decoded (checked below).
            let log = c.proc(&name).stderr();
            let file = format!("ckpt-{newest:010}.bin");
            assert!(
                log.lines()
                    .any(|l| l.contains("resumed from") && l.contains(&file)),
                "life {life} did not resume from {file}:\n{log}"
            );
        }
        // Let it run an arbitrary 0.3-2.3 s, following what it publishes.
        x ^= x << 13;
        x ^= x >> 7;
        x ^= x << 17;
        let until = Instant::now() + Duration::from_millis(300 + x % 2000);
        while Instant::now() < until {
            if let Ok(Some(s)) = metrics.try_recv() {
                if let Ok(m) = serde_json::from_slice::<LearnerMetrics>(&s.payload().to_bytes()) {
                    assert_eq!(m.incarnation, first.incarnation, "life {life}");
                    assert!(
                        m.policy_version >= highest,
                        "life {life}: version {} after {highest}",
                        m.policy_version
                    );
                    highest = m.policy_version;
                }
            } else if let Ok(Some(s)) = evals.try_recv() {
                if let Ok(e) = serde_json::from_slice::<EvalMetrics>(&s.payload().to_bytes()) {
                    evaluations.push(e.mean_return);
                }
            } else {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        }
        c.kill(&name);
        // Whatever the kill interrupted, every checkpoint on disk is whole.
        let files: Vec<String> = list_dir(&ckpt_dir)
            .into_iter()
            .filter(|n| checkpoint_version(n).is_some())
            .collect();
        assert!(!files.is_empty(), "life {life}: no checkpoint yet");
        for f in &files {
            if let Err(e) = runfiles::load(&ckpt_dir.join(f)) {
                panic!("life {life}: a torn checkpoint {f}: {e:#}");
            }
        }
    }
    while let Ok(Some(s)) = evals.try_recv() {
        if let Ok(e) = serde_json::from_slice::<EvalMetrics>(&s.payload().to_bytes()) {
            evaluations.push(e.mean_return);
        }
    }

    // The last life ends cleanly; nothing half-written is left.
    let name = format!("learner-{LIVES}");
    c.start_learner(&name, &[&LEARNER[..], &["--resume"]].concat())
        .await;
    wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
        "an update of the last life",
        |_, m| !incarnations.contains(&m.incarnation),
    )
    .await
    .unwrap();
    c.stop_and_check_whole(&name, &format!("{LIVES} kills"))
        .await;

    // Training went on across the kills: the last quarter of the evaluations is well
    // above the first life's first ones (a run that restarted from scratch with every
    // life would keep falling back to them). Not the first quarter: on an idle machine
    // the run solves within it, and a policy that trains on without a stop may drift
    // back a little afterwards (CI saw −338.7 → −258.1 from a start at −1329).
    assert!(evaluations.len() >= 4, "{evaluations:?}");
    let k = evaluations.len() / 4;
    let mean = |xs: &[f64]| xs.iter().sum::<f64>() / xs.len() as f64;
    let (early, late) = (
        mean(&evaluations[..3.min(k)]),
        mean(&evaluations[evaluations.len() - k..]),
    );
    assert!(
        late > early + 100.0,
        "the run did not improve across {LIVES} kills: {early:.1} → {late:.1} ({evaluations:?})"
    );
}
