//! Helpers for the tests that run the docker-compose clusters of `deploy/`: whether
//! Docker is usable (skip outside CI, fail in CI), building the image with
//! `deploy/build-images.sh`, a compose project that is always brought down with its
//! volumes, also when a test fails, and [`ComposeRun`], the one preset every compose
//! test starts from.

use anyhow::{bail, Context, Result};
use std::path::{Path, PathBuf};
use std::process::{Command, Output, Stdio};
use std::time::{Duration, Instant};

/// The repository root (the parent of this crate).
pub fn repo_root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("tests/ has a parent")
        .to_path_buf()
}

/// Runs `cmd` to completion, killing it after `timeout`; stdout and stderr captured.
pub fn run_timeout(mut cmd: Command, timeout: Duration) -> Result<Output> {
    let what = format!("{cmd:?}");
    let mut child = cmd
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("spawning {what}"))?;
    let mut out = child.stdout.take().expect("piped");
    let mut err = child.stderr.take().expect("piped");
    let t_out = std::thread::spawn(move || {
        let mut v = Vec::new();
        std::io::Read::read_to_end(&mut out, &mut v).ok();
        v
    });
    let t_err = std::thread::spawn(move || {
        let mut v = Vec::new();
        std::io::Read::read_to_end(&mut err, &mut v).ok();
        v
    });
    let deadline = Instant::now() + timeout;
    let status = loop {
        if let Some(s) = child.try_wait()? {
            break s;
        }
        if Instant::now() >= deadline {
            let _ = child.kill();
            let _ = child.wait();
            bail!("{what} did not finish within {timeout:?}");
        }
        std::thread::sleep(Duration::from_millis(50));
    };
    Ok(Output {
        status,
        stdout: t_out.join().expect("stdout reader"),
        stderr: t_err.join().expect("stderr reader"),
    })
}

/// Fails with the command's output unless it exited 0; returns its stdout.
pub fn check(out: Output, what: &str) -> Result<String> {
    if !out.status.success() {
        bail!(
            "{what} failed ({}):\n--- stdout\n{}\n--- stderr\n{}",
            out.status,
            String::from_utf8_lossy(&out.stdout),
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).into_owned())
}

/// True when `CI=true`: Docker tests must run, never skip.
pub fn in_ci() -> bool {
    std::env::var("CI").is_ok_and(|v| v == "true")
}

/// Whether `docker info` and `docker-compose version` work. Outside CI a machine
/// without them skips the test (returns false after printing why); with `CI=true`
/// this panics instead.
pub fn docker_or_skip(test: &str) -> bool {
    let probe = |args: &[&str]| -> Result<(), String> {
        let mut c = Command::new(args[0]);
        c.args(&args[1..]);
        match run_timeout(c, Duration::from_secs(60)) {
            Ok(o) if o.status.success() => Ok(()),
            Ok(o) => Err(format!(
                "`{}` failed: {}",
                args.join(" "),
                String::from_utf8_lossy(&o.stderr).trim()
            )),
            Err(e) => Err(format!("`{}`: {e:#}", args.join(" "))),
        }
    };
    let why = match probe(&["docker", "info"]).and_then(|_| probe(&["docker-compose", "version"])) {
        Ok(()) => return true,
        Err(why) => why,
    };
    if in_ci() {
        panic!("CI=true and Docker is not usable, so {test} cannot run: {why}");
    }
    eprintln!(
        "SKIPPED {test}: Docker is not usable on this machine ({why}). These tests need a \
         Docker engine and docker-compose; under CI=true they fail instead of skipping."
    );
    false
}

/// Builds `polyc:latest` with `deploy/build-images.sh` from the binary under test.
pub fn build_image() -> Result<()> {
    let mut c = Command::new(repo_root().join("deploy/build-images.sh"));
    c.env("POLYC_BIN", crate::polyc_bin())
        .env("POLYC_IMAGE", "polyc")
        .current_dir(repo_root());
    check(
        run_timeout(c, Duration::from_secs(600))?,
        "deploy/build-images.sh",
    )
    .map(|_| ())
}

/// A docker-compose project: `docker-compose -p <project> -f <file> …` with the given
/// environment (compose interpolates it into the file). On drop it runs `down -v`
/// (after printing the services' logs if the test is failing).
pub struct Compose {
    pub project: String,
    file: PathBuf,
    env: Vec<(String, String)>,
}

impl Compose {
    /// `project` must be lowercase letters, digits, `-` or `_`.
    pub fn new(project: &str, file: &Path, env: &[(&str, String)]) -> Self {
        Self {
            project: project.to_ascii_lowercase(),
            file: file.to_path_buf(),
            env: env
                .iter()
                .map(|(k, v)| (k.to_string(), v.clone()))
                .collect(),
        }
    }

