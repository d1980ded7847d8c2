//! Building Zenoh sessions from endpoints, and the small publishing helpers every role
//! shares.

use anyhow::{Context, Result};
use serde::Serialize;
use zenoh::bytes::Encoding;

/// Where a process listens and whom it connects to.
#[derive(Clone, Debug, Default)]
pub struct Endpoints {
    /// e.g. `tcp/127.0.0.1:7447`; empty means "do not listen" (outgoing links only).
    pub listen: Vec<String>,
    /// e.g. `tcp/10.0.0.5:7447`.
    pub connect: Vec<String>,
    /// Zenoh mode: `peer` or `client`. Unset: `client` for a process that only connects
    /// (no `listen`, no config file), `peer` otherwise — see [`Endpoints::effective_mode`].
    pub mode: Option<String>,
    /// Multicast scouting finds peers on the LAN; off by default so that two runs on
    /// one machine (or concurrent tests) never meet by accident.
    pub multicast_scouting: bool,
    /// A full Zenoh JSON5 config file (TLS, access control …); the fields above are
    /// applied on top of it.
    pub config_file: Option<std::path::PathBuf>,
}

impl Endpoints {
    /// The mode to put in the config, if any. A process that listens nowhere and only
    /// connects cannot be reached by other peers, so it is a client in all but name;
    /// and as a *peer* behind a router it may not be heard at all: a peer learner and a
    /// peer actor connected only to `polyc router` never exchanged weights in 45 s,
    /// while as clients they trained at once (Zenoh's default `peer_to_peer` routing
    /// expects peers to link up directly, eclipse-zenoh/zenoh#372). So such a process
    /// defaults to `client`, which works both through a router and straight to a
    /// listening peer (`polyc up`, a learner with `--listen`).
    pub fn effective_mode(&self) -> Option<&str> {
        match &self.mode {
            Some(m) => Some(m),
            None if self.config_file.is_none()
                && self.listen.is_empty()
                && !self.connect.is_empty() =>
            {
                Some("client")
            }
            None => None,
        }
    }

    /// Builds the Zenoh config these endpoints describe.
    pub fn config(&self) -> Result<zenoh::Config> {
        let mut c = match &self.config_file {
            Some(p) => zenoh::Config::from_file(p)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("reading Zenoh config {}", p.display()))?,
            None => zenoh::Config::default(),
        };
        let set = |c: &mut zenoh::Config, k: &str, v: String| -> Result<()> {
            c.insert_json5(k, &v)
                .map_err(|e| anyhow::anyhow!("{e}"))
                .with_context(|| format!("setting Zenoh config {k} = {v}"))
        };
        if let Some(m) = self.effective_mode() {
            set(&mut c, "mode", serde_json::to_string(m)?)?;
            if self.mode.is_none() {
                // Keep what a connect-only peer did: wait for the other side to come up
                // and reconnect after it restarts, instead of a client's exit at once.
                set(&mut c, "connect/timeout_ms", "-1".into())?;
                set(&mut c, "connect/exit_on_failure", "false".into())?;
            }
        }
        if self.config_file.is_none() || !self.listen.is_empty() {
            set(
                &mut c,
                "listen/endpoints",
                serde_json::to_string(&self.listen)?,
            )?;
        }
        if !self.connect.is_empty() {
            set(
                &mut c,
                "connect/endpoints",
                serde_json::to_string(&self.connect)?,
            )?;
        }
        if self.config_file.is_none() {
            set(
                &mut c,
                "scouting/multicast/enabled",
                self.multicast_scouting.to_string(),
            )?;
        }
        Ok(c)
    }

    /// Replaces port 0 in `tcp/` and `tls/` listen endpoints with a free port picked now,
    /// so the process can say (and publish) where it listens: Zenoh binds port 0 but
    /// reports no loopback locator back. The port is free when picked; another process
    /// could take it before Zenoh binds, in which case opening fails and names it.
    pub fn resolve_listen_ports(&mut self) -> Result<()> {
        for ep in &mut self.listen {
            let Some((proto, rest)) = ep.split_once('/') else {
                continue;
            };
            if !matches!(proto, "tcp" | "tls") {
                continue;
            }
            let (addr, meta) = match rest.split_once('#') {
                Some((a, m)) => (a, Some(m)),
                None => (rest, None),
            };
            let Some((host, "0")) = addr.rsplit_once(':') else {
                continue;
            };
            let bind_host = host.trim_start_matches('[').trim_end_matches(']');
            let port = std::net::TcpListener::bind((bind_host, 0))
                .and_then(|l| l.local_addr())
                .with_context(|| format!("picking a free port for {ep}"))?
                .port();
            *ep = match meta {
                Some(m) => format!("{proto}/{host}:{port}#{m}"),
                None => format!("{proto}/{host}:{port}"),
            };
        }
        Ok(())
    }

    /// Opens a session, naming the endpoints in the error if it fails.
    pub async fn open(&self) -> Result<zenoh::Session> {
        let c = self.config()?;
        // Zenoh waits for `connect` endpoints without a word (forever, by our default);
        // say so now and then, so a mistyped or down host is not a silent hang. A plain
        // thread: a tokio timer did not fire while the open was retrying.
        let (opened, watch) = std::sync::mpsc::channel::<()>();
        if !self.connect.is_empty() {
            let connect = self.connect.clone();
            std::thread::spawn(move || {
                let started = std::time::Instant::now();
                let mut wait = std::time::Duration::from_secs(5);
                while let Err(std::sync::mpsc::RecvTimeoutError::Timeout) = watch.recv_timeout(wait)
                {
                    tracing::warn!(
                        "still waiting to connect to {connect:?} after {} s; is it up and reachable?",
                        started.elapsed().as_secs()
                    );
                    wait = std::time::Duration::from_secs(30);
                }
            });
        }
        let session = zenoh::open(c).await;
        drop(opened);
        session
            .map_err(|e| anyhow::anyhow!("{e}"))
            .with_context(|| {
                format!(
                    "opening Zenoh session (listen {:?}, connect {:?})",
                    self.listen, self.connect
                )
            })
    }
}

