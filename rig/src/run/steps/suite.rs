//! The bench suite (`fixtures/bench/`) built into the rig, for `rig bench-test`: run
//! against a board on a serial port with no scenario file at hand.

use std::path::{Path, PathBuf};

use crate::error::{Error, Result};
use crate::run::PreparedRun;

/// The suite's scenarios, by file name, as `fixtures/bench/` has them.
const SCENARIOS: [(&str, &str); 8] = [
    ("01-heartbeat-version.toml", include_str!("../../../../fixtures/bench/01-heartbeat-version.toml")),
    ("02-param-round-trip.toml", include_str!("../../../../fixtures/bench/02-param-round-trip.toml")),
    ("03-message-rates.toml", include_str!("../../../../fixtures/bench/03-message-rates.toml")),
    ("04-arm-disarm.toml", include_str!("../../../../fixtures/bench/04-arm-disarm.toml")),
    ("05-takeoff-hover-land.toml", include_str!("../../../../fixtures/bench/05-takeoff-hover-land.toml")),
    ("06-offboard-loss-failsafe.toml", include_str!("../../../../fixtures/bench/06-offboard-loss-failsafe.toml")),
    ("07-rtl.toml", include_str!("../../../../fixtures/bench/07-rtl.toml")),
    ("08-gps-loss.toml", include_str!("../../../../fixtures/bench/08-gps-loss.toml")),
];
/// The tag of a scenario that only the built-in vehicle can pass (its file says why):
/// `rig bench-test` leaves it out.
pub const BUILTIN_ONLY: &str = "builtin-only";
/// The camera and pad the scenarios name (a run records them, though no agent looks).
const NAMED: [(&str, &str); 2] = [
    ("cameras/logitech-640x480.toml", include_str!("../../../../fixtures/cameras/logitech-640x480.toml")),
    ("pads/paper-pad.toml", include_str!("../../../../fixtures/pads/paper-pad.toml")),
];

/// The bench suite against the Pixhawk on `serial` at `baud` (without the scenarios
/// tagged `BUILTIN_ONLY`), written under `dir`
/// (`dir/bench/*.toml` and the files they name, which the records attach) and read
/// back as every scenario is.
pub fn pixhawk_suite(serial: &Path, baud: u32, hitl_check: bool, dir: &Path) -> Result<Vec<PreparedRun>> {
    let write = |relative: &str, text: &str| -> Result<PathBuf> {
        let path = dir.join(relative);
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| Error::io(parent, e))?;
        }
        std::fs::write(&path, text).map_err(|e| Error::io(&path, e))?;
        Ok(path)
    };
    for (relative, text) in NAMED {
        write(relative, text)?;
    }
    let serial = toml::Value::String(serial.display().to_string());
    let mut runs = Vec::new();
    for (name, text) in SCENARIOS {
        let text = format!("{text}\n[backend]\nkind = \"pixhawk\"\nserial = {serial}\nbaud = {baud}\nhitl_check = {hitl_check}\n");
        let run = PreparedRun::load(&write(&format!("bench/{name}"), &text)?)?;
        if !run.file.scenario.tags.iter().any(|t| t == BUILTIN_ONLY) {
            runs.push(run);
        }
    }
    Ok(runs)
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_built_in_suite_is_the_fixtures_folder() {
        let folder = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/bench");
        let mut on_disk: Vec<String> = std::fs::read_dir(&folder).unwrap().map(|e| e.unwrap().file_name().to_string_lossy().into_owned()).collect();
        on_disk.sort();
        let built_in: Vec<&str> = super::SCENARIOS.iter().map(|(n, _)| *n).collect();
        assert_eq!(on_disk, built_in, "fixtures/bench/ and the suite `rig bench-test` runs differ");
        let dir = tempfile::tempdir().unwrap();
        let runs = super::pixhawk_suite(std::path::Path::new("/dev/ttyACM0"), 57_600, true, dir.path()).unwrap();
        assert!(runs.iter().all(|r| r.file.scenario.backend.name() == "pixhawk" && !r.file.scenario.flies_agent()));
        assert_eq!(runs.len(), built_in.len() - 1, "the built-in-only GPS loss is left out");
        assert!(runs.iter().all(|r| r.file.scenario.name != "bench-gps-loss"));
    }
}
