//! `examples/dashboard.py` (the eclipse-zenoh Python package) against a real distributed
//! run: a learner, one actor and a certifier as separate processes. The dashboard must
//! show learner rows, time out with a message while no certificate exists, and then print
//! the certificate row with the verdict and volumes the certifier published.
//!
//! Python: `$POLYC_PYTHON`, else `python3`. Without `import zenoh` the test skips with a
//! message, except under `CI=true`, where it fails (`.ci/run` installs the package).

use polyc_tests::*;
use proto::status::{Certificate, LearnerMetrics};
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

fn dashboard_script() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../examples/dashboard.py")
}

/// The Python to run the dashboard with, or `None` (after saying why) to skip.
fn python_with_zenoh() -> Option<String> {
    let python = std::env::var("POLYC_PYTHON").unwrap_or_else(|_| "python3".into());
    let probe = Command::new(&python).args(["-c", "import zenoh"]).output();
    let why = match probe {
        Ok(o) if o.status.success() => return Some(python),
        Ok(o) => format!(
            "`{python} -c 'import zenoh'` failed: {}",
            // The traceback's last line: "ModuleNotFoundError: No module named 'zenoh'".
            String::from_utf8_lossy(&o.stderr)
                .trim()
                .lines()
                .last()
                .unwrap_or("")
        ),
        Err(e) => format!("cannot run {python:?}: {e}"),
    };
    let help = "install it with `python3 -m venv /tmp/polyc-venv && \
                /tmp/polyc-venv/bin/pip install eclipse-zenoh==1.10.2` and set \
                POLYC_PYTHON=/tmp/polyc-venv/bin/python";
    if std::env::var("CI").is_ok_and(|v| v == "true") {
        panic!("CI=true and the Python dashboard cannot run: {why}; {help}");
    }
    eprintln!("SKIPPED dashboard_py: {why}; {help}");
    None
}

/// Runs the dashboard to completion on a blocking thread.
async fn dashboard(python: &str, args: &[&str], timeout: Duration) -> Output {
    let mut cmd = Command::new(python);
    cmd.arg(dashboard_script())
        .args(args)
        .env("PYTHONUNBUFFERED", "1");
    tokio::task::spawn_blocking(move || run_command(cmd, timeout))
        .await
        .expect("dashboard runner thread")
}

/// The rows of the dashboard's table whose event column is `event`, split into columns.
fn rows<'a>(stdout: &'a str, run: &str, event: &str) -> Vec<Vec<&'a str>> {
    stdout
        .lines()
        .map(|l| l.split_whitespace().collect::<Vec<_>>())
        .filter(|c| c.len() > 3 && c[1] == run && c[2] == event)
        .collect()
}

fn percent(s: &str) -> f64 {
    s.strip_suffix('%')
        .and_then(|p| p.parse::<f64>().ok())
        .unwrap_or_else(|| panic!("{s:?} is not a percentage"))
        / 100.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_dashboard_shows_training_and_the_published_certificate() {
    let Some(python) = python_with_zenoh() else {
        return;
    };
    let dir = TestDir::new("dashboard-py");
    let run = unique_run("dashpy");
    let port = free_port();
    let ep = endpoint(port);
    let runs = dir.path().join("runs");
    let runs = runs.to_str().unwrap();

    let mut learner = start_learner(
        dir.path(),
        &run,
        port,
        std::path::Path::new(runs),
        &["--batch-size", "2048", "--checkpoint-every", "2"],
    )
    .await;
    let mut actor = start_actor(dir.path(), &run, "w0", &ep, &QUICK_ACTOR);
    let session = client_session(port).await.unwrap();
    let metrics = subscribe(&session, &format!("polyc/{run}/metrics/learner/*"))
        .await
        .unwrap();
    let certs = subscribe(&session, &format!("polyc/{run}/certificates/*"))
        .await
        .unwrap();
    wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut [&mut learner, &mut actor],
        "the first learner update",
        |_, _| true,
    )
    .await
    .unwrap();
    // Nobody reads it from here on; a full FIFO would hold up the session.
    drop(metrics);

    // No certifier yet: learner rows, then a timeout that says what it waited for.
    let out = dashboard(
        &python,
        &[
            "--connect",
            &ep,
            "--run",
            &run,
            "--until-certificate",
            "--timeout",
            "6",
        ],
        Duration::from_secs(60),
    )
    .await;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stdout}\n{stderr}");
    assert!(
        stderr.contains("timed out after 6 s waiting for a certificate"),
        "{stderr}"
    );
    let learner_rows = rows(&stdout, &run, "learner");
    assert!(
        !learner_rows.is_empty(),
        "no learner rows:\n{stdout}\n{stderr}"
    );
    for r in &learner_rows {
        let version: u64 = r[3].parse().unwrap_or_else(|_| panic!("version in {r:?}"));
        let steps: u64 = r[4]
            .parse()
            .unwrap_or_else(|_| panic!("env steps in {r:?}"));
        assert!(version >= 1 && steps >= 2048, "{r:?}\n{stdout}");
    }
    assert!(rows(&stdout, &run, "certificate").is_empty(), "{stdout}");

    // With a certifier: the dashboard prints its certificate and exits 0.
    let mut certifier = Proc::spawn(
        "certifier",
        dir.path(),
        &[
            "certifier",
            "--run",
            &run,
            "--connect",
            &ep,
            "--runs-dir",
            runs,
            "--grid",
            "101x101",
            "--mc-trials",
            "200",
        ],
    );
    let out = dashboard(
        &python,
        &[
            "--connect",
            &ep,
            "--run",
            &run,
            "--until-certificate",
            "--timeout",
            "120",
        ],
        Duration::from_secs(180),
    )
    .await;
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "dashboard failed ({}):\n{stdout}\n{stderr}\n{}",
        out.status,
        reports(&[&learner, &actor, &certifier])
    );
    let cert_rows = rows(&stdout, &run, "certificate");
    assert_eq!(cert_rows.len(), 1, "{stdout}");
    let row = &cert_rows[0];
    assert_eq!(
        row.len(),
        7,
        "time run event version verdict certified ROA: {row:?}"
    );
    let version: u64 = row[3].parse().unwrap();

    // The certificate the certifier published for that version, as this test saw it.
    let (_, published) = wait_json::<Certificate>(
        &certs,
        Duration::from_secs(30),
        &mut [&mut learner, &mut actor, &mut certifier],
        "the certificate the dashboard showed",
        |_, c| c.checkpoint_version == version,
    )
    .await
    .unwrap();
    assert_eq!(row[4], published.verdict, "{row:?} vs {published:?}");
    // Printed as percentages with two decimals.
    for (shown, actual) in [
        (row[5], published.certified_volume_fraction),
        (row[6], published.empirical_roa_fraction),
    ] {
        assert!(
            (percent(shown) - actual).abs() <= 0.00005 + 1e-12,
            "dashboard shows {shown}, the certifier published {actual}: {row:?}"
        );
    }
}

#[test]
fn python_dashboard_names_an_unreachable_endpoint() {
    let Some(python) = python_with_zenoh() else {
        return;
    };
    let ep = endpoint(free_port());
    let mut cmd = Command::new(&python);
    cmd.arg(dashboard_script())
        .args(["--connect", &ep, "--timeout", "5"]);
    let out = run_command(cmd, Duration::from_secs(60));
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains(&format!("dashboard: cannot connect to {ep}")),
        "{stderr}"
    );
}
