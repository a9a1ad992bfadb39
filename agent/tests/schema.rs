//! `schemas/agent.schema.json` is generated from the configuration types; this fails
//! when it is stale (`UPDATE_SCHEMAS=1 cargo test -p agent --test schema` rewrites it),
//! and every agent fixture must load.

use std::path::PathBuf;

#[test]
fn agent_schema_is_current_and_fixtures_load() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..");
    let path = root.join("schemas/agent.schema.json");
    let text = serde_json::to_string_pretty(&agent::config::schema()).unwrap() + "\n";
    if std::env::var_os("UPDATE_SCHEMAS").is_some() {
        std::fs::write(&path, &text).unwrap();
    }
    assert!(std::fs::read_to_string(&path).unwrap_or_default() == text, "{} is out of date", path.display());
    for entry in std::fs::read_dir(root.join("fixtures/agents")).unwrap() {
        agent::config::AgentConfig::load(&entry.unwrap().path()).unwrap();
    }
}
