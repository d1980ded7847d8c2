//! `deploy/dashboard/` in headless Chromium against `polyc router` (REST plugin) with a
//! real learner, actor and certifier connected to it. The page is opened before any
//! certificate exists, so what it shows arrived by Server-Sent Events: the learning
//! curve grows, the certificate panel shows the verdict and volumes the certifier
//! published, and the landscape PNG (base64 in the event) is displayed.
//!
//! A screenshot is kept in the test directory; with `$POLYC_DASHBOARD_SCREENSHOT` set,
//! the test also waits for a validated certificate and writes a second screenshot there
//! (that is how `docs/dashboard.png` is made).
//!
//! Chromium: `$POLYC_CHROMIUM`, else `chromium`. Missing, the test skips with a message,
//! except under `CI=true`, where it fails (`.ci/run` installs Debian's package).

use polyc_tests::cdp::{chromium_available, Browser};
use polyc_tests::compose::in_ci;
use polyc_tests::*;
use proto::status::Certificate;
use serde_json::Value;
use std::path::Path;
use std::time::{Duration, Instant};

/// What the page shows, read from its DOM (null while it loads).
const STATE_JS: &str = r#"(() => {
  if (!document.getElementById("certificate")) return null;  // still loading
  const t = (id) => document.getElementById(id).textContent;
  const cert = document.getElementById("certificate").dataset;
  const img = document.getElementById("landscape");
  return {
    status: document.getElementById("status").dataset.state,
    status_text: t("status"),
    points: Number(document.getElementById("curve").dataset.points || 0),
    policy_version: t("policy-version"),
    verdict: cert.verdict,
    run: cert.run || null,
    version: cert.version === undefined ? null : Number(cert.version),
    verdict_text: t("verdict"),
    certified: t("certified"),
    empirical: t("empirical"),
    mc: t("mc"),
    picture_key: img.hidden ? null : (img.dataset.key || null),
    picture_width: img.complete ? img.naturalWidth : 0,
  };
})()"#;

