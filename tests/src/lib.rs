//! Shared helpers for the workspace-level integration tests: they run the real `polyc`
//! binary as separate OS processes and watch them over Zenoh, as a user's dashboard
//! would.
//!
//! Key design decision: one fixture starts roles — [`Cluster`] (router, learner,
//! certifier, actors or `up`, wired as the README wires them) for processes on this
//! machine, [`compose::ComposeRun`] for the docker-compose clusters — so a test says
//! which roles with which flags, and how they find each other is written once.
//!
//! The binary is not built by this crate (a package cannot depend on another package's
//! binary on stable Cargo). `cargo nextest run --workspace --release` builds it,
//! because the `polyc` package has integration tests of its own (`cli/tests/`), and
//! Cargo builds a package's binaries whenever its integration tests are built. With
//! `-p polyc-tests` alone, add `-p polyc` (or `cargo build --release -p polyc` first).
//! [`polyc_bin`] refuses a missing or out-of-date binary rather than testing old code.

pub mod cdp;
pub mod cluster;
pub mod compose;
pub mod http;
pub mod schema;
pub mod secure;

pub use cluster::{Cluster, Role};

use anyhow::{anyhow, bail, Context, Result};
use serde::de::DeserializeOwned;
use std::fs::File;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, ExitStatus, Output, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant, SystemTime};
use zenoh::handlers::FifoChannelHandler;
use zenoh::pubsub::Subscriber;
use zenoh::sample::Sample;
use zenoh::Session;

/// The `polyc` binary next to the test executable (`target/<profile>/polyc`), or
/// `$POLYC_BIN`. Panics with instructions if it is missing or older than its sources.
pub fn polyc_bin() -> PathBuf {
    if let Some(p) = std::env::var_os("POLYC_BIN") {
        let p = PathBuf::from(p);
        assert!(p.is_file(), "POLYC_BIN={} is not a file", p.display());
        return p;
    }
    let exe = std::env::current_exe().expect("current_exe");
    // target/<profile>/deps/<test>-<hash> → target/<profile>
    let profile_dir = exe
        .parent()
        .and_then(Path::parent)
        .expect("test executable lives in target/<profile>/deps");
    let bin = profile_dir.join(format!("polyc{}", std::env::consts::EXE_SUFFIX));
    assert!(
        bin.is_file(),
        "the polyc binary {} does not exist. These tests run the real binary; build it \
         with the README's `cargo nextest run --workspace --release` (which builds it), \
         or add `-p polyc` to a `-p polyc-tests` run, or `cargo build --release -p polyc`",
        bin.display()
    );
    if let Some(newer) = newer_source(&bin) {
        panic!(
            "the polyc binary {} is older than its source {}: these tests would run old \
             code. Rebuild it (`cargo build --release -p polyc`, or run the tests with \
             `cargo nextest run --workspace --release`, which builds it)",
            bin.display(),
            newer.display()
        );
    }
    bin
}

/// A source file listed in the binary's Cargo dep-info (`polyc.d`) that is newer than
/// the binary, if any — the same test Cargo's own fingerprint makes.
fn newer_source(bin: &Path) -> Option<PathBuf> {
    let built = std::fs::metadata(bin).ok()?.modified().ok()?;
    let dep_info = std::fs::read_to_string(bin.with_extension("d")).ok()?;
    // `target: dep dep …`, spaces in paths escaped as `\ `.
    let (_, deps) = dep_info.split_once(": ")?;
    let deps = deps.replace("\\ ", "\u{0}");
    deps.split_whitespace()
        .map(|d| PathBuf::from(d.replace('\u{0}', " ")))
        .find(|p| {
            std::fs::metadata(p)
                .and_then(|m| m.modified())
                .is_ok_and(|t| t > built)
        })
}

