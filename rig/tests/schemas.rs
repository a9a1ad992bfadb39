//! The JSON Schemas in `schemas/` are generated from the Rust types; this test fails
//! when they are out of date. `UPDATE_SCHEMAS=1 cargo test --test schemas` rewrites them.

use std::path::PathBuf;

fn check(file: &str, generated: serde_json::Value) {
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../schemas").join(file);
    let text = serde_json::to_string_pretty(&generated).unwrap() + "\n";
    if std::env::var_os("UPDATE_SCHEMAS").is_some() {
        std::fs::write(&path, &text).unwrap();
        return;
    }
    let stored = std::fs::read_to_string(&path).unwrap_or_default();
    assert!(stored == text, "{} is out of date: run UPDATE_SCHEMAS=1 cargo test --test schemas", path.display());
}

#[test]
fn world_schema_is_current() {
    check("world.schema.json", rig::config::world_schema());
}

#[test]
fn pad_schema_is_current() {
    check("pad.schema.json", vision_contract::pad::schema());
}

#[test]
fn camera_schema_is_current() {
    check("camera.schema.json", vision_contract::camera::schema());
}

/// Every fixture validates, so a fixture can never drift from its schema's rules.
#[test]
fn fixtures_load() {
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures");
    for entry in std::fs::read_dir(root.join("pads")).unwrap() {
        vision_contract::pad::PadLayout::load(&entry.unwrap().path()).unwrap();
    }
    for entry in std::fs::read_dir(root.join("cameras")).unwrap() {
        vision_contract::camera::CameraModel::load(&entry.unwrap().path()).unwrap();
    }
    for entry in std::fs::read_dir(root.join("worlds")).unwrap() {
        rig::config::SimConfig::load(&entry.unwrap().path()).unwrap();
    }
}

#[test]
fn scenario_schema_is_current_and_every_scenario_fixture_loads() {
    check("scenario.schema.json", rig::scenario::schema());
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/scenarios");
    let files = rig::run::collect(&[root]).unwrap();
    assert!(files.len() >= 6, "{files:?}");
    for f in files {
        rig::run::ScenarioFile::load(&f).unwrap_or_else(|e| panic!("{e}"));
    }
}
