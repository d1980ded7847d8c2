//! Pictures of certificates, end to end: a running certifier writes
//! `landscape-v<version>.png/.svg` into the run directory and publishes the PNG on
//! `polyc/<run>/pictures/landscape` (encoding `image/png`, also answered on `get`);
//! `polyc plot --run` and `polyc certify --pictures` draw a run's newest checkpoint.

use polyc_tests::*;
use std::path::Path;
use std::time::{Duration, Instant};

fn assert_svg(path: &Path) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let doc = roxmltree::Document::parse(&text)
        .unwrap_or_else(|e| panic!("{} is not well-formed: {e}", path.display()));
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    assert!(
        doc.descendants().any(|n| n.has_tag_name("polyline")),
        "{} draws no lines",
        path.display()
    );
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn certifier_publishes_landscape_pictures_and_polyc_plot_draws_a_run() {
    let mut c = Cluster::builder("pictures")
        .learner(&["--batch-size", "2048", "--checkpoint-every", "1"])
        .start()
        .await;
    let run_dir = c.run_dir();
    let session = c.client().await;
    let key = c.key("pictures/landscape");
    let pictures = subscribe(&session, &key).await.unwrap();
    c.start_certifier(&["--grid", "101x101", "--mc-trials", "100"])
        .await;
    c.start_actor("w0", &QUICK_ACTOR);

    // A PNG arrives on the pictures key, with its encoding.
    let deadline = Instant::now() + Duration::from_secs(60);
    let sample = loop {
        for p in c.all() {
            p.check_alive().unwrap();
        }
        assert!(
            Instant::now() < deadline,
            "no picture on {key} within 60 s\n{}",
            c.reports()
        );
        if let Ok(Ok(s)) =
            tokio::time::timeout(Duration::from_millis(250), pictures.recv_async()).await
        {
            break s;
        }
    };
    assert_eq!(sample.key_expr().as_str(), key);
    assert_eq!(sample.encoding().to_string(), "image/png");
    let bytes = sample.payload().to_bytes();
    assert_eq!(png_size(&bytes), (1000, 760));

    // The run directory holds the same picture per version, PNG and SVG.
    let written: Vec<String> = std::fs::read_dir(&run_dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().into_owned())
        .filter(|n| n.starts_with("landscape-v") && n.ends_with(".png"))
        .collect();
    assert!(
        !written.is_empty(),
        "no landscape-v*.png in {}",
        run_dir.display()
    );
    for name in &written {
        let png = std::fs::read(run_dir.join(name)).unwrap();
        assert_eq!(png_size(&png), (1000, 760), "{name}");
        assert_svg(&run_dir.join(name.replace(".png", ".svg")));
    }

    // A late dashboard gets the latest picture with a `get`.
    let replies = session
        .get(&key)
        .timeout(Duration::from_secs(5))
        .await
        .unwrap();
    let reply = replies.recv_async().await.expect("a reply to get");
    let got = reply.result().expect("a picture, not an error");
    assert_eq!(got.encoding().to_string(), "image/png");
    assert_eq!(png_size(&got.payload().to_bytes()), (1000, 760));

    // `polyc plot --run` draws the run's newest checkpoint.
    let learner = c.proc("learner");
    learner.terminate();
    let status = learner.wait_exit(Duration::from_secs(30)).await;
    assert!(status.is_some_and(|s| s.success()), "{}", learner.report());
    c.proc("w0").terminate();
    c.proc("certifier").terminate();
    let dir = &c.dir;
    let out = dir.path().join("pics");
    let o = run_polyc(
        dir.path(),
        &[
            "plot",
            "--run",
            run_dir.to_str().unwrap(),
            "--out",
            out.to_str().unwrap(),
            "--grid",
            "61x61",
            "--mc-trials",
            "50",
            "--starts",
            "4",
            "--size",
            "800x600",
        ],
        Duration::from_secs(60),
    );
    let (stdout, stderr) = (
        String::from_utf8_lossy(&o.stdout),
        String::from_utf8_lossy(&o.stderr),
    );
    assert!(o.status.success(), "polyc plot failed: {stderr}");
    assert_eq!(stdout.lines().count(), 4, "{stdout}");
    for name in ["landscape.png", "phase.png"] {
        assert_eq!(
            png_size(&std::fs::read(out.join(name)).unwrap()),
            (800, 600),
            "{name}"
        );
    }
    for name in ["landscape.svg", "phase.svg"] {
        assert_svg(&out.join(name));
    }
    assert!(stderr.contains("candidate critic"), "{stderr}");

    // `polyc certify --pictures DIR` writes the same four files and still prints JSON.
    let ckpt = std::fs::read_dir(run_dir.join("checkpoints"))
        .unwrap()
        .filter_map(|e| e.ok().map(|e| e.path()))
        .find(|p| p.extension().is_some_and(|e| e == "bin"))
        .expect("a checkpoint");
    let pics2 = dir.path().join("pics2");
    let o = run_polyc(
        dir.path(),
        &[
            "certify",
            "--checkpoint",
            ckpt.to_str().unwrap(),
            "--pictures",
            pics2.to_str().unwrap(),
            "--grid",
            "61x61",
            "--mc-trials",
            "50",
            "--candidate",
            "lqr",
        ],
        Duration::from_secs(60),
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let cert: serde_json::Value = serde_json::from_slice(&o.stdout).expect("certificate JSON");
    assert_eq!(cert["candidate"], "lqr");
    assert_eq!(
        png_size(&std::fs::read(pics2.join("landscape.png")).unwrap()),
        (1000, 760)
    );
    assert_svg(&pics2.join("phase.svg"));

    // Bad input: a directory without checkpoints, axes the state does not have.
    let empty = dir.path().join("empty-run");
    std::fs::create_dir_all(&empty).unwrap();
    let o = run_polyc(
        dir.path(),
        &["plot", "--run", empty.to_str().unwrap()],
        Duration::from_secs(20),
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(
        err.contains("has no checkpoints") && err.contains("empty-run"),
        "{err}"
    );
    let o = run_polyc(
        dir.path(),
        &[
            "plot",
            "--run",
            run_dir.to_str().unwrap(),
            "--axes",
            "0,2",
            "--grid",
            "31x31",
        ],
        Duration::from_secs(20),
    );
    let err = String::from_utf8_lossy(&o.stderr);
    assert_eq!(o.status.code(), Some(1), "{err}");
    assert!(err.contains("axes 0,2"), "{err}");
}
