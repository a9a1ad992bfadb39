//! A run made ready: its scenario and every file the scenario names (pad layout,
//! camera model, agent configuration, wind time series) read once and checked, before
//! anything of a suite starts. The flight uses what was read here, and the record
//! attaches the very bytes that were checked.

use std::path::{Path, PathBuf};

use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

use super::ScenarioFile;
use crate::error::{Error, Result};
use crate::scenario::line_of;
use crate::world::wind::{parse_wind_csv, WindSample};

/// A named file as it was read for the run, attached to its record under `name`.
#[derive(Debug, Clone)]
pub struct Attachment {
    pub name: &'static str,
    pub data: Vec<u8>,
}

/// A scenario and everything it names, loaded and valid. Made only by `prepare`.
#[derive(Debug, Clone)]
pub struct PreparedRun {
    pub file: ScenarioFile,
    pub layout: PadLayout,
    pub camera: CameraModel,
    /// `[wind] csv` read and checked; empty without one.
    pub wind_series: Vec<WindSample>,
    /// The pad, camera and agent files' bytes.
    pub attachments: Vec<Attachment>,
}

impl PreparedRun {
    /// Reads and checks a scenario file and everything it names.
    pub fn load(path: &Path) -> Result<Self> {
        Self::prepare(ScenarioFile::load(path)?)
    }

    /// Reads and checks everything `file` names. Every error is the user's input: it
    /// names the scenario's field (and line), the file it names and what was expected.
    pub fn prepare(file: ScenarioFile) -> Result<Self> {
        let s = &file.scenario;
        let mut attachments = Vec::new();
        let (text, data) = read_named(&file, "camera", "pad", &s.camera.pad, "a pad layout file")?;
        let layout = PadLayout::parse(&text, &s.camera.pad).map_err(|e| named_invalid(&file, "camera", "pad", "a valid pad layout", e))?;
        attachments.push(Attachment { name: "pad.toml", data });
        let (text, data) = read_named(&file, "camera", "model", &s.camera.model, "a camera model file")?;
        let camera = CameraModel::parse(&text, &s.camera.model).map_err(|e| named_invalid(&file, "camera", "model", "a valid camera model", e))?;
        attachments.push(Attachment { name: "camera.toml", data });
        if let Some(config) = &s.agent.config {
            let (text, data) = read_named(&file, "agent", "config", config, "an agent configuration file")?;
            if s.agent.command.is_empty() {
                // The rig's own agent: its configuration is checked by its own types.
                let parsed: agent::config::AgentConfig = toml::from_str(&text).map_err(|e| named_invalid(&file, "agent", "config", "a valid agent configuration", Error::Toml { file: config.clone(), message: e.to_string() }))?;
                parsed.validate(config).map_err(|e| named_invalid(&file, "agent", "config", "a valid agent configuration", e))?;
            } else {
                // Another agent's configuration: the rig knows only that it is TOML.
                toml::from_str::<toml::Table>(&text).map_err(|e| named_invalid(&file, "agent", "config", "a TOML file", Error::Toml { file: config.clone(), message: e.to_string() }))?;
            }
            attachments.push(Attachment { name: "agent.toml", data });
        }
        if let Some(program) = s.agent.command.first() {
            if !program_exists(program) {
                return Err(Error::invalid(&file.path, field(&file, "agent", "command"), format!("a program to run first, but {program}: no such file{}", if program.contains('/') { "" } else { " on PATH" })));
            }
        }
        // The PX4 the backend starts: a missing one is found here, not after a record is
        // made and PX4 never connects. (A Pixhawk's serial port is looked for when the run
        // opens it: a board may be plugged in between.)
        if let Some((bin, from_env)) = s.backend.px4_binary().filter(|(b, _)| !b.is_file()) {
            let found = if bin.is_dir() { "is a folder" } else { "no such file" };
            let named = if from_env { " (from PX4_SITL_BIN)" } else { "" };
            return Err(Error::invalid(&file.path, field(&file, "backend", "px4"), format!("PX4's `px4` binary, but {}{named}: {found}", bin.display())));
        }
        let wind_series = match &s.wind.csv {
            Some(csv) => {
                let (text, _) = read_named(&file, "wind", "csv", csv, "a wind CSV file (t,north,east,down)")?;
                parse_wind_csv(&text, csv).map_err(|e| named_invalid(&file, "wind", "csv", "a valid wind time series", e))?
            }
            None => Vec::new(),
        };
        Ok(Self { file, layout, camera, wind_series, attachments })
    }
}

