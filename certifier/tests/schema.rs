//! The certifier's JSON validates against `docs/certificate.schema.json`, with the
//! maintained `jsonschema` validator (draft 2020-12, as the schema declares):
//! heuristic certificates (`almost`, `strict`, grid and sampling), a sound one that does not
//! validate (an untrained network) and a real sound one, of the committed checkpoint
//! `tests/data/pendulum-seed0-v93.bin` (version 93 of `polyc up --env pendulum --seed 0`).

use nn::{Critic, DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_certifier::checkpoint::certify_checkpoint;
use polyc_certifier::grid::certify;
use polyc_certifier::CriticCandidate;
use proto::status::Certificate;
use proto::Checkpoint;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde_json::Value;

const SCHEMA: &str = include_str!("../../docs/certificate.schema.json");
const FIXTURE: &[u8] = include_bytes!("data/pendulum-seed0-v93.bin");

/// Every way `value` breaks `schema`, as `<instance path>: <what>`; empty means valid.
fn validate(schema: &Value, value: &Value) -> Vec<String> {
    let validator = jsonschema::validator_for(schema).expect("the schema compiles");
    validator
        .iter_errors(value)
        .map(|e| format!("{}: {e}", e.instance_path()))
        .collect()
}

/// [`validate`] against `#/$defs/<name>` of `schema`, its other definitions in reach.
fn validate_def(schema: &Value, name: &str, value: &Value) -> Vec<String> {
    assert!(schema["$defs"].get(name).is_some(), "no $defs/{name}");
    let def = serde_json::json!({
        "$schema": schema["$schema"],
        "$defs": schema["$defs"],
        "$ref": format!("#/$defs/{name}"),
    });
    validate(&def, value)
}

fn certificate_json() -> Value {
    certificate_json_with(Default::default(), Default::default())
}

fn certificate_json_with(mode: polyc_certifier::Mode, method: polyc_certifier::Method) -> Value {
    let mut rng = StdRng::seed_from_u64(3);
    let norm = RunningNorm::new(3, 10.0, true);
    let policy = Policy {
        squashed: None,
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
        (Mode::Sound, Method::Grid),
    ] {
        let cert = certificate_json_with(mode, method);
        let errors = validate(&schema, &cert);
        assert!(
            errors.is_empty(),
            "{mode:?} {method:?}: {errors:#?}\n{cert:#}"
        );
        assert_eq!(cert["mode"], mode.name());
        // Non-finite numbers (no ellipsoid in a sound certificate that fails) are
        // written as null and read back.
        let back: Result<Certificate, _> = serde_json::from_value(cert.clone());
        assert!(back.is_ok(), "{mode:?} {method:?}: {back:?}\n{cert:#}");
        assert!(!cert["claim"].as_str().unwrap().is_empty(), "{cert:#}");
        if mode == Mode::Sound {
            assert_eq!(cert["soundness"], "sound");
            assert_eq!(cert["method"], "branch-and-bound");
            assert!(cert["sound"].is_object(), "{cert:#}");
        } else {
            assert_eq!(cert["soundness"], "heuristic");
            assert!(cert["sound"].is_null(), "{cert:#}");
            assert_eq!(cert["fixed_points"], serde_json::json!([]));
            assert_eq!(cert["counterexamples"], serde_json::json!([]));
        }
    }
}

/// A real sound certificate: the committed checkpoint, certified in the default mode.
#[test]
fn a_real_sound_certificate_validates_against_the_documented_schema() {
    let schema: Value = serde_json::from_str(SCHEMA).unwrap();
    let ckpt: Checkpoint = proto::decode(FIXTURE).expect("the fixture decodes");
    let cfg = polyc_certifier::CertifyConfig::default();
    assert_eq!(
        cfg.mode,
        polyc_certifier::Mode::Sound,
        "sound is the default"
    );
    let cert = certify_checkpoint(&ckpt, &cfg).unwrap();
    let json = serde_json::to_value(&cert).unwrap();
    let errors = validate(&schema, &json);
    assert!(errors.is_empty(), "{errors:#?}\n{json:#}");
    assert_eq!(json["soundness"], "sound");
    assert_eq!(json["verdict"], "validated", "{json:#}");
    // The sub-objects are filled, each valid against its own definition.
    let fixed_points = json["fixed_points"].as_array().unwrap();
    assert!(
        fixed_points.iter().any(|f| f["kind"] == "equilibrium"),
        "{json:#}"
    );
    let counterexamples = json["counterexamples"].as_array().unwrap();
    assert!(!counterexamples.is_empty(), "{json:#}");
    for (def, v) in fixed_points
        .iter()
        .map(|f| ("fixed_point", f))
        .chain(counterexamples.iter().map(|c| ("counterexample", c)))
        .chain([("sound_report", &json["sound"])])
    {
        let errors = validate_def(&schema, def, v);
        assert!(errors.is_empty(), "{def}: {errors:#?}\n{v:#}");
    }
    assert!(json["mc_success_lower_bound"].is_number(), "{json:#}");
    // What the schema describes reads back as the Rust type.
    let back: Certificate = serde_json::from_value(json).unwrap();
    assert_eq!(back.sound, cert.sound);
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
