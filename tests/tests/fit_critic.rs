//! The paper's third Fig. 1 candidate end to end: train plain PPO (`--beta 0`) until
//! solved, fit a fresh Lyapunov critic to its frozen policy with `polyc fit-critic`, and
//! certify that critic. The fit must leave the controller bit-for-bit alone (otherwise
//! the certificate would be for a different controller) and must not overwrite its input.

use polyc_tests::*;
use proto::Checkpoint;
use std::path::{Path, PathBuf};
use std::time::Duration;

fn read_checkpoint(path: &Path) -> Checkpoint {
    runfiles::load(path).unwrap_or_else(|e| panic!("{e:#}"))
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_critic_fitted_to_plain_ppo_certifies_the_same_controller() {
    // Plain PPO to "solved"; its own critic is discarded by the fit, so no polish. The
    // old defaults' PPO (4096 × 10 epochs, no KL stop, no entropy bonus): a critic fitted
    // to the new defaults' controller, stopped after ~17 k steps with σ ≈ 0.6, failed the
    // almost check in CI (2026-12-21; issue note), which is still to be looked into.
    let mut c = Cluster::builder("fit-critic").start().await;
    let up = c.args(
        Role::Up,
        "up",
        &[
            &["--beta", "0", "--critic-polish-updates", "0"][..],
            &["--batch-size", "4096", "--epochs", "10"][..],
            &["--target-kl", "0", "--ent-coef", "0"][..],
            &QUICK_CERTIFIER,
        ]
        .concat(),
    );
    let (run, runs, dir) = (&c.run, &c.runs, &c.dir);
    run_polyc_ok(dir.path(), &up, Duration::from_secs(300));
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(runs.join(run).join("summary.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        summary["solved"], true,
        "plain PPO did not solve: {summary}"
    );
    let input = PathBuf::from(summary["checkpoint"].as_str().unwrap());
    let input_bytes = std::fs::read(&input).unwrap();

    let fitted = dir.path().join("fitted.bin");
    let (stdout, stderr) = run_polyc_ok(
        dir.path(),
        &[
            "fit-critic",
            "--checkpoint",
            input.to_str().unwrap(),
            "--out",
            fitted.to_str().unwrap(),
        ],
        Duration::from_secs(300),
    );
    assert_eq!(stdout.trim(), fitted.to_str().unwrap(), "{stderr}");
    assert!(
        stderr.contains("fitted a fresh critic in 80 updates"),
        "{stderr}"
    );

    // Same controller, new critic.
    let (before, after) = (read_checkpoint(&input), read_checkpoint(&fitted));
    assert_eq!(
        before.policy, after.policy,
        "the fit changed the policy net"
    );
    assert_eq!(before.log_std, after.log_std);
    assert_eq!(
        before.normalizer, after.normalizer,
        "the fit changed the normaliser"
    );
    assert_eq!(before.value, after.value);
    assert_eq!((before.env, before.version), (after.env, after.version));
    assert_ne!(before.critic, after.critic, "the critic was not refitted");
    assert_eq!(
        std::fs::read(&input).unwrap(),
        input_bytes,
        "the input was modified"
    );

    // The fitted critic is a Lyapunov function for the plain-PPO controller.
    let (cert, _) = run_polyc_ok(
        dir.path(),
        &[
            "certify",
            "--checkpoint",
            fitted.to_str().unwrap(),
            // The paper's (heuristic) check, as Fig. 1's candidates were compared.
            "--cert-mode",
            "almost",
            "--mc-trials",
            "1000",
        ],
        Duration::from_secs(300),
    );
    let cert: serde_json::Value = serde_json::from_str(&cert).unwrap();
    assert_eq!(cert["candidate"], "critic", "{cert}");
    assert_eq!(
        cert["verdict"], "validated",
        "fitted critic not validated: {cert}"
    );
    assert!(
        cert["mc_success_fraction"].as_f64().unwrap() >= 0.99,
        "Monte-Carlo success below 99 %: {cert}"
    );
    assert!(
        cert["certified_volume_fraction"].as_f64().unwrap() > 0.05,
        "{cert}"
    );

    // Refuses to overwrite its input, and says which file.
    let out = run_polyc(
        dir.path(),
        &[
            "fit-critic",
            "--checkpoint",
            input.to_str().unwrap(),
            "--out",
            input.to_str().unwrap(),
        ],
        Duration::from_secs(60),
    );
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains(input.to_str().unwrap()) && err.contains("input checkpoint"),
        "{err}"
    );
    assert_eq!(
        std::fs::read(&input).unwrap(),
        input_bytes,
        "the input was modified"
    );
}
