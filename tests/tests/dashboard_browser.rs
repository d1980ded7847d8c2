//! `deploy/dashboard/` in headless Chromium against `polyc router` (REST plugin) with a
//! real learner, actor and certifier connected to it. The page is opened before any
//! certificate exists, so what it shows arrived by Server-Sent Events: the learning
//! curve grows, the certificate panel shows the verdict with its soundness ("validated
//! (heuristic)", "validated (sound proof)"), the claim and the volumes the certifier
//! published, and the landscape PNG (base64 in the event) is displayed.
//!
//! A second test sends a certifier alone the committed trained checkpoint and checks that
//! the page shows its sound certificate as "validated (sound proof)".
//!
//! A screenshot is kept in the test directory; with `$POLYC_DASHBOARD_SCREENSHOT` set,
//! the test also waits for a validated certificate (a sound one, if one comes within 5
//! minutes) and writes a second screenshot there (that is how `docs/dashboard.png` is made).
//!
//! Chromium: `$POLYC_CHROMIUM`, else `chromium`. Missing, the test skips with a message,
//! except under `CI=true`, where it fails (`.ci/run` installs Debian's package).

use polyc_tests::cdp::{chromium_available, Browser};
use polyc_tests::compose::in_ci;
use polyc_tests::*;
use proto::status::Certificate;
use proto::Checkpoint;
use serde_json::Value;
use std::path::Path;
use std::time::{Duration, Instant};

/// A trained checkpoint: version 93 of `polyc up --env pendulum --seed 0`.
const FIXTURE: &[u8] = include_bytes!("../../certifier/tests/data/pendulum-seed0-v93.bin");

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
    soundness: cert.soundness || null,
    soundness_text: t("soundness"),
    claim: t("claim"),
    certified_label: t("certified-label"),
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

/// The certificate panel shows `published`: verdict and soundness, claim, the certified
/// fraction under the label its soundness calls for, empirical ROA, Monte-Carlo success.
fn check_panel(state: &Value, published: &Certificate) {
    assert_eq!(
        state["soundness"],
        published.soundness.as_str(),
        "{state:#}"
    );
    assert_eq!(state["verdict"], published.verdict.as_str(), "{state:#}");
    let verdict_text = match (published.is_validated(), published.soundness.as_str()) {
        (true, "sound") => "validated (sound proof)",
        (false, "sound") => "not validated (no sound proof)",
        (true, _) => "validated (heuristic)",
        (false, _) => "not validated (heuristic)",
    };
    assert_eq!(state["verdict_text"], verdict_text, "{state:#}");
    assert_eq!(state["claim"], published.claim.as_str(), "{state:#}");
    let certified_label = if published.soundness == "sound" {
        "certified volume (proven)"
    } else {
        "certified cells (count)"
    };
    assert_eq!(state["certified_label"], certified_label, "{state:#}");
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
    let mut mc = format!(
        "{:.2}% of {}",
        100.0 * published.mc_success_fraction,
        published.mc_trials
    );
    if let (Some(low), Some(conf)) = (published.mc_success_lower_bound, published.mc_confidence) {
        mc += &format!(" (≥ {:.2}% at {}%)", 100.0 * low, (100.0 * conf).round());
    }
    assert_eq!(state["mc"].as_str().unwrap(), mc, "{state:#}");
}

/// Whether headless Chromium runs; outside CI a machine without it skips (false, after
/// saying why), under `CI=true` this fails instead.
fn chromium_or_skip() -> bool {
    let Err(e) = chromium_available() else {
        return true;
    };
    let help = "install Debian's `chromium` package or set POLYC_CHROMIUM";
    assert!(
        !in_ci(),
        "CI=true and headless Chromium cannot run: {e:#}; {help}"
    );
    eprintln!("SKIPPED dashboard_browser: {e:#}; {help}");
    false
}