/// A unique id for run names: `<prefix>-<pid>-<n>`, distinct across the tests of one
/// binary and across concurrently running test binaries.
pub fn unique_run(prefix: &str) -> String {
    static N: AtomicU64 = AtomicU64::new(0);
    let nanos = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.subsec_nanos())
        .unwrap_or(0);
    format!(
        "{prefix}-{}-{}-{nanos:x}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A free TCP port on 127.0.0.1 for a process to listen on, below the kernel's
/// ephemeral range. A port the OS hands out for `bind(…:0)` comes from that range, the
/// one it also draws the source ports of outgoing connections from, so between this
/// check and the process's own bind another test's client could take it (a CI run lost
/// a router to "Address already in use" on 37953 that way). Below the range only
/// listeners compete: each call starts at a spot that differs per process and per
/// call, and takes the first port that binds.
pub fn free_port() -> u16 {
    static CALLS: AtomicU64 = AtomicU64::new(0);
    let low = std::fs::read_to_string("/proc/sys/net/ipv4/ip_local_port_range")
        .ok()
        .and_then(|r| r.split_whitespace().next()?.parse::<u16>().ok())
        .unwrap_or(32768);
    let (first, span) = (10_000u16, low.saturating_sub(10_000));
    if span < 1000 {
        return std::net::TcpListener::bind("127.0.0.1:0")
            .and_then(|l| l.local_addr())
            .expect("binding 127.0.0.1:0")
            .port();
    }
    let nanos = SystemTime::now()
        .duration_since(SystemTime::UNIX_EPOCH)
        .map(|d| d.subsec_nanos() as u64)
        .unwrap_or(0);
    let call = CALLS.fetch_add(1, Ordering::Relaxed);
    let start = (std::process::id() as u64)
        .wrapping_mul(7919)
        .wrapping_add(nanos)
        .wrapping_add(call.wrapping_mul(104_729));
    (0..span as u64)
        .map(|i| first + ((start + i) % span as u64) as u16)
        .find(|&p| std::net::TcpListener::bind(("127.0.0.1", p)).is_ok())
        .expect("no free port below the ephemeral range")
}

/// `tcp/127.0.0.1:<port>`.
pub fn endpoint(port: u16) -> String {
    format!("tcp/127.0.0.1:{port}")
}

/// A temporary directory that is kept (and its path printed) when the test panics, so
/// the processes' logs can be read after a failure.
pub struct TestDir {
    dir: Option<tempfile::TempDir>,
}

impl TestDir {
    pub fn new(prefix: &str) -> Self {
        let dir = tempfile::Builder::new()
            .prefix(&format!("polyc-{prefix}-"))
            .tempdir()
            .expect("creating a temp dir");
        Self { dir: Some(dir) }
    }
    pub fn path(&self) -> &Path {
        self.dir.as_ref().expect("present until drop").path()
    }
}

impl Drop for TestDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            if let Some(d) = self.dir.take() {
                eprintln!("test failed: keeping {}", d.keep().display());
            }
        }
    }
}

/// A running `polyc` process. Its stdout and stderr go to files in the test dir
/// (a pipe nobody reads could fill up and stall it); it is killed on drop.
pub struct Proc {
    pub name: String,
    child: Child,
    stdout: PathBuf,
    stderr: PathBuf,
    status: Option<ExitStatus>,
}

impl Proc {
    /// Spawns `polyc <args>` with `dir` as working directory; `name` labels its logs.
    pub fn spawn<S: AsRef<str> + std::fmt::Debug>(name: &str, dir: &Path, args: &[S]) -> Self {
        Self::spawn_env(name, dir, args, &[])
    }

