//! What a real learner and a real actor publish on `metrics/learner/<id>` and
//! `metrics/actor/<worker>` validates against `docs/metrics.schema.json` (the schema
//! `docs/topics.md` promises dashboards), with `application/json` encoding.

use polyc_tests::*;
use proto::schema::{validate, validate_def};
use serde_json::Value;
use std::time::Duration;

const SCHEMA: &str = include_str!("../../docs/metrics.schema.json");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn learner_and_actor_metrics_validate_against_the_documented_schema() {
    let schema: Value = serde_json::from_str(SCHEMA).expect("the schema is valid JSON");
    let dir = TestDir::new("metrics-schema");
    let run = unique_run("mschema");
    let port = free_port();
    let ep = endpoint(port);
    let runs = dir.path().join("runs");
    let mut learner = Proc::spawn(
        "learner",
        dir.path(),
        &[
            "learner",
            "--run",
            &run,
            "--listen",
            &ep,
            "--runs-dir",
            runs.to_str().unwrap(),
            "--batch-size",
            "2048",
        ],
    );
    wait_listening(port, Duration::from_secs(20), &mut [&mut learner])
        .await
        .unwrap();
    let session = client_session(port).await.unwrap();
    let sub = subscribe(&session, &format!("polyc/{run}/metrics/**"))
        .await
        .unwrap();
    let mut actor = Proc::spawn(
        "actor",
        dir.path(),
        &[
            "actor",
            "--run",
            &run,
            "--worker",
            "w0",
            "--connect",
            &ep,
            "--n-envs",
            "2",
            "--n-steps",
            "1024",
            "--max-wait-ms",
            "500",
        ],
    );

    // Until both roles have published, the learner three updates, the last with a mean
    // return (not null).
    let (mut learner_ok, mut actor_ok) = (false, false);
    let mut checked = 0;
    let mut learner_updates = 0;
    let deadline = std::time::Instant::now() + Duration::from_secs(90);
    while !(learner_ok && actor_ok) {
        assert!(
            std::time::Instant::now() < deadline,
            "learner metrics seen: {learner_ok}, actor metrics seen: {actor_ok}\n{}",
            reports(&[&learner, &actor])
        );
        learner.check_alive().unwrap();
        actor.check_alive().unwrap();
        let Ok(Ok(sample)) =
            tokio::time::timeout(Duration::from_millis(500), sub.recv_async()).await
        else {
            continue;
        };
        let key = sample.key_expr().as_str().to_string();
        assert_eq!(sample.encoding().to_string(), "application/json", "{key}");
        let v: Value = serde_json::from_slice(&sample.payload().to_bytes())
            .unwrap_or_else(|e| panic!("{key} is not JSON: {e}"));
        let (def, other) =
            if key == format!("polyc/{run}/metrics/learner/learner-{}", learner.pid()) {
                learner_updates += 1;
                learner_ok = learner_updates >= 3 && !v["mean_return"].is_null();
                ("learner", "actor")
            } else if key == format!("polyc/{run}/metrics/actor/w0") {
                actor_ok = true;
                ("actor", "learner")
            } else {
                panic!("unexpected metrics key {key}: {v}");
            };
        let errors = validate(&schema, &v);
        assert!(errors.is_empty(), "{key}: {errors:#?}\n{v:#}");
        let errors = validate_def(&schema, def, &v);
        assert!(errors.is_empty(), "{key} as {def}: {errors:#?}\n{v:#}");
        // The two definitions are distinct: the schema says which payload is which.
        assert!(
            !validate_def(&schema, other, &v).is_empty(),
            "{key} also passes as {other}"
        );
        checked += 1;
    }
    eprintln!("{checked} metrics messages validated");
}