/// Checks an endpoint string such as `tcp/127.0.0.1:7447` for the CLI, so a typo is a
/// clear error naming the value rather than a Zenoh failure later.
pub fn check_endpoint(s: &str) -> Result<(), String> {
    let (proto, addr) = s
        .split_once('/')
        .ok_or_else(|| format!("endpoint {s:?} must look like tcp/HOST:PORT"))?;
    if !matches!(
        proto,
        "tcp" | "tls" | "udp" | "quic" | "ws" | "unixsock-stream"
    ) {
        return Err(format!("endpoint {s:?}: unknown protocol {proto:?}"));
    }
    if proto == "unixsock-stream" {
        return Ok(());
    }
    let addr = addr.split('#').next().unwrap_or(addr);
    let (_, port) = addr
        .rsplit_once(':')
        .ok_or_else(|| format!("endpoint {s:?} has no :PORT"))?;
    port.parse::<u16>()
        .map_err(|_| format!("endpoint {s:?}: port {port:?} is not a number in 0..=65535"))?;
    Ok(())
}

/// Publishes a value as JSON with encoding `application/json`.
pub async fn put_json<T: Serialize>(session: &zenoh::Session, key: &str, value: &T) -> Result<()> {
    let bytes = serde_json::to_vec(value)?;
    session
        .put(key, bytes)
        .encoding(Encoding::APPLICATION_JSON)
        .await
        .map_err(|e| anyhow::anyhow!("{e}"))
        .with_context(|| format!("publishing {key}"))
}

/// The latest value published under a key, answered to every `get` whose key expression
/// meets it — how a late joiner gets the current weights, checkpoint, status or
/// certificate at once. One queryable per instance, served by a task that ends with
/// the session.
#[derive(Clone)]
pub struct LatestValue {
    latest: std::sync::Arc<std::sync::Mutex<Option<(String, zenoh::bytes::ZBytes)>>>,
}

impl LatestValue {
    /// Declares a queryable on `key_expr` (which may hold wildcards, e.g.
    /// `polyc/r/certificates/**`); replies carry `encoding`.
    pub async fn declare(
        session: &zenoh::Session,
        key_expr: String,
        encoding: Encoding,
    ) -> Result<Self> {
        let q = session
            .declare_queryable(key_expr.clone())
            .await
            .map_err(zerr)
            .with_context(|| format!("declaring a queryable on {key_expr}"))?;
        let this = LatestValue {
            latest: Default::default(),
        };
        let latest = this.latest.clone();
        tokio::spawn(async move {
            while let Ok(query) = q.recv_async().await {
                let Some((key, bytes)) = latest.lock().unwrap().clone() else {
                    continue;
                };
                let meets = zenoh::key_expr::KeyExpr::new(key.clone())
                    .map(|k| query.key_expr().intersects(&k))
                    .unwrap_or(false);
                if meets {
                    if let Err(e) = query
                        .reply(key.clone(), bytes)
                        .encoding(encoding.clone())
                        .await
                    {
                        tracing::warn!("replying to get on {key}: {e}");
                    }
                }
            }
        });
        Ok(this)
    }

