//! A minimal HTTP/1.1 client over `std::net::TcpStream`, enough to talk to the Zenoh
//! REST plugin as a browser or `curl` would: plain GETs (JSON arrays of samples) and
//! Server-Sent Event streams. Chunked transfer encoding is decoded; nothing else of
//! HTTP is attempted.

use anyhow::{bail, Context, Result};
use std::io::{BufRead, BufReader, Write};
use std::net::{Shutdown, TcpStream};
use std::sync::mpsc;
use std::time::Duration;

/// A complete response.
#[derive(Debug)]
pub struct Response {
    pub status: u16,
    /// Header names lower-cased.
    pub headers: Vec<(String, String)>,
    pub body: Vec<u8>,
}

impl Response {
    pub fn header(&self, name: &str) -> Option<&str> {
        self.headers
            .iter()
            .find(|(k, _)| k == name)
            .map(|(_, v)| v.as_str())
    }
    pub fn text(&self) -> String {
        String::from_utf8_lossy(&self.body).into_owned()
    }
}

fn request(addr: &str, path: &str, accept: &str, timeout: Duration) -> Result<TcpStream> {
    let stream = TcpStream::connect(addr).with_context(|| format!("connecting to {addr}"))?;
    stream.set_read_timeout(Some(timeout))?;
    stream.set_write_timeout(Some(timeout))?;
    let req = format!(
        "GET {path} HTTP/1.1\r\nHost: {addr}\r\nAccept: {accept}\r\nConnection: close\r\n\r\n"
    );
    (&stream)
        .write_all(req.as_bytes())
        .with_context(|| format!("sending GET {path} to {addr}"))?;
    Ok(stream)
}

/// Reads the status line and headers.
fn head(r: &mut impl BufRead, what: &str) -> Result<(u16, Vec<(String, String)>)> {
    let mut line = String::new();
    r.read_line(&mut line)
        .with_context(|| format!("reading the status line of {what}"))?;
    let status = line
        .split_whitespace()
        .nth(1)
        .and_then(|s| s.parse::<u16>().ok())
        .with_context(|| format!("{what}: not an HTTP status line: {line:?}"))?;
    let mut headers = Vec::new();
    loop {
        line.clear();
        r.read_line(&mut line)
            .with_context(|| format!("reading headers of {what}"))?;
        let l = line.trim_end();
        if l.is_empty() {
            break;
        }
        if let Some((k, v)) = l.split_once(':') {
            headers.push((k.trim().to_ascii_lowercase(), v.trim().to_string()));
        }
    }
    Ok((status, headers))
}

/// The body of a response, `chunked` or not, as it arrives: `sink` gets each piece.
fn body(r: &mut impl BufRead, chunked: bool, mut sink: impl FnMut(&[u8]) -> bool) -> Result<()> {
    if !chunked {
        let mut buf = [0u8; 8192];
        loop {
            let n = r.read(&mut buf)?;
            if n == 0 || !sink(&buf[..n]) {
                return Ok(());
            }
        }
    }
    let mut line = String::new();
    loop {
        line.clear();
        if r.read_line(&mut line)? == 0 {
            return Ok(());
        }
        let size = usize::from_str_radix(line.trim().split(';').next().unwrap_or(""), 16)
            .with_context(|| format!("bad chunk size line {line:?}"))?;
        if size == 0 {
            return Ok(());
        }
        let mut chunk = vec![0u8; size];
        r.read_exact(&mut chunk)?;
        let mut crlf = [0u8; 2];
        r.read_exact(&mut crlf)?;
        if !sink(&chunk) {
            return Ok(());
        }
    }
}

/// `GET http://<addr><path>` with the given `Accept`, read to the end.
pub fn get(addr: &str, path: &str, accept: &str, timeout: Duration) -> Result<Response> {
    let what = format!("GET http://{addr}{path}");
    let stream = request(addr, path, accept, timeout)?;
    let mut r = BufReader::new(stream);
    let (status, headers) = head(&mut r, &what)?;
    let chunked = headers
        .iter()
        .any(|(k, v)| k == "transfer-encoding" && v.contains("chunked"));
    let mut out = Vec::new();
    body(&mut r, chunked, |b| {
        out.extend_from_slice(b);
        true
    })
    .with_context(|| format!("reading the body of {what}"))?;
    Ok(Response {
        status,
        headers,
        body: out,
    })
}

