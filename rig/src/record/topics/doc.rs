//! The fields part of `schemas/topics.md`, written from the generated schemas so the
//! document lists exactly what the record holds (checked current by a test).

use serde_json::Value;

use super::{schemas, Topic};

/// A property's type in words: `number`, `[number; 3]`, `agent, gcs, ...`, `Time`.
fn type_of(schema: &Value, defs: &Value) -> String {
    if let Some(r) = schema.get("$ref").and_then(Value::as_str) {
        let name = r.rsplit('/').next().unwrap_or(r);
        let def = &defs[name];
        return if def.get("properties").is_some() { name.to_string() } else { type_of(def, defs) };
    }
    if let Some(values) = schema.get("enum").and_then(Value::as_array) {
        return values.iter().map(|v| format!("`{}`", v.as_str().unwrap_or_default())).collect::<Vec<_>>().join(", ");
    }
    if let Some(c) = schema.get("const").and_then(Value::as_str) {
        return format!("`{c}`");
    }
    if let Some(variants) = schema.get("oneOf").or_else(|| schema.get("anyOf")).and_then(Value::as_array) {
        return variants.iter().map(|v| type_of(v, defs)).collect::<Vec<_>>().join(", ");
    }
    let kinds: Vec<&str> = match schema.get("type") {
        Some(Value::String(t)) => vec![t.as_str()],
        Some(Value::Array(ts)) => ts.iter().filter_map(Value::as_str).collect(),
        _ => vec!["any"],
    };
    let mut words = Vec::new();
    for kind in kinds {
        words.push(match kind {
            "array" => {
                let item = schema.get("items").map_or("any".to_string(), |i| type_of(i, defs));
                match (schema.get("minItems"), schema.get("maxItems")) {
                    (Some(a), Some(b)) if a == b => format!("[{item}; {a}]"),
                    _ => format!("[{item}]"),
                }
            }
            "object" if schema.get("properties").is_none() => "object".to_string(),
            other => other.to_string(),
        });
    }
    words.join(" or ")
}

fn cell(text: &str) -> String {
    text.replace('\n', " ").replace('|', "\\|")
}

/// One table row per property, nested objects' fields as `outer.inner`.
fn rows(schema: &Value, defs: &Value, prefix: &str, out: &mut String) {
    let Some(props) = schema.get("properties").and_then(Value::as_object) else { return };
    let required: Vec<&str> = schema.get("required").and_then(Value::as_array).map(|r| r.iter().filter_map(Value::as_str).collect()).unwrap_or_default();
    for (name, prop) in props {
        let field = format!("{prefix}{name}");
        let description = prop.get("description").and_then(Value::as_str).unwrap_or_default();
        let optional = if required.contains(&name.as_str()) { "" } else { " (optional)" };
        out.push_str(&format!("| `{field}` | {}{optional} | {} |\n", cell(&type_of(prop, defs)), cell(description)));
        let nested = prop.get("$ref").and_then(Value::as_str).and_then(|r| defs.get(r.rsplit('/').next()?));
        let nested = nested.or_else(|| prop.get("items").and_then(|i| i.get("$ref")).and_then(Value::as_str).and_then(|r| defs.get(r.rsplit('/').next()?)));
        if let Some(def) = nested {
            let inner = if prop.get("items").is_some() { format!("{field}[].") } else { format!("{field}.") };
            rows(def, defs, &inner, out);
        }
    }
}

/// The fields of every topic's schema, as Markdown.
pub fn fields_markdown() -> String {
    let mut out = String::new();
    for (name, schema) in schemas() {
        let topics: Vec<String> = Topic::ALL.iter().filter(|t| t.schema_name() == name).map(|t| format!("`{}`", t.name())).collect();
        out.push_str(&format!("### `{name}` ({})\n\n", topics.join(", ")));
        if let Some(d) = schema.get("description").and_then(Value::as_str) {
            out.push_str(&format!("{}.\n\n", d.trim_end_matches('.')));
        }
        let defs = schema.get("$defs").cloned().unwrap_or(Value::Null);
        let variants = schema.get("oneOf").and_then(Value::as_array).cloned().unwrap_or_else(|| vec![schema.clone()]);
        for variant in &variants {
            if let (true, Some(d)) = (variants.len() > 1, variant.get("description").and_then(Value::as_str)) {
                out.push_str(&format!("{}.\n\n", d.trim_end_matches('.')));
            }
            out.push_str("| field | type | meaning and unit |\n|---|---|---|\n");
            rows(variant, &defs, "", &mut out);
            out.push('\n');
        }
    }
    out
}
