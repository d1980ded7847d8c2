//! Bad invocations exit non-zero with a message that names the bad value, before any
//! network or training work starts.

use polyc_tests::{run_polyc, TestDir};
use std::time::Duration;

/// Runs `polyc <args>` in a scratch dir; returns (exit code, stderr).
fn fails(dir: &TestDir, args: &[&str]) -> (i32, String) {
    let out = run_polyc(dir.path(), args, Duration::from_secs(30));
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let code = out.status.code().unwrap_or_else(|| {
        panic!(
            "polyc {args:?} died by a signal ({:?}):\n{stderr}",
            out.status
        )
    });
    assert_ne!(code, 0, "polyc {args:?} succeeded but should not have");
    assert!(
        !stderr.contains("panicked"),
        "polyc {args:?} panicked instead of reporting an error:\n{stderr}"
    );
    (code, stderr)
}

#[test]
fn bad_flag_values_are_named() {
    let dir = TestDir::new("bad-flags");
    // (arguments, strings the error must contain)
    let cases: &[(&[&str], &[&str])] = &[
        (&["up", "--actors", "0"], &["--actors", "'0'"]),
        (&["up", "--env", "cartpole"], &["--env", "cartpole"]),
        (&["learner", "--run", "a/b"], &["--run", "a/b"]),
        (
            &["actor", "--run", "r", "--connect", "nonsense"],
            &["--connect", "nonsense"],
        ),
        (&["up", "--beta", "1.5"], &["--beta", "1.5"]),
        (&["up", "--algo", "ddpg"], &["--algo", "ddpg"]),
        (
            &[
                "fit-critic",
                "--checkpoint",
                "c.bin",
                "--out",
                "o.bin",
                "--updates",
                "0",
            ],
            &["--updates", "'0'"],
        ),
        (
            &["up", "--critic-polish-anneal", "maybe"],
            &["--critic-polish-anneal", "maybe"],
        ),
        (&["up", "--grid", "2x2"], &["--grid", "2x2"]),
        (
            &["certify", "--checkpoint", "c.bin", "--grid", "51xfoo"],
            &["51xfoo"],
        ),
        (&["learner", "--run", "r", "--lr", "-1"], &["-1"]),
        (&["learner", "--run", "r", "--lr=-1"], &["--lr", "-1"]),
        (&["learner", "--run", "r", "--lr=nan"], &["--lr", "nan"]),
        (
            &["up", "--counterexample-weight", "-1"],
            &["--counterexample-weight", "-1"],
        ),
        (
            &["learner", "--run", "r", "--counterexample-weight=inf"],
            &["--counterexample-weight", "inf"],
        ),
        (
            &["up", "--fixed-point-weight=nan"],
            &["--fixed-point-weight", "nan"],
        ),
        (
            &["learner", "--run", "r", "--fixed-point-weight", "-0.5"],
            &["--fixed-point-weight", "-0.5"],
        ),
        (
            &["up", "--listen", "tcp/127.0.0.1"],
            &["--listen", "tcp/127.0.0.1"],
        ),
        (
            &["certify", "--checkpoint", "c.bin", "--cert-mode", "bogus"],
            &["--cert-mode", "bogus", "almost, strict"],
        ),
        (
            &[
                "certify",
                "--checkpoint",
                "c.bin",
                "--sound-max-depth",
                "12",
            ],
            &["--sound-max-depth", "12", "1..=11"],
        ),
        (
            &["certifier", "--run", "r", "--sound-max-boxes", "0"],
            &["--sound-max-boxes", "0"],
        ),
        (
            &["certifier", "--run", "r", "--sound-time-limit-s", "-1"],
            &["--sound-time-limit-s", "-1"],
        ),
        (
            &["certifier", "--run", "r", "--cert-method", "bogus"],
            &["--cert-method", "bogus", "grid, sampling"],
        ),
    ];
    for (args, needles) in cases {
        let (code, stderr) = fails(&dir, args);
        // Usage errors are clap's exit code 2.
        assert_eq!(code, 2, "polyc {args:?}: exit code {code}\n{stderr}");
        for n in *needles {
            assert!(
                stderr.contains(n),
                "polyc {args:?}: stderr does not name {n:?}:\n{stderr}"
            );
        }
    }
    // Flags that are each valid but do not go together, and config files that cannot
    // be read: checked when the configuration is assembled, still before anything runs.
    let combinations: &[(&[&str], &[&str])] = &[
        (&["up", "--utd", "2"], &["--utd", "--algo polyc"]),
        (
            &["up", "--algo", "sac", "--lac-config", "l.json"],
            &["--lac-config", "--algo sac"],
        ),
        (
            &[
                "learner",
                "--run",
                "r",
                "--algo",
                "lac",
                "--lac-config",
                "missing.json",
            ],
            &["missing.json"],
        ),
    ];
    for (args, needles) in combinations {
        let (_, stderr) = fails(&dir, args);
        for n in *needles {
            assert!(
                stderr.contains(n),
                "polyc {args:?}: stderr does not name {n:?}:\n{stderr}"
            );
        }
    }
    // Nothing was started: no run directory appeared.
    assert!(
        !dir.path().join("runs").exists(),
        "a rejected invocation created runs/"
    );
}

