//! Smoke tests of the `polyc` binary itself. Besides checking the CLI, their presence
//! makes `cargo test`/`cargo nextest run --workspace` build `target/<profile>/polyc`,
//! which the process-level tests in `polyc-tests` run.

use std::process::Command;

fn polyc(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_polyc"))
        .args(args)
        .output()
        .expect("running polyc")
}

#[test]
fn help_lists_every_subcommand() {
    let out = polyc(&["--help"]);
    assert!(out.status.success(), "{out:?}");
    let text = String::from_utf8_lossy(&out.stdout);
    for cmd in [
        "up",
        "actor",
        "learner",
        "certifier",
        "eval",
        "certify",
        "fit-critic",
        "router",
    ] {
        assert!(
            text.lines()
                .any(|l| l.trim_start().starts_with(&format!("{cmd} "))),
            "--help does not list `{cmd}`:\n{text}"
        );
    }
}

/// `--grid` takes one value, `301x301`, parsed into a vector; clap once read the
/// `Vec` field type as a repeatable flag and panicked on any `--grid`.
#[test]
fn grid_flag_parses() {
    let out = polyc(&[
        "certify",
        "--grid",
        "51x51",
        "--checkpoint",
        "/nonexistent/ckpt.bin",
    ]);
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(!err.contains("panicked"), "{err}");
    assert!(err.contains("/nonexistent/ckpt.bin"), "{err}");
}
