//! Headless Chromium driven over the Chrome DevTools Protocol, enough to test a web page
//! that never finishes loading (Server-Sent Events): navigate, evaluate JavaScript,
//! take a screenshot. `chromium --dump-dom` cannot do this: it dumps at the load event,
//! and `--virtual-time-budget` never expires while an event stream is open.
//!
//! The protocol runs over a WebSocket; this is a minimal client (text frames out, masked
//! as the standard requires; text, continuation, ping and close frames in) over
//! `std::net::TcpStream`, because no WebSocket crate is in the dependency tree.

use anyhow::{anyhow, bail, Context, Result};
use base64::Engine;
use serde_json::{json, Value};
use std::io::{BufRead, BufReader, Read, Write};
use std::net::TcpStream;
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// The Chromium binary: `$POLYC_CHROMIUM`, else `chromium` (Debian's package).
pub fn chromium_bin() -> String {
    std::env::var("POLYC_CHROMIUM").unwrap_or_else(|_| "chromium".into())
}

/// Whether `chromium --version` runs; the error says why not.
pub fn chromium_available() -> Result<String> {
    let bin = chromium_bin();
    let out = Command::new(&bin)
        .arg("--version")
        .output()
        .with_context(|| format!("running {bin} --version"))?;
    if !out.status.success() {
        bail!(
            "{bin} --version failed: {}",
            String::from_utf8_lossy(&out.stderr)
        );
    }
    Ok(String::from_utf8_lossy(&out.stdout).trim().to_string())
}

/// A headless Chromium with one page, killed on drop.
pub struct Browser {
    child: Child,
    ws: WebSocket,
    next_id: u64,
}

