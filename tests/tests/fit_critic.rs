//! The paper's third Fig. 1 candidate end to end: train plain PPO (`--beta 0`) until
//! solved, fit a fresh Lyapunov critic to its frozen policy with `polyc fit-critic`, and
//! certify that critic. The fit must leave the controller bit-for-bit alone (otherwise
//! the certificate would be for a different controller) and must not overwrite its input.

use polyc_tests::*;
use proto::Checkpoint;
use std::path::{Path, PathBuf};
use std::time::Duration;

fn polyc_ok(dir: &Path, args: &[&str], timeout: Duration) -> (String, String) {
    let out = run_polyc(dir, args, timeout);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(
        out.status.success(),
        "polyc {args:?} failed ({:?}):\n{stdout}\n{stderr}",
        out.status
    );
    (stdout, stderr)
}

fn read_checkpoint(path: &Path) -> Checkpoint {
    let bytes = std::fs::read(path).unwrap_or_else(|e| panic!("reading {}: {e}", path.display()));
    proto::decode(&bytes).unwrap_or_else(|e| panic!("decoding {}: {e}", path.display()))
}

#[test]
fn a_critic_fitted_to_plain_ppo_certifies_the_same_controller() {
    let dir = TestDir::new("fit-critic");
    let run = unique_run("fitcritic");
    let runs = dir.path().join("runs");
    let ep = endpoint(free_port());
    // Plain PPO to "solved"; its own critic is discarded by the fit, so no polish.
    polyc_ok(
        dir.path(),
        &[
            "up",
            "--beta",
            "0",
            "--run",
            &run,
            "--runs-dir",
            runs.to_str().unwrap(),
            "--listen",
            &ep,
            "--no-progress",
            "--critic-polish-updates",
            "0",
            "--grid",
            "51x51",
            "--mc-trials",
            "100",
        ],
        Duration::from_secs(300),
    );
    let summary: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(runs.join(&run).join("summary.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        summary["solved"], true,
        "plain PPO did not solve: {summary}"
    );
    let input = PathBuf::from(summary["checkpoint"].as_str().unwrap());
    let input_bytes = std::fs::read(&input).unwrap();

    let fitted = dir.path().join("fitted.bin");
    let (stdout, stderr) = polyc_ok(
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
    let (cert, _) = polyc_ok(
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