    /// [`Proc::spawn`] with `env` added to its environment (e.g. `POLYC_FAILPOINT`).
    pub fn spawn_env<S: AsRef<str> + std::fmt::Debug>(
        name: &str,
        dir: &Path,
        args: &[S],
        env: &[(&str, &str)],
    ) -> Self {
        let stdout = dir.join(format!("{name}.stdout"));
        let stderr = dir.join(format!("{name}.stderr"));
        let child = Command::new(polyc_bin())
            .args(args.iter().map(AsRef::<str>::as_ref))
            .envs(env.iter().copied())
            .current_dir(dir)
            .env("NO_COLOR", "1")
            .env("RUST_BACKTRACE", "1")
            .stdin(Stdio::null())
            .stdout(File::create(&stdout).expect("creating stdout log"))
            .stderr(File::create(&stderr).expect("creating stderr log"))
            .spawn()
            .unwrap_or_else(|e| panic!("spawning polyc {args:?}: {e}"));
        Self {
            name: name.to_string(),
            child,
            stdout,
            stderr,
            status: None,
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.id()
    }

    /// Its exit status, if it has exited.
    pub fn exited(&mut self) -> Option<ExitStatus> {
        if self.status.is_none() {
            self.status = self.child.try_wait().expect("try_wait");
        }
        self.status
    }

    /// Fails (with its stderr) if it has exited.
    pub fn check_alive(&mut self) -> Result<()> {
        match self.exited() {
            None => Ok(()),
            Some(s) => bail!("{} exited unexpectedly ({s})\n{}", self.name, self.report()),
        }
    }

    /// SIGKILL (on Unix), then reap it.
    pub fn kill(&mut self) {
        if self.exited().is_none() {
            let _ = self.child.kill();
            self.status = self.child.wait().ok();
        }
    }

    /// Sends SIGTERM (a graceful stop) without waiting.
    pub fn terminate(&mut self) {
        if self.exited().is_none() {
            let _ = Command::new("kill")
                .args(["-TERM", &self.pid().to_string()])
                .status();
        }
    }

    /// SIGTERM, then waits up to `timeout`; panics with its report unless it exited 0
    /// (a graceful stop: roles write what they must and exit cleanly).
    pub async fn stop_cleanly(&mut self, timeout: Duration) {
        self.terminate();
        let status = self.wait_exit(timeout).await;
        assert!(
            status.is_some_and(|s| s.success()),
            "{} did not stop cleanly on SIGTERM within {timeout:?}: {status:?}\n{}",
            self.name,
            self.report()
        );
    }

    /// Waits up to `timeout` for it to exit on its own.
    pub async fn wait_exit(&mut self, timeout: Duration) -> Option<ExitStatus> {
        let deadline = Instant::now() + timeout;
        loop {
            if let Some(s) = self.exited() {
                return Some(s);
            }
            if Instant::now() >= deadline {
                return None;
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    /// Waits up to `timeout` until its stderr holds `needle` (e.g. a failpoint's line);
    /// fails with its report if it exits first or the time runs out.
    pub async fn wait_stderr(&mut self, needle: &str, timeout: Duration) -> Result<()> {
        let deadline = Instant::now() + timeout;
        loop {
            if self.stderr().contains(needle) {
                return Ok(());
            }
            self.check_alive()
                .with_context(|| format!("before it logged {needle:?}"))?;
            if Instant::now() >= deadline {
                bail!(
                    "{} did not log {needle:?} within {timeout:?}\n{}",
                    self.name,
                    self.report()
                );
            }
            tokio::time::sleep(Duration::from_millis(50)).await;
        }
    }

    pub fn stdout(&self) -> String {
        std::fs::read_to_string(&self.stdout).unwrap_or_default()
    }

    pub fn stderr(&self) -> String {
        std::fs::read_to_string(&self.stderr).unwrap_or_default()
    }

    /// Name, status, every panic message and the tail of stderr, for failure messages.
    /// A panic's backtrace is longer than the tail: its message (the line that says
    /// what went wrong) would otherwise be cut.
    pub fn report(&self) -> String {
        let err = self.stderr();
        let lines: Vec<&str> = err.lines().collect();
        let tail_from = lines.len().saturating_sub(40);
        let panics: Vec<String> = lines[..tail_from]
            .iter()
            .enumerate()
            .filter(|(_, l)| l.contains("panicked at") || l.contains("panic in a"))
            .map(|(i, _)| lines[i..(i + 3).min(tail_from)].join("\n"))
            .collect();
        let panics = if panics.is_empty() {
            String::new()
        } else {
            format!("panics before the tail:\n{}\n", panics.join("\n"))
        };
        let tail = lines[tail_from..].join("\n");
        format!(
            "--- {} (pid {}, status {:?}), {panics}last stderr lines:\n{tail}\n--- end {}",
            self.name,
            self.child.id(),
            self.status,
            self.name
        )
    }
}

impl Drop for Proc {
    fn drop(&mut self) {
        self.kill();
        if std::thread::panicking() {
            eprintln!("{}", self.report());
        }
    }
}

/// Reports of all `procs`, for failure messages.
pub fn reports(procs: &[&Proc]) -> String {
    procs
        .iter()
        .map(|p| p.report())
        .collect::<Vec<_>>()
        .join("\n")
}

/// Runs `polyc <args>` to completion (killed after `timeout`), in `dir`.
pub fn run_polyc<S: AsRef<str>>(dir: &Path, args: &[S], timeout: Duration) -> Output {
    let mut cmd = Command::new(polyc_bin());
    cmd.args(args.iter().map(AsRef::<str>::as_ref))
        .current_dir(dir)
        .env("NO_COLOR", "1");
    run_command(cmd, timeout)
}

/// [`run_polyc`] that must succeed and must not panic; returns (stdout, stderr).
pub fn run_polyc_ok<S: AsRef<str> + std::fmt::Debug>(
    dir: &Path,
    args: &[S],
    timeout: Duration,
) -> (String, String) {
    let out = run_polyc(dir, args, timeout);
    let (stdout, stderr) = (
        String::from_utf8_lossy(&out.stdout).into_owned(),
        String::from_utf8_lossy(&out.stderr).into_owned(),
    );
    assert!(
        out.status.success(),
        "polyc {args:?} failed ({:?}):\n{stdout}\n{stderr}",
        out.status
    );
    assert!(!stderr.contains("panicked"), "polyc {args:?}:\n{stderr}");
    (stdout, stderr)
}

/// Runs `cmd` to completion with stdin closed and stdout/stderr captured; kills it and
/// panics after `timeout` ([`compose::run_timeout`], for tests that want the panic).
pub fn run_command(cmd: Command, timeout: Duration) -> Output {
    compose::run_timeout(cmd, timeout).unwrap_or_else(|e| panic!("{e:#}"))
}

/// Waits until something accepts TCP connections on 127.0.0.1:`port`.
pub async fn wait_listening(port: u16, timeout: Duration, procs: &mut [&mut Proc]) -> Result<()> {
    let deadline = Instant::now() + timeout;
    loop {
        if tokio::net::TcpStream::connect(("127.0.0.1", port))
            .await
            .is_ok()
        {
            return Ok(());
        }
        for p in procs.iter_mut() {
            p.check_alive()?;
        }
        if Instant::now() >= deadline {
            bail!("nothing listens on 127.0.0.1:{port} after {timeout:?}");
        }
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

/// A learner for kill tests: small batches, a checkpoint after every update, and no
/// stop at "solved" or at a step budget (the kills are what such a run is about; a run
/// that ends would go on to polish and certify, and on an idle machine Pendulum's
/// 300 000 steps and the polish take about 12 s of a learner's time, less than the
/// kill loop's eight lives).
pub const KILL_TEST_LEARNER: [&str; 7] = [
    "--batch-size",
    "2048",
    "--checkpoint-every",
    "1",
    "--no-early-stop",
    "--max-env-steps",
    "0",
];

/// Small, quick segments for an actor in a test: 2 envs × 1024 steps, and at most
/// 500 ms of waiting for new weights.
pub const QUICK_ACTOR: [&str; 6] = ["--n-envs", "2", "--n-steps", "1024", "--max-wait-ms", "500"];

/// A quick certifier for a test: a 51×51 grid and 100 Monte-Carlo trials.
pub const QUICK_CERTIFIER: [&str; 4] = ["--grid", "51x51", "--mc-trials", "100"];

/// A Zenoh client session connected to `tcp/127.0.0.1:<port>`, not listening, with
/// multicast scouting off (so concurrent tests never meet).
pub async fn client_session(port: u16) -> Result<Session> {
    proto::net::Endpoints {
        listen: vec![],
        connect: vec![endpoint(port)],
        mode: Some("client".into()),
        multicast_scouting: false,
        config_file: None,
    }
    .open()
    .await
}

/// A FIFO subscriber on `key`.
pub async fn subscribe(
    session: &Session,
    key: &str,
) -> Result<Subscriber<FifoChannelHandler<Sample>>> {
    session
        .declare_subscriber(key.to_string())
        .await
        .map_err(|e| anyhow!("subscribing to {key}: {e}"))
}

/// Receives samples from `sub` until one decodes as JSON `T` and satisfies `pred`
/// (given the sample's key), or `timeout` passes. Fails early if any of `procs` exits.
pub async fn wait_json<T: DeserializeOwned>(
    sub: &Subscriber<FifoChannelHandler<Sample>>,
    timeout: Duration,
    procs: &mut [&mut Proc],
    what: &str,
    mut pred: impl FnMut(&str, &T) -> bool,
) -> Result<(String, T)> {
    let deadline = Instant::now() + timeout;
    let mut seen = 0usize;
    let mut last: Option<String> = None;
    loop {
        for p in procs.iter_mut() {
            p.check_alive()
                .with_context(|| format!("while waiting for {what}"))?;
        }
        let now = Instant::now();
        if now >= deadline {
            bail!(
                "timed out after {timeout:?} waiting for {what}: {seen} samples seen, last {}",
                last.as_deref().unwrap_or("none")
            );
        }
        let slice = (deadline - now).min(Duration::from_millis(250));
        match tokio::time::timeout(slice, sub.recv_async()).await {
            Err(_) => continue,
            Ok(Err(e)) => bail!("subscriber closed while waiting for {what}: {e}"),
            Ok(Ok(sample)) => {
                seen += 1;
                let key = sample.key_expr().as_str().to_string();
                let bytes = sample.payload().to_bytes();
                last = Some(format!("{key}: {}", String::from_utf8_lossy(&bytes)));
                let v: T = serde_json::from_slice(&bytes).with_context(|| {
                    format!(
                        "sample on {key} is not the expected JSON: {}",
                        String::from_utf8_lossy(&bytes)
                    )
                })?;
                if pred(&key, &v) {
                    return Ok((key, v));
                }
            }
        }
    }
}

/// The distinct keys of the liveliness tokens matching `key_expr`, as one `get` sees
/// them. One token can be answered twice — by its owner and by a peer that routes it
/// (seen in CI: `alive/actor/good` twice with one actor up) — and keys are unique per
/// process (a duplicate id is refused), so the keys are deduplicated.
pub async fn alive_tokens(session: &Session, key_expr: &str) -> Result<Vec<String>> {
    let replies = session
        .liveliness()
        .get(key_expr.to_string())
        .timeout(Duration::from_secs(2))
        .await
        .map_err(|e| anyhow!("liveliness get {key_expr}: {e}"))?;
    let mut keys = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            keys.push(s.key_expr().as_str().to_string());
        }
    }
    keys.sort();
    keys.dedup();
    Ok(keys)
}

/// Polls liveliness until `pred` holds for the token keys matching `key_expr`.
pub async fn wait_tokens(
    session: &Session,
    key_expr: &str,
    timeout: Duration,
    procs: &mut [&mut Proc],
    what: &str,
    pred: impl Fn(&[String]) -> bool,
) -> Result<Vec<String>> {
    let deadline = Instant::now() + timeout;
    loop {
        for p in procs.iter_mut() {
            p.check_alive()
                .with_context(|| format!("while waiting for {what}"))?;
        }
        let keys = alive_tokens(session, key_expr).await?;
        if pred(&keys) {
            return Ok(keys);
        }
        if Instant::now() >= deadline {
            bail!("timed out after {timeout:?} waiting for {what}; tokens now: {keys:?}");
        }
        tokio::time::sleep(Duration::from_millis(100)).await;
    }
}

/// The decoded payloads of a `get` on `key` (binary polyc messages).
pub async fn get_messages<M: proto::codec::Message>(
    session: &Session,
    key: &str,
) -> Result<Vec<M>> {
    let replies = session
        .get(key.to_string())
        .timeout(Duration::from_secs(3))
        .await
        .map_err(|e| anyhow!("get {key}: {e}"))?;
    let mut out = Vec::new();
    while let Ok(r) = replies.recv_async().await {
        if let Ok(s) = r.result() {
            out.push(
                proto::decode::<M>(&s.payload().to_bytes())
                    .with_context(|| format!("decoding reply on {key}"))?,
            );
        }
    }
    Ok(out)
}

/// Files in `dir` (names only, sorted); empty if it does not exist.
pub fn list_dir(dir: &Path) -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir(dir)
        .map(|rd| {
            rd.filter_map(|e| e.ok())
                .map(|e| e.file_name().to_string_lossy().into_owned())
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v
}

/// The version in a checkpoint file name `ckpt-<10 digits>.bin`.
pub fn checkpoint_version(name: &str) -> Option<u64> {
    runfiles::checkpoint_version(name)
}

/// The newest checkpoint version in `<run_dir>/checkpoints`.
pub fn newest_checkpoint(run_dir: &Path) -> Option<u64> {
    list_dir(&run_dir.join("checkpoints"))
        .iter()
        .filter_map(|n| checkpoint_version(n))
        .max()
}

/// (width, height) of a PNG that decodes completely; panics on anything else.
pub fn png_size(bytes: &[u8]) -> (u32, u32) {
    let mut reader = png::Decoder::new(std::io::Cursor::new(bytes))
        .read_info()
        .expect("a PNG header");
    let mut buf = vec![0; reader.output_buffer_size().expect("sized")];
    let info = reader.next_frame(&mut buf).expect("PNG image data");
    (info.width, info.height)
}

/// What is torn or left half-done in a run directory, one line each (empty: whole).
/// Every checkpoint decodes (header, checksum, dimensions), every `.json` parses, every
/// line of every `.jsonl` parses and the last one ends, every `.png` decodes, and no
/// temp file of a killed writer is left (anywhere below `run_dir`).
pub fn run_dir_problems(run_dir: &Path) -> Vec<String> {
    let mut problems = Vec::new();
    let mut dirs = vec![run_dir.to_path_buf()];
    if !run_dir.is_dir() {
        return vec![format!("{} is not a directory", run_dir.display())];
    }
    while let Some(dir) = dirs.pop() {
        let Ok(rd) = std::fs::read_dir(&dir) else {
            problems.push(format!("cannot list {}", dir.display()));
            continue;
        };
        for p in rd.filter_map(|e| e.ok().map(|e| e.path())) {
            if p.is_dir() {
                dirs.push(p);
                continue;
            }
            let name = p.file_name().and_then(|n| n.to_str()).unwrap_or_default();
            let shown = p.strip_prefix(run_dir).unwrap_or(&p).display().to_string();
            if runfiles::is_temp_name(name) {
                problems.push(format!("{shown}: a temp file left by a killed writer"));
                continue;
            }
            let bytes = match std::fs::read(&p) {
                Ok(b) => b,
                Err(e) => {
                    problems.push(format!("{shown}: unreadable: {e}"));
                    continue;
                }
            };
            if checkpoint_version(name).is_some() {
                if let Err(e) = runfiles::load(&p) {
                    problems.push(format!("{shown}: {e:#}"));
                }
            } else if name.ends_with(".jsonl") {
                if bytes.last().is_some_and(|&b| b != b'\n') {
                    problems.push(format!("{shown}: the last line is half written"));
                }
                for (i, line) in bytes.split(|&b| b == b'\n').enumerate() {
                    if !line.is_empty()
                        && serde_json::from_slice::<serde_json::Value>(line).is_err()
                    {
                        problems.push(format!("{shown}: line {} is not JSON", i + 1));
                    }
                }
            } else if name.ends_with(".json") {
                if let Err(e) = serde_json::from_slice::<serde_json::Value>(&bytes) {
                    problems.push(format!("{shown}: not JSON: {e}"));
                }
            } else if name.ends_with(".png") {
                let decoded = png::Decoder::new(std::io::Cursor::new(&bytes))
                    .read_info()
                    .map_err(|e| e.to_string())
                    .and_then(|mut r| {
                        let mut buf = vec![0; r.output_buffer_size().unwrap_or(0)];
                        r.next_frame(&mut buf)
                            .map(|_| ())
                            .map_err(|e| e.to_string())
                    });
                if let Err(e) = decoded {
                    problems.push(format!("{shown}: not a whole PNG: {e}"));
                }
            }
        }
    }
    problems.sort();
    problems
}

/// Panics naming every problem [`run_dir_problems`] finds: after a fault, the run
/// directory is still whole.
pub fn assert_run_dir_whole(run_dir: &Path, after: &str) {
    let problems = run_dir_problems(run_dir);
    assert!(
        problems.is_empty(),
        "after {after}, {} is not whole:\n  {}",
        run_dir.display(),
        problems.join("\n  ")
    );
}
