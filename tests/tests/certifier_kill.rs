//! `kill -9` of the certifier at the moment it has computed a certificate and not yet
//! recorded or published it (failpoint `certify`), under a training learner. Training
//! goes on without it; a restarted certifier certifies the learner's newest checkpoint,
//! and every certificate names the SHA-256 of the checkpoint file it is of; at the end
//! the run directory (certificates.jsonl included) is whole.

use polyc_tests::*;
use proto::status::{Certificate, LearnerMetrics};
use std::time::Duration;

const LEARNER: [&str; 7] = KILL_TEST_LEARNER;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_killed_certifier_restarts_on_the_newest_checkpoint() {
    let mut c = Cluster::builder("cert-kill")
        .router()
        .learner(&LEARNER)
        .start()
        .await;
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    let certs = c.subscribe(&session, "certificates/*").await;
    // Almost mode: what is tested is which checkpoint a certificate is of, not a proof.
    let certifier: Vec<&str> = QUICK_CERTIFIER
        .iter()
        .copied()
        .chain(["--cert-mode", "almost"])
        .collect();
    c.start_env(
        Role::Certifier,
        "certifier",
        &certifier,
        &[("POLYC_FAILPOINT", "certify@2")],
    )
    .await;
    c.start_actor("a0", &[&QUICK_ACTOR[..], &["--seed", "1"]].concat());
    c.proc("certifier")
        .wait_stderr("failpoint certify reached", Duration::from_secs(120))
        .await
        .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    c.kill("certifier");

    // Training goes on without a certifier.
    let (_, at_kill) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
        "an update after the certifier's kill",
        |_, _| true,
    )
    .await
    .unwrap();
    let (_, later) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
        "two more updates without a certifier",
        |_, m| m.policy_version >= at_kill.policy_version + 2,
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    while certs.try_recv().ok().flatten().is_some() {}

    // The restarted certifier starts from the newest checkpoint, and its certificates
    // are of the files on disk, byte for byte.
    c.start_certifier(&certifier).await;
    let run_dir = c.run_dir();
    let (_, cert) = wait_json::<Certificate>(
        &certs,
        Duration::from_secs(120),
        &mut c.all(),
        "a certificate from the restarted certifier",
        |_, _| true,
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}\n{}", c.reports()));
    assert!(
        cert.checkpoint_version >= later.policy_version,
        "the restarted certifier certified version {}, older than {} published before it started",
        cert.checkpoint_version,
        later.policy_version
    );
    let file = runfiles::checkpoint_path(&run_dir, cert.checkpoint_version);
    let on_disk = runfiles::sha256_hex(&std::fs::read(&file).unwrap());
    assert_eq!(
        cert.checkpoint_sha256.as_deref(),
        Some(on_disk.as_str()),
        "the certificate of version {} is not of {}",
        cert.checkpoint_version,
        file.display()
    );
    let log = std::fs::read_to_string(run_dir.join("certificates.jsonl")).unwrap();
    assert!(
        log.lines().any(|l| serde_json::from_str::<Certificate>(l)
            .is_ok_and(|k| k.checkpoint_version == cert.checkpoint_version)),
        "certificates.jsonl does not hold the certificate of {}",
        cert.checkpoint_version
    );
    c.proc("learner")
        .stop_cleanly(Duration::from_secs(60))
        .await;
    c.stop_and_check_whole("certifier", "a certifier kill")
        .await;
}
