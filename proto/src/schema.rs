//! A validator for the small subset of JSON Schema that the documented schemas
//! (`docs/certificate.schema.json`, `docs/metrics.schema.json`) use, so tests can check
//! that what polyc publishes is what `docs/` promises without a JSON Schema dependency.
//!
//! Supported: `type` (one or a list), `enum`, `minimum`, `required`, `properties`,
//! `additionalProperties: false`, `items`, `oneOf`, and `$ref` to `#/$defs/<name>`.
//! Any other validating keyword is reported as an error rather than ignored, so a schema
//! can never promise more than this validator checks.

use serde_json::Value;

/// Keywords that carry no constraint.
const ANNOTATIONS: &[&str] = &["$schema", "$id", "$defs", "title", "description"];
const CHECKED: &[&str] = &[
    "type",
    "enum",
    "minimum",
    "required",
    "properties",
    "additionalProperties",
    "items",
    "oneOf",
    "$ref",
];

/// Every way `value` breaks `schema`, each as `<path>: <what>`; empty means valid.
pub fn validate(schema: &Value, value: &Value) -> Vec<String> {
    let mut errors = Vec::new();
    check(schema, schema, value, "$", &mut errors);
    errors
}

/// Like [`validate`], against the sub-schema `#/$defs/<name>` of `schema`.
pub fn validate_def(schema: &Value, name: &str, value: &Value) -> Vec<String> {
    let mut errors = Vec::new();
    match schema.pointer(&format!("/$defs/{name}")) {
        Some(def) => check(schema, def, value, "$", &mut errors),
        None => errors.push(format!("schema has no $defs/{name}")),
    }
    errors
}

fn type_ok(t: &str, v: &Value) -> Result<bool, String> {
    Ok(match t {
        "object" => v.is_object(),
        "array" => v.is_array(),
        "string" => v.is_string(),
        "integer" => v.is_u64() || v.is_i64(),
        "number" => v.is_number(),
        "null" => v.is_null(),
        "boolean" => v.is_boolean(),
        other => return Err(format!("unsupported type {other:?}")),
    })
}

