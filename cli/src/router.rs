//! `polyc router`: a Zenoh router with the REST plugin linked in.
//!
//! Why embed rather than ship the stock `zenohd`: there is no image registry here, so
//! the router must be built from source either way, and `zenohd` loads the REST plugin
//! as a shared library that has to be compiled with exactly the same rustc and zenoh
//! features as `zenohd` itself (a second full zenoh build in CI, and an ABI trap for
//! users). Linking the plugin statically into the `polyc` binary costs nothing extra:
//! one binary, one image, every role.

use crate::args::endpoint;
use anyhow::{anyhow, Context, Result};
use std::net::SocketAddr;
use std::path::PathBuf;

#[derive(clap::Args)]
pub struct RouterArgs {
    /// Endpoint to listen on (repeatable). Default: tcp/0.0.0.0:7447, unless
    /// --zenoh-config gives listen endpoints.
    #[arg(long, value_parser = endpoint)]
    listen: Vec<String>,
    /// Another router to connect to, e.g. tcp/10.0.0.5:7447 (repeatable).
    #[arg(long, value_parser = endpoint)]
    connect: Vec<String>,
    /// HTTP port of the REST plugin: a port (binds 0.0.0.0), IPv4:PORT, or `none` to
    /// disable it. Default: 8000, unless --zenoh-config sets plugins/rest/http_port, or
    /// enables access control (then: off, and only a loopback address is accepted).
    #[arg(long, value_parser = rest_http_port)]
    rest_http_port: Option<RestPort>,
    /// Answer multicast scouting (off by default, like every polyc role).
    #[arg(long)]
    scout: bool,
    /// A Zenoh JSON5 config file (TLS, access control, …); the flags above override it.
    #[arg(long)]
    zenoh_config: Option<PathBuf>,
}

#[derive(Clone, Debug, PartialEq)]
pub enum RestPort {
    Off,
    At(SocketAddr),
}

/// `8000` → 0.0.0.0:8000, `127.0.0.1:8000`, or `none`.
fn rest_http_port(s: &str) -> Result<RestPort, String> {
    if s.eq_ignore_ascii_case("none") {
        return Ok(RestPort::Off);
    }
    let addr = match s.parse::<u16>() {
        Ok(port) => SocketAddr::from(([0, 0, 0, 0], port)),
        Err(_) => s
            .parse::<SocketAddr>()
            .map_err(|_| format!("{s:?} is not a port, an IPv4:PORT address, or `none`"))?,
    };
    if addr.port() == 0 {
        return Err(format!(
            "{s:?}: port 0 would bind a random port that no client could find"
        ));
    }
    // The plugin's own parser splits at the first ':', so it cannot take IPv6 literals.
    if addr.is_ipv6() {
        return Err(format!(
            "{s:?}: the REST plugin takes a port or an IPv4:PORT address"
        ));
    }
    Ok(RestPort::At(addr))
}

impl RouterArgs {
    /// The Zenoh config: the file (if any), then router mode, endpoints, scouting and
    /// the REST plugin from the flags. Returns whether the REST plugin is wanted.
    fn config(&self) -> Result<(zenoh::Config, Option<String>)> {
        let listen = if self.listen.is_empty() && self.zenoh_config.is_none() {
            vec!["tcp/0.0.0.0:7447".to_string()]
        } else {
            self.listen.clone()
        };
        let mut c = proto::net::Endpoints {
            listen,
            connect: self.connect.clone(),
            mode: Some("router".into()),
            multicast_scouting: self.scout,
            config_file: self.zenoh_config.clone(),
        }
        .config()?;
        let set = |c: &mut zenoh::Config, k: &str, v: &str| -> Result<()> {
            c.insert_json5(k, v)
                .map_err(|e| anyhow!("{e}"))
                .with_context(|| format!("setting Zenoh config {k} = {v}"))
        };
        if self.scout {
            set(&mut c, "scouting/multicast/enabled", "true")?;
        }
        // The admin space lets a REST client ask the router who is connected
        // (`GET /@/local/router`), as with zenohd.
        set(&mut c, "adminspace/enabled", "true")?;
        let from_file = c
            .get_json("plugins/rest/http_port")
            .ok()
            .and_then(|s| serde_json::from_str::<serde_json::Value>(&s).ok())
            .filter(|v| !v.is_null());
        // The REST plugin's requests run on the router's own session, which access
        // control does not cover (it filters the links of remote sessions): REST on a
        // router with access control would hand every key, read and write, to anyone
        // who reaches the HTTP port. There it is off unless asked for, and only on a
        // loopback address.
        let acl = c
            .get_json("access_control/enabled")
            .is_ok_and(|v| v.trim() == "true");
        let rest = match (&self.rest_http_port, from_file) {
            (Some(RestPort::Off), _) => None,
            (Some(RestPort::At(a)), _) => Some(a.to_string()),
            (None, Some(v)) => Some(match v {
                serde_json::Value::String(s) => s,
                other => other.to_string(),
            }),
            (None, None) if acl => None,
            (None, None) => Some("0.0.0.0:8000".to_string()),
        };
        if let (true, Some(addr)) = (acl, &rest) {
            let loopback = addr
                .parse::<SocketAddr>()
                .is_ok_and(|a| a.ip().is_loopback());
            if !loopback {
                return Err(anyhow!(
                    "the REST plugin on {addr} would bypass the access control of {}: \
                     HTTP requests run inside the router, where access control does not \
                     apply. Bind it to 127.0.0.1:PORT or turn it off (--rest-http-port none)",
                    self.zenoh_config
                        .as_deref()
                        .map(|p| p.display().to_string())
                        .unwrap_or_else(|| "the Zenoh config".into())
                ));
            }
        }
        if let Some(addr) = &rest {
            set(
                &mut c,
                "plugins/rest/http_port",
                &serde_json::to_string(addr)?,
            )?;
        }
        Ok((c, rest))
    }
}

