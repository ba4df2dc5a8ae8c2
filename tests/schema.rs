//! The bundle contract, written once: `runtime/manifest.schema.json`. The
//! runtime's `Manifest::parse` agrees with it field by field, on the
//! shipped model's manifest: without a field it refuses the manifest
//! exactly where the schema's `x-required-by` names the runtime, and a
//! required field out of its `const`, `enum` or range is refused.
//! `export/tests/test_schema.py` holds the exporter's reader to the same
//! file and validates what the exporter writes against it (jsonschema), so
//! a field added or made required on one side and not the other fails a
//! test on that side.
// Test code: a failed unwrap is a failed test (the library denies them).
#![allow(clippy::unwrap_used, clippy::expect_used, clippy::panic)]

use std::path::Path;

use serde_json::Value;
use statedrive::model::manifest::Manifest;

fn read(rel: &str) -> Value {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join(rel);
    serde_json::from_slice(&std::fs::read(&path).unwrap()).unwrap()
}

/// A step into a JSON value: an object's key or an array's index.
#[derive(Clone, Debug)]
enum Step {
    Key(String),
    Index(usize),
}

/// Every property the schema declares that `value` holds, with its path:
/// into objects' properties, the first item of arrays, and the first entry
/// of maps (`files`).
fn fields(schema: &Value, value: &Value, at: &[Step], out: &mut Vec<(Vec<Step>, Value)>) {
    match value {
        Value::Object(obj) => {
            if let Some(Value::Object(props)) = schema.get("properties") {
                for (key, sub) in props {
                    if let Some(v) = obj.get(key) {
                        let mut p = at.to_vec();
                        p.push(Step::Key(key.clone()));
                        out.push((p.clone(), sub.clone()));
                        fields(sub, v, &p, out);
                    }
                }
            }
            if let (Some(extra @ Value::Object(_)), Some((first, v))) =
                (schema.get("additionalProperties"), obj.iter().next())
            {
                let mut p = at.to_vec();
                p.push(Step::Key(first.clone()));
                fields(extra, v, &p, out);
            }
        }
        Value::Array(items) => {
            if let (Some(sub @ Value::Object(_)), Some(v)) = (schema.get("items"), items.first()) {
                let mut p = at.to_vec();
                p.push(Step::Index(0));
                fields(sub, v, &p, out);
            }
        }
        _ => {}
    }
}

fn name(path: &[Step]) -> String {
    path.iter()
        .map(|s| match s {
            Step::Key(k) => k.clone(),
            Step::Index(i) => i.to_string(),
        })
        .collect::<Vec<_>>()
        .join(".")
}

/// The object holding the path's last step, and that step's key.
fn parent<'a>(m: &'a mut Value, path: &[Step]) -> (&'a mut serde_json::Map<String, Value>, String) {
    let mut o = m;
    for s in &path[..path.len() - 1] {
        o = match s {
            Step::Key(k) => o.get_mut(k).unwrap(),
            Step::Index(i) => o.get_mut(*i).unwrap(),
        };
    }
    let Some(Step::Key(last)) = path.last() else {
        panic!("{path:?} does not end in a key");
    };
    (o.as_object_mut().unwrap(), last.clone())
}

/// A value the schema refuses for this property, if it gives one.
fn wrong(sub: &Value) -> Option<Value> {
    if let Some(c) = sub.get("const") {
        return match c {
            Value::String(s) => Some(Value::String(format!("{s}x"))),
            Value::Array(_) => Some(Value::Array(Vec::new())),
            Value::Number(n) if n.is_u64() => Some(Value::from(n.as_u64().unwrap() + 1)),
            _ => None,
        };
    }
    if let Some(Value::Array(e)) = sub.get("enum") {
        return Some(if e.iter().all(Value::is_string) {
            Value::from("no-such-value")
        } else {
            Value::from(999)
        });
    }
    if sub.get("type") == Some(&Value::from("integer")) {
        return sub
            .get("maximum")
            .and_then(Value::as_u64)
            .map(|m| Value::from(m + 1));
    }
    None
}

fn refused(m: &Value) -> bool {
    Manifest::parse(&m.to_string()).is_err()
}

#[test]
fn the_runtime_refuses_exactly_what_the_schema_says_it_needs() {
    let schema = read("manifest.schema.json");
    let manifest = read("reference/manifest.json");
    assert!(!refused(&manifest), "the shipped manifest must parse");
    let mut all = Vec::new();
    fields(&schema, &manifest, &[], &mut all);
    let mut mismatches = Vec::new();
    let mut probed = 0;
    for (path, sub) in &all {
        if matches!(path.last(), Some(Step::Index(_))) {
            continue;
        }
        probed += 1;
        let needs = sub
            .get("x-required-by")
            .and_then(Value::as_array)
            .is_some_and(|by| by.iter().any(|s| s == "runtime"));
        let mut without = manifest.clone();
        let (obj, key) = parent(&mut without, path);
        obj.remove(&key);
        if refused(&without) != needs {
            mismatches.push(format!(
                "{}: the runtime {} a manifest without it; x-required-by says {}",
                name(path),
                if needs { "accepts" } else { "refuses" },
                sub.get("x-required-by").unwrap_or(&Value::Null)
            ));
        }
        if let (true, Some(bad)) = (needs, wrong(sub)) {
            let mut m = manifest.clone();
            let (obj, key) = parent(&mut m, path);
            obj.insert(key, bad.clone());
            if !refused(&m) {
                mismatches.push(format!(
                    "{}: the runtime accepts {bad}, which the schema refuses",
                    name(path)
                ));
            }
        }
    }
    assert!(probed > 60, "{probed} fields probed");
    assert!(mismatches.is_empty(), "{}", mismatches.join("\n"));
}

#[test]
fn the_schema_declares_every_field_the_shipped_manifest_holds() {
    // The exporter's side validates with jsonschema; here the runtime's
    // fixture is checked to be the schema's (no undeclared key anywhere
    // outside `provenance.training`, whose form is the training config's).
    fn walk(schema: &Value, value: &Value, at: &str, out: &mut Vec<String>) {
        match value {
            Value::Object(obj) => {
                let props = schema.get("properties").and_then(Value::as_object);
                let extra = schema.get("additionalProperties");
                for (k, v) in obj {
                    let here = format!("{at}.{k}");
                    match (props.and_then(|p| p.get(k)), extra) {
                        (Some(sub), _) => walk(sub, v, &here, out),
                        (None, Some(sub @ Value::Object(_))) => walk(sub, v, &here, out),
                        (None, Some(Value::Bool(false))) => out.push(here),
                        _ => {}
                    }
                }
            }
            Value::Array(items) => {
                if let Some(sub) = schema.get("items") {
                    for (i, v) in items.iter().enumerate() {
                        walk(sub, v, &format!("{at}[{i}]"), out);
                    }
                }
            }
            _ => {}
        }
    }
    let mut undeclared = Vec::new();
    walk(
        &read("manifest.schema.json"),
        &read("reference/manifest.json"),
        "",
        &mut undeclared,
    );
    assert!(undeclared.is_empty(), "not in the schema: {undeclared:?}");
}