fn check(root: &Value, schema: &Value, v: &Value, path: &str, errors: &mut Vec<String>) {
    let Some(obj) = schema.as_object() else {
        errors.push(format!("{path}: schema {schema} is not an object"));
        return;
    };
    for k in obj.keys() {
        if !ANNOTATIONS.contains(&k.as_str()) && !CHECKED.contains(&k.as_str()) {
            errors.push(format!("{path}: unsupported schema keyword {k:?}"));
        }
    }
    if let Some(r) = obj.get("$ref") {
        let target = r
            .as_str()
            .and_then(|r| r.strip_prefix('#'))
            .and_then(|p| root.pointer(p));
        match target {
            Some(t) => check(root, t, v, path, errors),
            None => errors.push(format!("{path}: unresolvable $ref {r}")),
        }
    }
    if let Some(branches) = obj.get("oneOf").and_then(Value::as_array) {
        let passing = branches
            .iter()
            .filter(|b| {
                let mut e = Vec::new();
                check(root, b, v, path, &mut e);
                e.is_empty()
            })
            .count();
        if passing != 1 {
            errors.push(format!(
                "{path}: matches {passing} of the {} oneOf branches, not exactly one",
                branches.len()
            ));
        }
    }
    if let Some(t) = obj.get("type") {
        let types: Vec<&Value> = match t {
            Value::Array(ts) => ts.iter().collect(),
            t => vec![t],
        };
        let mut ok = false;
        for t in types {
            match t.as_str().map(|t| type_ok(t, v)) {
                Some(Ok(b)) => ok |= b,
                Some(Err(e)) => errors.push(format!("{path}: {e}")),
                None => errors.push(format!("{path}: bad type {t} in schema")),
            }
        }
        if !ok {
            errors.push(format!("{path}: {v} is not of type {t}"));
            return;
        }
    }
    if let Some(e) = obj.get("enum").and_then(Value::as_array) {
        if !e.contains(v) {
            errors.push(format!("{path}: {v} not in {e:?}"));
        }
    }
    if let (Some(min), Some(x)) = (obj.get("minimum").and_then(Value::as_f64), v.as_f64()) {
        if x < min {
            errors.push(format!("{path}: {v} is below the minimum {min}"));
        }
    }
    if let Some(fields) = v.as_object() {
        let props = obj.get("properties").and_then(Value::as_object);
        for r in obj
            .get("required")
            .and_then(Value::as_array)
            .into_iter()
            .flatten()
        {
            if !r.as_str().is_some_and(|r| fields.contains_key(r)) {
                errors.push(format!("{path}: missing required {r}"));
            }
        }
        for (k, val) in fields {
            match props.and_then(|p| p.get(k)) {
                Some(s) => check(root, s, val, &format!("{path}.{k}"), errors),
                None if obj.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    errors.push(format!("{path}: unexpected property {k}"))
                }
                None => {}
            }
        }
    }
    if let (Some(items), Some(arr)) = (obj.get("items"), v.as_array()) {
        for (i, x) in arr.iter().enumerate() {
            check(root, items, x, &format!("{path}[{i}]"), errors);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    fn schema() -> Value {
        json!({
            "$defs": {
                "a": { "type": "object", "additionalProperties": false, "required": ["n"],
                       "properties": { "n": { "type": "integer", "minimum": 0 },
                                       "s": { "type": ["string", "null"], "enum": ["x", null] } } },
                "b": { "type": "object", "required": ["tags"],
                       "properties": { "tags": { "type": "array", "items": { "type": "string" } } } }
            },
            "oneOf": [ { "$ref": "#/$defs/a" }, { "$ref": "#/$defs/b" } ]
        })
    }

    #[test]
    fn accepts_what_the_schema_allows() {
        assert_eq!(
            validate(&schema(), &json!({"n": 3, "s": null})),
            Vec::<String>::new()
        );
        assert_eq!(
            validate(&schema(), &json!({"tags": ["t"], "more": 1})),
            Vec::<String>::new()
        );
        assert_eq!(
            validate_def(&schema(), "a", &json!({"n": 0, "s": "x"})),
            Vec::<String>::new()
        );
    }

    #[test]
    fn names_each_violation() {
        let s = schema();
        let e = validate_def(&s, "a", &json!({"n": -1, "s": "y", "extra": true}));
        assert_eq!(e.len(), 3, "{e:?}");
        assert!(e.iter().any(|e| e.contains("below the minimum")), "{e:?}");
        assert!(
            e.iter().any(|e| e.contains("unexpected property extra")),
            "{e:?}"
        );
        let e = validate_def(&s, "b", &json!({"tags": ["t", 5]}));
        assert_eq!(e, ["$.tags[1]: 5 is not of type \"string\""]);
        let e = validate_def(&s, "a", &json!({"n": 1.5}));
        assert_eq!(e, ["$.n: 1.5 is not of type \"integer\""]);
        // Neither branch, and both branches.
        assert_eq!(validate(&s, &json!({"x": 1})).len(), 1);
        let both = json!({"oneOf": [{"type": "number"}, {"type": "integer"}]});
        assert_eq!(validate(&both, &json!(3)).len(), 1);
        assert_eq!(validate(&both, &json!(3.5)), Vec::<String>::new());
        assert_eq!(validate(&s, &json!([])).len(), 1);
    }

    #[test]
    fn refuses_keywords_it_does_not_check() {
        let e = validate(&json!({"type": "string", "pattern": "^a"}), &json!("b"));
        assert_eq!(e, ["$: unsupported schema keyword \"pattern\""]);
        let e = validate_def(&schema(), "nope", &json!(1));
        assert_eq!(e, ["schema has no $defs/nope"]);
    }
}
