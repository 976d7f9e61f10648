//! The check of service answers against `openapi.yaml`: the documented status for the
//! route and method, the media type, and the body's JSON schema (the subset the spec uses).

use super::http::Reply;
use serde_json::Value;
use std::sync::OnceLock;

/// `openapi.yaml`, parsed.
pub fn spec() -> &'static Value {
    static S: OnceLock<Value> = OnceLock::new();
    S.get_or_init(|| {
        let text =
            std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/openapi.yaml")).unwrap();
        serde_norway::from_str(&text).expect("openapi.yaml parses")
    })
}

/// `v`, or what its `$ref` points to.
pub fn resolve(v: &Value) -> &Value {
    match v.get("$ref").and_then(Value::as_str) {
        Some(r) => {
            let ptr = r.strip_prefix('#').expect("local $ref");
            resolve(
                spec()
                    .pointer(ptr)
                    .unwrap_or_else(|| panic!("dangling $ref {r}")),
            )
        }
        None => v,
    }
}

/// Checks `value` against the subset of JSON Schema the spec uses: type (or list of types),
/// required, properties, additionalProperties: false, items, enum, oneOf.
pub fn validate(value: &Value, schema: &Value, at: &str) -> Result<(), String> {
    let schema = resolve(schema);
    if let Some(alts) = schema.get("oneOf").and_then(Value::as_array) {
        let errs: Vec<String> = alts
            .iter()
            .filter_map(|a| validate(value, a, at).err())
            .collect();
        if errs.len() == alts.len() {
            return Err(format!("{at}: matches no alternative: {errs:?}"));
        }
    }
    if let Some(t) = schema.get("type") {
        let types: Vec<&str> = match t {
            Value::String(s) => vec![s.as_str()],
            Value::Array(a) => a.iter().filter_map(Value::as_str).collect(),
            _ => return Err(format!("bad type in schema at {at}")),
        };
        let ok = types.iter().any(|t| match *t {
            "object" => value.is_object(),
            "array" => value.is_array(),
            "string" => value.is_string(),
            "integer" => value.is_i64() || value.is_u64(),
            "number" => value.is_number(),
            "boolean" => value.is_boolean(),
            "null" => value.is_null(),
            _ => false,
        });
        if !ok {
            return Err(format!("{at}: {value} is not of type {types:?}"));
        }
    }
    if let Some(e) = schema.get("enum").and_then(Value::as_array) {
        if !e.contains(value) {
            return Err(format!("{at}: {value} not in {e:?}"));
        }
    }
    if let Some(obj) = value.as_object() {
        let required = schema.get("required").and_then(Value::as_array);
        for key in required.into_iter().flatten().filter_map(Value::as_str) {
            if !obj.contains_key(key) {
                return Err(format!("{at}: required field {key} missing in {value}"));
            }
        }
        let props = schema.get("properties").and_then(Value::as_object);
        for (k, v) in obj {
            match props.and_then(|p| p.get(k)) {
                Some(s) => validate(v, s, &format!("{at}.{k}"))?,
                None if schema.get("additionalProperties") == Some(&Value::Bool(false)) => {
                    return Err(format!("{at}: field {k} is not documented"))
                }
                None => {}
            }
        }
    }
    if let (Some(items), Some(arr)) = (schema.get("items"), value.as_array()) {
        for (i, v) in arr.iter().enumerate() {
            validate(v, items, &format!("{at}[{i}]"))?;
        }
    }
    Ok(())
}

/// Asserts that the spec documents this reply: the status for the route and method (or the
/// shared NotFound / MethodNotAllowed responses), its media type, and the body's schema.
pub fn conforms(method: &str, route: Option<&str>, r: &Reply) {
    let s = spec();
    let op = route.map(|p| &s["paths"][p][method]);
    let documented = match op {
        Some(op) if op.is_object() => op["responses"].get(r.status.to_string()),
        Some(_) => {
            assert_eq!(r.status, 405, "{method} {route:?} is not documented");
            s.pointer("/components/responses/MethodNotAllowed")
        }
        None => {
            assert_eq!(r.status, 404, "unknown routes must answer 404");
            s.pointer("/components/responses/NotFound")
        }
    };
    let resp = resolve(documented.unwrap_or_else(|| {
        panic!(
            "status {} of {method} {route:?} is not in openapi.yaml: {}",
            r.status,
            r.text()
        )
    }));
    let media = r.content_type.split(';').next().unwrap().trim();
    let schema = resp["content"].get(media).unwrap_or_else(|| {
        panic!(
            "{method} {route:?} {}: media type {media:?} not documented",
            r.status
        )
    });
    if media == "application/json" {
        if let Err(e) = validate(&r.json(), &schema["schema"], "$") {
            panic!("{method} {route:?} {}: {e}", r.status);
        }
    }
}
