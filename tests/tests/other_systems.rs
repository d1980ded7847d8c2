//! The car and the quadrotor run end to end like Pendulum: `polyc up --env car` trains,
//! certifies on the car's straight-road slice (the certificate says so), and reports
//! tracking figures; `polyc eval` evaluates the car on an unseen road, with the tracking
//! columns and the picture; the quadrotor, with no interval extension, gets the
//! heuristic sampling certificate by default, labelled so.

use polyc_tests::*;
use std::path::PathBuf;
use std::time::Duration;

/// Runs `polyc up` with `args` to a small budget and returns (summary, certificates.jsonl
/// lines, the cluster).
async fn up_to_summary(
    name: &str,
    args: &[&str],
) -> (serde_json::Value, Vec<serde_json::Value>, Cluster) {
    let mut c = Cluster::builder(name)
        .up(&[
            args,
            &[
                "--critic-polish-updates",
                "0",
                "--max-env-steps",
                "8192",
                "--mc-trials",
                "100",
            ][..],
        ]
        .concat())
        .start()
        .await;
    let mut up = c.take("up");
    let status = up.wait_exit(Duration::from_secs(120)).await;
    assert!(
        status.is_some_and(|s| s.success()),
        "polyc up did not finish with success within 120 s: {status:?}\n{}",
        up.report()
    );
    let dir = c.runs.join(&c.run);
    let text = std::fs::read_to_string(dir.join("summary.json")).unwrap();
    let summary: serde_json::Value = serde_json::from_str(&text).unwrap();
    let certs = std::fs::read_to_string(dir.join("certificates.jsonl"))
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap())
        .collect();
    (summary, certs, c)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_car_runs_end_to_end_is_certified_on_its_slice_and_evaluates_on_unseen_roads() {
    let (s, certs, c) = up_to_summary("car", &["--env", "car", "--cert-mode", "almost"]).await;
    assert_eq!(s["env"], "car", "{s}");
    let t = &s["heldout_tracking"];
    assert_eq!(
        t["names"],
        serde_json::json!(["lateral_error_m", "heading_error_rad", "speed_error_m_s"]),
        "{s}"
    );
    assert!(
        t["pass_fraction"]
            .as_f64()
            .is_some_and(|f| (0.0..=1.0).contains(&f)),
        "{s}"
    );
    assert!(t["test"].as_str().unwrap().contains("0.5"), "{s}");
    // Every certificate is of the slice, and says so first.
    assert!(!certs.is_empty());
    for cert in &certs {
        assert_eq!(cert["env"], "car-slice-v8", "{cert}");
        assert_eq!(cert["soundness"], "heuristic", "{cert}");
        assert!(
            cert["claim"].as_str().unwrap().starts_with(
                "Scope: the car on a straight path at a constant target speed of 8 m/s"
            ),
            "{cert}"
        );
        assert_eq!(cert["grid"], serde_json::json!([43, 43, 43]), "{cert}");
    }

    // The final policy on a road it never saw: tracking figures, CSV columns, picture.
    let ckpt = PathBuf::from(s["checkpoint"].as_str().unwrap());
    let (csv, png) = (c.dir.path().join("s.csv"), c.dir.path().join("s.png"));
    let out = std::process::Command::new(polyc_bin())
        .args(["eval", "--checkpoint"])
        .arg(&ckpt)
        .args(["--env", "car-s-curve", "--episodes", "10", "--out"])
        .arg(&csv)
        .arg("--picture")
        .arg(&png)
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout}\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    assert!(
        stdout.contains("env car-s-curve, trained on car"),
        "{stdout}"
    );
    assert!(
        stdout.contains("tracking: ") && stdout.contains("lateral_error_m: RMS"),
        "{stdout}"
    );
    let text = std::fs::read_to_string(&csv).unwrap();
    let header = text.lines().next().unwrap();
    assert!(
        header.ends_with(",lateral_error_m,heading_error_rad,speed_error_m_s"),
        "{header}"
    );
    // The lateral error column is the state's d_e after the step.
    let cols: Vec<&str> = header.split(',').collect();
    let (d, e) = (
        cols.iter().position(|&c| c == "next_d_e").unwrap(),
        cols.iter().position(|&c| c == "lateral_error_m").unwrap(),
    );
    for row in text.lines().skip(1).take(50) {
        let f: Vec<&str> = row.split(',').collect();
        assert_eq!(f[d], f[e], "{row}");
    }
    let bytes = std::fs::read(&png).unwrap();
    assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n");
    // Below the map, the tested error against time with its tolerance band.
    let svg = c.dir.path().join("s.svg");
    let out = std::process::Command::new(polyc_bin())
        .args(["eval", "--checkpoint"])
        .arg(&ckpt)
        .args(["--env", "car-lane-change", "--episodes", "4", "--picture"])
        .arg(&svg)
        .output()
        .unwrap();
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let text = std::fs::read_to_string(&svg).unwrap();
    for label in [
        "x (m)",
        "time (s)",
        "lateral_error_m",
        "below: ±0.5 tolerance",
    ] {
        assert!(text.contains(label), "{label} missing from the picture");
    }

    // Not on a system whose networks it does not fit.
    let out = std::process::Command::new(polyc_bin())
        .args(["eval", "--checkpoint"])
        .arg(&ckpt)
        .args(["--env", "pendulum"])
        .output()
        .unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(!out.status.success());
    assert!(
        stderr.contains("car") && stderr.contains("pendulum"),
        "{stderr}"
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_quadrotor_runs_end_to_end_with_a_labelled_heuristic_certificate_by_default() {
    let (s, certs, _c) = up_to_summary("quadrotor", &["--env", "quadrotor"]).await;
    assert_eq!(s["env"], "quadrotor", "{s}");
    assert_eq!(s["soundness"], "heuristic", "{s}");
    assert_eq!(
        s["heldout_tracking"]["names"],
        serde_json::json!(["position_error_m", "velocity_error_m_s"]),
        "{s}"
    );
    assert!(!certs.is_empty());
    for cert in &certs {
        assert_eq!(cert["env"], "quadrotor", "{cert}");
        assert_eq!(cert["mode"], "almost", "{cert}");
        assert_eq!(cert["method"], "sampling", "{cert}");
        assert_eq!(cert["soundness"], "heuristic", "{cert}");
        assert!(cert["claim"]
            .as_str()
            .unwrap()
            .starts_with("Heuristic, not a proof"));
        // ... and says why no proof exists, slices included (issue 14).
        let claim = cert["claim"].as_str().unwrap();
        assert!(
            claim.contains("No sound certificate exists for quadrotor")
                && claim.contains("no 2-D subspace is invariant"),
            "{claim}"
        );
        // A heuristic certificate that validates still certified something.
        if cert["verdict"] == "validated" {
            assert!(cert["cells_certified"].as_u64().unwrap() > 0, "{cert}");
        }
    }
}
