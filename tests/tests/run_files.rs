//! Faults of the run directory, with real `polyc` processes: what is on disk is never
//! lost or misdescribed.
//!
//! - A learner asked to continue (or start) a run whose checkpoints are all unreadable
//!   refuses, names them, and leaves them as they are (it used to log "no checkpoint
//!   yet", start at version 0 and overwrite them).
//! - A failing write of `metrics.jsonl` or `eval.jsonl` is logged and counted in the
//!   published metrics (`write_errors`), and training goes on (it used to be ignored
//!   without a word).
//! - `eval.jsonl` holds the learner's evaluation after every update, in order, and ends
//!   with the evaluation `summary.json` reports: the learning curve a figure is drawn
//!   from (it used to exist only on Zenoh, for whoever was subscribed).
//! - A certifier with no learner up certifies the run directory's newest readable
//!   checkpoint (a truncated newer file is skipped, named),
//!   names the bytes it certified (`checkpoint_sha256` = the file's SHA-256), and
//!   certifies a version again when its content changes (it used to skip a version it
//!   had certified, and to wait for a learner to publish).

use polyc_tests::*;
use proto::status::{Certificate, EvalMetrics, LearnerMetrics, RunSummary};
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
    // Every append to the two logs fails with ENOSPC, as on a full disk.
    for log in ["metrics.jsonl", "eval.jsonl"] {
        std::os::unix::fs::symlink("/dev/full", c.run_dir().join(log)).unwrap();
    }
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
        "three updates, each with its failed writes counted",
        |_, m| m.policy_version >= 3,
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    // Update v's metrics count its own metrics.jsonl write and the eval.jsonl writes of
    // the updates before it: an update is evaluated after its metrics are published.
    assert_eq!(
        m.write_errors,
        2 * m.policy_version - 1,
        "one failed write per log and update: {m:?}"
    );
    let log = c.proc("learner").stderr();
    for file in ["metrics.jsonl", "eval.jsonl"] {
        assert!(
            log.contains(&format!("could not append to {file}")),
            "the failed writes of {file} were not logged:\n{log}"
        );
    }
    // Checkpoints still go to disk: only the logs are broken.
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

/// Runs `polyc up` with `budget` and `eval` flags (and the quick certifier) to its end
/// and returns the cluster, the summary, and eval.jsonl as text and as lines; the run
/// directory holds no half-written file.
async fn finished_run_and_its_curve(
    name: &str,
    budget: &[&str],
    eval: &[&str],
) -> (Cluster, RunSummary, String, Vec<EvalMetrics>) {
    let mut c = Cluster::builder(name)
        .up(&[budget, eval, &QUICK_CERTIFIER].concat())
        .start()
        .await;
    let mut up = c.take("up");
    let exit = up.wait_exit(Duration::from_secs(240)).await;
    assert!(exit.is_some_and(|s| s.success()), "{}", up.report());
    let run_dir = c.run_dir();
    assert_run_dir_whole(&run_dir, "a finished run");
    let summary: RunSummary = serde_json::from_str(
        &std::fs::read_to_string(run_dir.join("summary.json")).expect("summary.json"),
    )
    .expect("summary.json is a RunSummary");
    let path = run_dir.join("eval.jsonl");
    let text = std::fs::read_to_string(&path)
        .unwrap_or_else(|e| panic!("{}: {e}; {:?}", path.display(), list_dir(&run_dir)));
    let evals = text
        .lines()
        .enumerate()
        .map(|(i, l)| {
            serde_json::from_str(l).unwrap_or_else(|e| {
                panic!("eval.jsonl line {} is not an EvalMetrics: {e}\n{l}", i + 1)
            })
        })
        .collect();
    (c, summary, text, evals)
}

