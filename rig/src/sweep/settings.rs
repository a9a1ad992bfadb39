//! Settings by their path (`platform.path[0].speed_mps`, `agent.config.pid.kp`): parsed,
//! checked against the JSON Schema of the file they live in, and set in a TOML
//! document. No I/O: the caller loads the documents and writes the results.

use std::fmt;

use serde_json::Value as Json;

/// One step of a setting's path.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Step {
    Key(String),
    Index(usize),
}

impl fmt::Display for Step {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Step::Key(k) => write!(f, ".{k}"),
            Step::Index(i) => write!(f, "[{i}]"),
        }
    }
}

pub fn display(steps: &[Step]) -> String {
    steps.iter().map(Step::to_string).collect::<String>().trim_start_matches('.').to_string()
}

/// Parses `a.b[2].c`.
pub fn parse(path: &str) -> Result<Vec<Step>, String> {
    let mut steps = Vec::new();
    for part in path.split('.') {
        let (key, mut rest) = match part.find('[') {
            Some(i) => (&part[..i], &part[i..]),
            None => (part, ""),
        };
        if key.is_empty() || !key.chars().all(|c| c.is_ascii_alphanumeric() || c == '_' || c == '-') {
            return Err(format!("`{part}` is not a setting's name (letters, digits, _ and -, then optional [index])"));
        }
        steps.push(Step::Key(key.to_string()));
        while !rest.is_empty() {
            let close = rest.find(']').ok_or_else(|| format!("`{part}`: an unclosed ["))?;
            let index: usize = rest[1..close].parse().map_err(|_| format!("`{part}`: expected a number inside [ ]"))?;
            steps.push(Step::Index(index));
            rest = &rest[close + 1..];
            if !rest.is_empty() && !rest.starts_with('[') {
                return Err(format!("`{part}`: unexpected `{rest}` after ]"));
            }
        }
    }
    Ok(steps)
}

/// A schema node with its `$ref` followed.
fn resolve<'a>(root: &'a Json, node: &'a Json) -> &'a Json {
    let mut node = node;
    for _ in 0..32 {
        let Some(r) = node.get("$ref").and_then(Json::as_str) else { break };
        let Some(target) = r.strip_prefix("#/").and_then(|p| p.split('/').try_fold(root, |n, k| n.get(k))) else { break };
        node = target;
    }
    node
}

/// Every alternative a node allows (itself, and the members of anyOf/oneOf/allOf).
fn alternatives<'a>(root: &'a Json, node: &'a Json, out: &mut Vec<&'a Json>) {
    let node = resolve(root, node);
    out.push(node);
    for key in ["anyOf", "oneOf", "allOf"] {
        if let Some(list) = node.get(key).and_then(Json::as_array) {
            for n in list {
                alternatives(root, n, out);
            }
        }
    }
}

fn types(node: &Json) -> Vec<&str> {
    match node.get("type") {
        Some(Json::String(t)) => vec![t.as_str()],
        Some(Json::Array(a)) => a.iter().filter_map(Json::as_str).collect(),
        _ => Vec::new(),
    }
}

/// Checks that `steps` name a setting of the schema and that `value` fits it.
pub fn check(schema: &Json, steps: &[Step], value: &Json) -> Result<(), String> {
    let mut nodes = Vec::new();
    alternatives(schema, schema, &mut nodes);
    for (i, step) in steps.iter().enumerate() {
        let mut next = Vec::new();
        match step {
            Step::Key(key) => {
                for n in &nodes {
                    if let Some(child) = n.get("properties").and_then(|p| p.get(key)) {
                        alternatives(schema, child, &mut next);
                    }
                }
                if next.is_empty() {
                    let mut known: Vec<&str> = nodes.iter().filter_map(|n| n.get("properties").and_then(Json::as_object)).flat_map(|p| p.keys().map(String::as_str)).collect();
                    known.sort_unstable();
                    known.dedup();
                    let at = if i == 0 { "the file's top level".to_string() } else { format!("`{}`", display(&steps[..i])) };
                    return Err(if known.is_empty() {
                        format!("`{key}`: {at} has no settings inside")
                    } else {
                        format!("`{key}` is not a setting of {at} (expected one of {})", known.join(", "))
                    });
                }
            }
            Step::Index(_) => {
                for n in &nodes {
                    if let Some(items) = n.get("items") {
                        alternatives(schema, items, &mut next);
                    }
                }
                if next.is_empty() {
                    return Err(format!("`{}` is not a list", display(&steps[..i])));
                }
            }
        }
        nodes = next;
    }
    let fits = |n: &&Json| {
        if let Some(options) = n.get("enum").and_then(Json::as_array) {
            return options.contains(value);
        }
        if let Some(c) = n.get("const") {
            return c == value;
        }
        types(n).iter().any(|t| match (*t, value) {
            ("number", Json::Number(_)) => true,
            ("integer", Json::Number(x)) => x.is_i64() || x.is_u64(),
            ("string", Json::String(_)) | ("boolean", Json::Bool(_)) | ("array", Json::Array(_)) | ("object", Json::Object(_)) => true,
            _ => false,
        })
    };
    if nodes.iter().any(fits) {
        return Ok(());
    }
    let mut expected: Vec<String> = nodes.iter().flat_map(|n| types(n).into_iter().map(str::to_string)).collect();
    for n in &nodes {
        if let Some(options) = n.get("enum").and_then(Json::as_array) {
            expected.push(format!("one of {}", options.iter().map(Json::to_string).collect::<Vec<_>>().join(", ")));
        }
    }
    expected.retain(|t| t != "null");
    expected.dedup();
    Err(format!("`{}` = {value}: expected {}", display(steps), if expected.is_empty() { "another kind of value".to_string() } else { expected.join(" or ") }))
}

