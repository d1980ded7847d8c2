//! Faults of the run directory, with real `polyc` processes: what is on disk is never
//! lost or misdescribed.
//!
//! - A learner asked to continue (or start) a run whose checkpoints are all unreadable
//!   refuses, names them, and leaves them as they are (it used to log "no checkpoint
//!   yet", start at version 0 and overwrite them).
//! - A failing write of `metrics.jsonl` is logged and counted in the published metrics
//!   (`write_errors`), and training goes on (it used to be ignored without a word).
//! - A certifier with no learner up certifies the run directory's newest readable
//!   checkpoint (a truncated newer file is skipped, named),
//!   names the bytes it certified (`checkpoint_sha256` = the file's SHA-256), and
//!   certifies a version again when its content changes (it used to skip a version it
//!   had certified, and to wait for a learner to publish).

use polyc_tests::*;
use proto::status::{Certificate, LearnerMetrics};
use proto::Checkpoint;
use std::path::{Path, PathBuf};
use std::time::Duration;

/// A solved Pendulum checkpoint (seed 0, version 93), committed with the certifier's
/// tests.
fn fixture() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../certifier/tests/data/pendulum-seed0-v93.bin")
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_run_whose_checkpoints_are_all_unreadable_is_refused_and_left_alone() {
    let c = Cluster::builder("unreadable").start().await;
    let ckpts = c.run_dir().join("checkpoints");
    std::fs::create_dir_all(&ckpts).unwrap();
    let whole = std::fs::read(fixture()).unwrap();
    // One truncated by a crash that bypassed the rename, one from elsewhere.
    let files = [
        (
            ckpts.join("ckpt-0000000040.bin"),
            whole[..whole.len() / 2].to_vec(),
        ),
        (
            ckpts.join("ckpt-0000000045.bin"),
            b"not a checkpoint at all".to_vec(),
        ),
    ];
    for (p, bytes) in &files {
        std::fs::write(p, bytes).unwrap();
    }
    for resume in [true, false] {
        let mut args = vec![
            "learner".to_string(),
            "--run".into(),
            c.run.clone(),
            "--runs-dir".into(),
            c.runs_str().into(),
            "--listen".into(),
            endpoint(free_port()),
        ];
        if resume {
            args.push("--resume".into());
        }
        let out = run_polyc(c.dir.path(), &args, Duration::from_secs(60));
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success(),
            "resume {resume}: the learner started over a run it cannot read:\n{stderr}"
        );
        assert!(
            stderr.contains("none of the 2 checkpoint file(s)")
                && stderr.contains("ckpt-0000000040.bin")
                && stderr.contains(&ckpts.display().to_string()),
            "resume {resume}: the error does not name the unreadable checkpoints:\n{stderr}"
        );
        for (p, bytes) in &files {
            assert_eq!(
                &std::fs::read(p).unwrap(),
                bytes,
                "{} was changed",
                p.display()
            );
        }
        assert_eq!(
            list_dir(&ckpts).len(),
            2,
            "files were added: {:?}",
            list_dir(&ckpts)
        );
        assert!(
            !c.run_dir().join("config.json").exists(),
            "the refused learner wrote config.json"
        );
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_failing_metrics_log_is_counted_and_training_goes_on() {
    if !Path::new("/dev/full").exists() {
        panic!("this test needs /dev/full (Linux) to make writes fail");
    }
    let mut c = Cluster::builder("write-errors").start().await;
    std::fs::create_dir_all(c.run_dir()).unwrap();
    // Every append to metrics.jsonl fails with ENOSPC, as on a full disk.
    std::os::unix::fs::symlink("/dev/full", c.run_dir().join("metrics.jsonl")).unwrap();
    c.start_learner(
        "learner",
        &[
            "--batch-size",
            "2048",
            "--no-early-stop",
            "--checkpoint-every",
            "1",
        ],
    )
    .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    c.start_actor("w0", &QUICK_ACTOR);
    let (_, m) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(120),
        &mut c.all(),
        "three updates, each with a failed metrics.jsonl write counted",
        |_, m| m.policy_version >= 3,
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    assert_eq!(
        m.write_errors, m.policy_version,
        "one failed write per update: {m:?}"
    );
    let log = c.proc("learner").stderr();
    assert!(
        log.contains("could not append to metrics.jsonl"),
        "the failed writes were not logged:\n{log}"
    );
    // Checkpoints still go to disk: only the metrics log is broken.
    assert!(newest_checkpoint(&c.run_dir()).is_some(), "{}", c.reports());
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_certifier_alone_certifies_the_run_directory_and_again_when_a_version_changes() {
    let bytes = std::fs::read(fixture()).unwrap();
    let mut ckpt: Checkpoint = proto::decode(&bytes).unwrap();
    // Through a router, so the test's subscription is up before the certifier starts.
    let mut c = Cluster::builder("cert-files").router().start().await;
    // The fixture, as this run's newest checkpoint (its bytes re-encoded for this run).
    ckpt.run = c.run.clone();
    let on_disk = proto::encode(&ckpt);
    let ckpts = c.run_dir().join("checkpoints");
    std::fs::create_dir_all(&ckpts).unwrap();
    std::fs::write(ckpts.join("ckpt-0000000093.bin"), &on_disk).unwrap();
    let disk_sha = runfiles::sha256_hex(&on_disk);
    // A newer file that is not a checkpoint (truncated): skipped, 93 is the newest.
    std::fs::write(
        ckpts.join("ckpt-0000000095.bin"),
        &on_disk[..on_disk.len() / 3],
    )
    .unwrap();

    let session = c.client().await;
    let certs = c.subscribe(&session, "certificates/*").await;
    // No learner is up: the certifier starts from the run directory. Almost mode: what
    // is tested is which bytes a certificate is of, not how long a proof takes.
    let certifier_args: Vec<&str> = QUICK_CERTIFIER
        .iter()
        .copied()
        .chain(["--cert-mode", "almost"])
        .collect();
    c.start_certifier(&certifier_args).await;
    let certificate_of = |sha: String| {
        move |_: &str, cert: &Certificate| {
            cert.checkpoint_version == 93 && cert.checkpoint_sha256.as_deref() == Some(sha.as_str())
        }
    };
    let (_, first) = wait_json::<Certificate>(
        &certs,
        Duration::from_secs(120),
        &mut c.all(),
        "the certificate of the file on disk",
        certificate_of(disk_sha.clone()),
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    assert_eq!(first.run, c.run);
    let log = c.proc("certifier").stderr();
    assert!(
        log.contains("skipping unreadable checkpoint") && log.contains("ckpt-0000000095.bin"),
        "the truncated newer file was not named:\n{log}"
    );
    assert!(
        log.contains("certifying the run directory's newest checkpoint")
            && log.contains("ckpt-0000000093.bin"),
        "{}",
        c.reports()
    );

    // Version 93 again with other content (a learner that rewrote it): certified
    // again, and the certificate names the new bytes, not the old.
    ckpt.critic.params[0] += 0.25;
    let changed = proto::encode(&ckpt);
    let changed_sha = runfiles::sha256_hex(&changed);
    assert_ne!(changed_sha, disk_sha);
    session
        .put(c.key("checkpoints"), changed)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .unwrap();
    let (_, second) = wait_json::<Certificate>(
        &certs,
        Duration::from_secs(120),
        &mut c.all(),
        "a certificate of the changed version 93",
        certificate_of(changed_sha),
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    assert_ne!(first.checkpoint_sha256, second.checkpoint_sha256);
}

/// Garbage planted at the paths of checkpoints the learner has not written yet (a disk
/// error, a meddler) is replaced by the real checkpoint when its version comes, never
/// kept in its place — periodic checkpoints and the final one a stop writes alike.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn garbage_at_a_future_checkpoint_path_is_replaced_by_the_checkpoint() {
    for (every, what) in [("1", "periodic"), ("1000", "final")] {
        let mut c = Cluster::builder("planted")
            .learner(&[
                "--batch-size",
                "2048",
                "--no-early-stop",
                "--checkpoint-every",
                every,
            ])
            .start()
            .await;
        let session = c.client().await;
        let metrics = c.subscribe(&session, "metrics/learner/*").await;
        c.start_actor("w0", &QUICK_ACTOR);
        let (_, m) = wait_json::<LearnerMetrics>(
            &metrics,
            Duration::from_secs(60),
            &mut c.all(),
            "a first update",
            |_, _| true,
        )
        .await
        .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
        let planted: Vec<u64> = (m.policy_version + 2..m.policy_version + 200).collect();
        for &v in &planted {
            let path = runfiles::checkpoint_path(&c.run_dir(), v);
            std::fs::create_dir_all(path.parent().unwrap()).unwrap();
            std::fs::write(&path, b"PLYC not a checkpoint").unwrap();
        }
        wait_json::<LearnerMetrics>(
            &metrics,
            Duration::from_secs(120),
            &mut c.all(),
            "updates into the planted versions",
            |_, m| m.policy_version >= planted[0] + 5,
        )
        .await
        .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
        // A stop writes the final checkpoint at the version reached.
        let learner = c.proc("learner");
        learner.stop_cleanly(Duration::from_secs(30)).await;
        let summary: serde_json::Value = serde_json::from_str(learner.stdout().trim()).unwrap();
        let last = summary["version"].as_u64().expect("summary.version");
        assert!(
            planted.contains(&last),
            "{what}: stopped at {last}, outside {planted:?}"
        );
        let written: Vec<u64> = if what == "periodic" {
            (planted[0]..=last).collect()
        } else {
            vec![last]
        };
        for v in written {
            let path = runfiles::checkpoint_path(&c.run_dir(), v);
            let ckpt = runfiles::load(&path).unwrap_or_else(|e| {
                panic!("{what}: the planted file at version {v} was kept: {e:#}")
            });
            assert_eq!(ckpt.version, v, "{}", path.display());
        }
    }
}
