//! `polyc up` to a small step budget writes its summary; `polyc eval` of the summary's
//! checkpoint writes a trajectory CSV consistent with the return it prints.

use polyc_tests::*;
use std::path::PathBuf;
use std::time::Duration;

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn up_then_eval_writes_a_consistent_csv() {
    let mut c = Cluster::builder("eval-csv")
        .up(&[
            &["--critic-polish-updates", "0", "--max-env-steps", "8192"][..],
            &QUICK_CERTIFIER,
        ]
        .concat())
        .start()
        .await;
    let (run, runs) = (c.run.clone(), c.runs.clone());
    let mut up = c.take("up");
    let dir = &c.dir;
    let status = up.wait_exit(Duration::from_secs(60)).await;
    assert!(
        status.is_some_and(|s| s.success()),
        "polyc up did not finish with success within 60 s: {status:?}\n{}",
        up.report()
    );

    let summary_path = runs.join(&run).join("summary.json");
    let text = std::fs::read_to_string(&summary_path)
        .unwrap_or_else(|e| panic!("reading {}: {e}\n{}", summary_path.display(), up.report()));
    let s: serde_json::Value = serde_json::from_str(&text).unwrap();
    for key in [
        "env",
        "algo",
        "seed",
        "solved",
        "eval_mean_return",
        "eval_episodes",
        "env_steps",
        "wall_s",
        "verdict",
        "c1",
        "c2",
        "certified_volume_fraction",
        "checkpoint",
    ] {
        assert!(s.get(key).is_some(), "summary.json has no {key:?}:\n{text}");
    }
    assert_eq!(s["env"], "pendulum", "{text}");
    assert_eq!(s["algo"], "polyc", "{text}");
    assert_eq!(s["seed"], 0, "{text}");
    assert!(s["solved"].is_boolean(), "{text}");
    let steps = s["env_steps"].as_u64().expect("env_steps");
    assert!(
        (8192..8192 + 4096).contains(&steps),
        "stopped at {steps} env steps, budget 8192: {text}"
    );
    assert!(
        s["eval_mean_return"].as_f64().is_some_and(f64::is_finite),
        "{text}"
    );
    assert!(s["wall_s"].as_f64().is_some_and(|w| w > 0.0), "{text}");
    // With 60 s to spare the certificate of the final checkpoint arrives.
    assert!(
        matches!(s["verdict"].as_str(), Some("validated" | "not_validated")),
        "no certificate verdict: {text}"
    );
    let frac = s["certified_volume_fraction"].as_f64().expect("fraction");
    assert!((0.0..=1.0).contains(&frac), "{text}");
    assert!(
        up.stdout()
            .contains(&format!("summary: {}", summary_path.display())),
        "up does not print where the summary is:\n{}",
        up.stdout()
    );

    // Deterministic evaluation of the final checkpoint, with a trajectory CSV.
    let ckpt = PathBuf::from(s["checkpoint"].as_str().expect("checkpoint path"));
    assert!(ckpt.is_file(), "{} does not exist", ckpt.display());
    let csv_path = dir.path().join("traj.csv");
    let eval = |out: &std::path::Path| {
        let o = run_polyc(
            dir.path(),
            &[
                "eval",
                "--checkpoint",
                ckpt.to_str().unwrap(),
                "--episodes",
                "3",
                "--out",
                out.to_str().unwrap(),
            ],
            Duration::from_secs(30),
        );
        let stdout = String::from_utf8_lossy(&o.stdout).into_owned();
        assert!(
            o.status.success(),
            "eval failed: {stdout}\n{}",
            String::from_utf8_lossy(&o.stderr)
        );
        stdout
    };
    let stdout = eval(&csv_path);
    // "mean return -1234.56 ± 12.34 over 3 episodes (…)"
    let printed: f64 = stdout
        .split("mean return ")
        .nth(1)
        .and_then(|r| r.split_whitespace().next())
        .and_then(|x| x.parse().ok())
        .unwrap_or_else(|| panic!("no mean return in eval output: {stdout:?}"));
    assert!(stdout.contains("over 3 episodes"), "{stdout}");

    let csv = std::fs::read_to_string(&csv_path).unwrap();
    let mut lines = csv.lines();
    assert_eq!(
        lines.next(),
        Some("episode,step,theta,theta_dot,torque,reward,next_theta,next_theta_dot")
    );
    let mut sums = [0.0f64; 3];
    let mut steps_per_episode = [0usize; 3];
    let mut last_next: [Option<(f64, f64)>; 3] = [None; 3];
    let mut rows = 0;
    for (i, line) in lines.enumerate() {
        let f: Vec<f64> = line
            .split(',')
            .map(|x| {
                x.parse()
                    .unwrap_or_else(|_| panic!("row {i}: {x:?} is not a number: {line}"))
            })
            .collect();
        assert_eq!(f.len(), 8, "row {i}: {line}");
        assert!(f.iter().all(|x| x.is_finite()), "row {i}: {line}");
        let (ep, step) = (f[0] as usize, f[1] as usize);
        assert!(ep < 3, "row {i}: episode {ep}");
        assert_eq!(
            step, steps_per_episode[ep],
            "row {i}: steps of episode {ep} out of order"
        );
        steps_per_episode[ep] += 1;
        if let Some(prev) = last_next[ep] {
            assert_eq!(
                prev,
                (f[2], f[3]),
                "row {i}: episode {ep} does not continue from its previous next state"
            );
        }
        last_next[ep] = Some((f[6], f[7]));
        assert!(
            (-2.0..=2.0).contains(&f[4]),
            "row {i}: torque {} outside [-2, 2]",
            f[4]
        );
        assert!(
            f[5] <= 0.0,
            "row {i}: Pendulum rewards are costs ≤ 0: {line}"
        );
        sums[ep] += f[5];
        rows += 1;
    }
    assert_eq!(rows, 3 * 200, "3 episodes of 200 steps");
    assert_eq!(steps_per_episode, [200; 3]);
    let mean = sums.iter().sum::<f64>() / 3.0;
    assert!(
        (mean - printed).abs() <= 1e-3 * mean.abs().max(1.0),
        "printed mean return {printed} but the CSV's rewards sum to a mean of {mean}"
    );

    // Deterministic: the same command writes the same file.
    let again = dir.path().join("traj2.csv");
    let stdout2 = eval(&again);
    assert_eq!(stdout, stdout2);
    assert!(
        csv == std::fs::read_to_string(&again).unwrap(),
        "two evaluations of one checkpoint differ"
    );
}
