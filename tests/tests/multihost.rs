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
use polyc_tests::http;
use polyc_tests::*;
use proto::status::{Certificate, LearnerMetrics};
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
        // The run's own batch and segments (the defaults): it trains to `done`, and
        // smaller batches would only mean more evaluations per env step.
        &[
            ("POLYC_CHECKPOINT_EVERY", "2".into()),
            // Pendulum solves in about 15 000 env steps, in a second or two, so the
            // partition and the heal below (about 15 s: Zenoh's 10 s lease, then a
            // reconnect) happen while the critic polishes, and need its updates to go
            // on until actor-b is back. 160 updates take about 30 s on an idle machine
            // and longer on a busy one (the lease does not); the default 80 is too
            // close, and 320 made the test outlive its bound on a busy CI machine.
            ("POLYC_POLISH_UPDATES", "160".into()),
            ("POLYC_CERT_GRID", "51x51".into()),
            ("POLYC_MC_TRIALS", "100".into()),
            // Pendulum's proof takes seconds here, but an unlucky critic can run the
            // level search to its limit: the test's run must end within its bound.
            ("POLYC_SOUND_TIME_LIMIT_S", "60".into()),
        ],
    )
    else {
        return;
    };
    let dir = TestDir::new("multihost");
    let long = Duration::from_secs(180);
    // Where the time went, on stderr: a timed-out run shows it.
    let started = std::time::Instant::now();
    let phase = |what: &str| eprintln!("[{:6.1} s] {what}", started.elapsed().as_secs_f64());
    cluster.run(&["up", "-d"], long).unwrap();
    phase("the cluster is up");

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

    // A partition: actor-b loses its network for longer than Zenoh's 10 s lease, so
    // the router and the learner drop it (its token goes), while actor-c trains on.
    // Healed, actor-b reconnects by itself, with no restart: its token is back and the
    // learner lists it among the live workers again.
    let metrics_sse =
        http::open_sse(&rest, &format!("/polyc/{run}/metrics/learner/**"), long).unwrap();
    let next_metrics = |what: &str, timeout: Duration, want: &dyn Fn(&LearnerMetrics) -> bool| {
        http::wait_learner(&metrics_sse, &run, timeout, what, want)
    };
    let both = |m: &LearnerMetrics| m.workers_seen == ["actor-b", "actor-c"];
    next_metrics("an update with both actors", long, &both);
    phase("an update with both actors");
    let (actor_b, _) = networks("actor-b");
    let docker_network = |verb: &str| {
        let mut c = Command::new("docker");
        c.args(["network", verb, &net("b"), &actor_b]);
        check(run_timeout(c, Duration::from_secs(60)).unwrap(), verb).unwrap();
    };
    docker_network("disconnect");
    phase("actor-b disconnected");
    let cut = next_metrics(
        "an update after actor-b's lease expired (actor-c alone)",
        Duration::from_secs(60),
        &|m| m.workers_seen == ["actor-c"],
    );
    let during = next_metrics(
        "another update during the partition",
        Duration::from_secs(60),
        &|m| m.policy_version > cut.policy_version,
    );
    assert_eq!(during.workers_seen, ["actor-c"], "{during:?}");
    phase("two updates with actor-c alone");
    docker_network("connect");
    let healed = next_metrics(
        "an update after the heal with actor-b back",
        Duration::from_secs(90),
        &both,
    );
    assert!(healed.policy_version > during.policy_version, "{healed:?}");
    assert_eq!(healed.dropped_malformed, 0, "{healed:?}");
    assert_eq!(healed.dropped_duplicate, 0, "{healed:?}");
    drop(metrics_sse);
    phase("an update with actor-b back");

    // The run trains on both actors' data to its end (solved, polished, certified), as
    // on one machine: its status says done, and its metrics show both actors, version
    // after version.
    // Bounded well inside nextest's limit for this test (.config/nextest.toml), so a
    // run that does not finish fails here, with the learner's log.
    let status = http::wait_done(&rest, &run, Duration::from_secs(360), || {
        cluster.logs(Some("learner"))
    });
    let summary = status.summary.expect("a done status carries the summary");
    phase(&format!(
        "the run is done: solved at {:?} env steps ({:?} s), {} env steps and {} updates \
         in {:.1} s",
        summary.solved_at_env_steps,
        summary.solved_at_wall_s,
        summary.env_steps,
        summary.updates,
        summary.wall_s
    ));
    assert!(summary.solved, "{summary:#?}");
    assert_eq!(summary.dropped_malformed, 0, "{summary:#?}");
    let metrics = dir.path().join("metrics.jsonl");
    let mut cp = Command::new("docker");
    cp.args(["cp", &format!("{learner_id}:/runs/{run}/metrics.jsonl")])
        .arg(&metrics);
    check(run_timeout(cp, long).unwrap(), "docker cp metrics.jsonl").unwrap();
    let lines: Vec<LearnerMetrics> = std::fs::read_to_string(&metrics)
        .unwrap()
        .lines()
        .map(|l| serde_json::from_str(l).unwrap_or_else(|e| panic!("metrics line ({e}): {l}")))
        .collect();
    let versions: Vec<u64> = lines.iter().map(|m| m.policy_version).collect();
    assert!(
        versions.windows(2).all(|w| w[1] > w[0]),
        "policy versions do not grow: {versions:?}"
    );
    assert!(
        lines
            .iter()
            .filter(|m| m.workers_seen == ["actor-b", "actor-c"])
            .count()
            >= 4,
        "fewer than four updates saw both actors: {:?}",
        lines.iter().map(|m| &m.workers_seen).collect::<Vec<_>>()
    );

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
            // The run is done by now: a probe that reaches the learner hears so and exits.
            .args(["--zenoh-config", "/probe.json5", "--max-segments", "1"])
            .arg("--exit-when-done")
            .args(["--n-envs", "1", "--n-steps", "64"]);
        run_timeout(c, Duration::from_secs(120)).unwrap()
    };
    phase("a certificate arrived through the router");
    let from_a = probe("a", "probe-a");
    let stderr = String::from_utf8_lossy(&from_a.stderr).into_owned();
    check(from_a, "a probe actor on network a").unwrap();
    assert!(
        stderr.contains("the run is done"),
        "the probe on network a did not hear the learner's status:\n{stderr}"
    );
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
    phase("the probes: a reaches the learner, b and c do not");
}