/// A program as the agent's process would find it: a path, or a name on PATH.
fn program_exists(program: &str) -> bool {
    if program.contains('/') {
        return Path::new(program).is_file();
    }
    std::env::var_os("PATH").is_some_and(|paths| std::env::split_paths(&paths).any(|dir| dir.join(program).is_file()))
}

/// `camera.pad (line 7)`: the scenario's field that names a file.
fn field(file: &ScenarioFile, table: &str, key: &str) -> String {
    match line_of(&file.text, table, key) {
        Some(line) => format!("{table}.{key} (line {line})"),
        None => format!("{table}.{key}"),
    }
}

fn named_invalid(file: &ScenarioFile, table: &str, key: &str, what: &str, cause: impl std::fmt::Display) -> Error {
    Error::invalid(&file.path, field(file, table, key), format!("{what}, but: {cause}"))
}

/// A file a scenario names, as text and bytes; a missing file, a folder or unreadable
/// bytes are the scenario's error.
fn read_named(file: &ScenarioFile, table: &str, key: &str, path: &PathBuf, what: &str) -> Result<(String, Vec<u8>)> {
    let fail = |why: String| Err(Error::invalid(&file.path, field(file, table, key), format!("{what}, but {}: {why}", path.display())));
    if path.is_dir() {
        return fail("is a folder".into());
    }
    let data = match std::fs::read(path) {
        Ok(d) => d,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return fail("no such file".into()),
        Err(e) => return fail(e.to_string()),
    };
    match String::from_utf8(data.clone()) {
        Ok(text) => Ok((text, data)),
        Err(e) => fail(format!("not UTF-8 text ({e})")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn fixtures() -> PathBuf {
        PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures")
    }

    fn scenario_in(dir: &Path, body: &str) -> PathBuf {
        let path = dir.join("s.toml");
        std::fs::write(&path, format!("name = \"t\"\nduration_s = 5\n{body}")).unwrap();
        path
    }

    #[test]
    fn every_named_file_is_checked_and_named_in_the_error() {
        let dir = tempfile::tempdir().unwrap();
        let f = fixtures();
        let camera = f.join("cameras/logitech-640x480.toml");
        let pad = f.join("pads/paper-pad.toml");
        let good = format!("[camera]\nmodel = \"{}\"\npad = \"{}\"\n", camera.display(), pad.display());
        let run = PreparedRun::load(&scenario_in(dir.path(), &good)).unwrap();
        assert_eq!(run.attachments.len(), 2);

        let missing = good.replace(&pad.display().to_string(), "/nowhere/pad.toml");
        let err = PreparedRun::load(&scenario_in(dir.path(), &missing)).unwrap_err();
        assert!(err.is_bad_input());
        let text = err.to_string();
        assert!(text.contains("s.toml") && text.contains("camera.pad (line 5)") && text.contains("/nowhere/pad.toml"), "{text}");

        let folder = good.replace(&camera.display().to_string(), &dir.path().display().to_string());
        let text = PreparedRun::load(&scenario_in(dir.path(), &folder)).unwrap_err().to_string();
        assert!(text.contains("camera.model (line 4)") && text.contains("is a folder"), "{text}");

        let bad_camera = dir.path().join("fx0.toml");
        std::fs::write(&bad_camera, std::fs::read_to_string(&camera).unwrap().replace("fx = ", "fx = 0 #")).unwrap();
        let text = PreparedRun::load(&scenario_in(dir.path(), &good.replace(&camera.display().to_string(), &bad_camera.display().to_string()))).unwrap_err().to_string();
        assert!(text.contains("camera.model") && text.contains("fx0.toml") && text.contains("`fx`"), "{text}");

        let csv = dir.path().join("w.csv");
        std::fs::write(&csv, "t,north,east,down\n0,1,0,0\n1,x,0,0\n").unwrap();
        let text = PreparedRun::load(&scenario_in(dir.path(), &format!("{good}[wind]\ncsv = \"w.csv\"\n"))).unwrap_err().to_string();
        assert!(text.contains("wind.csv (line 7)") && text.contains("w.csv: line 3"), "{text}");

        let agent = dir.path().join("agent.toml");
        std::fs::write(&agent, "[pid]\nmax_speed_mps = -1\n").unwrap();
        let text = PreparedRun::load(&scenario_in(dir.path(), &format!("{good}[agent]\nconfig = \"agent.toml\"\n"))).unwrap_err().to_string();
        assert!(text.contains("agent.config (line 7)") && text.contains("pid.max_speed_mps"), "{text}");
    }
}
