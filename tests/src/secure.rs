//! Helpers for the tests of the secure profile (`deploy/secure/`): the material
//! `make-certs.sh` generates, and Zenoh sessions opened with a role's identity or with
//! none.

use crate::compose::{check, repo_root, run_timeout};
use anyhow::{anyhow, Context, Result};
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Duration;
use zenoh::Session;

/// The roles `make-certs.sh` makes an identity for.
pub const ROLES: [&str; 5] = ["router", "learner", "certifier", "actor", "dashboard"];

/// Runs `deploy/secure/make-certs.sh <out>` and returns `out`.
pub fn make_certs(out: &Path) -> Result<PathBuf> {
    let script = repo_root().join("deploy/secure/make-certs.sh");
    let mut c = Command::new("bash");
    c.arg(&script).arg(out);
    check(
        run_timeout(c, Duration::from_secs(60))?,
        &format!("{} {}", script.display(), out.display()),
    )?;
    Ok(out.to_path_buf())
}

/// `OUT_DIR/<role>/zenoh.json5`.
pub fn role_config(out: &Path, role: &str) -> PathBuf {
    out.join(role).join("zenoh.json5")
}

/// `tls/127.0.0.1:<port>` (the router's certificate names 127.0.0.1).
pub fn tls_endpoint(port: u16) -> String {
    format!("tls/127.0.0.1:{port}")
}

/// Makes `c` a client of `endpoint` that gives up after 5 s instead of retrying forever,
/// so a refused session is an error rather than a hang.
pub fn give_up_after_5s(c: &mut zenoh::Config, endpoint: &str) -> Result<()> {
    for (k, v) in [
        ("mode", "\"client\"".to_string()),
        ("connect/endpoints", serde_json::to_string(&[endpoint])?),
        ("connect/timeout_ms", "5000".into()),
        ("connect/exit_on_failure", "true".into()),
        ("scouting/multicast/enabled", "false".into()),
    ] {
        c.insert_json5(k, &v)
            .map_err(|e| anyhow!("{e}"))
            .with_context(|| format!("setting {k} = {v}"))?;
    }
    Ok(())
}

/// The Zenoh config of `role` from `out`, connecting to the router at `port`.
pub fn config_as(out: &Path, role: &str, port: u16) -> Result<zenoh::Config> {
    let path = role_config(out, role);
    let mut c = zenoh::Config::from_file(&path)
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("reading {}", path.display()))?;
    give_up_after_5s(&mut c, &tls_endpoint(port))?;
    Ok(c)
}

/// A session with `role`'s identity (certificate, user and password).
pub async fn session_as(out: &Path, role: &str, port: u16) -> Result<Session> {
    open(config_as(out, role, port)?)
        .await
        .with_context(|| format!("opening a session as {role}"))
}

pub async fn open(c: zenoh::Config) -> Result<Session> {
    zenoh::open(c).await.map_err(|e| anyhow!("{e}"))
}

/// Sets `key` (a JSON5 value) in `c`.
pub fn set(c: &mut zenoh::Config, key: &str, json5: &str) -> Result<()> {
    c.insert_json5(key, json5)
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("setting {key} = {json5}"))
}
