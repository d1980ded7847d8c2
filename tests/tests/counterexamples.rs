//! Counterexamples train the critic: a real learner, fed by a real actor, takes in a
//! counterexample set published on `polyc/<run>/counterexamples/<version>` (as the
//! certifier publishes it), adds it to the critic's risk of its next updates, and drops
//! and counts the malformed ones.

use polyc_tests::schema::validate_def;
use polyc_tests::*;
use proto::status::{CounterexampleSet, LearnerMetrics};
use std::time::Duration;
use zenoh::bytes::Encoding;

const SCHEMA: &str = include_str!("../../docs/metrics.schema.json");

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn counterexamples_reach_the_critics_risk_and_garbage_is_counted() {
    let mut c = Cluster::builder("counterexamples")
        .learner(&[
            "--batch-size",
            "2048",
            "--counterexample-weight",
            "2",
            "--fixed-point-weight",
            "0.5",
        ])
        .start()
        .await;
    let run = c.run.clone();
    let session = c.client().await;
    let metrics = c.subscribe(&session, "metrics/learner/*").await;
    // The learner declares its subscribers before its liveliness token.
    c.wait_alive(&session, "learner", 1).await;

    let set = CounterexampleSet {
        run: run.clone(),
        env: "pendulum".into(),
        checkpoint_version: 0,
        states: vec![
            vec![0.5, -1.75],
            vec![-0.48, 1.6],
            vec![2.9, 7.5],
            // An angle one turn round: wrapped, not refused.
            vec![3.0 + std::f64::consts::TAU, 0.0],
            vec![-3.1, -8.0],
        ],
        fixed_points: vec![vec![0.4115, 0.0], vec![-0.4115, 0.0]],
    };
    let good = serde_json::to_vec(&set).unwrap();
    // What the test sends is what the schema documents.
    let schema: serde_json::Value = serde_json::from_str(SCHEMA).unwrap();
    let errors = validate_def(
        &schema,
        "counterexamples",
        &serde_json::to_value(&set).unwrap(),
    );
    assert!(errors.is_empty(), "{errors:#?}");

    let mut bad: Vec<(&str, Vec<u8>)> = vec![("not JSON", b"{\"run\": \"x\", [".to_vec())];
    let mut s = set.clone();
    s.states[1] = vec![0.1, 0.2, 0.3];
    bad.push(("a 3-D state", serde_json::to_vec(&s).unwrap()));
    let mut s = set.clone();
    s.states[0][1] = 100.0;
    bad.push((
        "theta_dot outside the domain",
        serde_json::to_vec(&s).unwrap(),
    ));
    let mut s = set.clone();
    s.checkpoint_version = 1_000_000;
    bad.push(("a future checkpoint", serde_json::to_vec(&s).unwrap()));
    let mut s = set.clone();
    s.env = "cartpole".into();
    bad.push(("another env", serde_json::to_vec(&s).unwrap()));
    // JSON has no NaN; a writer that emits one anyway sends this.
    let nan = String::from_utf8(good.clone())
        .unwrap()
        .replacen("0.5", "NaN", 1);
    bad.push(("NaN", nan.into_bytes()));

    // One key, one session: they arrive in order, before the actor's first batch is
    // trained on (the set carries version 0, which the learner has published).
    let key = format!("polyc/{run}/counterexamples/0");
    for (_, bytes) in &bad {
        session
            .put(&key, bytes.clone())
            .encoding(Encoding::APPLICATION_JSON)
            .await
            .unwrap();
    }
    session
        .put(&key, good)
        .encoding(Encoding::APPLICATION_JSON)
        .await
        .unwrap();

    c.start_actor("w0", &QUICK_ACTOR);
    let (_, m) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
        "an update that trained on the counterexamples",
        |_, m| m.update.counterexample_risk.is_some(),
    )
    .await
    .unwrap_or_else(|e| panic!("{e:#}"));
    let labels: Vec<&str> = bad.iter().map(|(l, _)| *l).collect();
    assert_eq!(m.counterexample_sets, 1, "{m:?}");
    assert_eq!(m.counterexamples_buffered, set.states.len() as u64, "{m:?}");
    assert_eq!(m.fixed_points_buffered, 2, "{m:?}");
    assert_eq!(
        m.dropped_malformed,
        bad.len() as u64,
        "each of {labels:?} must be dropped as malformed: {m:?}"
    );
    let (risk, frac, fixed) = (
        m.update.counterexample_risk.unwrap(),
        m.update.counterexample_violation_fraction,
        m.update.fixed_point_risk,
    );
    assert!(risk.is_finite() && risk >= 0.0, "{m:?}");
    assert!(frac.is_some_and(|f| (0.0..=1.0).contains(&f)), "{m:?}");
    assert!(fixed.is_some_and(|f| f.is_finite() && f >= 0.0), "{m:?}");
    assert!(m.update.lyapunov_risk.is_finite(), "{m:?}");

    // The next update trains on them again (the buffer persists), and the learner stays up.
    let v = m.policy_version;
    let (_, m2) = wait_json::<LearnerMetrics>(
        &metrics,
        Duration::from_secs(60),
        &mut c.all(),
        "the next update",
        |_, m| m.policy_version > v,
    )
    .await
    .unwrap();
    assert!(m2.update.counterexample_risk.is_some(), "{m2:?}");
    assert_eq!(m2.counterexamples_buffered, set.states.len() as u64);
    let learner = c.proc("learner");
    assert!(
        learner
            .stderr()
            .contains("dropped a counterexample message"),
        "the drops are not logged:\n{}",
        learner.report()
    );
}
