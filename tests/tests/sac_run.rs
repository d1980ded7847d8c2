//! `polyc up --algo sac`: SAC trains in the same service (actors, weights, checkpoints,
//! certifier) and solves Pendulum; its checkpoint carries the squashed head and the
//! off-policy state; `polyc eval` reports which episodes fell over.

use polyc_tests::*;
use std::path::PathBuf;
use std::time::Duration;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sac_solves_pendulum_in_the_same_pipeline() {
    let mut c = Cluster::builder("sac")
        .up(&[
            &[
                "--algo",
                "sac",
                "--critic-polish-updates",
                "2",
                // The heuristic final certificate: sound branch-and-bound on a critic
                // that cannot be certified runs to the minimum box width (minutes on a
                // loaded CI machine); the pipeline, not the proof, is under test here.
                "--cert-mode",
                "almost",
                "--max-env-steps",
                "30000",
                "--eval-episodes",
                "20",
                "--heldout-episodes",
                "20",
            ][..],
            &QUICK_CERTIFIER,
        ]
        .concat())
        .start()
        .await;
    let (run, runs) = (c.run.clone(), c.runs.clone());
    let mut up = c.take("up");
    let status = up.wait_exit(Duration::from_secs(200)).await;
    assert!(
        status.is_some_and(|s| s.success()),
        "polyc up --algo sac did not finish with success within 200 s: {status:?}\n{}",
        up.report()
    );
    let run_dir = runs.join(&run);
    let text = std::fs::read_to_string(run_dir.join("summary.json")).unwrap();
    let s: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(s["algo"], "sac", "{text}");
    assert_eq!(
        s["solved"], true,
        "SAC did not solve Pendulum in 30 000 steps: {text}"
    );
    // Off-policy: nothing is too old to train on.
    assert_eq!(s["dropped_stale"], 0, "{text}");
    assert!(
        matches!(s["verdict"].as_str(), Some("validated" | "not_validated")),
        "no certificate of the SAC controller: {text}"
    );
    assert_eq!(s["soundness"], "heuristic", "{text}");

    // The final checkpoint: the deterministic net ends in the scale layer, the head and
    // the twin Q nets with their targets are there.
    let ckpt = PathBuf::from(s["checkpoint"].as_str().expect("checkpoint path"));
    let cp = runfiles::load(&ckpt).unwrap();
    let head = cp
        .squashed
        .as_ref()
        .expect("a SAC checkpoint has a squashed head");
    assert_eq!(head.log_std.output_dim(), 1);
    assert_eq!(proto::SquashedHead::scale(&cp.policy), vec![2.0]);
    let off = cp
        .off_policy
        .as_ref()
        .expect("a SAC checkpoint has its off-policy state");
    assert_eq!(
        (off.algo.as_str(), off.critics.len(), off.targets.len()),
        ("sac", 2, 2)
    );
    assert!(off.gradient_steps > 0);
    assert_run_dir_whole(&run_dir, "a finished SAC run");

    // `polyc eval` of it: the fall-over report, as text and as JSON.
    let out = run_polyc(
        c.dir.path(),
        &[
            "eval",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--episodes",
            "20",
            "--json",
        ],
        Duration::from_secs(30),
    );
    assert!(out.status.success(), "{out:?}");
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        stdout.contains("fell over (the angle left (−π, π]) in "),
        "{stdout}"
    );
    let report: serde_json::Value = serde_json::from_str(stdout.lines().last().unwrap()).unwrap();
    let fell = report["report"]["fell_over"].as_array().expect("fell_over");
    let max_abs = report["report"]["max_abs_angle"]
        .as_array()
        .expect("max_abs_angle");
    assert_eq!((fell.len(), max_abs.len()), (20, 20), "{stdout}");
    for (f, m) in fell.iter().zip(max_abs) {
        // Falling over is leaving (−π, π]: it happens exactly when |θ| passed π.
        assert_eq!(
            f.as_bool().unwrap(),
            m.as_f64().unwrap() > std::f64::consts::PI,
            "{stdout}"
        );
    }
}