fn percent(s: &str) -> f64 {
    s.strip_suffix('%')
        .and_then(|p| p.parse::<f64>().ok())
        .unwrap_or_else(|| panic!("{s:?} is not a percentage"))
        / 100.0
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_dashboard_shows_the_learning_curve_and_the_certificate() {
    if let Err(e) = chromium_available() {
        let help = "install Debian's `chromium` package or set POLYC_CHROMIUM";
        assert!(
            !in_ci(),
            "CI=true and headless Chromium cannot run: {e:#}; {help}"
        );
        eprintln!("SKIPPED dashboard_browser: {e:#}; {help}");
        return;
    }
    let dir = TestDir::new("dashboard-browser");
    let run = unique_run("dashweb");
    let (zport, hport) = (free_port(), free_port());
    let ep = endpoint(zport);
    let rest = format!("127.0.0.1:{hport}");
    let runs = dir.path().join("runs");
    let runs = runs.to_str().unwrap();

    let mut router = Proc::spawn(
        "router",
        dir.path(),
        &["router", "--listen", &ep, "--rest-http-port", &rest],
    );
    wait_listening(zport, Duration::from_secs(20), &mut [&mut router])
        .await
        .unwrap();
    wait_listening(hport, Duration::from_secs(20), &mut [&mut router])
        .await
        .unwrap();
    let session = client_session(zport).await.unwrap();
    let certs = subscribe(&session, &format!("polyc/{run}/certificates/*"))
        .await
        .unwrap();

    let client = ["--mode", "client", "--connect", &ep];
    let mut learner = Proc::spawn(
        "learner",
        dir.path(),
        &[
            &["learner", "--run", &run, "--runs-dir", runs][..],
            &["--batch-size", "2048", "--checkpoint-every", "3"],
            &client,
        ]
        .concat(),
    );
    wait_tokens(
        &session,
        &format!("polyc/{run}/alive/learner/*"),
        Duration::from_secs(30),
        &mut [&mut router, &mut learner],
        "the learner's liveliness token",
        |t| !t.is_empty(),
    )
    .await
    .unwrap();

    // The page first, so that everything it shows comes by Server-Sent Events.
    let page = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../deploy/dashboard/index.html")
        .canonicalize()
        .expect("deploy/dashboard/index.html exists");
    let url = format!("file://{}?router=http://{rest}&run={run}", page.display());
    let mut browser = Browser::launch(&dir.path().join("chromium"), 1280, 1000).unwrap();
    browser.navigate(&url).unwrap();

    let mut actor = Proc::spawn(
        "actor",
        dir.path(),
        &[
            &["actor", "--run", &run, "--worker", "w0", "--seed", "1"][..],
            &["--n-envs", "2", "--n-steps", "1024", "--max-wait-ms", "500"],
            &client,
        ]
        .concat(),
    );
    let mut certifier = Proc::spawn(
        "certifier",
        dir.path(),
        &[
            &["certifier", "--run", &run, "--runs-dir", runs][..],
            &["--grid", "101x101", "--mc-trials", "200"],
            &client,
        ]
        .concat(),
    );

    // Until the page shows a certificate and a curve of several updates.
    let deadline = Instant::now() + Duration::from_secs(150);
    let state: Value = loop {
        for p in [&mut router, &mut learner, &mut actor, &mut certifier] {
            p.check_alive().unwrap();
        }
        let s = browser.eval(STATE_JS).unwrap();
        let picture = s["picture_width"].as_u64().unwrap_or(0) > 0;
        if s["version"].is_u64() && s["points"].as_u64().unwrap_or(0) >= 5 && picture {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "the page shows no certificate, curve and picture after 150 s: {s:#}\n{}",
            reports(&[&router, &learner, &actor, &certifier])
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    let png = browser.screenshot().unwrap();
    assert!(
        png.starts_with(b"\x89PNG\r\n\x1a\n"),
        "screenshot is not a PNG"
    );
    std::fs::write(dir.path().join("dashboard.png"), &png).unwrap();

    assert_eq!(state["status"], "live", "{state:#}");
    assert_eq!(state["run"], run.as_str(), "{state:#}");
    let policy_version: u64 = state["policy_version"]
        .as_str()
        .and_then(|v| v.parse().ok())
        .unwrap_or_else(|| panic!("policy version shown: {state:#}"));
    assert!(policy_version >= 1, "{state:#}");
    // The certifier's PNG, decoded from the event's base64 by the browser.
    assert_eq!(
        state["picture_key"],
        format!("polyc/{run}/pictures/landscape").as_str(),
        "{state:#}"
    );

    // The certificate the page shows is the one the certifier published.
    let version = state["version"].as_u64().unwrap();
    let (_, published) = wait_json::<Certificate>(
        &certs,
        Duration::from_secs(30),
        &mut [&mut router, &mut learner, &mut actor, &mut certifier],
        "the certificate the page shows",
        |_, c| c.checkpoint_version == version,
    )
    .await
    .unwrap();
    assert_eq!(state["verdict"], published.verdict.as_str(), "{state:#}");
    let verdict_text = if published.is_validated() {
        "validated"
    } else {
        "not validated"
    };
    assert_eq!(state["verdict_text"], verdict_text, "{state:#}");
    for (field, actual) in [
        ("certified", published.certified_volume_fraction),
        ("empirical", published.empirical_roa_fraction),
    ] {
        let shown = state[field].as_str().unwrap();
        assert!(
            (percent(shown) - actual).abs() <= 0.00005 + 1e-12,
            "page shows {field} {shown}, the certifier published {actual}: {state:#}"
        );
    }
    assert_eq!(
        state["mc"].as_str().unwrap(),
        format!(
            "{:.2}% of {}",
            100.0 * published.mc_success_fraction,
            published.mc_trials
        ),
        "{state:#}"
    );

    // For docs/dashboard.png: a later moment of the same run, once a certificate is
    // validated (or after 5 more minutes, whatever the page shows then).
    if let Some(out) = std::env::var_os("POLYC_DASHBOARD_SCREENSHOT") {
        let until = Instant::now() + Duration::from_secs(300);
        while Instant::now() < until {
            let s = browser.eval(STATE_JS).unwrap();
            if s["verdict"] == "validated" && s["points"].as_u64().unwrap_or(0) >= 15 {
                break;
            }
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
        tokio::time::sleep(Duration::from_secs(1)).await;
        std::fs::write(&out, browser.screenshot().unwrap()).unwrap();
        eprintln!("screenshot written to {}", Path::new(&out).display());
    }
}
