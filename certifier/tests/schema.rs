//! The certifier's JSON validates against `docs/certificate.schema.json`, with the small
//! validator in `proto::schema` (the subset of JSON Schema the documented schemas use).

use nn::{Critic, DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_certifier::grid::certify;
use polyc_certifier::CriticCandidate;
use proto::schema::validate;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde_json::Value;

const SCHEMA: &str = include_str!("../../docs/certificate.schema.json");

fn certificate_json() -> Value {
    certificate_json_with(Default::default(), Default::default())
}

fn certificate_json_with(mode: polyc_certifier::Mode, method: polyc_certifier::Method) -> Value {
    let mut rng = StdRng::seed_from_u64(3);
    let norm = RunningNorm::new(3, 10.0, true);
    let policy = Policy {
        version: 7,
        norm: norm.clone(),
        mean: Mlp::new(&[3, 16, 1], 0.01, &mut rng),
        dist: DiagGaussian::new(1, 0.0),
    };
    let critic = CriticCandidate(Critic {
        norm,
        net: Mlp::new(&[3, 16, 1], 1.0, &mut rng),
    });
    let env = envs::make("pendulum").unwrap();
    let cfg = polyc_certifier::CertifyConfig {
        grid: vec![41, 41],
        mc_trials: 50,
        roa_samples: 50,
        samples: 5000,
        mode,
        method,
        ..Default::default()
    };
    let (cert, _) = certify(&env, &policy, &critic, &cfg, "schema-test", 7).unwrap();
    serde_json::to_value(&cert).unwrap()
}

#[test]
fn certificates_validate_against_the_documented_schema() {
    use polyc_certifier::{Method, Mode};
    let schema: Value = serde_json::from_str(SCHEMA).expect("the schema is valid JSON");
    for (mode, method) in [
        (Mode::Almost, Method::Grid),
        (Mode::Strict, Method::Grid),
        (Mode::Almost, Method::Sampling),
    ] {
        let cert = certificate_json_with(mode, method);
        let mut errors = Vec::new();
        errors.extend(validate(&schema, &cert));
        assert!(
            errors.is_empty(),
            "{mode:?} {method:?}: {errors:#?}\n{cert:#}"
        );
        assert_eq!(cert["mode"], mode.name());
    }
}

#[test]
fn the_validator_rejects_what_the_schema_forbids() {
    let schema: Value = serde_json::from_str(SCHEMA).unwrap();
    let mut cert = certificate_json();
    let obj = cert.as_object_mut().unwrap();
    obj.remove("verdict");
    obj.insert("surprise".into(), Value::Bool(true));
    obj.insert("grid".into(), serde_json::json!(["301"]));
    let errors = validate(&schema, &cert);
    assert_eq!(errors.len(), 3, "{errors:#?}");
}
