//! The documented JSON Schemas (`docs/*.schema.json`), checked with the maintained
//! `jsonschema` validator: what polyc publishes must be what `docs/` promises.

use serde_json::Value;

/// Every way `value` breaks `schema`, each as `<instance path>: <what>`; empty means
/// valid. A schema that is itself invalid is reported as one error.
pub fn validate(schema: &Value, value: &Value) -> Vec<String> {
    match jsonschema::validator_for(schema) {
        Ok(v) => v
            .iter_errors(value)
            .map(|e| format!("{}: {e}", e.instance_path()))
            .collect(),
        Err(e) => vec![format!("the schema does not compile: {e}")],
    }
}

/// Like [`validate`], against the definition `#/$defs/<name>` of `schema` (with the
/// rest of its `$defs` in reach of its `$ref`s).
pub fn validate_def(schema: &Value, name: &str, value: &Value) -> Vec<String> {
    if schema.pointer(&format!("/$defs/{name}")).is_none() {
        return vec![format!("schema has no $defs/{name}")];
    }
    let mut def = serde_json::json!({
        "$ref": format!("#/$defs/{name}"),
        "$defs": schema["$defs"],
    });
    if let Some(draft) = schema.get("$schema") {
        def["$schema"] = draft.clone();
    }
    validate(&def, value)
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn names_violations_and_unknown_definitions() {
        let s = json!({
            "$schema": "https://json-schema.org/draft/2020-12/schema",
            "$defs": {
                "a": { "type": "object", "additionalProperties": false, "required": ["n"],
                       "properties": { "n": { "$ref": "#/$defs/count" } } },
                "count": { "type": "integer", "minimum": 0 }
            },
            "oneOf": [ { "$ref": "#/$defs/a" } ]
        });
        assert_eq!(
            validate_def(&s, "a", &json!({"n": 2})),
            Vec::<String>::new()
        );
        assert_eq!(validate(&s, &json!({"n": 2})), Vec::<String>::new());
        let e = validate_def(&s, "a", &json!({"n": -1, "extra": true}));
        assert_eq!(e.len(), 2, "{e:?}");
        assert!(e.iter().any(|e| e.starts_with("/n: ")), "{e:?}");
        assert!(!validate(&s, &json!([])).is_empty());
        assert_eq!(
            validate_def(&s, "nope", &json!(1)),
            ["schema has no $defs/nope"]
        );
    }
}
