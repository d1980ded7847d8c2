//! A distributed run as separate OS processes: one learner, one certifier, two actors.
//! The test watches it from its own Zenoh session like a dashboard: training advances,
//! both workers contribute, certificates arrive, and losing a worker does not stall
//! training.

use polyc_tests::*;
use proto::status::LearnerMetrics;
use std::time::{Duration, Instant};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn learner_certifier_and_two_actors() {
    let mut c = Cluster::builder("distributed")
        .learner(&["--checkpoint-every", "2"])
        .start()
        .await;
    let run = c.run.clone();
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    let certs = c.subscribe(&session, "certificates/*").await;
    c.start_certifier(&["--grid", "101x101", "--mc-trials", "200"])
        .await;
    for (w, seed) in [("w0", "1"), ("w1", "2")] {
        c.start_actor(w, &[&QUICK_ACTOR[..], &["--seed", seed]].concat());
    }

    // Training advances, update after update, with data from both workers.
    let started = Instant::now();
    let mut versions = Vec::new();
    let mut last = LearnerMetrics::default();
    while versions.len() < 4 || last.workers_seen.len() < 2 {
        let (_, m) = wait_json::<LearnerMetrics>(
            &metrics,
            Duration::from_secs(40).saturating_sub(started.elapsed()),
            &mut c.all(),
            "learner metrics from several updates, with both workers seen",
            |_, _| true,
        )
        .await
        .unwrap_or_else(|e| panic!("{e:#}\nversions so far {versions:?}, last {last:?}"));
        versions.push(m.policy_version);
        last = m;
    }
    // One metrics message per update, each one version up, from the very first update.
    assert_eq!(versions[0], 1, "first metrics: {versions:?}");
    assert!(
        versions.windows(2).all(|w| w[1] == w[0] + 1),
        "policy versions must rise by one with every update: {versions:?}"
    );
    assert_eq!(last.workers_seen, ["w0", "w1"], "{last:?}");
    assert_eq!(last.dropped_malformed, 0, "{last:?}");
    assert!(last.transitions_trained > 0 && last.env_steps >= last.transitions_trained);
    assert!(
        last.update.policy_loss.is_finite() && last.update.value_loss.is_finite(),
        "{last:?}"
    );

    // A certificate of an (even, with --checkpoint-every 2) checkpoint arrives as JSON.
    let (key, cert) = wait_json::<serde_json::Value>(
        &certs,
        Duration::from_secs(40),
        &mut c.all(),
        "a certificate",
        |_, _| true,
    )
    .await
    .unwrap();
    let version = cert["checkpoint_version"]
        .as_u64()
        .unwrap_or_else(|| panic!("certificate without checkpoint_version: {cert}"));
    assert!(
        version >= 2 && version % 2 == 0,
        "certified version {version} is not a checkpoint (--checkpoint-every 2): {cert}"
    );
    assert_eq!(key, format!("polyc/{run}/certificates/{version}"));
    assert_eq!(cert["run"], run.as_str(), "{cert}");
    assert!(
        matches!(
            cert["verdict"].as_str(),
            Some("validated" | "not_validated")
        ),
        "{cert}"
    );
    for field in ["c1", "c2"] {
        let v = cert
            .get(field)
            .unwrap_or_else(|| panic!("certificate without {field}: {cert}"));
        assert!(
            v.is_null() || v.as_f64().is_some_and(f64::is_finite),
            "{cert}"
        );
    }
    assert_eq!(cert["grid"], serde_json::json!([101, 101]), "{cert}");
    assert!(
        c.run_dir().join("certificates.jsonl").is_file(),
        "the certifier keeps no certificates.jsonl"
    );

    // Both workers hold liveliness tokens.
    let alive = format!("polyc/{run}/alive/actor/**");
    let w0_key = format!("polyc/{run}/alive/actor/w0");
    let w1_key = format!("polyc/{run}/alive/actor/w1");
    wait_tokens(
        &session,
        &alive,
        Duration::from_secs(10),
        &mut [],
        "both actors' tokens",
        |t| t.contains(&w0_key) && t.contains(&w1_key),
    )
    .await
    .unwrap();

    // Kill w1 outright. The learner keeps training on w0's data alone.
    c.kill("w1");
    // Skip metrics already queued from before the kill.
    let mut v_kill = last.policy_version;
    while let Ok(Some(s)) = metrics.try_recv() {
        if let Ok(m) = serde_json::from_slice::<LearnerMetrics>(&s.payload().to_bytes()) {
            v_kill = v_kill.max(m.policy_version);
        }
    }
    let (_, after) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(40),
        &mut c.all(),
        "learner metrics three updates after w1 was killed",
        |_, m| m.policy_version >= v_kill + 3,
    )
    .await
    .unwrap();
    assert_eq!(after.dropped_malformed, 0, "{after:?}");

    // w1's token goes away (its TCP link closes with the process), w0's stays.
    wait_tokens(
        &session,
        &alive,
        Duration::from_secs(20),
        &mut c.only(&["learner", "w0"]),
        "w1's token to disappear",
        |t| t.contains(&w0_key) && !t.contains(&w1_key),
    )
    .await
    .unwrap();

    // w1 restarts under its old id (a new process, so a new incarnation): it gets the
    // current weights as soon as it has joined, and its data is trained on again.
    let v_restart = after.policy_version;
    c.start_actor("w1", &[&QUICK_ACTOR[..], &["--seed", "3"]].concat());
    let (_, back) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(40),
        &mut c.all(),
        "learner metrics with the restarted w1 among the live workers",
        |_, m| m.workers_seen.iter().any(|w| w == "w1"),
    )
    .await
    .unwrap();
    assert_eq!(back.dropped_duplicate, 0, "{back:?}");
    let log = c.proc("w1").stderr();
    let joined = log
        .lines()
        .find(|l| l.contains("joined the run with its current weights"))
        .unwrap_or_else(|| panic!("the restarted w1 never had weights:\n{log}"));
    let field = |name: &str| -> u64 {
        joined
            .split_whitespace()
            .find_map(|t| t.strip_prefix(&format!("{name}=")))
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("no {name}= in {joined:?}"))
    };
    assert!(
        field("version") >= v_restart,
        "w1 rejoined with old weights: {joined}"
    );
    // About 0.4 s here on an idle machine (a 0.3 s claim settle is most of it); the
    // bound leaves room for a loaded CI machine.
    let ms = field("ms");
    eprintln!("the restarted actor had the current weights {ms} ms after it started");
    assert!(ms < 3000, "w1 took {ms} ms to get the weights: {joined}");

    // A graceful stop: SIGTERM makes the learner write a final checkpoint and exit 0.
    let learner = c.proc("learner");
    learner.stop_cleanly(Duration::from_secs(30)).await;
    let summary: serde_json::Value =
        serde_json::from_str(learner.stdout().trim()).unwrap_or_else(|e| {
            panic!(
                "learner stdout is not its JSON summary ({e}):\n{}",
                learner.stdout()
            )
        });
    let final_version = summary["version"].as_u64().expect("summary.version");
    assert!(final_version >= after.policy_version, "{summary}");
    assert_eq!(
        newest_checkpoint(&c.run_dir()),
        Some(final_version),
        "the final checkpoint is not the stopped learner's version"
    );
    // The certifier may still be writing the pictures of a checkpoint it took before the
    // learner stopped (CI once caught `.landscape-v10.png.tmp-<pid>` mid-write): a clean
    // stop lets that write finish, so what is checked is what a killed actor left.
    c.proc("certifier")
        .stop_cleanly(Duration::from_secs(60))
        .await;
    assert_run_dir_whole(&c.run_dir(), "an actor kill and restart");
}