impl Browser {
    /// Starts Chromium with its profile in `profile_dir` (fresh, so no state leaks between
    /// runs) and a `width`×`height` window, and attaches to its page.
    pub fn launch(profile_dir: &Path, width: u32, height: u32) -> Result<Self> {
        std::fs::create_dir_all(profile_dir)?;
        let log = std::fs::File::create(profile_dir.join("chromium.stderr"))?;
        let mut child = Command::new(chromium_bin())
            .args([
                "--headless",
                // As root in a container there is no user namespace for the sandbox.
                "--no-sandbox",
                "--disable-gpu",
                "--disable-dev-shm-usage",
                "--no-first-run",
                "--no-default-browser-check",
                "--hide-scrollbars",
                "--remote-debugging-port=0",
                &format!("--window-size={width},{height}"),
                &format!("--user-data-dir={}", profile_dir.display()),
                "about:blank",
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::null())
            .stderr(log)
            .spawn()
            .with_context(|| format!("spawning {}", chromium_bin()))?;
        let port = match devtools_port(profile_dir, &mut child, Duration::from_secs(60)) {
            Ok(p) => p,
            Err(e) => {
                let _ = child.kill();
                let _ = child.wait();
                return Err(e);
            }
        };
        let ws = page_socket(port).and_then(|url| WebSocket::connect(&url));
        match ws {
            Ok(ws) => Ok(Self {
                child,
                ws,
                next_id: 1,
            }),
            Err(e) => {
                let _ = child.kill();
                let _ = child.wait();
                Err(e)
            }
        }
    }

    /// Sends one command and waits for its answer (events in between are skipped).
    pub fn call(&mut self, method: &str, params: Value) -> Result<Value> {
        let id = self.next_id;
        self.next_id += 1;
        self.ws
            .send(&json!({"id": id, "method": method, "params": params}).to_string())?;
        loop {
            let msg: Value = serde_json::from_str(&self.ws.recv()?)
                .with_context(|| format!("DevTools answer to {method} is not JSON"))?;
            if msg["id"] == id {
                if let Some(e) = msg.get("error") {
                    bail!("DevTools {method} failed: {e}");
                }
                return Ok(msg["result"].clone());
            }
        }
    }

    pub fn navigate(&mut self, url: &str) -> Result<()> {
        let r = self.call("Page.navigate", json!({ "url": url }))?;
        if let Some(e) = r.get("errorText") {
            bail!("navigating to {url}: {e}");
        }
        Ok(())
    }

    /// The value of a JavaScript expression in the page (JSON-serialisable values only).
    pub fn eval(&mut self, expression: &str) -> Result<Value> {
        let r = self.call(
            "Runtime.evaluate",
            json!({ "expression": expression, "returnByValue": true }),
        )?;
        if let Some(e) = r.get("exceptionDetails") {
            bail!("evaluating {expression}: {e}");
        }
        Ok(r["result"]["value"].clone())
    }

    /// A PNG of the page as it is now.
    pub fn screenshot(&mut self) -> Result<Vec<u8>> {
        let r = self.call("Page.captureScreenshot", json!({ "format": "png" }))?;
        let data = r["data"]
            .as_str()
            .ok_or_else(|| anyhow!("screenshot without data: {r}"))?;
        base64::engine::general_purpose::STANDARD
            .decode(data)
            .context("decoding the screenshot")
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// Chromium writes the port it chose to `<profile>/DevToolsActivePort`.
fn devtools_port(profile_dir: &Path, child: &mut Child, timeout: Duration) -> Result<u16> {
    let file: PathBuf = profile_dir.join("DevToolsActivePort");
    let deadline = Instant::now() + timeout;
    loop {
        if let Ok(s) = std::fs::read_to_string(&file) {
            if let Some(p) = s.lines().next().and_then(|l| l.trim().parse().ok()) {
                return Ok(p);
            }
        }
        if let Some(status) = child.try_wait()? {
            bail!(
                "chromium exited ({status}) before opening DevTools; see {}",
                profile_dir.join("chromium.stderr").display()
            );
        }
        if Instant::now() >= deadline {
            bail!("chromium wrote no {} within {timeout:?}", file.display());
        }
        std::thread::sleep(Duration::from_millis(100));
    }
}

/// The WebSocket URL of the browser's page target, from `GET /json/list`.
fn page_socket(port: u16) -> Result<String> {
    let addr = format!("127.0.0.1:{port}");
    let s = TcpStream::connect(&addr).with_context(|| format!("connecting to {addr}"))?;
    s.set_read_timeout(Some(Duration::from_secs(10)))?;
    write!(&s, "GET /json/list HTTP/1.1\r\nHost: {addr}\r\n\r\n")?;
    // DevTools keeps the connection open: read exactly Content-Length bytes.
    let mut r = BufReader::new(s);
    let mut length = None;
    loop {
        let mut line = String::new();
        r.read_line(&mut line)
            .context("reading DevTools /json/list")?;
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            if k.eq_ignore_ascii_case("content-length") {
                length = v.trim().parse::<usize>().ok();
            }
        }
    }
    let mut body = vec![0u8; length.ok_or_else(|| anyhow!("/json/list without Content-Length"))?];
    r.read_exact(&mut body)
        .context("reading DevTools /json/list")?;
    let targets: Vec<Value> = serde_json::from_slice(&body)
        .with_context(|| format!("/json/list: {}", String::from_utf8_lossy(&body)))?;
    targets
        .iter()
        .find(|t| t["type"] == "page")
        .and_then(|t| t["webSocketDebuggerUrl"].as_str())
        .map(str::to_string)
        .ok_or_else(|| anyhow!("no page target in {targets:?}"))
}

/// A client WebSocket (RFC 6455) carrying text messages.
struct WebSocket {
    reader: BufReader<TcpStream>,
    writer: TcpStream,
}

impl WebSocket {
    fn connect(url: &str) -> Result<Self> {
        let rest = url
            .strip_prefix("ws://")
            .ok_or_else(|| anyhow!("not a ws:// URL: {url}"))?;
        let (host, path) = rest.split_once('/').unwrap_or((rest, ""));
        let stream = TcpStream::connect(host).with_context(|| format!("connecting to {url}"))?;
        stream.set_read_timeout(Some(Duration::from_secs(30)))?;
        let mut writer = stream.try_clone()?;
        // The key's only job is to prove the server speaks WebSocket; any 16 bytes do.
        write!(
            writer,
            "GET /{path} HTTP/1.1\r\nHost: {host}\r\nUpgrade: websocket\r\nConnection: Upgrade\r\n\
             Sec-WebSocket-Key: cG9seWMtZGFzaGJvYXJkIQ==\r\nSec-WebSocket-Version: 13\r\n\r\n"
        )?;
        let mut reader = BufReader::new(stream);
        let mut status = String::new();
        reader.read_line(&mut status)?;
        if !status.starts_with("HTTP/1.1 101") {
            bail!("WebSocket upgrade to {url} refused: {}", status.trim());
        }
        loop {
            let mut line = String::new();
            reader.read_line(&mut line)?;
            if line == "\r\n" || line.is_empty() {
                break;
            }
        }
        Ok(Self { reader, writer })
    }

    fn frame(&mut self, opcode: u8, payload: &[u8]) -> Result<()> {
        let mut f = vec![0x80 | opcode];
        match payload.len() {
            n if n < 126 => f.push(0x80 | n as u8),
            n if n <= 0xffff => {
                f.push(0x80 | 126);
                f.extend_from_slice(&(n as u16).to_be_bytes());
            }
            n => {
                f.push(0x80 | 127);
                f.extend_from_slice(&(n as u64).to_be_bytes());
            }
        }
        // Clients must mask; the key need not be secret for a local test.
        let nanos = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .map(|d| d.subsec_nanos())
            .unwrap_or(0x5a5a_5a5a);
        let mask = nanos.to_be_bytes();
        f.extend_from_slice(&mask);
        f.extend(payload.iter().enumerate().map(|(i, b)| b ^ mask[i % 4]));
        self.writer
            .write_all(&f)
            .context("writing a WebSocket frame")
    }

    fn send(&mut self, text: &str) -> Result<()> {
        self.frame(0x1, text.as_bytes())
    }

    fn recv(&mut self) -> Result<String> {
        let mut message = Vec::new();
        loop {
            let mut h = [0u8; 2];
            self.reader
                .read_exact(&mut h)
                .context("reading a WebSocket frame")?;
            let (fin, opcode) = (h[0] & 0x80 != 0, h[0] & 0x0f);
            let len = match h[1] & 0x7f {
                126 => {
                    let mut b = [0u8; 2];
                    self.reader.read_exact(&mut b)?;
                    u16::from_be_bytes(b) as usize
                }
                127 => {
                    let mut b = [0u8; 8];
                    self.reader.read_exact(&mut b)?;
                    u64::from_be_bytes(b) as usize
                }
                n => n as usize,
            };
            let mask = if h[1] & 0x80 != 0 {
                let mut m = [0u8; 4];
                self.reader.read_exact(&mut m)?;
                Some(m)
            } else {
                None
            };
            let mut payload = vec![0u8; len];
            self.reader.read_exact(&mut payload)?;
            if let Some(m) = mask {
                payload
                    .iter_mut()
                    .enumerate()
                    .for_each(|(i, b)| *b ^= m[i % 4]);
            }
            match opcode {
                // Continuation, text, binary.
                0x0..=0x2 => message.extend_from_slice(&payload),
                0x8 => bail!("DevTools closed the WebSocket"),
                0x9 => {
                    self.frame(0xA, &payload)?;
                    continue;
                }
                _ => continue,
            }
            if fin {
                return String::from_utf8(message).context("WebSocket text is not UTF-8");
            }
        }
    }
}
