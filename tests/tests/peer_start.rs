//! Zenoh peers with `deploy/zenoh/peer.json5`: a learner listening and two actors
//! connecting to it, started again and again in both orders and with different gaps.
//! Every start must train (the learner's first update within 30 s).
//!
//! The hang this catches: a peer actor's session opens without a link when the learner
//! is not listening yet (peer mode gives up waiting after the scouting delay, a client
//! would wait), its one `get` for the weights finds no learner, and the learner's one
//! publication of its first weights does not reach the actor's subscription. Each side
//! then waited for the other for ever (the learner for transitions, the actor for
//! weights): every start with the actors first, one in ten by hand. Actors without
//! weights now ask again every second.

use polyc_tests::compose::repo_root;
use polyc_tests::*;
use std::time::{Duration, Instant};

/// (actors first?, gap between the two starts in ms).
const STARTS: [(bool, u64); 8] = [
    (true, 300),
    (true, 1500),
    (true, 0),
    (true, 800),
    (false, 0),
    (false, 300),
    (false, 1000),
    (false, 2500),
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn peer_learner_and_actors_train_whichever_starts_first() {
    let config = repo_root().join("deploy/zenoh/peer.json5");
    let config = config.to_str().expect("a UTF-8 path");
    let peer = ["--zenoh-config", config];
    let learner = [&peer[..], &["--batch-size", "2048"]].concat();
    for (i, &(actors_first, gap_ms)) in STARTS.iter().enumerate() {
        let what = format!(
            "start {i} ({} first, {gap_ms} ms apart)",
            if actors_first { "actors" } else { "learner" }
        );
        let mut c = Cluster::builder("peer-start").start().await;
        let actor = [&QUICK_ACTOR[..], &peer[..]].concat();
        let gap = Duration::from_millis(gap_ms);
        if actors_first {
            c.start_actor("a0", &actor);
            c.start_actor("a1", &actor);
            tokio::time::sleep(gap).await;
            c.start_learner("learner", &learner).await;
        } else {
            c.start_learner("learner", &learner).await;
            tokio::time::sleep(gap).await;
            c.start_actor("a0", &actor);
            c.start_actor("a1", &actor);
        }
        let log = c.run_dir().join("metrics.jsonl");
        let started = Instant::now();
        while std::fs::metadata(&log).map_or(0, |m| m.len()) == 0 {
            assert!(
                started.elapsed() < Duration::from_secs(30),
                "{what}: no update in 30 s\n{}",
                c.reports()
            );
            for p in c.all() {
                p.check_alive().unwrap_or_else(|e| panic!("{what}: {e:#}"));
            }
            tokio::time::sleep(Duration::from_millis(100)).await;
        }
        eprintln!(
            "{what}: the first update {} ms after the last start",
            started.elapsed().as_millis()
        );
    }
}
