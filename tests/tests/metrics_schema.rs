//! What a real learner and a real actor publish on `metrics/learner/<id>` and
//! `metrics/actor/<worker>` validates against `docs/metrics.schema.json` (the schema
//! `docs/topics.md` promises dashboards), with `application/json` encoding.

use polyc_tests::schema::{validate, validate_def};
use polyc_tests::*;
use serde_json::Value;
use std::time::Duration;

const SCHEMA: &str = include_str!("../../docs/metrics.schema.json");
const STATUS_SCHEMA: &str = include_str!("../../docs/status.schema.json");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn learner_and_actor_metrics_validate_against_the_documented_schema() {
    let schema: Value = serde_json::from_str(SCHEMA).expect("the schema is valid JSON");
    let mut c = Cluster::builder("metrics-schema")
        .learner(&["--batch-size", "2048"])
        .start()
        .await;
    let run = c.run.clone();
    let session = c.client().await;
    let sub = c.subscribe(&session, "metrics/**").await;
    c.start_actor("w0", &QUICK_ACTOR);
    let learner_pid = c.proc("learner").pid();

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
            c.reports()
        );
        for p in c.all() {
            p.check_alive().unwrap();
        }
        let Ok(Ok(sample)) =
            tokio::time::timeout(Duration::from_millis(500), sub.recv_async()).await
        else {
            continue;
        };
        let key = sample.key_expr().as_str().to_string();
        assert_eq!(sample.encoding().to_string(), "application/json", "{key}");
        let v: Value = serde_json::from_slice(&sample.payload().to_bytes())
            .unwrap_or_else(|e| panic!("{key} is not JSON: {e}"));
        let (def, other) = if key == format!("polyc/{run}/metrics/learner/learner-{learner_pid}") {
            learner_updates += 1;
            learner_ok = learner_updates >= 3 && !v["mean_return"].is_null();
            ("learner", "actor")
        } else if key == format!("polyc/{run}/metrics/actor/w0") {
            actor_ok = true;
            ("actor", "learner")
        } else if key == format!("polyc/{run}/metrics/eval/learner-{learner_pid}") {
            // The learner's evaluation after every update.
            ("eval", "learner")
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

/// `polyc up` publishes its deterministic evaluation after every update on
/// `metrics/eval/learner-0` (the learning curve when every training episode starts uniformly
/// over the domain, as by default); each message validates as `$defs/eval` only, and
/// the last one is the evaluation of the final policy version.
#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn up_evaluations_validate_against_the_documented_schema() {
    let schema: Value = serde_json::from_str(SCHEMA).expect("the schema is valid JSON");
    let mut c = Cluster::builder("eval-schema")
        .up(&[
            &["--critic-polish-updates", "0", "--max-env-steps", "16384"][..],
            &["--eval-episodes", "10"],
            &QUICK_CERTIFIER,
        ]
        .concat())
        .start()
        .await;
    let (run, runs) = (c.run.clone(), c.runs.clone());
    let session = c.client().await;
    let sub = c.subscribe(&session, "metrics/eval/**").await;
    let status_sub = c.subscribe(&session, "status").await;
    let mut up = c.take("up");
    let status_schema: Value = serde_json::from_str(STATUS_SCHEMA).unwrap();
    let mut phases: Vec<String> = Vec::new();
    let mut seen: Vec<Value> = Vec::new();
    let deadline = std::time::Instant::now() + Duration::from_secs(120);
    while up.exited().is_none() {
        assert!(std::time::Instant::now() < deadline, "{}", up.report());
        // Every status message validates against docs/status.schema.json.
        while let Ok(Some(st)) = status_sub.try_recv() {
            assert_eq!(st.encoding().to_string(), "application/json");
            let v: Value = serde_json::from_slice(&st.payload().to_bytes()).unwrap();
            let errors = validate(&status_schema, &v);
            assert!(errors.is_empty(), "status: {errors:#?}\n{v:#}");
            let phase = v["phase"].as_str().unwrap().to_string();
            if phases.last() != Some(&phase) {
                phases.push(phase);
            }
        }
        let Ok(Ok(sample)) =
            tokio::time::timeout(Duration::from_millis(200), sub.recv_async()).await
        else {
            continue;
        };
        let key = sample.key_expr().as_str().to_string();
        assert_eq!(key, format!("polyc/{run}/metrics/eval/learner-0"));
        assert_eq!(sample.encoding().to_string(), "application/json", "{key}");
        let v: Value = serde_json::from_slice(&sample.payload().to_bytes()).unwrap();
        let errors = validate_def(&schema, "eval", &v);
        assert!(errors.is_empty(), "{key}: {errors:#?}\n{v:#}");
        assert!(validate(&schema, &v).is_empty(), "{v:#}");
        for other in ["learner", "actor"] {
            assert!(
                !validate_def(&schema, other, &v).is_empty(),
                "passes as {other}"
            );
        }
        assert_eq!(v["run"], run.as_str());
        assert_eq!(v["episodes"], 10);
        seen.push(v);
    }
    assert!(up.exited().is_some_and(|s| s.success()), "{}", up.report());
    while let Ok(Some(st)) = status_sub.try_recv() {
        let v: Value = serde_json::from_slice(&st.payload().to_bytes()).unwrap();
        assert!(validate(&status_schema, &v).is_empty(), "{v:#}");
        let phase = v["phase"].as_str().unwrap().to_string();
        if phases.last() != Some(&phase) {
            phases.push(phase);
        }
    }
    // No polish (--critic-polish-updates 0): training, then certifying, then done.
    assert_eq!(
        phases,
        ["training", "certifying", "done"],
        "{}",
        up.report()
    );
    // Some of the early messages may have gone out before we subscribed; the rest are
    // one per update, in order, ending with the final version.
    assert!(
        seen.len() >= 2,
        "{} evaluations seen:\n{}",
        seen.len(),
        up.report()
    );
    let versions: Vec<u64> = seen
        .iter()
        .map(|v| v["policy_version"].as_u64().unwrap())
        .collect();
    assert!(
        versions.windows(2).all(|w| w[1] == w[0] + 1),
        "{versions:?}"
    );
    let summary: Value = serde_json::from_str(
        &std::fs::read_to_string(runs.join(&run).join("summary.json")).unwrap(),
    )
    .unwrap();
    assert_eq!(
        versions.last().copied(),
        summary["policy_version"].as_u64(),
        "{summary}"
    );
}