/// `GET` with `Accept: application/json`, expecting 200 and a JSON body.
pub fn get_json(addr: &str, path: &str, timeout: Duration) -> Result<serde_json::Value> {
    let r = get(addr, path, "application/json", timeout)?;
    if r.status != 200 {
        bail!("GET http://{addr}{path}: status {}: {}", r.status, r.text());
    }
    serde_json::from_slice(&r.body)
        .with_context(|| format!("GET http://{addr}{path}: body is not JSON: {}", r.text()))
}

/// One Server-Sent Event.
#[derive(Clone, Debug)]
pub struct SseEvent {
    /// `event:` field (the REST plugin names events by sample kind: `PUT`, `DELETE`).
    pub event: String,
    /// `data:` lines joined with '\n'.
    pub data: String,
}

/// An open SSE stream; events arrive on a channel from a reader thread. Dropping it
/// closes the connection.
pub struct Sse {
    stream: TcpStream,
    rx: mpsc::Receiver<Result<SseEvent, String>>,
    pub content_type: String,
}

impl Sse {
    /// Opens `GET <path>` with `Accept: text/event-stream` and checks the response
    /// is an event stream.
    pub fn open(addr: &str, path: &str) -> Result<Sse> {
        let what = format!("SSE GET http://{addr}{path}");
        // No read timeout on the stream itself: events may be minutes apart.
        let stream = request(addr, path, "text/event-stream", Duration::from_secs(10))?;
        stream.set_read_timeout(None)?;
        let mut r = BufReader::new(stream.try_clone()?);
        let (status, headers) = head(&mut r, &what)?;
        let content_type = headers
            .iter()
            .find(|(k, _)| k == "content-type")
            .map(|(_, v)| v.clone())
            .unwrap_or_default();
        if status != 200 || !content_type.starts_with("text/event-stream") {
            bail!("{what}: status {status}, content-type {content_type:?}");
        }
        let chunked = headers
            .iter()
            .any(|(k, v)| k == "transfer-encoding" && v.contains("chunked"));
        let (tx, rx) = mpsc::channel();
        std::thread::spawn(move || {
            let mut pending = String::new();
            let res = body(&mut r, chunked, |b| {
                pending.push_str(&String::from_utf8_lossy(b));
                // Events end with a blank line.
                while let Some(end) = pending.find("\n\n") {
                    let block: String = pending.drain(..end + 2).collect();
                    let mut ev = SseEvent {
                        event: "message".into(),
                        data: String::new(),
                    };
                    let mut data = Vec::new();
                    for l in block.lines() {
                        if let Some(v) = l.strip_prefix("event:") {
                            ev.event = v.trim().to_string();
                        } else if let Some(v) = l.strip_prefix("data:") {
                            data.push(v.strip_prefix(' ').unwrap_or(v).to_string());
                        }
                    }
                    if data.is_empty() {
                        continue; // a comment or keep-alive
                    }
                    ev.data = data.join("\n");
                    if tx.send(Ok(ev)).is_err() {
                        return false;
                    }
                }
                true
            });
            let _ = tx.send(Err(match res {
                Ok(()) => "the server closed the event stream".to_string(),
                Err(e) => format!("reading the event stream: {e:#}"),
            }));
        });
        Ok(Sse {
            stream,
            rx,
            content_type,
        })
    }

    /// The next event, waiting at most `timeout`; `Ok(None)` on timeout.
    pub fn next(&self, timeout: Duration) -> Result<Option<SseEvent>> {
        match self.rx.recv_timeout(timeout) {
            Ok(Ok(e)) => Ok(Some(e)),
            Ok(Err(e)) => bail!("{e}"),
            Err(mpsc::RecvTimeoutError::Timeout) => Ok(None),
            Err(mpsc::RecvTimeoutError::Disconnected) => bail!("event stream reader ended"),
        }
    }
}

impl Drop for Sse {
    fn drop(&mut self) {
        let _ = self.stream.shutdown(Shutdown::Both);
    }
}

/// Polls `GET <path>` (a Zenoh `get` through the REST plugin) until it returns a
/// non-empty JSON array, and returns its first sample. Connection errors (a router not
/// up yet) are retried until `timeout`; `alive` is called between attempts and may
/// fail the wait early.
pub fn wait_first_sample(
    addr: &str,
    path: &str,
    timeout: Duration,
    mut alive: impl FnMut() -> Result<()>,
) -> Result<serde_json::Value> {
    let started = std::time::Instant::now();
    let mut last;
    loop {
        alive()?;
        match get_json(addr, path, Duration::from_secs(15)) {
            Ok(serde_json::Value::Array(a)) if !a.is_empty() => return Ok(a[0].clone()),
            Ok(v) => last = format!("answer {v}"),
            Err(e) => last = format!("{e:#}"),
        }
        if started.elapsed() > timeout {
            bail!("GET http://{addr}{path}: nothing within {timeout:?}; last: {last}");
        }
        std::thread::sleep(Duration::from_millis(500));
    }
}

