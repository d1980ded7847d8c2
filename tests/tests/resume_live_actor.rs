//! A worker that outlives its learner follows the resumed learner, even though the
//! resumed weights are *older* than the ones the worker last used (the learner restarts
//! from its last checkpoint, not from its last update).

use polyc_tests::*;
use proto::status::LearnerMetrics;
use std::time::{Duration, Instant};

fn as_refs(v: &[String]) -> Vec<&str> {
    v.iter().map(|s| s.as_str()).collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn surviving_actor_follows_a_resumed_learner() {
    let dir = TestDir::new("resume-live");
    let run = unique_run("resume-live");
    let port = free_port();
    let ep = endpoint(port);
    let runs_path = dir.path().join("runs");
    let runs = runs_path.to_str().unwrap();
    let learner_args = |extra: &[&'static str]| {
        let mut v: Vec<String> = [
            "learner",
            "--run",
            &run,
            "--listen",
            &ep,
            "--runs-dir",
            runs,
            "--batch-size",
            "2048",
            "--checkpoint-every",
            "3",
        ]
        .iter()
        .map(|s| s.to_string())
        .collect();
        v.extend(extra.iter().map(|s| s.to_string()));
        v
    };

    let a1 = learner_args(&[]);
    let mut learner = Proc::spawn("learner-1", dir.path(), &as_refs(&a1));
    wait_listening(port, Duration::from_secs(20), &mut [&mut learner])
        .await
        .unwrap();
    let actor_args = [
        "actor",
        "--run",
        &run,
        "--worker",
        "a0",
        "--connect",
        &ep,
        "--n-envs",
        "2",
        "--n-steps",
        "1024",
        "--max-wait-ms",
        "500",
    ];
    let mut actor = Proc::spawn("actor", dir.path(), &actor_args);
    let session = client_session(port).await.unwrap();
    let metrics = subscribe(&session, &format!("polyc/{run}/metrics/learner/*"))
        .await
        .unwrap();
    // Run past a checkpoint (every 3 updates) so the actor holds newer weights than it.
    let started = Instant::now();
    loop {
        let (_, m) = wait_json::<LearnerMetrics>(
            &metrics,
            Duration::from_secs(40).saturating_sub(started.elapsed()),
            &mut [&mut learner, &mut actor],
            "the first learner's updates",
            |_, _| true,
        )
        .await
        .unwrap();
        if m.policy_version >= 4 && m.policy_version % 3 != 0 {
            break;
        }
    }
    learner.kill();
    drop(metrics);
    session.close().await.unwrap();
    let k = newest_checkpoint(&runs_path.join(&run)).expect("a checkpoint");

    let a2 = learner_args(&["--resume"]);
    let mut learner = Proc::spawn("learner-2", dir.path(), &as_refs(&a2));
    wait_listening(port, Duration::from_secs(20), &mut [&mut learner])
        .await
        .unwrap();
    let session = client_session(port).await.unwrap();
    let metrics = subscribe(&session, &format!("polyc/{run}/metrics/learner/*"))
        .await
        .unwrap();
    // The same actor process (it reconnects on its own) must drive two more updates.
    let (_, m) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(40),
        &mut [&mut learner, &mut actor],
        "the resumed learner training on the surviving actor's data",
        |_, m: &LearnerMetrics| m.policy_version >= k + 2,
    )
    .await
    .unwrap();
    assert!(m.workers_seen.contains(&"a0".to_string()), "{m:?}");
}
