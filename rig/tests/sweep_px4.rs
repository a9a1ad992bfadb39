//! The paper's Table 1 on PX4 plans as the built-in one does. Its own test binary:
//! loading a px4-sitl scenario without a `px4` binary named needs PX4_SITL_BIN, which
//! this sets (see the test).

use std::path::PathBuf;

/// The paper's Table 1 on PX4 (fixtures/sweeps/paper-table-1-px4.toml) plans the
/// built-in table's 18 cells, in the same order, with the same reference figures, three
/// seeds each; every cell's scenario flies px4-sitl with the 94 deg camera, its gains
/// and platform speed, and the rover starting on an event (PX4 boots first).
#[test]
fn the_paper_table_on_px4_plans_the_built_in_tables_cells_on_px4_sitl() {
    let manifest = PathBuf::from(env!("CARGO_MANIFEST_DIR"));
    // A px4-sitl scenario names its `px4` binary or takes PX4_SITL_BIN; nothing runs
    // here, so the tests' stand-in will do. The only test of this binary, so no other
    // thread reads the environment while it is set.
    unsafe { std::env::set_var("PX4_SITL_BIN", manifest.join("../tests/px4-hil-client")) };
    let root = manifest.join("../fixtures/sweeps");
    let load = |name: &str| rig::sweep::Sweep::load(&root.join(name)).unwrap_or_else(|e| panic!("{e}"));
    let (builtin, px4) = (load("paper-table-1.toml"), load("paper-table-1-px4.toml"));
    assert_eq!((px4.cells.len(), px4.seeds.len(), px4.runs().len()), (18, 3, 54));
    assert_eq!(px4.cells, builtin.cells);
    assert_eq!(px4.reference_column(), builtin.reference_column());
    assert_eq!(px4.spec.metrics, builtin.spec.metrics);
    assert_eq!(px4.base.scenario.backend.name(), "px4-sitl");
    assert_eq!(builtin.base.scenario.platform.start, None);
    let out = tempfile::tempdir().unwrap();
    for cell in 0..px4.cells.len() {
        let files = px4.materialize(cell, out.path()).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(files.iter().map(|f| f.scenario.seed).collect::<Vec<_>>(), vec![1, 2, 3]);
        let [kp, kd, speed] = [0, 1, 2].map(|i| px4.cells[cell][i].as_f64().unwrap());
        for file in &files {
            let s = &file.scenario;
            assert_eq!(s.backend.name(), "px4-sitl", "{}", file.path.display());
            assert!(s.platform.start.is_some() && s.platform.start_delay_s == 0.0, "{}", file.path.display());
            assert!(matches!(s.platform.path[..], [rig::world::platform::Segment::Straight { speed_mps, length_m }] if speed_mps == speed && length_m == 20.0));
            let camera = vision_contract::camera::CameraModel::load(&s.camera.model).unwrap();
            assert_eq!((camera.fx, camera.fy), (300.0, 300.0));
            let agent: toml::Value = toml::from_str(&std::fs::read_to_string(s.agent.config.as_ref().unwrap()).unwrap()).unwrap();
            assert_eq!((agent["pid"]["kp"].as_float(), agent["pid"]["kd"].as_float()), (Some(kp), Some(kd)), "{}", file.path.display());
        }
    }
    // Issue 16's ladder on PX4 (fast-ladder-px4.toml, the default agent, and
    // fast-ladder-paper-px4.toml, the paper's): the same 8 cells, on px4-sitl, and the
    // paper's cells fly the paper's PID mode, which never yaws.
    let (ladder, paper) = (load("fast-ladder-px4.toml"), load("fast-ladder-paper-px4.toml"));
    assert_eq!((ladder.cells.len(), ladder.seeds.len(), paper.seeds.len()), (8, 3, 2));
    assert_eq!(paper.cells, ladder.cells);
    assert_eq!(ladder.base.scenario.backend.name(), "px4-sitl");
    let out = tempfile::tempdir().unwrap();
    let file = &paper.materialize(0, out.path()).unwrap_or_else(|e| panic!("{e}"))[0];
    assert_eq!(file.scenario.backend.name(), "px4-sitl");
    let agent: toml::Value = toml::from_str(&std::fs::read_to_string(file.scenario.agent.config.as_ref().unwrap()).unwrap()).unwrap();
    assert_eq!((agent["guidance"]["mode"].as_str(), agent["guidance"]["yaw_along_track"].as_bool()), (Some("pid"), Some(false)));
    // Issue 16's gust goal on PX4: 20 seeds, the turbulence off and on.
    let gusts = load("fast-gusts-8mps-20-seeds-px4.toml");
    assert_eq!((gusts.cells.len(), gusts.seeds.len()), (2, 20));
    assert_eq!(gusts.base.scenario.backend.name(), "px4-sitl");
    // And every other sweep on PX4 loads (tests/schemas.rs loads the rest).
    for entry in std::fs::read_dir(&root).unwrap() {
        let path = entry.unwrap().path();
        if path.file_stem().is_some_and(|s| s.to_string_lossy().ends_with("-px4")) {
            rig::sweep::Sweep::load(&path).unwrap_or_else(|e| panic!("{e}"));
        }
    }
}

