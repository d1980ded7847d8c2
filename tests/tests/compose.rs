//! The docker-compose cluster of `deploy/docker-compose.yml`, for real, with the quick
//! start's defaults: the image built by `deploy/build-images.sh`, a router, a learner, a
//! certifier and two actors in containers on a private network. Through the router's
//! REST plugin (plain HTTP from this test, as a dashboard would) a certificate arrives;
//! scaling actors from 2 to 3 brings the third actor's transitions into training;
//! `down` keeps the runs volume and `up` again resumes the learner where it stopped;
//! the run then ends by itself — `GET /polyc/<run>/status` says `done` — and the
//! summary on the volume shows it trained (held out far above an untrained policy)
//! with a validated sound certificate;
//! `down -v` cleans up (always, also when the test fails).
//!
//! Needs Docker and docker-compose: outside CI a machine without them skips with a
//! message; under `CI=true` the test fails instead.

use polyc_tests::compose::{in_ci, repo_root, ComposeRun};
use polyc_tests::http::{self, open_sse, wait_learner};
use polyc_tests::*;
use proto::status::{Certificate, RunSummary};
use std::collections::BTreeSet;
use std::time::{Duration, Instant};

#[test]
fn compose_cluster_trains_scales_and_resumes() {
    // The quick start's settings: only the run id and the host ports differ.
    let Some(ComposeRun {
        run,
        zport,
        rest,
        cluster,
    }) = ComposeRun::prepare(
        "compose_cluster_trains_scales_and_resumes",
        "compose",
        "deploy/docker-compose.yml",
        &[],
    )
    else {
        return;
    };
    let long = Duration::from_secs(300);
    let started = Instant::now();
    cluster
        .run(&["up", "-d", "--scale", "actor=2"], long)
        .unwrap();

    // A certificate, through the router's REST plugin.
    let path = format!("/polyc/{run}/certificates/**");
    let sample = http::wait_first_sample(&rest, &path, long, || Ok(())).unwrap();
    assert_eq!(sample["encoding"], "application/json", "{sample}");
    let cert: Certificate = serde_json::from_value(sample["value"].clone())
        .unwrap_or_else(|e| panic!("certificate JSON ({e}): {sample}"));
    assert_eq!(cert.run, run);
    assert!(matches!(
        cert.verdict.as_str(),
        "validated" | "not_validated"
    ));

    // The Python dashboard (examples/dashboard.py, eclipse-zenoh) sees it too.
    dashboard_sees_certificate(&run, zport);

    // Scale 2 → 3: the learner's metrics name all three workers, i.e. it trained on
    // the transitions of the new one. Worker ids are `<hostname>-1` and a container's
    // hostname is its short id.
    let sse = open_sse(&rest, &format!("/polyc/{run}/metrics/learner/**"), long).unwrap();
    let first = wait_learner(&sse, &run, long, "learner metrics", |_| true);
    cluster
        .run(&["up", "-d", "--no-recreate", "--scale", "actor=3"], long)
        .unwrap();
    let actors = cluster.containers("actor").unwrap();
    assert_eq!(actors.len(), 3, "{actors:?}");
    let expected: BTreeSet<String> = actors.iter().map(|id| format!("{}-1", &id[..12])).collect();
    let scaled = wait_learner(&sse, &run, long, "all three actors seen", |m| {
        m.workers_seen.len() >= 3
    });
    let seen: BTreeSet<String> = scaled.workers_seen.iter().cloned().collect();
    assert_eq!(seen, expected, "{scaled:?}");
    assert_eq!(scaled.dropped_malformed, 0, "{scaled:?}");
    assert!(scaled.policy_version > first.policy_version);
    drop(sse);

    // `down` keeps the volume; the learner's checkpoint is on it.
    let before = scaled.policy_version;
    cluster.run(&["down", "-t", "30"], long).unwrap();
    assert!(
        cluster.volume_exists("runs").unwrap(),
        "down removed the runs volume"
    );

    // `up` again: the learner resumes from that checkpoint — its versions continue
    // above the last one seen before `down` instead of starting again at 1.
    cluster
        .run(&["up", "-d", "--scale", "actor=2"], long)
        .unwrap();
    // The resumed learner's status, not its metrics stream: resumed mid-polish it can
    // finish within seconds, before a subscriber connects through the restarted router
    // (CI, 2026-12-18: the stream stayed empty for 300 s after a 10 s resumed run).
    let resumed = http::wait_status(
        &rest,
        &run,
        long,
        "a new incarnation past the version seen before `down`",
        || cluster.logs(Some("learner")),
        |st| st.incarnation != scaled.incarnation && st.policy_version > before,
    );
    assert!(
        resumed.policy_version > before && resumed.env_steps > scaled.env_steps,
        "after up again the learner is at version {} ({} env steps); before down it was at \
         {before} ({} env steps)",
        resumed.policy_version,
        resumed.env_steps,
        scaled.env_steps
    );
    let logs = cluster.logs(Some("learner"));
    assert!(
        logs.contains("resumed from /runs/"),
        "the learner's logs do not say it resumed:\n{logs}"
    );

    // The run ends by itself: trained, polished, certified. Its status, asked through
    // the REST plugin, says done and carries the summary.
    let status = http::wait_done(&rest, &run, Duration::from_secs(900), || {
        cluster.logs(Some("learner"))
    });
    eprintln!(
        "the cluster's run was done {:.0} s after `up` (with a down/up in between)",
        started.elapsed().as_secs_f64()
    );
    let summary = status
        .summary
        .clone()
        .expect("a done status carries the summary");
    // It trained: the held-out return is far above an untrained policy's (about −1200
    // on Pendulum). Not `solved` itself (the stop set's −200): with actors scaled and the
    // cluster restarted mid-run, which data each update sees depends on timing, and a
    // clean-clone CI run (2026-12-24) ended its whole 300 000-step budget at −218.4 on
    // the stop set (held out −206.0), where other runs solve within 40 000 steps.
    eprintln!(
        "solved: {} (stop set {:.1}, held out {:.1}, {} env steps)",
        summary.solved, summary.eval_mean_return, summary.heldout_mean_return, summary.env_steps
    );
    // The summary and the certificates on the volume (`docker cp` needs no tools in
    // the image): a failed verdict below prints the final certificate's reasons.
    let learner = cluster.containers("learner").unwrap();
    let on_volume = |name: &str| {
        let copy = std::env::temp_dir().join(format!("{run}-{name}"));
        let mut cp = std::process::Command::new("docker");
        cp.args(["cp", &format!("{}:/runs/{run}/{name}", learner[0])])
            .arg(&copy);
        polyc_tests::compose::check(
            polyc_tests::compose::run_timeout(cp, Duration::from_secs(60)).unwrap(),
            &format!("docker cp {name}"),
        )
        .unwrap();
        let text = std::fs::read_to_string(&copy).unwrap();
        let _ = std::fs::remove_file(&copy);
        text
    };
    let final_certificates: Vec<String> = on_volume("certificates.jsonl")
        .lines()
        .filter_map(|l| serde_json::from_str::<Certificate>(l).ok())
        .filter(|c| c.checkpoint_version == summary.policy_version)
        .map(|c| format!("{} {}: {}", c.soundness, c.verdict, c.reasons.join("; ")))
        .collect();
    let certificates = format!(
        "the final checkpoint's certificates:\n{}",
        final_certificates.join("\n")
    );
    eprintln!("{certificates}");
    // The reasons first: CI shows a failure's head and tail, and the summary is long.
    let why = format!("{certificates}\n{summary:#?}");
    assert!(summary.heldout_mean_return > -400.0, "{why}");
    assert_eq!(summary.verdict.as_deref(), Some("validated"), "{why}");
    assert_eq!(summary.soundness.as_deref(), Some("sound"), "{why}");
    let on_volume: RunSummary = serde_json::from_str(&on_volume("summary.json")).unwrap();
    assert_eq!(on_volume, summary);

    // `down -v` removes everything, volume included.
    cluster.run(&["down", "-v", "-t", "30"], long).unwrap();
    assert!(!cluster.volume_exists("runs").unwrap());
}

