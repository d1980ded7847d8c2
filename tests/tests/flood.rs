//! A stranger floods the transitions key with garbage (`polyc bench flood`: random
//! bytes, random bodies under a valid header and checksum, well-formed batches with a
//! NaN, as fast as the link takes them) beside a real run of a learner and two actors.
//! Every garbage message is dropped and counted, the actors are not starved: the
//! learner goes on training on both actors' data while the flood runs, and its run
//! directory stays whole. (Its cost in throughput is measured by `bench/flood.sh`, see
//! BENCHMARKS.md.)

use polyc_tests::*;
use proto::status::LearnerMetrics;
use std::time::Duration;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_garbage_flood_does_not_starve_the_actors() {
    let mut c = Cluster::builder("flood")
        .learner(&["--batch-size", "2048", "--no-early-stop"])
        .start()
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    let run = c.run.clone();
    let ep = c.ep.clone();
    let flooder = Proc::spawn(
        "flooder",
        c.dir.path(),
        &[
            "bench",
            "flood",
            "--run",
            &run,
            "--connect",
            &ep,
            "--seconds",
            "600",
            "--bytes",
            "16384",
        ],
    );
    for (w, seed) in [("a0", "1"), ("a1", "2")] {
        c.start_actor(w, &[&QUICK_ACTOR[..], &["--seed", seed]].concat());
    }
    // The flood is on: the learner is dropping garbage.
    let (_, flooded) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
        "an update with garbage dropped",
        |_, m| m.dropped_malformed >= 300,
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}\n{}", c.reports(), flooder.report()));
    // Ten more updates of both actors' data under the flood.
    let (_, later) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(120),
        &mut c.all(),
        "ten more updates under the flood",
        |_, m| m.policy_version >= flooded.policy_version + 10,
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}\n{}", c.reports(), flooder.report()));
    let mut flooder = flooder;
    flooder
        .check_alive()
        .expect("the flood ran through the updates");
    assert!(
        later.dropped_malformed > flooded.dropped_malformed,
        "the flood stopped reaching the learner: {flooded:?} then {later:?}"
    );
    assert_eq!(later.workers_seen, ["a0", "a1"], "{later:?}");
    assert!(
        later.transitions_trained >= flooded.transitions_trained + 10 * 2048,
        "{later:?}"
    );
    assert_eq!(later.dropped_duplicate, 0, "{later:?}");
    eprintln!(
        "under the flood: {} garbage messages dropped, {} updates, {} transitions trained",
        later.dropped_malformed, later.policy_version, later.transitions_trained
    );
    flooder.kill();
    c.stop_and_check_whole("learner", "a garbage flood").await;
}