/// `deploy/dashboard/index.html` in a fresh headless Chromium, pointed at the cluster's
/// router and run.
fn open_dashboard(c: &Cluster) -> Browser {
    let page = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../deploy/dashboard/index.html")
        .canonicalize()
        .expect("deploy/dashboard/index.html exists");
    let url = format!(
        "file://{}?router=http://{}&run={}",
        page.display(),
        c.rest(),
        c.run
    );
    let mut browser = Browser::launch(&c.dir.path().join("chromium"), 1280, 1000).unwrap();
    browser.navigate(&url).unwrap();
    browser
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_dashboard_shows_the_learning_curve_and_the_certificate() {
    if !chromium_or_skip() {
        return;
    }
    let mut c = Cluster::builder("dashboard-browser").router().start().await;
    let run = c.run.clone();
    let session = c.client().await;
    let certs = c.subscribe(&session, "certificates/*").await;

    let client = ["--mode", "client"];
    c.start_learner(
        "learner",
        &[
            &client[..],
            &["--batch-size", "2048", "--checkpoint-every", "3"],
        ]
        .concat(),
    )
    .await;
    c.wait_alive(&session, "learner", 1).await;

    // The page first, so that everything it shows comes by Server-Sent Events.
    let mut browser = open_dashboard(&c);

    c.start_actor(
        "w0",
        &[&client[..], &["--seed", "1"], &QUICK_ACTOR].concat(),
    );
    c.start_certifier(&[&client[..], &["--grid", "101x101", "--mc-trials", "200"]].concat())
        .await;

    // Until the page shows a certificate and a curve of several updates.
    let deadline = Instant::now() + Duration::from_secs(150);
    let state: Value = loop {
        for p in c.all() {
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
            c.reports()
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    let png = browser.screenshot().unwrap();
    assert!(
        png.starts_with(b"\x89PNG\r\n\x1a\n"),
        "screenshot is not a PNG"
    );
    std::fs::write(c.dir.path().join("dashboard.png"), &png).unwrap();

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
    // A checkpoint gets two (a quick heuristic one, then the sound one): the soundness
    // tells them apart.
    let soundness = state["soundness"].as_str().unwrap_or_default().to_string();
    assert!(
        ["sound", "heuristic"].contains(&soundness.as_str()),
        "{state:#}"
    );
    let (_, published) = wait_json::<Certificate>(
        &certs,
        Duration::from_secs(30),
        &mut c.all(),
        "the certificate the page shows",
        |_, cert| cert.checkpoint_version == version && cert.soundness == soundness,
    )
    .await
    .unwrap();
    check_panel(&state, &published);

    // For docs/dashboard.png: a later moment of the same run, once a sound certificate
    // is validated (or after 5 more minutes, the last validated one the page showed, else
    // whatever it shows then).
    if let Some(out) = std::env::var_os("POLYC_DASHBOARD_SCREENSHOT") {
        let until = Instant::now() + Duration::from_secs(300);
        let (mut sound, mut heuristic): (Option<Vec<u8>>, Option<Vec<u8>>) = (None, None);
        while sound.is_none() && Instant::now() < until {
            let s = browser.eval(STATE_JS).unwrap();
            if s["verdict"] == "validated" && s["points"].as_u64().unwrap_or(0) >= 15 {
                // Give its picture a moment; the next checkpoint's quick heuristic
                // certificate may replace it meanwhile.
                tokio::time::sleep(Duration::from_secs(1)).await;
                let png = browser.screenshot().unwrap();
                let now = browser.eval(STATE_JS).unwrap();
                if now["version"] == s["version"] && now["soundness"] == s["soundness"] {
                    if s["soundness"] == "sound" {
                        sound = Some(png);
                    } else {
                        heuristic = Some(png);
                    }
                }
            }
            tokio::time::sleep(Duration::from_millis(500)).await;
        }
        let png = match sound.or(heuristic) {
            Some(png) => png,
            None => browser.screenshot().unwrap(),
        };
        std::fs::write(&out, png).unwrap();
        eprintln!("screenshot written to {}", Path::new(&out).display());
    }
}

/// A trained controller's sound certificate on the page: `polyc router` with a certifier
/// alone, sent the committed checkpoint (version 93 of `polyc up --env pendulum --seed 0`,
/// renamed to this run). The page shows the quick heuristic certificate, then the sound
/// one, "validated (sound proof)", which the next heuristic one of the same checkpoint
/// could not replace.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn browser_dashboard_shows_a_sound_certificate() {
    if !chromium_or_skip() {
        return;
    }
    let mut c = Cluster::builder("dashboard-browser-sound")
        .router()
        .start()
        .await;
    let run = c.run.clone();
    let session = c.client().await;
    let certs = c.subscribe(&session, "certificates/*").await;
    c.start_certifier(&[
        "--mode",
        "client",
        "--grid",
        "101x101",
        "--mc-trials",
        "200",
    ])
    .await;
    c.wait_alive(&session, "certifier", 1).await;

    let mut browser = open_dashboard(&c);

    // The checkpoint, until the certifier has taken it in (it certifies a version once).
    let mut ckpt: Checkpoint = proto::decode(FIXTURE).expect("the fixture decodes");
    ckpt.run = run.clone();
    let bytes = proto::encode(&ckpt);
    let key = proto::keys::checkpoints(&run);
    let mut published: Vec<Certificate> = Vec::new();
    for attempt in 0.. {
        session.put(&key, bytes.clone()).await.unwrap();
        match wait_json::<Certificate>(
            &certs,
            Duration::from_secs(3),
            &mut c.all(),
            "a certificate of the checkpoint",
            |_, _| true,
        )
        .await
        {
            Ok((_, cert)) => {
                published.push(cert);
                break;
            }
            Err(e) if attempt >= 20 => panic!("{e:#}\n{}", c.reports()),
            Err(_) => {}
        }
    }
    let (_, sound) = wait_json::<Certificate>(
        &certs,
        Duration::from_secs(120),
        &mut c.all(),
        "the sound certificate",
        |_, cert| cert.soundness == "sound",
    )
    .await
    .unwrap();
    assert_eq!(published[0].soundness, "heuristic", "{:?}", published[0]);
    assert_eq!(
        (sound.checkpoint_version, sound.verdict.as_str()),
        (93, "validated"),
        "{sound:?}"
    );

    // Until the page shows it, with its picture.
    let deadline = Instant::now() + Duration::from_secs(30);
    let state = loop {
        let s = browser.eval(STATE_JS).unwrap();
        if s["soundness"] == "sound" && s["picture_width"].as_u64().unwrap_or(0) > 0 {
            break s;
        }
        assert!(
            Instant::now() < deadline,
            "the page shows no sound certificate 30 s after it was published: {s:#}\n{}",
            c.reports()
        );
        tokio::time::sleep(Duration::from_millis(250)).await;
    };
    assert_eq!(
        state["verdict_text"], "validated (sound proof)",
        "{state:#}"
    );
    check_panel(&state, &sound);
    assert!(
        state["mc"].as_str().unwrap().contains(" at 95%)"),
        "the Monte-Carlo lower bound: {state:#}"
    );
    std::fs::write(
        c.dir.path().join("dashboard.png"),
        browser.screenshot().unwrap(),
    )
    .unwrap();
}