#[test]
fn certification_settings_are_checked_before_a_role_starts() {
    let dir = TestDir::new("bad-cert-settings");
    // Values clap accepts but the certifier cannot use: every role that certifies
    // refuses them at start (exit 1), naming the value, instead of warning on every
    // checkpoint. The standalone certifier checks them against its --env.
    let cases: &[(&[&str], &[&str])] = &[
        (
            &["certifier", "--run", "r", "--grid", "10"],
            &["grid 10", "2 state axes"],
        ),
        (
            &["certifier", "--run", "r", "--grid", "10x10x10"],
            &["grid 10x10x10"],
        ),
        (
            &["certifier", "--run", "r", "--epsilon-fraction", "2"],
            &["epsilon fraction 2"],
        ),
        (
            &[
                "certifier",
                "--run",
                "r",
                "--cert-mode",
                "strict",
                "--cert-method",
                "sampling",
            ],
            &["strict mode", "--cert-method grid"],
        ),
        (
            &["certifier", "--run", "r", "--env", "cartpole"],
            &["--env", "cartpole"],
        ),
        (&["up", "--grid", "10"], &["grid 10"]),
        (&["up", "--epsilon-fraction", "2"], &["epsilon fraction 2"]),
    ];
    for (args, needles) in cases {
        let (code, stderr) = fails(&dir, args);
        let expected = if args.contains(&"--env") { 2 } else { 1 };
        assert_eq!(code, expected, "polyc {args:?}: exit code {code}\n{stderr}");
        for n in *needles {
            assert!(
                stderr.contains(n),
                "polyc {args:?}: stderr does not name {n:?}:\n{stderr}"
            );
        }
    }
    assert!(
        !dir.path().join("runs").exists(),
        "a rejected invocation created runs/"
    );
}

#[test]
fn help_names_the_certification_flags_as_they_are_spelled() {
    // The certifier's flags are --cert-mode and --cert-method; --mode is Zenoh's.
    let dir = TestDir::new("help-flags");
    for cmd in ["certify", "certifier", "plot", "up"] {
        let out = run_polyc(dir.path(), &[cmd, "--help"], Duration::from_secs(30));
        assert!(out.status.success(), "polyc {cmd} --help failed");
        let help = String::from_utf8_lossy(&out.stdout);
        for flag in ["--cert-mode", "--cert-method", "--cert-method sampling"] {
            assert!(
                help.contains(flag),
                "polyc {cmd} --help lacks {flag}:\n{help}"
            );
        }
        for wrong in [
            "--method",
            "--mode almost",
            "--mode strict",
            "--mode sampling",
        ] {
            assert!(
                !help.contains(wrong),
                "polyc {cmd} --help says {wrong}:\n{help}"
            );
        }
    }
}

#[test]
fn eval_of_a_missing_checkpoint_names_the_path() {
    let dir = TestDir::new("bad-eval");
    let (code, stderr) = fails(&dir, &["eval", "--checkpoint", "/nonexistent/file.bin"]);
    assert_eq!(code, 1, "{stderr}");
    assert!(stderr.contains("/nonexistent/file.bin"), "{stderr}");
}

#[test]
fn eval_of_garbage_says_it_could_not_decode() {
    let dir = TestDir::new("garbage-eval");
    // Random bytes, a valid header with a garbage body, a body that does not match its
    // checksum, and a checkpoint of a future protocol version: each is refused with a
    // decode error naming the file.
    let header = |version: u16, body: &[u8]| {
        let mut b = proto::MAGIC.to_vec();
        b.extend_from_slice(&version.to_le_bytes());
        b.extend_from_slice(&[3, 0]); // kind = checkpoint
        b.extend_from_slice(&crc32fast::hash(body).to_le_bytes());
        b.extend_from_slice(body);
        b
    };
    let mut flipped = header(proto::PROTOCOL_VERSION, b"garbage");
    *flipped.last_mut().unwrap() ^= 1;
    let garbage: Vec<u8> = (0u32..4096)
        .map(|i| (i.wrapping_mul(2_654_435_761) >> 13) as u8)
        .collect();
    let files: &[(&str, Vec<u8>, &str)] = &[
        ("garbage.bin", garbage, "not a polyc message"),
        (
            "body.bin",
            header(proto::PROTOCOL_VERSION, b"garbage"),
            "malformed body",
        ),
        ("flipped.bin", flipped, "checksum mismatch"),
        (
            "future.bin",
            header(proto::PROTOCOL_VERSION + 1, b"whatever"),
            "protocol version",
        ),
        ("empty.bin", Vec::new(), "shorter than"),
    ];
    for (name, bytes, why) in files {
        let path = dir.path().join(name);
        std::fs::write(&path, bytes).unwrap();
        let p = path.to_str().unwrap();
        let (code, stderr) = fails(&dir, &["eval", "--checkpoint", p]);
        assert_eq!(code, 1, "{name}: {stderr}");
        assert!(
            stderr.contains("decoding checkpoint") && stderr.contains(p),
            "{name}: stderr does not say it could not decode {p}:\n{stderr}"
        );
        assert!(
            stderr.contains(why),
            "{name}: expected {why:?} in:\n{stderr}"
        );
        // `certify` reads checkpoints the same way.
        let (_, stderr) = fails(&dir, &["certify", "--checkpoint", p]);
        assert!(stderr.contains("decoding checkpoint"), "{name}: {stderr}");
    }
}