/// A whole run, as `polyc up` makes it, training and polishing: `eval.jsonl` has one
/// line per update (the polishing ones repeat the frozen policy's evaluation under new
/// versions), each an `EvalMetrics`, with versions and env steps rising line by line,
/// at the env steps metrics.jsonl gives that version; its last line is the final
/// policy, which `summary.json` evaluates again on the same episodes.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eval_jsonl_is_the_learning_curve_and_ends_at_the_summary() {
    let (c, summary, text, evals) = finished_run_and_its_curve(
        "eval-log",
        &["--critic-polish-updates", "2", "--max-env-steps", "16384"],
        &["--eval-episodes", "10"],
    )
    .await;
    let run_dir = c.run_dir();
    assert_eq!(
        evals.len() as u64,
        summary.updates,
        "one line per update:\n{text}"
    );
    assert!(
        summary.updates > 2,
        "no training update before the 2 polishing ones: {summary:#?}"
    );
    for (i, w) in evals.windows(2).enumerate() {
        assert!(
            w[1].policy_version > w[0].policy_version && w[1].env_steps > w[0].env_steps,
            "eval.jsonl lines {} and {} do not rise:\n{text}",
            i + 1,
            i + 2
        );
    }
    assert!(
        evals.iter().all(|e| e.run == c.run && e.episodes == 10),
        "{text}"
    );
    // Each training update's evaluation is timed; the 2 polishing lines repeat the
    // frozen one and cost nothing.
    let (training, polishing) = evals.split_at(evals.len() - 2);
    assert!(
        training.iter().all(|e| e.eval_s > 0.0) && polishing.iter().all(|e| e.eval_s == 0.0),
        "{text}"
    );
    // The same version's env steps in both logs: the curve is drawn against the x the
    // training metrics give.
    let metrics: Vec<LearnerMetrics> = std::fs::read_to_string(run_dir.join("metrics.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    for e in &evals {
        let m = metrics
            .iter()
            .find(|m| m.policy_version == e.policy_version)
            .unwrap_or_else(|| panic!("metrics.jsonl has no version {}", e.policy_version));
        assert_eq!(m.env_steps, e.env_steps, "version {}", e.policy_version);
    }
    // The last line is the final policy: the summary's version and env steps, and its
    // stop-set evaluation (the same seeds, the same frozen policy mean: the same
    // returns, up to the order they are summed in).
    let last = evals.last().unwrap();
    assert_eq!(
        (last.policy_version, last.env_steps, last.episodes as usize),
        (
            summary.policy_version,
            summary.env_steps,
            summary.eval_episodes
        ),
        "the last line of eval.jsonl is not the summary's final policy:\n{text}\n{summary:#?}"
    );
    let close = |a: f64, b: f64| (a - b).abs() <= 1e-9 * a.abs().max(1.0);
    assert!(
        close(last.mean_return, summary.eval_mean_return)
            && close(last.std_return, summary.eval_std_return),
        "eval.jsonl ends at {} ± {}, summary.json says {} ± {}",
        last.mean_return,
        last.std_return,
        summary.eval_mean_return,
        summary.eval_std_return
    );
}

/// `--eval-every 3`: the stop set is evaluated after every third training update and
/// after the final one (the curve and the summary end on the final policy), and
/// `eval.jsonl` has exactly those lines.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn eval_every_thins_the_curve_and_keeps_the_final_policy() {
    let (_c, summary, text, evals) = finished_run_and_its_curve(
        "eval-every",
        &["--critic-polish-updates", "0", "--max-env-steps", "28672"],
        &["--eval-every", "3", "--eval-episodes", "4"],
    )
    .await;
    let versions: Vec<u64> = evals.iter().map(|e| e.policy_version).collect();
    let updates = summary.updates;
    assert!(updates >= 4, "{summary:#?}");
    let mut expected: Vec<u64> = (1..=updates).filter(|v| v.is_multiple_of(3)).collect();
    if !updates.is_multiple_of(3) {
        expected.push(updates);
    }
    assert_eq!(versions, expected, "{text}");
    assert_eq!(summary.policy_version, updates, "{summary:#?}");
}
