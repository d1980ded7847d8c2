//! A stop (SIGTERM) that arrives while the certifier is in the middle of a proof: the
//! certifier process, and `polyc up` with its certifier inside, exit cleanly at once
//! instead of waiting for the proof (the car's final one takes ~10 min, the MuJoCo
//! walker's longer). The failpoint `proving` stands for a proof that never ends: a
//! process that waited for it would never exit.

use polyc_tests::*;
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
