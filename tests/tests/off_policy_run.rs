//! `polyc up --algo sac` and `--algo lac`: the off-policy learners train in the same
//! service (actors, weights, checkpoints, certifier) and solve Pendulum; their
//! checkpoints carry the squashed head and the off-policy state; `polyc eval` reports
//! which episodes fell over; `polyc certify --candidate lac` certifies LAC's own critic.

use polyc_tests::compose::repo_root;
use polyc_tests::*;
use std::path::PathBuf;
use std::time::Duration;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn sac_solves_pendulum_in_the_same_pipeline() {
    let (c, ckpt) = off_policy_run_solves("sac", 2).await;
    eval_reports_falling_over(&c, &ckpt);
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn lac_solves_pendulum_and_its_own_critic_is_a_candidate() {
    let (c, ckpt) = off_policy_run_solves("lac", 1).await;
    let cp = runfiles::load(&ckpt).unwrap();
    let off = cp.off_policy.as_ref().unwrap();
    assert_eq!(off.target_actor.len(), 2, "LAC keeps its target actor");
    assert_eq!(
        off.critics[0].output_dim(),
        16,
        "L's squared output is 16 wide"
    );
    assert!(off.log_lambda.exp() > 0.0);
    // LAC's L(s, π(s)) as the candidate (heuristic mode: the pipeline is under test;
    // the candidate's sound enclosure has its own test in the certifier).
    let out = run_polyc(
        c.dir.path(),
        &[
            "certify",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--candidate",
            "lac",
            "--cert-mode",
            "almost",
        ],
        Duration::from_secs(60),
    );
    assert!(out.status.success(), "{out:?}");
    let cert: proto::status::Certificate =
        serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("{e}: {out:?}"));
    assert_eq!(cert.candidate, "lac");
    assert_eq!(cert.soundness, "heuristic");
    // An on-policy checkpoint has no LAC critic: a clear error, not a panic.
    let fixture = repo_root().join("certifier/tests/data/pendulum-seed0-v93.bin");
    let out = run_polyc(
        c.dir.path(),
        &[
            "certify",
            "--checkpoint",
            fixture.to_str().unwrap(),
            "--candidate",
            "lac",
        ],
        Duration::from_secs(30),
    );
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("no LAC state"), "{err}");
}

/// `polyc up --algo <algo>` to the end; returns the cluster and the final checkpoint.
async fn off_policy_run_solves(algo: &str, n_critics: usize) -> (Cluster, PathBuf) {
    let mut c = Cluster::builder(algo)
        .up(&[
            &[
                "--algo",
                algo,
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
        "polyc up --algo {algo} did not finish with success within 200 s: {status:?}\n{}",
        up.report()
    );
    let run_dir = runs.join(&run);
    let text = std::fs::read_to_string(run_dir.join("summary.json")).unwrap();
    let s: serde_json::Value = serde_json::from_str(&text).unwrap();
    assert_eq!(s["algo"], algo, "{text}");
    assert_eq!(
        s["solved"], true,
        "{algo} did not solve Pendulum in 30 000 steps: {text}"
    );
    // Off-policy: nothing is too old to train on.
    assert_eq!(s["dropped_stale"], 0, "{text}");
    assert!(
        matches!(s["verdict"].as_str(), Some("validated" | "not_validated")),
        "no certificate of the {algo} controller: {text}"
    );
    assert_eq!(s["soundness"], "heuristic", "{text}");

    // The final checkpoint: the deterministic net ends in the scale layer, the head and
    // the critics (SAC's twin Q nets, LAC's L) with their targets are there.
    let ckpt = PathBuf::from(s["checkpoint"].as_str().expect("checkpoint path"));
    let cp = runfiles::load(&ckpt).unwrap();
    let head = cp
        .squashed
        .as_ref()
        .expect("an off-policy checkpoint has a squashed head");
    assert_eq!(head.log_std.output_dim(), 1);
    assert_eq!(proto::SquashedHead::scale(&cp.policy), vec![2.0]);
    let off = cp
        .off_policy
        .as_ref()
        .expect("an off-policy checkpoint has its off-policy state");
    assert_eq!(
        (off.algo.as_str(), off.critics.len(), off.targets.len()),
        (algo, n_critics, n_critics)
    );
    assert!(off.gradient_steps > 0);
    assert_run_dir_whole(&run_dir, &format!("a finished {algo} run"));
    (c, ckpt)
}

/// `polyc eval` of a checkpoint: the fall-over report, as text and as JSON.
fn eval_reports_falling_over(c: &Cluster, ckpt: &std::path::Path) {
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