    fn command(&self, args: &[&str]) -> Command {
        let mut c = Command::new("docker-compose");
        c.arg("-p")
            .arg(&self.project)
            .arg("-f")
            .arg(&self.file)
            .args(args)
            .env("NO_COLOR", "1");
        for (k, v) in &self.env {
            c.env(k, v);
        }
        c
    }

    /// Runs `docker-compose … <args>`; fails with its output unless it exits 0.
    pub fn run(&self, args: &[&str], timeout: Duration) -> Result<String> {
        let out = run_timeout(self.command(args), timeout)?;
        check(
            out,
            &format!("docker-compose -p {} {}", self.project, args.join(" ")),
        )
    }

    /// The logs of every service (or of `service`), without colours.
    pub fn logs(&self, service: Option<&str>) -> String {
        let mut args = vec!["logs", "--no-color"];
        args.extend(service);
        match run_timeout(self.command(&args), Duration::from_secs(60)) {
            Ok(o) => String::from_utf8_lossy(&o.stdout).into_owned(),
            Err(e) => format!("(no logs: {e:#})"),
        }
    }

    /// The container ids of `service`.
    pub fn containers(&self, service: &str) -> Result<Vec<String>> {
        Ok(self
            .run(&["ps", "-q", service], Duration::from_secs(60))?
            .lines()
            .map(|l| l.trim().to_string())
            .filter(|l| !l.is_empty())
            .collect())
    }

    /// `docker inspect -f <format> <container>`, trimmed.
    pub fn inspect(&self, container: &str, format: &str) -> Result<String> {
        let mut c = Command::new("docker");
        c.args(["inspect", "-f", format, container]);
        Ok(check(
            run_timeout(c, Duration::from_secs(30))?,
            &format!("docker inspect {container}"),
        )?
        .trim()
        .to_string())
    }

    /// Whether the named volume `<project>_<name>` exists.
    pub fn volume_exists(&self, name: &str) -> Result<bool> {
        let mut c = Command::new("docker");
        c.args(["volume", "inspect", &format!("{}_{name}", self.project)]);
        Ok(run_timeout(c, Duration::from_secs(30))?.status.success())
    }
}

impl Drop for Compose {
    fn drop(&mut self) {
        if std::thread::panicking() {
            let logs = self.logs(None);
            let lines: Vec<&str> = logs.lines().collect();
            eprintln!(
                "--- docker-compose -p {} logs (last 200 lines):\n{}\n--- end of logs",
                self.project,
                lines[lines.len().saturating_sub(200)..].join("\n")
            );
        }
        match run_timeout(
            self.command(&["down", "-v", "--remove-orphans", "-t", "10"]),
            Duration::from_secs(120),
        ) {
            Ok(o) if o.status.success() => {}
            Ok(o) => eprintln!(
                "docker-compose -p {} down -v failed: {}",
                self.project,
                String::from_utf8_lossy(&o.stderr)
            ),
            Err(e) => eprintln!("docker-compose -p {} down -v: {e:#}", self.project),
        }
    }
}

/// The preset of the compose tests: Docker checked, the image built, a unique run id
/// (also the compose project, so networks and volumes are the test's own) and free host
/// ports for Zenoh and the REST plugin, handed to the file as `POLYC_RUN`,
/// `POLYC_ZENOH_PORT` and `POLYC_REST_PORT`; `env` adds the file's other settings.
pub struct ComposeRun {
    pub run: String,
    pub zport: u16,
    /// The REST plugin on the host, `127.0.0.1:<port>`.
    pub rest: String,
    pub cluster: Compose,
}

impl ComposeRun {
    /// `None` (after saying why) where Docker is not usable outside CI; see
    /// [`docker_or_skip`]. `file` is relative to the repository root.
    pub fn prepare(test: &str, prefix: &str, file: &str, env: &[(&str, String)]) -> Option<Self> {
        if !docker_or_skip(test) {
            return None;
        }
        build_image().expect("building the image");
        let run = crate::unique_run(prefix);
        let (zport, hport) = (crate::free_port(), crate::free_port());
        let mut all = vec![
            ("POLYC_RUN", run.clone()),
            ("POLYC_ZENOH_PORT", zport.to_string()),
            ("POLYC_REST_PORT", hport.to_string()),
        ];
        all.extend(env.iter().cloned());
        let cluster = Compose::new(&run, &repo_root().join(file), &all);
        Some(Self {
            run,
            zport,
            rest: format!("127.0.0.1:{hport}"),
            cluster,
        })
    }
}
