//! A learner killed outright resumes from its newest checkpoint: versions and counters
//! continue instead of restarting at 0, and a kill leaves no temp files behind. Without
//! `--resume` an existing run directory is refused.

use polyc_tests::*;
use proto::status::LearnerMetrics;
use proto::PolicyWeights;
use std::collections::BTreeMap;
use std::path::Path;
use std::time::{Duration, Instant};

/// The learner of both lives: small batches, a checkpoint after every update.
const LEARNER: [&str; 4] = ["--batch-size", "2048", "--checkpoint-every", "1"];

/// Names of leftover temp files (`.<name>.tmp-<pid>`, see `runfiles::write_atomic`).
fn temp_files(dir: &Path) -> Vec<String> {
    list_dir(dir)
        .into_iter()
        .filter(|n| n.starts_with('.') || n.contains(".tmp"))
        .collect()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn killed_learner_resumes_from_its_checkpoint() {
    let mut c = Cluster::builder("resume").learner(&LEARNER).start().await;
    let run = c.run.clone();
    let run_dir = c.run_dir();
    let ckpt_dir = run_dir.join("checkpoints");

    // First life: train a few updates, checkpointing after each.
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    c.start_actor("a0", &[&QUICK_ACTOR[..], &["--seed", "1"]].concat());
    // Metrics by version, to compare the resumed counters with.
    let mut seen: BTreeMap<u64, LearnerMetrics> = BTreeMap::new();
    let started = Instant::now();
    while seen.keys().next_back().is_none_or(|&v| v < 3) {
        let (_, m) = wait_json::<LearnerMetrics>(
            &metrics,
            Duration::from_secs(40).saturating_sub(started.elapsed()),
            &mut c.all(),
            "three updates of the first learner",
            |_, _| true,
        )
        .await
        .unwrap();
        seen.insert(m.policy_version, m);
    }
    // Kill it as a crash would: no chance to write a final checkpoint. The actor goes
    // too, so the second life starts from a clean slate of workers.
    c.kill("learner");
    c.kill("a0");
    drop(metrics);
    session.close().await.unwrap();

    let k = newest_checkpoint(&run_dir).unwrap_or_else(|| {
        panic!(
            "no checkpoint in {}: {:?}",
            ckpt_dir.display(),
            list_dir(&ckpt_dir)
        )
    });
    assert!(k >= 2, "newest checkpoint is version {k}, expected ≥ 2");
    // The metrics of version k: the learner logs them before it writes checkpoint k (the
    // kill may have come before the published copy reached us).
    let log = std::fs::read_to_string(run_dir.join("metrics.jsonl")).unwrap();
    let at_k: LearnerMetrics = log
        .lines()
        .filter_map(|l| serde_json::from_str::<LearnerMetrics>(l).ok())
        .find(|m| m.policy_version == k)
        .unwrap_or_else(|| panic!("metrics.jsonl has no line for checkpoint {k}:\n{log}"));
    if let Some(m) = seen.get(&k) {
        assert_eq!(
            m, &at_k,
            "metrics.jsonl disagrees with the published metrics"
        );
    }

    // Without --resume the existing run directory is refused, naming the flag.
    let other = endpoint(free_port());
    let refused = [
        &[
            "learner",
            "--run",
            &run,
            "--listen",
            &other,
            "--runs-dir",
            c.runs_str(),
        ][..],
        &LEARNER,
    ]
    .concat();
    let out = run_polyc(c.dir.path(), &refused, Duration::from_secs(30));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        !out.status.success(),
        "a second learner on {run} started without --resume"
    );
    assert!(
        stderr.contains("--resume"),
        "the refusal does not name --resume:\n{stderr}"
    );
    assert_eq!(
        newest_checkpoint(&run_dir),
        Some(k),
        "the refused learner touched the checkpoints"
    );

    // The highest version the first life published, recorded before it published it.
    let high_water = runfiles::read_high_water(&run_dir)
        .unwrap()
        .expect("the first learner recorded its published versions");
    assert!(
        high_water >= k,
        "high water {high_water} below checkpoint {k}"
    );

    // Second life, same port and run directory.
    c.start_learner("learner-2", &[&LEARNER[..], &["--resume"]].concat())
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    c.wait_alive(&session, "learner", 1).await;
    // A kill mid-write may have left a temp file; the resumed learner removed it.
    assert_eq!(
        temp_files(&ckpt_dir),
        Vec::<String>::new(),
        "temp files left after the resume: {:?}",
        list_dir(&ckpt_dir)
    );
    // Its weights continue from the checkpoint, before any new data, under a version
    // above every one published before.
    let resumed_at = high_water + 1;
    let w: Vec<PolicyWeights> = get_messages(&session, &c.key("weights")).await.unwrap();
    assert_eq!(
        w.iter().map(|w| w.version).collect::<Vec<_>>(),
        [resumed_at],
        "the resumed learner serves weights of the wrong version"
    );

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
    assert_eq!(
        first.policy_version,
        resumed_at + 1,
        "versions restarted: {first:?}"
    );
    assert_eq!(
        first.transitions_trained,
        at_k.transitions_trained + 2048,
        "trained-transition counter did not continue from checkpoint {k}: {first:?} vs {at_k:?}"
    );
    assert!(
        first.env_steps >= at_k.env_steps + 2048,
        "env-step counter did not continue from checkpoint {k}: {first:?} vs {at_k:?}"
    );
    // The checkpoint the next update writes has the next version.
    wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(40),
        &mut c.all(),
        "a second update of the resumed learner",
        |_, m| m.policy_version >= resumed_at + 2,
    )
    .await
    .unwrap();

    // Graceful stop; then the directory holds complete checkpoints only.
    let learner = c.proc("learner-2");
    learner.stop_cleanly(Duration::from_secs(30)).await;
    c.kill("a0");
    let files = list_dir(&ckpt_dir);
    assert_eq!(
        temp_files(&ckpt_dir),
        Vec::<String>::new(),
        "temp files left: {files:?}"
    );
    assert_eq!(
        temp_files(&run_dir),
        Vec::<String>::new(),
        "temp files left in the run dir"
    );
    // One per version up to k, then one per version the resumed learner trained.
    let versions: Vec<u64> = files.iter().filter_map(|n| checkpoint_version(n)).collect();
    let (first_life, second_life): (Vec<u64>, Vec<u64>) = versions.iter().partition(|&&v| v <= k);
    assert!(
        first_life.windows(2).all(|w| w[1] == w[0] + 1)
            && second_life.first() == Some(&(resumed_at + 1))
            && second_life.windows(2).all(|w| w[1] == w[0] + 1)
            && second_life.contains(&(resumed_at + 2)),
        "checkpoints are not one per trained version: {files:?}"
    );
    assert_run_dir_whole(&run_dir, "a learner kill and resume");
}
