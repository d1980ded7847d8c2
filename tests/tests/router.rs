//! `polyc router`: a learner, a certifier and an actor connect to it with nothing but
//! `--connect`, as the README shows (no other links between them; they become Zenoh
//! clients), and a plain HTTP client reads the run through the
//! router's REST plugin the way a browser dashboard does: a `GET` of the certificates
//! and a Server-Sent Event stream of the metrics.

use polyc_tests::http::{self, Sse};
use polyc_tests::*;
use std::time::{Duration, Instant};

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn roles_through_the_router_and_its_rest_plugin() {
    let mut c = Cluster::builder("router").router().start().await;
    let (run, rest) = (c.run.clone(), c.rest().to_string());

    // Subscribe before anything publishes, so the first update's metrics are seen.
    let sse = Sse::open(&rest, &format!("/polyc/{run}/metrics/**")).unwrap();

    // What the README's router commands give each role: `--connect` and nothing else.
    // (As Zenoh peers that listen nowhere, a learner and an actor behind a router never
    // heard each other; a process that only connects defaults to client mode.)
    c.start_learner(
        "learner",
        &["--batch-size", "1024", "--checkpoint-every", "1"],
    )
    .await;
    c.start_certifier(&QUICK_CERTIFIER).await;
    // What the README promises a new worker needs: nothing but --connect.
    c.start_actor(
        "w0",
        &[
            "--seed",
            "1",
            "--n-envs",
            "2",
            "--n-steps",
            "256",
            "--max-wait-ms",
            "500",
        ],
    );

    // The metrics stream: `event: PUT` samples whose `value` is the metrics JSON itself
    // (the plugin parses application/json payloads), keyed by the publisher's key.
    let started = Instant::now();
    let mut learner_versions = Vec::new();
    let mut actor_seen = false;
    while learner_versions.len() < 2 || !actor_seen {
        for p in c.all() {
            p.check_alive().unwrap();
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "within 60 s the SSE stream brought learner versions {learner_versions:?}, \
             actor metrics seen: {actor_seen}\n{}",
            c.reports()
        );
        let Some(ev) = sse.next(Duration::from_millis(500)).unwrap() else {
            continue;
        };
        assert_eq!(ev.event, "PUT", "{ev:?}");
        let sample: serde_json::Value = serde_json::from_str(&ev.data)
            .unwrap_or_else(|e| panic!("SSE data is not JSON ({e}): {}", ev.data));
        assert_eq!(sample["encoding"], "application/json", "{sample}");
        let key = sample["key"].as_str().expect("sample.key");
        let value = &sample["value"];
        if key.starts_with(&format!("polyc/{run}/metrics/learner/")) {
            let m: proto::status::LearnerMetrics = serde_json::from_value(value.clone())
                .unwrap_or_else(|e| panic!("learner metrics value ({e}): {sample}"));
            assert_eq!(m.run, run);
            learner_versions.push(m.policy_version);
            if m.policy_version >= 1 {
                assert_eq!(m.workers_seen, ["w0"], "{m:?}");
            }
        } else if key == format!("polyc/{run}/metrics/actor/w0") {
            let m: proto::status::ActorMetrics = serde_json::from_value(value.clone())
                .unwrap_or_else(|e| panic!("actor metrics value ({e}): {sample}"));
            assert_eq!(m.worker, "w0");
            actor_seen = true;
        } else if key.starts_with(&format!("polyc/{run}/metrics/eval/")) {
            // The learner's evaluation after every update (its schema has its own test).
            let m: proto::status::EvalMetrics = serde_json::from_value(value.clone())
                .unwrap_or_else(|e| panic!("eval metrics value ({e}): {sample}"));
            assert_eq!(m.run, run);
        } else {
            panic!("unexpected key {key} on the metrics stream: {sample}");
        }
    }
    assert!(
        learner_versions.windows(2).all(|w| w[1] > w[0]),
        "learner versions on the stream do not rise: {learner_versions:?}"
    );

    // The certificates: a GET is a Zenoh `get` on the key expression, answered by the
    // certifier with its latest certificate, returned as a JSON array of samples.
    let path = format!("/polyc/{run}/certificates/**");
    let started = Instant::now();
    let cert = loop {
        for p in c.all() {
            p.check_alive().unwrap();
        }
        let body = http::get_json(&rest, &path, Duration::from_secs(15)).unwrap();
        let samples = body
            .as_array()
            .unwrap_or_else(|| panic!("GET {path} is not a JSON array: {body}"));
        if let Some(s) = samples.first() {
            break s.clone();
        }
        assert!(
            started.elapsed() < Duration::from_secs(60),
            "no certificate through GET {path} within 60 s\n{}",
            c.reports()
        );
        tokio::time::sleep(Duration::from_millis(500)).await;
    };
    assert_eq!(cert["encoding"], "application/json", "{cert}");
    let parsed: proto::status::Certificate = serde_json::from_value(cert["value"].clone())
        .unwrap_or_else(|e| panic!("the certificate value does not parse ({e}): {cert}"));
    assert_eq!(parsed.run, run);
    assert_eq!(
        cert["key"],
        format!("polyc/{run}/certificates/{}", parsed.checkpoint_version),
        "{cert}"
    );
    assert!(matches!(
        parsed.verdict.as_str(),
        "validated" | "not_validated"
    ));
    // The latest certificate is either pass of the default `both` mode: the sampled
    // check on the `--grid` it was given, or the proof, whose `grid` is its initial
    // paving (32 boxes per axis by default).
    match parsed.soundness.as_str() {
        "heuristic" => assert_eq!(parsed.grid, [51, 51], "{cert}"),
        "sound" => {
            assert_eq!(parsed.method, "branch-and-bound", "{cert}");
            assert_eq!(parsed.grid, [32, 32], "{cert}");
        }
        other => panic!("soundness {other:?}: {cert}"),
    }

    // The router's admin space (through REST, as zenohd's) lists the three roles'
    // sessions, all three as clients.
    let local = http::get_json(&rest, "/@/local/router", Duration::from_secs(5)).unwrap();
    let sessions = local[0]["value"]["sessions"]
        .as_array()
        .unwrap_or_else(|| panic!("admin space without sessions: {local}"));
    let count = |w: &str| sessions.iter().filter(|s| s["whatami"] == w).count();
    assert!(
        count("client") == 3 && count("peer") == 0,
        "router sessions: {local}"
    );

    // SIGTERM stops the router cleanly.
    drop(sse);
    let router = c.proc("router");
    router.stop_cleanly(Duration::from_secs(15)).await;
}

#[test]
fn bad_router_flags_are_named() {
    let dir = TestDir::new("router-flags");
    for (args, needle) in [
        (&["router", "--rest-http-port", "eighty"][..], "eighty"),
        (&["router", "--rest-http-port", "0"][..], "\"0\""),
        (&["router", "--listen", "tcp/0.0.0.0"][..], "tcp/0.0.0.0"),
    ] {
        let out = run_polyc(dir.path(), args, Duration::from_secs(20));
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "polyc {args:?}:\n{stderr}");
        assert!(stderr.contains(needle), "polyc {args:?}:\n{stderr}");
    }
    // A taken HTTP port is an error naming it, not a router without REST.
    let taken = std::net::TcpListener::bind("127.0.0.1:0").unwrap();
    let addr = taken.local_addr().unwrap().to_string();
    let zport = free_port();
    let out = run_polyc(
        dir.path(),
        &[
            "router",
            "--listen",
            &endpoint(zport),
            "--rest-http-port",
            &addr,
        ],
        Duration::from_secs(20),
    );
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(stderr.contains(&addr), "{stderr}");
}
