//! The statistics an update computes and the metrics the learner publishes are one type:
//! `Polyc::update` returns a `proto::status::UpdateMetrics`, `LearnerMetrics` embeds it
//! flattened, so no statistic is copied field by field (or forgotten) on the way, and the
//! JSON is exactly what `docs/metrics.schema.json` documents.

use polyc_learner::{Polyc, PolycConfig, Segment};
use proto::status::{LearnerMetrics, UpdateMetrics};
use rand::{rngs::StdRng, SeedableRng};
use serde_json::Value;
use std::collections::BTreeSet;

const SCHEMA: &str = include_str!("../../docs/metrics.schema.json");

#[test]
fn an_updates_statistics_are_the_published_metrics() {
    let env = envs::make("pendulum").unwrap();
    let spec = env.spec().clone();
    let mut eq = vec![0.0f32; spec.obs_dim];
    env.observe(&spec.equilibrium, &mut eq);
    let cfg = PolycConfig {
        hidden: vec![16, 16],
        epochs: 2,
        critic_epochs: 2,
        ..PolycConfig::default()
    };
    let mut agent = Polyc::new(cfg, &spec, eq, 3);
    let policy = nn::Policy {
        squashed: None,
        version: 0,
        norm: agent.norm.clone(),
        mean: agent.policy.clone(),
        dist: agent.dist.clone(),
    };
    let mut rollout = actor::Rollout::new(envs::VecEnv::new(env, 2, 1), true);
    let batch = rollout.collect(&policy, 128, &mut StdRng::seed_from_u64(1));
    let stats = agent.update(&[Segment::of(&batch)]).unwrap();
    // The type itself: what the update returns is what the metrics hold.
    let update: &UpdateMetrics = &stats.metrics;
    assert!(
        update.value_loss > 0.0 && update.lyapunov_risk > 0.0,
        "{update:?}"
    );

    let metrics = LearnerMetrics {
        run: "r".into(),
        incarnation: proto::status::incarnation_hex(0x5eed),
        policy_version: 1,
        env_steps: 256,
        transitions_trained: stats.transitions as u64,
        update: update.clone(),
        ..Default::default()
    };
    let json = serde_json::to_value(&metrics).unwrap();
    let obj = json.as_object().unwrap();
    // Every statistic sits at the top level of the published JSON, with its value.
    let Value::Object(fields) = serde_json::to_value(update).unwrap() else {
        panic!("UpdateMetrics is not a JSON object");
    };
    assert!(fields.len() >= 14, "{fields:?}");
    for (k, v) in &fields {
        assert_eq!(obj.get(k), Some(v), "{k}");
    }
    assert!(!obj.contains_key("update"), "not flattened: {json}");

    // The keys are exactly the schema's, and the message validates.
    let schema: Value = serde_json::from_str(SCHEMA).unwrap();
    let learner = &schema["$defs"]["learner"];
    let documented: BTreeSet<&str> = learner["properties"]
        .as_object()
        .unwrap()
        .keys()
        .map(String::as_str)
        .collect();
    let required: BTreeSet<&str> = learner["required"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_str().unwrap())
        .collect();
    let published: BTreeSet<&str> = obj.keys().map(String::as_str).collect();
    assert_eq!(published, documented);
    assert_eq!(published, required);
    // Validated against `$defs/learner` with the maintained jsonschema validator.
    let def = serde_json::json!({
        "$schema": schema["$schema"],
        "$ref": "#/$defs/learner",
        "$defs": schema["$defs"],
    });
    let validator = jsonschema::validator_for(&def).expect("the schema compiles");
    let errors: Vec<String> = validator
        .iter_errors(&json)
        .map(|e| e.to_string())
        .collect();
    assert!(errors.is_empty(), "{errors:#?}\n{json:#}");

    // And it reads back into the same value.
    let back: LearnerMetrics = serde_json::from_value(json).unwrap();
    assert_eq!(back, metrics);
}
