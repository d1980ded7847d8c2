//! The certifier's JSON validates against `docs/certificate.schema.json`, with a small
//! validator for the subset of JSON Schema the file uses (type, enum, required,
//! properties, additionalProperties: false, items).

use nn::{Critic, DiagGaussian, Mlp, Policy, RunningNorm};
use polyc_certifier::grid::certify;
use polyc_certifier::CriticCandidate;
use rand::rngs::StdRng;
use rand::SeedableRng;
use serde_json::Value;

const SCHEMA: &str = include_str!("../../docs/certificate.schema.json");

fn type_ok(t: &str, v: &Value) -> bool {
    match t {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "integer" => v.is_u64() || v.is_i64(),
        "number" => v.is_number(),
        "null" => v.is_null(),
        "boolean" => v.is_boolean(),
        other => panic!("schema uses unsupported type {other}"),
    }
}

fn validate(schema: &Value, v: &Value, path: &str, errors: &mut Vec<String>) {
    if let Some(t) = schema.get("type") {
        let ok = match t {
            Value::String(t) => type_ok(t, v),
            Value::Array(ts) => ts.iter().any(|t| type_ok(t.as_str().unwrap(), v)),
            _ => panic!("bad type in schema at {path}"),
        };
        if !ok {
            errors.push(format!("{path}: {v} is not of type {t}"));
            return;
        }
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array) {
        if !e.contains(v) {
            errors.push(format!("{path}: {v} not in {e:?}"));
        }
    }
    if let Some(obj) = v.as_object() {
        let props = schema.get("properties").and_then(Value::as_object);
        for r in schema
            .get("required")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            if !obj.contains_key(r.as_str().unwrap()) {
                errors.push(format!("{path}: missing required {r}"));
            }
        }
        for (k, val) in obj {
            match props.and_then(|p| p.get(k)) {
                Some(s) => validate(s, val, &format!("{path}.{k}"), errors),
                None if schema.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    errors.push(format!("{path}: unexpected property {k}"))
                }
                None => {}
            }
        }
    }
    if let (Some(items), Some(arr)) = (schema.get("items"), v.as_array()) {
        for (i, x) in arr.iter().enumerate() {
            validate(items, x, &format!("{path}[{i}]"), errors);
        }
    }
}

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
        validate(&schema, &cert, "$", &mut errors);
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
    let mut errors = Vec::new();
    validate(&schema, &cert, "$", &mut errors);
    assert_eq!(errors.len(), 3, "{errors:#?}");
}
