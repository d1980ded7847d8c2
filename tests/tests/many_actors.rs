//! Four actors with the default segment (2 envs × 1 024 steps, twice their share of a
//! 4 096 batch): each update still trains on about one batch, not one segment per
//! actor. Whole segments gave every update 8 192 transitions, so a run with many
//! workers spent its env-step budget twice as fast for the same number of updates.

use polyc_tests::*;
use proto::status::LearnerMetrics;
use std::time::{Duration, Instant};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn four_actors_fill_one_batch_per_update() {
    const BATCH: u64 = 4096;
    let mut c = Cluster::builder("many-actors")
        .learner(&["--batch-size", "4096", "--checkpoint-every", "1000"])
        .start()
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    for (i, w) in ["w0", "w1", "w2", "w3"].into_iter().enumerate() {
        c.start_actor(w, &["--seed", &i.to_string()]);
    }
    c.wait_alive(&session, "actor", 4).await;

    // Per-update transitions from the cumulative count, once all four are counted.
    let started = Instant::now();
    let mut trained = Vec::new();
    let mut last: Option<LearnerMetrics> = None;
    while trained.len() < 8 {
        let (_, m) = wait_json::<LearnerMetrics>(
            &metrics,
            Duration::from_secs(120).saturating_sub(started.elapsed()),
            &mut c.all(),
            "learner metrics from eight updates with four workers",
            |_, _| true,
        )
        .await
        .unwrap_or_else(|e| panic!("{e:#}\nper-update transitions so far {trained:?}"));
        if let Some(prev) = &last {
            if prev.workers_seen.len() == 4 && m.policy_version == prev.policy_version + 1 {
                trained.push(m.transitions_trained - prev.transitions_trained);
            }
        }
        last = Some(m);
    }
    // Every update has at least a batch; the warm-up (actors that counted fewer live
    // workers, data at lag 1) may add a share. On average no more than a quarter over.
    assert!(trained.iter().all(|&t| t >= BATCH), "{trained:?}");
    let mean = trained.iter().sum::<u64>() as f64 / trained.len() as f64;
    assert!(
        mean <= 1.25 * BATCH as f64,
        "updates trained on {mean:.0} transitions on average for a {BATCH} batch: {trained:?}"
    );
    let last = last.expect("metrics");
    assert_eq!(last.dropped_malformed, 0, "{last:?}");
}