    /// Makes `bytes`, published under `key`, the value every later `get` receives.
    pub fn set(&self, key: impl Into<String>, bytes: impl Into<zenoh::bytes::ZBytes>) {
        *self.latest.lock().unwrap() = Some((key.into(), bytes.into()));
    }

    /// The key and bytes held now.
    pub fn get(&self) -> Option<(String, zenoh::bytes::ZBytes)> {
        self.latest.lock().unwrap().clone()
    }
}

/// A claim being served ([`crate::status::Claim`]): answered on its key for as long as
/// this lives.
pub struct ClaimServer {
    _queryable: LatestValue,
}

/// Serves `claim` on `polyc/<run>/claims/<role>/<id>`, waits `settle` so that the
/// declaration reaches the other sessions (two processes starting together then see
/// each other), and returns the other claims on `rivals` (a key expression: the role's
/// every id, or the claim's own id) that answer within `timeout` ([`other_claims`]).
pub async fn declare_claim(
    session: &zenoh::Session,
    claim: &crate::status::Claim,
    rivals: &str,
    settle: std::time::Duration,
    timeout: std::time::Duration,
) -> Result<(ClaimServer, Vec<crate::status::Claim>)> {
    let key = crate::keys::claim(&claim.run, &claim.role, &claim.id);
    let server = LatestValue::declare(session, key.clone(), Encoding::APPLICATION_JSON).await?;
    server.set(key, serde_json::to_vec(claim)?);
    tokio::time::sleep(settle).await;
    let others = other_claims(session, claim, rivals, timeout).await?;
    Ok((ClaimServer { _queryable: server }, others))
}

/// The claims on `pattern` other than `own` answering a `get` within `timeout`; replies
/// that do not parse are logged and skipped.
pub async fn other_claims(
    session: &zenoh::Session,
    own: &crate::status::Claim,
    pattern: &str,
    timeout: std::time::Duration,
) -> Result<Vec<crate::status::Claim>> {
    // Every queryable answers, and every answer is kept: two processes claiming the
    // same id serve the same key.
    let replies = session
        .get(pattern)
        .target(zenoh::query::QueryTarget::All)
        .consolidation(zenoh::query::ConsolidationMode::None)
        .timeout(timeout)
        .await
        .map_err(zerr)
        .with_context(|| format!("asking {pattern} who else holds a claim"))?;
    let mut others = Vec::new();
    while let Ok(reply) = replies.recv_async().await {
        let Ok(sample) = reply.result() else { continue };
        match serde_json::from_slice::<crate::status::Claim>(&sample.payload().to_bytes()) {
            Ok(c) if c.incarnation != own.incarnation => others.push(c),
            Ok(_) => {}
            Err(e) => tracing::warn!("ignoring a reply on {pattern} that is not a claim: {e}"),
        }
    }
    Ok(others)
}

/// Turns a zenoh error (a boxed trait object) into anyhow with context.
pub fn zerr(e: zenoh::Error) -> anyhow::Error {
    anyhow::anyhow!("{e}")
}

#[cfg(test)]
mod tests {
    use super::Endpoints;

    fn ep(listen: &[&str], connect: &[&str], mode: Option<&str>) -> Endpoints {
        Endpoints {
            listen: listen.iter().map(|s| s.to_string()).collect(),
            connect: connect.iter().map(|s| s.to_string()).collect(),
            mode: mode.map(str::to_string),
            ..Default::default()
        }
    }

    #[test]
    fn a_process_that_only_connects_is_a_client() {
        let r = "tcp/127.0.0.1:7447";
        assert_eq!(ep(&[], &[r], None).effective_mode(), Some("client"));
        assert_eq!(
            ep(&[r], &[], None).effective_mode(),
            None,
            "listeners stay peers"
        );
        assert_eq!(ep(&[r], &[r], None).effective_mode(), None);
        assert_eq!(ep(&[], &[], None).effective_mode(), None);
        assert_eq!(ep(&[], &[r], Some("peer")).effective_mode(), Some("peer"));
        let mut from_file = ep(&[], &[r], None);
        from_file.config_file = Some("zenoh.json5".into());
        assert_eq!(from_file.effective_mode(), None, "the file decides");
        let c = ep(&[], &[r], None).config().unwrap();
        assert_eq!(c.get_json("mode").unwrap(), "\"client\"");
        assert_eq!(c.get_json("connect/exit_on_failure").unwrap(), "false");
    }
}
