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
        // The scenario and every file it names (pad, camera, agent configuration, wind).
        rig::run::PreparedRun::load(&f).unwrap_or_else(|e| panic!("{e}"));
    }
}

/// The sweep format is current, and the paper's Table 1 plans its 18 cells with the
/// paper's figure beside every one (a reference row that matches no cell would leave
/// a gap).
#[test]
fn sweep_schema_is_current_and_the_paper_table_plans_whole() {
    check("sweep.schema.json", rig::sweep::schema());
    let root = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/sweeps");
    let sweep = rig::sweep::Sweep::load(&root.join("paper-table-1.toml")).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!((sweep.cells.len(), sweep.seeds.len(), sweep.runs().len()), (18, 5, 90));
    let reference = sweep.reference_column().unwrap();
    assert!(reference.values.iter().all(Option::is_some), "{reference:?}");
    let lost = reference.values.iter().filter(|v| **v == Some(rig::sweep::table::Figure::Lost)).count();
    assert_eq!(lost, 5);
    let halves: Vec<_> = [sweep.shard(1, 2), sweep.shard(2, 2)].concat();
    assert_eq!(halves.len(), 90);
    for entry in std::fs::read_dir(&root).unwrap() {
        let path = entry.unwrap().path();
        // A sweep on PX4 loads only with a `px4` binary named: tests/sweep_px4.rs loads
        // it with PX4's stand-in as PX4_SITL_BIN (in a test binary of its own, since
        // setting the environment beside other test threads is unsound).
        if path.file_stem().is_some_and(|s| s.to_string_lossy().ends_with("-px4")) {
            continue;
        }
        rig::sweep::Sweep::load(&path).unwrap_or_else(|e| panic!("{e}"));
    }
}

/// The topics' schemas, as every record carries them, one file per schema name; no
/// file left over from a schema that is gone.
#[test]
fn topic_schemas_are_current() {
    let schemas = rig::record::topics::schemas();
    for (name, schema) in &schemas {
        check(&format!("topics/{name}.json"), schema.clone());
    }
    let folder = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../schemas/topics");
    for entry in std::fs::read_dir(&folder).unwrap() {
        let file = entry.unwrap().file_name().to_string_lossy().into_owned();
        let name = file.strip_suffix(".json").unwrap_or(&file);
        assert!(schemas.iter().any(|(n, _)| *n == name), "schemas/topics/{file} belongs to no topic: remove it");
    }
}

/// `schemas/topics.md` lists every field of every topic, as generated.
#[test]
fn topics_doc_lists_every_field() {
    const START: &str = "do not edit below -->\n";
    const END: &str = "<!-- end of the generated fields -->";
    let path = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../schemas/topics.md");
    let text = std::fs::read_to_string(&path).unwrap();
    let (Some(a), Some(b)) = (text.find(START), text.find(END)) else { panic!("{} has lost its markers", path.display()) };
    let generated = rig::record::topics::doc::fields_markdown();
    let updated = format!("{}{generated}{}", &text[..a + START.len()], &text[b..]);
    if std::env::var_os("UPDATE_SCHEMAS").is_some() {
        std::fs::write(&path, &updated).unwrap();
        return;
    }
    assert!(text == updated, "{}'s fields are out of date: run UPDATE_SCHEMAS=1 cargo test --test schemas", path.display());
}
