//! `examples/dashboard.py` (the eclipse-zenoh Python package) against a real distributed
//! run: a learner, one actor and a certifier as separate processes. The dashboard must
//! show learner rows, time out with a message while no certificate exists, and then print
//! the certificate row with the verdict, soundness and volumes the certifier published.
//! A second test sends a certifier alone the committed trained checkpoint, whose sound
//! certificate validates, and checks the dashboard's rows for it (heuristic, then sound).
//!
//! Python: `$POLYC_PYTHON`, else `python3`. Without `import zenoh` the test skips with a
//! message, except under `CI=true`, where it fails (`.ci/run` installs the package).

use polyc_tests::*;
use proto::status::{Certificate, LearnerMetrics};
use proto::Checkpoint;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;

/// A trained checkpoint: version 93 of `polyc up --env pendulum --seed 0`.
const FIXTURE: &[u8] = include_bytes!("../../certifier/tests/data/pendulum-seed0-v93.bin");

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
    let mut c = Cluster::builder("dashboard-py")
        .learner(&["--batch-size", "2048", "--checkpoint-every", "2"])
        .actor("w0", &QUICK_ACTOR)
        .start()
        .await;
    let (run, ep) = (c.run.clone(), c.ep.clone());
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    let certs = c.subscribe(&session, "certificates/*").await;
    wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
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

    // With a certifier: the dashboard prints its first certificate (the quick heuristic
    // one of a checkpoint; the sound one follows) and exits 0.
    c.start_certifier(&["--grid", "101x101", "--mc-trials", "200"])
        .await;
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
        c.reports()
    );
    let cert_rows = rows(&stdout, &run, "certificate");
    assert_eq!(cert_rows.len(), 1, "{stdout}");
    check_certificate_rows(&cert_rows, &certs, &mut Vec::new(), &mut c.all()).await;
}

/// Each certificate row shows the verdict, soundness and volumes of a certificate the
/// certifier published, as the test saw it on `certs`. A checkpoint has two (a quick
/// heuristic one, then the sound one): the soundness tells them apart. The dashboard's
/// `get` at start may repeat one its subscription delivered, or deliver it out of order.
/// `seen`: certificates already taken from `certs`. Returns the certificate of each row.
async fn check_certificate_rows(
    cert_rows: &[Vec<&str>],
    certs: &Subscriber<FifoChannelHandler<Sample>>,
    seen: &mut Vec<Certificate>,
    procs: &mut [&mut Proc],
) -> Vec<Certificate> {
    let mut shown = Vec::new();
    for row in cert_rows {
        assert_eq!(
            row.len(),
            8,
            "time run event version verdict soundness certified ROA: {row:?}"
        );
        let version: u64 = row[3].parse().unwrap();
        let soundness = row[5];
        assert!(["sound", "heuristic"].contains(&soundness), "{row:?}");
        let is_it = |c: &Certificate| c.checkpoint_version == version && c.soundness == soundness;
        let published = match seen.iter().find(|c| is_it(c)) {
            Some(c) => c.clone(),
            None => {
                wait_json::<Certificate>(
                    certs,
                    Duration::from_secs(30),
                    procs,
                    "the certificate the dashboard showed",
                    |_, c| {
                        seen.push(c.clone());
                        is_it(c)
                    },
                )
                .await
                .unwrap()
                .1
            }
        };
        assert_eq!(row[4], published.verdict, "{row:?} vs {published:?}");
        assert_eq!(
            published.method == "branch-and-bound",
            soundness == "sound",
            "{row:?} vs {published:?}"
        );
        // Printed as percentages with two decimals.
        for (shown, actual) in [
            (row[6], published.certified_volume_fraction),
            (row[7], published.empirical_roa_fraction),
        ] {
            assert!(
                (percent(shown) - actual).abs() <= 0.00005 + 1e-12,
                "dashboard shows {shown}, the certifier published {actual}: {row:?}"
            );
        }
        shown.push(published);
    }
    shown
}

/// A trained controller's sound certificate: a certifier alone is sent the committed
/// checkpoint (version 93 of `polyc up --env pendulum --seed 0`, renamed to this run);
/// with `--until-sound` the dashboard prints the quick heuristic certificate, then exits
/// after the sound one, which validates.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn python_dashboard_shows_a_sound_certificate() {
    let Some(python) = python_with_zenoh() else {
        return;
    };
    let mut c = Cluster::builder("dashboard-py-sound")
        .certifier(&["--grid", "101x101", "--mc-trials", "200"])
        .start()
        .await;
    let (run, ep) = (c.run.clone(), c.ep.clone());
    let session = c.client().await;
    let certs = c.subscribe(&session, "certificates/*").await;
    c.wait_alive(&session, "certifier", 1).await;

    let py = python.clone();
    let args: Vec<String> = [
        "--connect",
        &ep,
        "--run",
        &run,
        "--until-sound",
        "--timeout",
        "120",
    ]
    .map(String::from)
    .to_vec();
    let shown = tokio::spawn(async move {
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        dashboard(&py, &args, Duration::from_secs(180)).await
    });
    tokio::time::sleep(Duration::from_secs(2)).await;

    // The checkpoint, until the certifier has taken it in (it certifies a version once,
    // so a repeat is skipped).
    let mut ckpt: Checkpoint = proto::decode(FIXTURE).expect("the fixture decodes");
    ckpt.run = run.clone();
    let bytes = proto::encode(&ckpt);
    let key = proto::keys::checkpoints(&run);
    let mut seen = Vec::new();
    for attempt in 0.. {
        session.put(&key, bytes.clone()).await.unwrap();
        let first = wait_json::<Certificate>(
            &certs,
            Duration::from_secs(3),
            &mut c.all(),
            "a certificate of the checkpoint",
            |_, _| true,
        )
        .await;
        match first {
            Ok((_, c)) => {
                seen.push(c);
                break;
            }
            Err(e) if attempt >= 20 => panic!("{e:#}\n{}", c.reports()),
            Err(_) => {}
        }
    }

    let out = shown.await.unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(
        out.status.success(),
        "dashboard failed ({}):\n{stdout}\n{stderr}\n{}",
        out.status,
        c.reports()
    );
    let cert_rows = rows(&stdout, &run, "certificate");
    let shown = check_certificate_rows(&cert_rows, &certs, &mut seen, &mut c.all()).await;
    let last = shown
        .last()
        .unwrap_or_else(|| panic!("no certificate row:\n{stdout}"));
    assert_eq!(
        (
            last.checkpoint_version,
            last.verdict.as_str(),
            last.soundness.as_str()
        ),
        (93, "validated", "sound"),
        "{stdout}"
    );
    assert!(last.sound.is_some() && last.certified_volume_fraction > 0.0);
    // The heuristic certificate, if the dashboard saw it, came first and says so.
    for c in &shown[..shown.len() - 1] {
        assert_eq!(c.soundness, "heuristic", "{stdout}");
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
