//! A worker that outlives its learner follows the resumed learner, even though the
//! resumed weights are *older* than the ones the worker last used (the learner restarts
//! from its last checkpoint, not from its last update).

use polyc_tests::*;
use proto::status::LearnerMetrics;
use std::time::{Duration, Instant};

/// Both learners: a checkpoint every 3 updates.
const LEARNER: [&str; 4] = ["--batch-size", "2048", "--checkpoint-every", "3"];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn surviving_actor_follows_a_resumed_learner() {
    let mut c = Cluster::builder("resume-live")
        .learner(&LEARNER)
        .actor("a0", &QUICK_ACTOR)
        .start()
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    // Run past a checkpoint (every 3 updates) so the actor holds newer weights than it.
    let started = Instant::now();
    loop {
        let (_, m) = wait_json::<LearnerMetrics>(
            &metrics,
            Duration::from_secs(40).saturating_sub(started.elapsed()),
            &mut c.all(),
            "the first learner's updates",
            |_, _| true,
        )
        .await
        .unwrap();
        if m.policy_version >= 4 && m.policy_version % 3 != 0 {
            break;
        }
    }
    c.kill("learner");
    drop(metrics);
    session.close().await.unwrap();
    let k = newest_checkpoint(&c.run_dir()).expect("a checkpoint");

    c.start_learner("learner-2", &[&LEARNER[..], &["--resume"]].concat())
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    // The same actor process (it reconnects on its own) must drive two more updates.
    let (_, m) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(40),
        &mut c.all(),
        "the resumed learner training on the surviving actor's data",
        |_, m: &LearnerMetrics| m.policy_version >= k + 2,
    )
    .await
    .unwrap();
    assert!(m.workers_seen.contains(&"a0".to_string()), "{m:?}");
    c.stop_and_check_whole("learner-2", "a learner kill under a live actor")
        .await;
}
