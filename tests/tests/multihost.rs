//! Roles on three separate networks joined only by the router
//! (`deploy/multihost/docker-compose.yml`): the learner and the certifier on network
//! a, actor-b on b, actor-c on c. Training proceeds on both actors' transitions, the
//! policy version grows and certificates arrive — and the learner, although it
//! listens, cannot be reached from b or c (while it can from a), so everything went
//! through the router.
//!
//! Needs Docker and docker-compose: outside CI a machine without them skips with a
//! message; under `CI=true` the test fails instead.

use polyc_tests::compose::{check, run_timeout, ComposeRun};
use polyc_tests::http::{self, open_sse, wait_learner};
use polyc_tests::*;
use proto::status::Certificate;
use std::process::Command;
use std::time::Duration;

#[test]
fn actors_on_other_networks_train_through_the_router() {
    let Some(ComposeRun {
        run, rest, cluster, ..
    }) = ComposeRun::prepare(
        "actors_on_other_networks_train_through_the_router",
        "multihost",
        "deploy/multihost/docker-compose.yml",
        &[
            ("POLYC_BATCH_SIZE", "1024".into()),
            ("POLYC_N_STEPS", "256".into()),
            ("POLYC_CHECKPOINT_EVERY", "2".into()),
            ("POLYC_CERT_GRID", "51x51".into()),
            ("POLYC_MC_TRIALS", "100".into()),
        ],
    )
    else {
        return;
    };
    let dir = TestDir::new("multihost");
    let long = Duration::from_secs(180);
    cluster.run(&["up", "-d"], long).unwrap();

    // Each container is on the networks the file says, and only those.
    let networks = |service: &str| -> (String, Vec<String>) {
        let ids = cluster.containers(service).unwrap();
        assert_eq!(ids.len(), 1, "{service}: {ids:?}");
        let nets = cluster
            .inspect(
                &ids[0],
                "{{range $k, $v := .NetworkSettings.Networks}}{{$k}} {{end}}",
            )
            .unwrap();
        let mut nets: Vec<String> = nets.split_whitespace().map(String::from).collect();
        nets.sort();
        (ids[0].clone(), nets)
    };
    let net = |n: &str| format!("{run}_{n}");
    let (learner_id, learner_nets) = networks("learner");
    assert_eq!(learner_nets, [net("a")]);
    assert_eq!(networks("certifier").1, [net("a")]);
    assert_eq!(networks("actor-b").1, [net("b")]);
    assert_eq!(networks("actor-c").1, [net("c")]);
    assert_eq!(networks("router").1, [net("a"), net("b"), net("c")]);

    // Training proceeds on both actors' data, version after version.
    let sse = open_sse(&rest, &format!("/polyc/{run}/metrics/learner/**"), long).unwrap();
    let mut versions = Vec::new();
    let last = wait_learner(
        &sse,
        &run,
        long,
        "four updates with both actors seen",
        |m| {
            versions.push(m.policy_version);
            m.workers_seen == ["actor-b", "actor-c"] && versions.len() >= 4
        },
    );
    assert!(
        versions.windows(2).all(|w| w[1] > w[0]),
        "policy versions do not grow: {versions:?}"
    );
    assert_eq!(last.dropped_malformed, 0, "{last:?}");
    drop(sse);

    // Certificates arrive (through the router's REST plugin).
    let sample = http::wait_first_sample(
        &rest,
        &format!("/polyc/{run}/certificates/**"),
        long,
        || Ok(()),
    )
    .unwrap();
    let cert: Certificate = serde_json::from_value(sample["value"].clone())
        .unwrap_or_else(|e| panic!("certificate JSON ({e}): {sample}"));
    assert_eq!(cert.run, run);

    // The learner listens on 7447 at its address on network a. A one-off actor
    // connecting straight there succeeds from network a (the probe works, the
    // endpoint is real) and fails from b and c (no route): the actors on b and c can
    // only have reached the learner through the router.
    let learner_ip = cluster
        .inspect(
            &learner_id,
            &format!(
                "{{{{(index .NetworkSettings.Networks \"{}\").IPAddress}}}}",
                net("a")
            ),
        )
        .unwrap();
    assert!(
        !learner_ip.is_empty(),
        "no address for the learner on {}",
        net("a")
    );
    // A client that gives up after 5 s instead of retrying forever.
    let probe_cfg = dir.path().join("probe.json5");
    std::fs::write(
        &probe_cfg,
        r#"{ mode: "client", connect: { timeout_ms: 5000, exit_on_failure: true },
             scouting: { multicast: { enabled: false } } }"#,
    )
    .unwrap();
    let probe = |network: &str, worker: &str| {
        let mut c = Command::new("docker");
        c.args(["run", "--rm", "--network", &net(network)])
            .arg("-v")
            .arg(format!("{}:/probe.json5:ro", probe_cfg.display()))
            .args(["polyc:latest", "actor", "--run", &run, "--worker", worker])
            .args(["--connect", &format!("tcp/{learner_ip}:7447")])
            .args(["--zenoh-config", "/probe.json5", "--max-segments", "1"])
            .args(["--n-envs", "1", "--n-steps", "64"]);
        run_timeout(c, Duration::from_secs(120)).unwrap()
    };
    let from_a = probe("a", "probe-a");
    let summary = check(from_a, "a probe actor on network a").unwrap();
    let summary: serde_json::Value = serde_json::from_str(summary.trim())
        .unwrap_or_else(|e| panic!("probe on a: stdout is not its summary ({e}): {summary}"));
    assert_eq!(summary["batches_sent"], 1, "{summary}");
    for network in ["b", "c"] {
        let out = probe(network, &format!("probe-{network}"));
        let stderr = String::from_utf8_lossy(&out.stderr);
        assert!(
            !out.status.success() && stderr.contains("Unable to connect"),
            "an actor on network {network} reached the learner at {learner_ip} directly \
             ({}):\n{stderr}",
            out.status
        );
    }
}