/// Runs `examples/dashboard.py --until-certificate` against the cluster's router and
/// checks it printed the run's certificate.
// HOOK (dashboard): examples/dashboard.py comes from the dashboard branch. Until it is
// in this checkout, this says so and returns; once it is, the check runs (and needs
// `import zenoh` in $POLYC_PYTHON or python3; under CI=true a missing package fails).
fn dashboard_sees_certificate(run: &str, zport: u16) {
    let script = repo_root().join("examples/dashboard.py");
    if !script.is_file() {
        eprintln!(
            "NOTE: {} does not exist in this checkout; the compose test skips the Python \
             dashboard check",
            script.display()
        );
        return;
    }
    let python = std::env::var("POLYC_PYTHON").unwrap_or_else(|_| "python3".into());
    let mut probe = std::process::Command::new(&python);
    probe.args(["-c", "import zenoh"]);
    let ok = polyc_tests::compose::run_timeout(probe, Duration::from_secs(60))
        .is_ok_and(|o| o.status.success());
    if !ok {
        let msg = format!(
            "{python} cannot `import zenoh` (pip install eclipse-zenoh==1.10.2 and set \
             POLYC_PYTHON)"
        );
        assert!(!in_ci(), "CI=true: {msg}");
        eprintln!("SKIPPED the Python dashboard check: {msg}");
        return;
    }
    let mut cmd = std::process::Command::new(&python);
    cmd.arg(&script)
        .args(["--connect", &endpoint(zport), "--run", run])
        .args(["--until-certificate", "--timeout", "120"])
        .env("PYTHONUNBUFFERED", "1");
    let out = polyc_tests::compose::run_timeout(cmd, Duration::from_secs(180)).unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "dashboard.py failed ({}):\n{stdout}\n{}",
        out.status,
        String::from_utf8_lossy(&out.stderr)
    );
    let row = stdout
        .lines()
        .find(|l| l.contains(run) && l.contains("validated"))
        .unwrap_or_else(|| panic!("dashboard.py printed no certificate row for {run}:\n{stdout}"));
    eprintln!("dashboard.py saw the certificate: {row}");
}