pub async fn run(a: RouterArgs, mut stop: tokio::sync::watch::Receiver<bool>) -> Result<()> {
    let (config, rest) = a.config()?;
    let listen = config
        .get_json("listen/endpoints")
        .unwrap_or_else(|_| "?".into());
    if let Some(addr) = &rest {
        // The plugin reports a bind failure only if it happens within 1 ms, and
        // otherwise just logs it and leaves the router running without HTTP: check
        // first, so a taken port is an error naming it.
        std::net::TcpListener::bind(addr.as_str())
            .with_context(|| format!("the REST plugin's HTTP address {addr} cannot be bound"))?;
    }
    let mut plugins = zenoh::internal::plugins::PluginsManager::static_plugins_only();
    if rest.is_some() {
        // Required: if the HTTP port cannot be bound, the router fails rather than
        // running without the REST interface a dashboard counts on.
        plugins.declare_static_plugin::<zenoh_plugin_rest::RestPlugin, &str>("rest", true);
    }
    // A required plugin that fails to start panics inside zenoh; turn that into an
    // error naming the port.
    let built = tokio::spawn(async move {
        zenoh::internal::runtime::RuntimeBuilder::new(config)
            .plugins_manager(plugins)
            .build()
            .await
    })
    .await;
    let mut runtime = match built {
        Ok(r) => r
            .map_err(|e| anyhow!("{e}"))
            .context("building the Zenoh router runtime")?,
        Err(e) => {
            return Err(anyhow!(
                "starting the router (REST plugin on {}): {}",
                rest.as_deref().unwrap_or("none"),
                panic_message(e)
            ))
        }
    };
    let session = zenoh::session::init(runtime.clone().into())
        .await
        .map_err(|e| anyhow!("{e}"))
        .context("opening the router's session")?;
    runtime
        .start()
        .await
        .map_err(|e| anyhow!("{e}"))
        .with_context(|| format!("starting the router (listen {})", listen))?;
    eprintln!(
        "polyc router {} up: listening on {}, REST plugin {}",
        session.zid(),
        listen,
        match &rest {
            Some(a) => format!("on http://{a}"),
            None => "off".into(),
        }
    );
    while !*stop.borrow() {
        if stop.changed().await.is_err() {
            break;
        }
    }
    eprintln!("polyc router: stopping");
    session
        .close()
        .await
        .map_err(|e| anyhow!("{e}"))
        .context("closing the router session")?;
    Ok(())
}

fn panic_message(e: tokio::task::JoinError) -> String {
    match e.try_into_panic() {
        Ok(p) => p
            .downcast_ref::<String>()
            .cloned()
            .or_else(|| p.downcast_ref::<&str>().map(|s| s.to_string()))
            .unwrap_or_else(|| "panicked".into()),
        Err(e) => e.to_string(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn args(file: &std::path::Path, rest: Option<RestPort>) -> RouterArgs {
        RouterArgs {
            listen: vec![],
            connect: vec![],
            rest_http_port: rest,
            scout: false,
            zenoh_config: Some(file.to_path_buf()),
        }
    }

    #[test]
    fn with_access_control_rest_is_off_or_on_loopback() {
        let file =
            std::env::temp_dir().join(format!("polyc-router-acl-{}.json5", std::process::id()));
        std::fs::write(
            &file,
            r#"{ mode: "router", access_control: { enabled: true, default_permission: "deny" } }"#,
        )
        .unwrap();
        let rest = |r: Option<RestPort>| args(&file, r).config().map(|(_, rest)| rest);
        assert_eq!(rest(None).unwrap(), None, "off by default");
        assert_eq!(rest(Some(RestPort::Off)).unwrap(), None);
        let lo = RestPort::At("127.0.0.1:9000".parse().unwrap());
        assert_eq!(rest(Some(lo)).unwrap().as_deref(), Some("127.0.0.1:9000"));
        let open = RestPort::At("0.0.0.0:9000".parse().unwrap());
        let e = format!("{:#}", rest(Some(open)).unwrap_err());
        assert!(
            e.contains("0.0.0.0:9000") && e.contains("access control"),
            "{e}"
        );
        // Without access control a file without a REST setting keeps the default.
        std::fs::write(&file, r#"{ mode: "router" }"#).unwrap();
        assert_eq!(rest(None).unwrap().as_deref(), Some("0.0.0.0:8000"));
        std::fs::remove_file(&file).unwrap();
    }

    #[test]
    fn rest_ports() {
        assert_eq!(rest_http_port("none"), Ok(RestPort::Off));
        assert_eq!(
            rest_http_port("8000"),
            Ok(RestPort::At("0.0.0.0:8000".parse().unwrap()))
        );
        assert_eq!(
            rest_http_port("127.0.0.1:9000"),
            Ok(RestPort::At("127.0.0.1:9000".parse().unwrap()))
        );
        for bad in ["0", "x", "70000", "[::1]:8000", "1.2.3.4"] {
            let e = rest_http_port(bad).unwrap_err();
            assert!(e.contains(bad), "{bad}: {e}");
        }
    }
}
