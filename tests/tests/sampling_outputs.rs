//! Every certification method works with every output: a short `polyc up` run certified
//! with `--cert-method sampling` draws its landscape, and `polyc certify` (CSV, text
//! picture, `--pictures`) and `polyc plot` do the same for its checkpoint. The sampling
//! method's landscape is V and L V on a display grid, and the outputs say so.

use polyc_tests::*;
use std::path::{Path, PathBuf};
use std::time::Duration;

fn polyc_ok<S: AsRef<str> + std::fmt::Debug>(dir: &Path, args: &[S]) -> (String, String) {
    run_polyc_ok(dir, args, Duration::from_secs(120))
}

/// (width, height) of the PNG file at `path`.
fn png_file_size(path: &Path) -> (u32, u32) {
    png_size(&std::fs::read(path).unwrap_or_else(|e| panic!("{}: {e}", path.display())))
}

/// The SVG parses and mentions the display grid it was drawn from.
fn assert_display_svg(path: &Path) {
    let text = std::fs::read_to_string(path).unwrap_or_else(|e| panic!("{}: {e}", path.display()));
    let doc = roxmltree::Document::parse(&text)
        .unwrap_or_else(|e| panic!("{} is not well-formed: {e}", path.display()));
    assert_eq!(doc.root_element().tag_name().name(), "svg");
    assert!(
        text.contains("display grid"),
        "{} does not say it was drawn on a display grid",
        path.display()
    );
}

fn sampling_certificate(stdout: &str) -> serde_json::Value {
    let cert: serde_json::Value = serde_json::from_str(stdout)
        .unwrap_or_else(|e| panic!("stdout is not a certificate ({e}):\n{stdout}"));
    assert_eq!(cert["method"], "sampling", "{cert}");
    assert_eq!(cert["sampling"]["samples"], 4000, "{cert}");
    cert
}

/// Sampling is a heuristic method: it goes with a heuristic mode (sound mode paves).
const SAMPLING: [&str; 8] = [
    "--cert-mode",
    "almost",
    "--cert-method",
    "sampling",
    "--samples",
    "4000",
    "--mc-trials",
    "20",
];

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn the_sampling_method_draws_and_exports_its_landscape() {
    // A short run, certified by sampling: the certifier publishes a landscape picture
    // for the checkpoint and `up` draws the final pictures.
    let mut c = Cluster::builder("sampling-outputs").start().await;
    let up = c.args(
        Role::Up,
        "up",
        &[
            &[
                "--actors",
                "1",
                "--envs-per-actor",
                "1",
                "--n-steps",
                "512",
                "--max-env-steps",
                "1024",
                "--eval-episodes",
                "1",
                "--critic-polish-updates",
                "0",
                "--checkpoint-every",
                "1",
            ][..],
            &SAMPLING,
        ]
        .concat(),
    );
    let (dir, run_dir) = (&c.dir, c.run_dir());
    let (_, stderr) = polyc_ok(dir.path(), &up);
    assert!(
        !stderr.contains("no landscape picture") && !stderr.contains("could not draw"),
        "{stderr}"
    );
    for name in ["landscape-v1.png", "landscape.png", "phase.png"] {
        assert_eq!(png_file_size(&run_dir.join(name)), (1000, 760), "{name}");
    }
    assert_display_svg(&run_dir.join("landscape.svg"));
    let ckpt: PathBuf = run_dir.join("checkpoints").join("ckpt-0000000001.bin");
    let ckpt = ckpt.to_str().unwrap();

    // `certify --landscape-csv --ascii`: the certificate on stdout, one CSV row per
    // display cell (the --grid given), the text picture and a note on stderr.
    let csv = dir.path().join("land.csv");
    let mut args = vec![
        "certify",
        "--checkpoint",
        ckpt,
        "--landscape-csv",
        csv.to_str().unwrap(),
        "--ascii",
        "--grid",
        "41x31",
    ];
    args.extend_from_slice(&SAMPLING);
    let (stdout, stderr) = polyc_ok(dir.path(), &args);
    let cert = sampling_certificate(&stdout);
    assert_eq!(cert["grid"], serde_json::json!([]), "{cert}");
    let text = std::fs::read_to_string(&csv).unwrap();
    let mut lines = text.lines();
    assert_eq!(lines.next(), Some("x0,x1,V,LV,violating,certified"));
    let rows: Vec<&str> = lines.collect();
    assert_eq!(rows.len(), 41 * 31);
    assert!(rows.iter().all(|r| r.split(',').count() == 6), "{text}");
    assert!(
        stderr.contains("certified from 4000 samples") && stderr.contains("41x31 display grid"),
        "{stderr}"
    );
    assert!(
        stderr.lines().filter(|l| l.len() == 100).count() >= 40,
        "no text picture:\n{stderr}"
    );

    // `certify --pictures`: still prints the certificate, and writes the four files.
    let pics = dir.path().join("pics");
    let mut args = vec![
        "certify",
        "--checkpoint",
        ckpt,
        "--pictures",
        pics.to_str().unwrap(),
    ];
    args.extend_from_slice(&SAMPLING);
    let (stdout, stderr) = polyc_ok(dir.path(), &args);
    sampling_certificate(&stdout);
    for name in ["landscape.png", "phase.png"] {
        assert_eq!(png_file_size(&pics.join(name)), (1000, 760), "{name}");
        assert!(stderr.contains(&format!("wrote {}", pics.join(name).display())));
    }
    assert_display_svg(&pics.join("landscape.svg"));
    assert_display_svg(&pics.join("phase.svg"));

    // `plot --cert-method sampling`.
    let out = dir.path().join("plot");
    let mut args = vec![
        "plot",
        "--checkpoint",
        ckpt,
        "--out",
        out.to_str().unwrap(),
        "--size",
        "800x600",
    ];
    args.extend_from_slice(&SAMPLING);
    let (stdout, stderr) = polyc_ok(dir.path(), &args);
    assert_eq!(stdout.lines().count(), 4, "{stdout}");
    assert!(stderr.contains("candidate critic"), "{stderr}");
    for name in ["landscape.png", "phase.png"] {
        assert_eq!(png_file_size(&out.join(name)), (800, 600), "{name}");
    }
    assert_display_svg(&out.join("landscape.svg"));
}
