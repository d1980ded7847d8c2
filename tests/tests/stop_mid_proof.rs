//! A stop (SIGTERM) that arrives while the certifier is in the middle of a proof: the
//! certifier process, and `polyc up` with its certifier inside, exit cleanly at once
//! instead of waiting for the proof (the car's final one takes ~10 min, the MuJoCo
//! walker's longer). The failpoint `proving` stands for a proof that never ends: a
//! process that waited for it would never exit.

use polyc_tests::*;
use proto::status::{Certificate, RunPhase, RunStatus};
use std::time::Duration;

/// How long a stop may take: the learner's checkpoint and the sessions' close, not a proof.
const STOP: Duration = Duration::from_secs(30);

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_certifier_stopped_in_the_middle_of_a_proof_exits_at_once() {
    let mut c = Cluster::builder("stop-proof")
        .router()
        .learner(&KILL_TEST_LEARNER)
        .start()
        .await;
    let session = c.client().await;
    let certs = c.subscribe(&session, "certificates/*").await;
    // Sound mode, as deployed: the quick heuristic pass of the first checkpoint is the
    // first arrival at `proving` and is published; the sound proof is the second, and
    // never ends.
    c.start_env(
        Role::Certifier,
        "certifier",
        &QUICK_CERTIFIER,
        &[("POLYC_FAILPOINT", "proving@2")],
    )
    .await;
    c.start_actor("a0", &[&QUICK_ACTOR[..], &["--seed", "1"]].concat());
    c.proc("certifier")
        .wait_stderr("failpoint proving reached", Duration::from_secs(120))
        .await
        .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    let (_, heuristic) = wait_json::<proto::status::Certificate>(
        &certs,
        Duration::from_secs(30),
        &mut c.all(),
        "the heuristic certificate published before the proof",
        |_, _| true,
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    assert_eq!(heuristic.soundness, "heuristic");

    c.proc("certifier").stop_cleanly(STOP).await;
    let err = c.proc("certifier").stderr();
    assert!(
        err.contains("stopped while certifying; the computation is abandoned"),
        "{err}"
    );
    // Nothing of the abandoned proof was recorded, and the rest of the run is whole.
    let log = std::fs::read_to_string(c.run_dir().join("certificates.jsonl")).unwrap();
    assert!(
        log.lines().all(|l| !l.contains(r#""soundness":"sound""#)),
        "{log}"
    );
    c.stop_and_check_whole("learner", "a certifier stopped mid-proof")
        .await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn polyc_up_stopped_in_the_middle_of_a_proof_exits_with_its_checkpoint() {
    let mut c = Cluster::builder("up-stop-proof").start().await;
    c.start_env(
        Role::Up,
        "up",
        &[&KILL_TEST_LEARNER[..], &QUICK_CERTIFIER].concat(),
        &[("POLYC_FAILPOINT", "proving")],
    )
    .await;
    c.proc("up")
        .wait_stderr("failpoint proving reached", Duration::from_secs(120))
        .await
        .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    c.proc("up").stop_cleanly(STOP).await;
    let out = c.proc("up").stdout();
    assert!(out.contains("stopped in phase training"), "{out}");
    // The learner wrote where it was, and the run directory is whole.
    assert!(runfiles::load_latest(&c.run_dir()).unwrap().is_some());
    assert_run_dir_whole(&c.run_dir(), "polyc up stopped mid-proof");
}

/// The run's final checkpoint arriving while an intermediate checkpoint's sound proof
/// runs: that proof is cancelled, nothing of it is published, and the final checkpoint
/// is certified at once. The failpoint `proof-stalls` stands for a proof longer than
/// the rest of the run: it holds the first checkpoint's sound pass (the second arrival;
/// the quick heuristic pass is the first) until the certifier cancels the proof. A
/// certifier that waited for it would leave the run in `certifying` for an hour.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_final_checkpoint_cancels_an_intermediate_proof() {
    final_checkpoint_cancels("cancel-proof", 2, "sound").await;
}

/// The same for a heuristic pass (MuJoCo's sampling certificates take about a minute):
/// the first checkpoint's quick heuristic pass is held, the final checkpoint cancels
/// it, and the stalled version gets no certificate at all, its sound pass skipped.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_final_checkpoint_cancels_an_intermediate_heuristic_pass() {
    final_checkpoint_cancels("cancel-heuristic", 1, "heuristic").await;
}

/// Holds the `arrival`-th certification pass (a `stalled` one) until the run's final
/// checkpoint cancels it, and checks the run ends certified and nothing of the
/// cancelled pass, or of the passes after it, was published.
async fn final_checkpoint_cancels(name: &str, arrival: u32, stalled: &str) {
    let mut c = Cluster::builder(name)
        .router()
        .learner(&[
            "--batch-size",
            "2048",
            "--checkpoint-every",
            "1",
            "--no-early-stop",
            "--max-env-steps",
            "16384",
            "--critic-polish-updates",
            "2",
            "--certify-timeout-s",
            "600",
        ])
        .start()
        .await;
    let session = c.client().await;
    let status = c.subscribe(&session, "status").await;
    let failpoint = format!("proof-stalls@{arrival}");
    c.start_env(
        Role::Certifier,
        "certifier",
        &QUICK_CERTIFIER,
        &[("POLYC_FAILPOINT", failpoint.as_str())],
    )
    .await;
    c.start_actor("a0", &[&QUICK_ACTOR[..], &["--seed", "1"]].concat());
    c.proc("certifier")
        .wait_stderr("failpoint proof-stalls reached", Duration::from_secs(120))
        .await
        .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    let (_, done) = wait_json::<RunStatus>(
        &status,
        Duration::from_secs(240),
        &mut c.all(),
        "the run to finish with its final certificate",
        |_, s| s.phase == RunPhase::Done,
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    let summary = done.summary.expect("the done status carries the summary");
    assert_eq!(summary.soundness.as_deref(), Some("sound"), "{summary:?}");
    let err = c.proc("certifier").stderr();
    let cancelled = err
        .lines()
        .find(|l| l.contains("this intermediate checkpoint's proof is cancelled"))
        .unwrap_or_else(|| panic!("the certifier cancelled nothing:\n{err}"));
    assert!(err.contains("failpoint proof-stalls released"), "{err}");
    assert!(
        cancelled.contains(&format!(
            "mode=\"{}\"",
            if stalled == "sound" {
                "sound"
            } else {
                "almost"
            }
        )),
        "{cancelled}"
    );
    // The stalled pass's version: nothing of the cancelled pass or the passes after it
    // is in certificates.jsonl; the final version has its sound certificate.
    let version: u64 = cancelled
        .split_whitespace()
        .find_map(|w| w.strip_prefix("version="))
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("no version in {cancelled}"));
    let log = std::fs::read_to_string(c.run_dir().join("certificates.jsonl")).unwrap();
    let certs: Vec<Certificate> = log
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    let of_stalled: Vec<&str> = certs
        .iter()
        .filter(|c| c.checkpoint_version == version)
        .map(|c| c.soundness.as_str())
        .collect();
    let expected: &[&str] = if stalled == "sound" {
        &["heuristic"]
    } else {
        &[]
    };
    assert_eq!(
        of_stalled, expected,
        "version {version}'s certificates, its {stalled} pass cancelled: {log}"
    );
    assert!(
        certs
            .iter()
            .any(|c| c.checkpoint_version == summary.policy_version && c.soundness == "sound"),
        "no sound certificate of the final version {}: {log}",
        summary.policy_version
    );
    c.proc("learner").wait_exit(Duration::from_secs(30)).await;
    assert_run_dir_whole(&c.run_dir(), "an intermediate proof cancelled");
}