/// Sets a value in a TOML document, making the tables on the way. A list index must
/// exist already (the base file says how many there are).
pub fn set(doc: &mut toml::Table, steps: &[Step], value: toml::Value) -> Result<(), String> {
    let Some((Step::Key(first), rest)) = steps.split_first() else { return Err("a path starts with a name".into()) };
    let mut slot = doc.entry(first.clone()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
    for (i, step) in rest.iter().enumerate() {
        let here = display(&steps[..=i]);
        slot = match step {
            Step::Key(key) => {
                if !slot.is_table() {
                    *slot = toml::Value::Table(toml::Table::new());
                }
                let Some(table) = slot.as_table_mut() else { unreachable!("made a table above") };
                table.entry(key.clone()).or_insert_with(|| toml::Value::Table(toml::Table::new()))
            }
            Step::Index(index) => {
                let list = slot.as_array_mut().ok_or_else(|| format!("`{here}` is not a list in the base file"))?;
                let len = list.len();
                list.get_mut(*index).ok_or_else(|| format!("`{here}[{index}]`: the base file's list has {len} entries"))?
            }
        };
    }
    *slot = value;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use serde_json::json;

    #[test]
    fn parses_paths() {
        assert_eq!(parse("platform.path[0].speed_mps").unwrap(), vec![Step::Key("platform".into()), Step::Key("path".into()), Step::Index(0), Step::Key("speed_mps".into())]);
        assert!(parse("a..b").is_err());
        assert!(parse("a[x]").is_err());
        assert!(parse("a[1]b").is_err());
        assert_eq!(display(&parse("a.b[2][3].c").unwrap()), "a.b[2][3].c");
    }

    #[test]
    fn checks_against_the_scenario_schema() {
        let schema = crate::scenario::schema();
        let ok = |p: &str, v: Json| check(&schema, &parse(p).unwrap(), &v);
        ok("platform.path[0].speed_mps", json!(0.5)).unwrap();
        ok("seed", json!(3)).unwrap();
        ok("wind.steady.speed_mps", json!(4)).unwrap();
        ok("agent.reaction", json!("immediate")).unwrap();
        let err = ok("platform.pth[0].speed_mps", json!(0.5)).unwrap_err();
        assert!(err.contains("`pth` is not a setting of `platform`") && err.contains("path"), "{err}");
        let err = ok("seed", json!("x")).unwrap_err();
        assert!(err.contains("expected integer"), "{err}");
        let err = ok("agent.reaction", json!("later")).unwrap_err();
        assert!(err.contains("next_frame"), "{err}");
        let err = ok("duration_s[0]", json!(1)).unwrap_err();
        assert!(err.contains("not a list"), "{err}");
    }

    #[test]
    fn sets_values_making_tables() {
        let mut doc: toml::Table = toml::from_str("[platform]\npath = [{ kind = \"straight\", length_m = 20.0, speed_mps = 0.5 }]\n").unwrap();
        set(&mut doc, &parse("platform.path[0].speed_mps").unwrap(), toml::Value::Float(1.0)).unwrap();
        set(&mut doc, &parse("wind.steady.speed_mps").unwrap(), toml::Value::Float(3.0)).unwrap();
        assert_eq!(doc["platform"]["path"][0]["speed_mps"].as_float(), Some(1.0));
        assert_eq!(doc["wind"]["steady"]["speed_mps"].as_float(), Some(3.0));
        let err = set(&mut doc, &parse("platform.path[1].speed_mps").unwrap(), toml::Value::Float(1.0)).unwrap_err();
        assert!(err.contains("has 1 entries"), "{err}");
    }
}