/// Opens an SSE stream, retrying while the server is not accepting yet.
pub fn open_sse(addr: &str, path: &str, timeout: Duration) -> Result<Sse> {
    let started = std::time::Instant::now();
    loop {
        match Sse::open(addr, path) {
            Ok(s) => return Ok(s),
            Err(e) if started.elapsed() > timeout => {
                return Err(e.context(format!("no event stream within {timeout:?}")))
            }
            Err(_) => std::thread::sleep(Duration::from_millis(300)),
        }
    }
}

/// The next `PUT` sample's `(key, value)` from an SSE stream of the REST plugin,
/// waiting at most `timeout` in total.
pub fn next_put(sse: &Sse, timeout: Duration) -> Result<(String, serde_json::Value)> {
    let deadline = std::time::Instant::now() + timeout;
    loop {
        let left = deadline.saturating_duration_since(std::time::Instant::now());
        if left.is_zero() {
            bail!("no PUT sample on the event stream within {timeout:?}");
        }
        let Some(ev) = sse.next(left)? else { continue };
        if ev.event != "PUT" {
            continue;
        }
        let sample: serde_json::Value = serde_json::from_str(&ev.data)
            .with_context(|| format!("SSE data is not JSON: {}", ev.data))?;
        let key = sample["key"]
            .as_str()
            .with_context(|| format!("SSE sample without key: {sample}"))?
            .to_string();
        return Ok((key, sample["value"].clone()));
    }
}

/// Learner metrics from an SSE stream of `/polyc/<run>/metrics/learner/**` until one
/// satisfies `pred`, within `timeout` in total; panics naming `what` and the last
/// metrics seen.
pub fn wait_learner(
    sse: &Sse,
    run: &str,
    timeout: Duration,
    what: &str,
    mut pred: impl FnMut(&proto::status::LearnerMetrics) -> bool,
) -> proto::status::LearnerMetrics {
    let started = std::time::Instant::now();
    let mut last = None;
    loop {
        let left = timeout.saturating_sub(started.elapsed());
        let (key, value) = next_put(sse, left)
            .unwrap_or_else(|e| panic!("waiting for {what}: {e:#}; last learner metrics {last:?}"));
        assert!(
            key.starts_with(&format!("polyc/{run}/metrics/learner/")),
            "{key}"
        );
        let m: proto::status::LearnerMetrics = serde_json::from_value(value.clone())
            .unwrap_or_else(|e| panic!("learner metrics on {key} ({e}): {value}"));
        if pred(&m) {
            return m;
        }
        last = Some(m);
    }
}

/// Asks `GET /polyc/<run>/status` every 2 s until the run's status says `done`, within
/// `timeout`; panics with the last answer and `context()` (e.g. the learner's logs).
pub fn wait_done(
    addr: &str,
    run: &str,
    timeout: Duration,
    context: impl Fn() -> String,
) -> proto::status::RunStatus {
    wait_status(addr, run, timeout, "a `done` status", context, |st| {
        st.phase == proto::status::RunPhase::Done
    })
}

/// Asks `GET /polyc/<run>/status` every 2 s until `pred` holds of the answer, within
/// `timeout`; panics naming `what`, with the last answer and `context()`. The status is
/// a queryable the learner answers in every phase, so unlike a subscription it cannot
/// miss a learner that got ahead of the client.
pub fn wait_status(
    addr: &str,
    run: &str,
    timeout: Duration,
    what: &str,
    context: impl Fn() -> String,
    mut pred: impl FnMut(&proto::status::RunStatus) -> bool,
) -> proto::status::RunStatus {
    let path = format!("/polyc/{run}/status");
    let started = std::time::Instant::now();
    loop {
        let last = get_json(addr, &path, Duration::from_secs(15));
        if let Ok(serde_json::Value::Array(a)) = &last {
            if let Some(st) = a.first().and_then(|s| {
                serde_json::from_value::<proto::status::RunStatus>(s["value"].clone()).ok()
            }) {
                if pred(&st) {
                    return st;
                }
            }
        }
        assert!(
            started.elapsed() < timeout,
            "no status with {what} on {path} within {timeout:?}; last answer {last:?}\n{}",
            context()
        );
        std::thread::sleep(Duration::from_secs(2));
    }
}
