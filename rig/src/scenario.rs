//! Scenario files: what to fly, against what, and what counts as a pass. Errors name
//! the file, the line and the field.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::camera::render::{Lighting, LightingPreset};
use crate::config::{SimConfig, VehicleConfig};
use crate::error::{Error, Result};
use crate::world::platform::PlatformConfig;
use crate::world::wind::WindConfig;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Scenario {
    pub name: String,
    #[serde(default)]
    pub tags: Vec<String>,
    #[serde(default)]
    pub description: String,
    /// Simulated seconds at most.
    #[schemars(range(min = 0, max = 3600))]
    pub duration_s: f64,
    /// End the run when the platform has driven its whole path (the paper's follow
    /// test: "the end of the experiment"); `duration_s` stays the upper bound.
    #[serde(default)]
    pub stop_with_platform: bool,
    #[serde(default)]
    pub seed: u64,
    #[serde(default, deserialize_with = "backend_table")]
    pub backend: Backend,
    #[serde(default)]
    pub vehicle: VehicleConfig,
    #[serde(default)]
    pub wind: WindConfig,
    #[serde(default)]
    pub platform: PlatformConfig,
    pub camera: CameraSection,
    /// The agent under test. A scenario with `[[steps]]` and no `[agent]` table flies
    /// the steps alone; one without steps always has an agent (the default one).
    #[serde(default)]
    pub agent: AgentSection,
    /// Whether the file has an `[agent]` table (see `flies_agent`).
    #[serde(skip)]
    pub agent_given: bool,
    #[serde(default)]
    pub record: RecordSection,
    /// Criteria by metric name: `true`/`false`, or a comparison such as "< 0.15".
    #[serde(default)]
    pub criteria: BTreeMap<String, Criterion>,
    /// How the run may end and pass (`/run/end` causes). Default: the flight's own
    /// ends, duration_reached, platform_stopped, agent_finished and steps_done. A fault scenario
    /// whose agent is meant to give up safely adds agent_failed.
    #[serde(default = "default_passing_ends")]
    pub passing_ends: Vec<crate::run::end::EndCause>,
    /// Faults to inject: `[[faults]]` entries of kind, target, parameters and when
    /// (`at_s`/`duration_s`, or a trigger).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub faults: Vec<crate::run::faults::FaultSpec>,
    /// Scripted steps: actions the rig takes as a ground station would, each with
    /// expectations and a deadline (`[[steps]]`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub steps: Vec<crate::run::steps::StepSpec>,
}

/// Which flight controller the agent flies.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(tag = "kind", rename_all = "kebab-case", deny_unknown_fields)]
pub enum Backend {
    /// The rig's own PX4-compatible vehicle.
    #[default]
    Builtin,
    /// PX4 SITL, started by the rig and flying the rig's world through the simulator
    /// API (TCP 4560 + instance); its offboard link (UDP 14540/14580 + instance) is
    /// routed to the agent.
    Px4Sitl {
        /// The `px4` binary (relative to the scenario); default: PX4_SITL_BIN.
        #[serde(default)]
        px4: Option<PathBuf>,
        /// PX4's instance; default: the first whose ports are free. At most 249: PX4
        /// makes it system instance + 1, and MAV_SYS_ID stops at 250.
        #[serde(default)]
        #[schemars(range(max = 249))]
        instance: Option<u16>,
        /// Seconds PX4 has to connect to the simulator port.
        #[serde(default = "default_connect_timeout_s")]
        #[schemars(range(min = 0, max = 3600))]
        connect_timeout_s: f64,
        /// Seconds of PX4's silence that end the run.
        #[serde(default = "default_reply_timeout_s")]
        #[schemars(range(min = 0, max = 3600))]
        reply_timeout_s: f64,
    },
    /// A Pixhawk in HITL mode on a serial port: the simulator API and its MAVLink on
    /// the one link, paced by the wall clock.
    Pixhawk {
        serial: PathBuf,
        #[serde(default = "default_baud")]
        baud: u32,
        /// Refuse a board whose HEARTBEAT does not say HITL (off only for stand-ins).
        #[serde(default = "default_true")]
        hitl_check: bool,
        #[serde(default = "default_reply_timeout_s")]
        #[schemars(range(min = 0, max = 3600))]
        reply_timeout_s: f64,
    },
    /// A vehicle already flying with its own simulator (PX4 SITL with Gazebo or SIH):
    /// the camera is rendered from its telemetry, paced by the wall clock; the
    /// scenario's wind cannot reach it.
    Attach {
        /// Where its MAVLink is: `udpin:HOST:PORT` (the rig listens there; PX4 SITL
        /// sends its offboard link to 14540) or `udpout:HOST:PORT` (the rig sends first).
        #[serde(default = "default_attach_address")]
        address: String,
        /// Seconds without its telemetry that end the run.
        #[serde(default = "default_reply_timeout_s")]
        #[schemars(range(min = 0, max = 3600))]
        telemetry_timeout_s: f64,
    },
}

/// `backend` is a table with a `kind`; a string there (`backend = "px4-sitl"`) would get
/// serde's "expected internally tagged enum", which says nothing to a user.
fn backend_table<'de, D: serde::Deserializer<'de>>(deserializer: D) -> Result<Backend, D::Error> {
    struct TableVisitor;
    impl<'de> serde::de::Visitor<'de> for TableVisitor {
        type Value = Backend;
        fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
            f.write_str("a table with a kind, such as [backend] kind = \"px4-sitl\" (kinds: builtin, px4-sitl, pixhawk, attach)")
        }
        fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<Backend, A::Error> {
            Backend::deserialize(serde::de::value::MapAccessDeserializer::new(map))
        }
    }
    deserializer.deserialize_any(TableVisitor)
}

impl Backend {
    /// The `px4` binary a px4-sitl backend starts: its own `px4`, else PX4_SITL_BIN's;
    /// and whether it came from the environment. None for other backends, or when
    /// neither names one.
    pub fn px4_binary(&self) -> Option<(PathBuf, bool)> {
        match self {
            Backend::Px4Sitl { px4: Some(p), .. } => Some((p.clone(), false)),
            Backend::Px4Sitl { px4: None, .. } => std::env::var_os("PX4_SITL_BIN").map(|p| (PathBuf::from(p), true)),
            _ => None,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            Backend::Builtin => "builtin",
            Backend::Px4Sitl { .. } => "px4-sitl",
            Backend::Pixhawk { .. } => "pixhawk",
            Backend::Attach { .. } => "attach",
        }
    }
}

fn default_passing_ends() -> Vec<crate::run::end::EndCause> {
    use crate::run::end::EndCause;
    vec![EndCause::DurationReached, EndCause::PlatformStopped, EndCause::AgentFinished, EndCause::StepsDone]
}

fn default_connect_timeout_s() -> f64 {
    60.0
}

fn default_reply_timeout_s() -> f64 {
    5.0
}

fn default_baud() -> u32 {
    921_600
}

fn default_true() -> bool {
    true
}

fn default_attach_address() -> String {
    "udpin:127.0.0.1:14540".into()
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum LightingChoice {
    Preset(LightingPreset),
    Custom(Lighting),
}

/// By hand rather than untagged: serde's untagged enum says only "data did not match
/// any variant"; this one names the presets, or what in the table was wrong.
impl<'de> Deserialize<'de> for LightingChoice {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct LightingVisitor;
        impl<'de> serde::de::Visitor<'de> for LightingVisitor {
            type Value = LightingChoice;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a preset (\"sunny\", \"overcast\", \"dusk\") or a table { gain = ..., contrast = ..., gamma = ... }")
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<LightingChoice, E> {
                LightingPreset::deserialize(serde::de::value::StrDeserializer::<E>::new(v)).map(LightingChoice::Preset)
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<LightingChoice, A::Error> {
                Lighting::deserialize(serde::de::value::MapAccessDeserializer::new(map)).map(LightingChoice::Custom)
            }
        }
        deserializer.deserialize_any(LightingVisitor)
    }
}

impl Default for LightingChoice {
    fn default() -> Self {
        LightingChoice::Preset(LightingPreset::Sunny)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CameraSection {
    /// Camera model file, relative to the scenario.
    pub model: PathBuf,
    /// Pad layout file, relative to the scenario.
    pub pad: PathBuf,
    #[serde(default)]
    pub lighting: LightingChoice,
    /// Sensor noise, grey levels.
    #[serde(default)]
    #[schemars(range(min = 0, max = 100))]
    pub noise: f64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct AgentSection {
    /// The agent's program and leading arguments; default: the `agent` beside `rig`.
    #[serde(default)]
    pub command: Vec<String>,
    /// The agent's configuration file, relative to the scenario.
    pub config: Option<PathBuf>,
    /// When the agent's reaction to a frame takes effect: `next_frame` (a processing
    /// latency of one frame period, and the rig renders while the agent works) or
    /// `immediate` (at the frame's own delivery time).
    #[serde(default)]
    pub reaction: Reaction,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Reaction {
    #[default]
    NextFrame,
    Immediate,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct RecordSection {
    /// Every Nth camera frame is recorded as a JPEG (0: none).
    #[serde(default = "default_image_every")]
    pub image_every: u32,
}

fn default_image_every() -> u32 {
    10
}

impl Default for RecordSection {
    fn default() -> Self {
        Self { image_every: default_image_every() }
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum Criterion {
    Flag(bool),
    /// "< 0.15", ">= 0.9", "== 0" ...
    Compare(String),
}

/// By hand rather than untagged: `crashed = 1` gets "expected true or false, or a
/// comparison", not serde's "data did not match any variant".
impl<'de> Deserialize<'de> for Criterion {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct CriterionVisitor;
        impl<'de> serde::de::Visitor<'de> for CriterionVisitor {
            type Value = Criterion;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("true or false (a flag metric), or a comparison in quotes such as \"< 0.15\"")
            }
            fn visit_bool<E: serde::de::Error>(self, v: bool) -> Result<Criterion, E> {
                Ok(Criterion::Flag(v))
            }
            fn visit_str<E: serde::de::Error>(self, v: &str) -> Result<Criterion, E> {
                Ok(Criterion::Compare(v.to_string()))
            }
        }
        deserializer.deserialize_any(CriterionVisitor)
    }
}

/// The metrics a criterion may name, and whether each is a flag.
pub const METRICS: &[(&str, bool)] = &[
    ("landed_on_pad", true),
    ("crashed", true),
    ("lost_for_good", true),
    ("armed", true),
    ("completed", true),
    ("tracking_efficiency", false),
    ("touchdown_error_m", false),
    ("touchdown_speed_mps", false),
    ("time_to_land_s", false),
    ("tracking_rmse_m", false),
    ("settling_time_s", false),
    ("pad_losses", false),
    ("aborts", false),
    ("frames_dropped", false),
];

#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Op {
    Lt,
    Le,
    Gt,
    Ge,
    Eq,
    Ne,
}

impl Op {
    pub fn holds(self, a: f64, b: f64) -> bool {
        match self {
            Op::Lt => a < b,
            Op::Le => a <= b,
            Op::Gt => a > b,
            Op::Ge => a >= b,
            Op::Eq => a == b,
            Op::Ne => a != b,
        }
    }
}

/// Parses "< 0.15" into an operator and a number.
pub fn parse_comparison(text: &str) -> Option<(Op, f64)> {
    let t = text.trim();
    let (op, rest) = [("<=", Op::Le), (">=", Op::Ge), ("==", Op::Eq), ("!=", Op::Ne), ("<", Op::Lt), (">", Op::Gt)]
        .iter()
        .find_map(|(s, op)| t.strip_prefix(s).map(|r| (*op, r)))?;
    let v: f64 = rest.trim().parse().ok()?;
    v.is_finite().then_some((op, v))
}

/// Where a field of a TOML document starts: the line of `key` inside `[table]`.
pub(crate) fn line_of(text: &str, table: &str, key: &str) -> Option<usize> {
    let mut in_table = table.is_empty();
    for (i, line) in text.lines().enumerate() {
        let l = line.trim();
        if l.starts_with('[') {
            in_table = l.trim_matches(|c| c == '[' || c == ']').trim() == table;
            continue;
        }
        if in_table && (l.starts_with(&format!("{key} ")) || l.starts_with(&format!("{key}="))) {
            return Some(i + 1);
        }
    }
    None
}

/// Whether a scenario's text has an `[agent]` table (it parsed already).
fn agent_given(text: &str) -> bool {
    toml::from_str::<toml::Table>(text).is_ok_and(|t| t.contains_key("agent"))
}

impl Scenario {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::input(path, e))?;
        Self::parse(&text, path)
    }

    /// A scenario as a run's record carries it: its paths are not looked up again.
    pub fn parse_unresolved(text: &str, path: &Path) -> Result<Self> {
        let mut s: Scenario = toml::from_str(text).map_err(|e| Error::Toml { file: path.to_path_buf(), message: e.to_string() })?;
        s.agent_given = agent_given(text);
        Ok(s)
    }

    /// Whether an agent flies: always without steps; with steps, when the scenario
    /// has an `[agent]` table (the agent flies while the steps act and check).
    pub fn flies_agent(&self) -> bool {
        self.steps.is_empty() || self.agent_given
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut s: Scenario = toml::from_str(text).map_err(|e| Error::Toml { file: path.to_path_buf(), message: e.to_string() })?;
        s.agent_given = agent_given(text);
        let base = path.parent().unwrap_or(Path::new("."));
        let resolve = |p: &mut PathBuf| {
            if p.is_relative() {
                *p = base.join(&*p);
            }
        };
        resolve(&mut s.camera.model);
        resolve(&mut s.camera.pad);
        if let Some(c) = &mut s.agent.config {
            resolve(c);
        }
        if let Some(c) = &mut s.wind.csv {
            resolve(c);
        }
        if let Backend::Px4Sitl { px4: Some(p), .. } = &mut s.backend {
            // A bare name is looked up on PATH, as a shell would.
            if p.components().count() > 1 {
                resolve(p);
            }
        }
        s.validate(text, path)?;
        Ok(s)
    }

    fn validate(&self, text: &str, file: &Path) -> Result<()> {
        let at = |table: &str, key: &str| {
            let field = if table.is_empty() { key.to_string() } else { format!("{table}.{key}") };
            match line_of(text, table, key) {
                Some(line) => format!("{field} (line {line})"),
                None => field,
            }
        };
        let bad = |table: &str, key: &str, expected: &str| Err(Error::invalid(file, at(table, key), expected));
        if self.name.trim().is_empty() {
            return bad("", "name", "a name");
        }
        if !(self.duration_s.is_finite() && self.duration_s > 0.0 && self.duration_s <= 3600.0) {
            return bad("", "duration_s", "a duration from 0 to 3600 s");
        }
        if self.stop_with_platform && self.platform.path.is_empty() {
            return bad("", "stop_with_platform", "a platform with a path to drive ([platform] path), or false");
        }
        if !(self.camera.noise.is_finite() && (0.0..=100.0).contains(&self.camera.noise)) {
            return bad("camera", "noise", "0 to 100 grey levels");
        }
        if let LightingChoice::Custom(l) = &self.camera.lighting {
            if ![l.gain, l.contrast, l.gamma].iter().all(|v| v.is_finite() && *v > 0.0 && *v < 10.0) {
                return bad("camera", "lighting", "a preset (sunny, overcast, dusk) or gain, contrast and gamma above 0");
            }
        }
        for (name, criterion) in &self.criteria {
            let Some(&(_, is_flag)) = METRICS.iter().find(|(m, _)| m == name) else {
                let known: Vec<&str> = METRICS.iter().map(|(m, _)| *m).collect();
                return bad("criteria", name, &format!("one of the metrics {}", known.join(", ")));
            };
            match (criterion, is_flag) {
                (Criterion::Flag(_), true) => {}
                (Criterion::Flag(_), false) => return bad("criteria", name, "a comparison such as \"< 0.15\" (this metric is a number)"),
                (Criterion::Compare(_), true) => return bad("criteria", name, "true or false (this metric is a flag)"),
                (Criterion::Compare(c), false) => {
                    if parse_comparison(c).is_none() {
                        return bad("criteria", name, "a comparison: <, <=, >, >=, == or != and a number, such as \"< 0.15\"");
                    }
                }
            }
        }
        {
            use crate::run::end::EndCause;
            if self.passing_ends.is_empty() || self.passing_ends.iter().any(|e| matches!(e, EndCause::Interrupted | EndCause::RigError)) {
                return bad("", "passing_ends", "run-end causes such as agent_finished or agent_failed (not empty; interrupted and rig_error never pass)");
            }
        }
        let timeout_ok = |v: f64| v.is_finite() && v > 0.0 && v <= 3600.0;
        match &self.backend {
            Backend::Builtin => {}
            Backend::Px4Sitl { instance, connect_timeout_s, reply_timeout_s, .. } => {
                if self.backend.px4_binary().is_none() {
                    return bad("backend", "px4", "the path of PX4's `px4` binary (or PX4_SITL_BIN set in the environment)");
                }
                if instance.is_some_and(|i| i > crate::hil::px4::MAX_INSTANCE) {
                    return bad("backend", "instance", "PX4's instance, 0 to 249 (PX4 makes it MAVLink system instance + 1, and MAV_SYS_ID stops at 250)");
                }
                if !timeout_ok(*connect_timeout_s) {
                    return bad("backend", "connect_timeout_s", "seconds, above 0 and at most 3600");
                }
                if !timeout_ok(*reply_timeout_s) {
                    return bad("backend", "reply_timeout_s", "seconds, above 0 and at most 3600");
                }
            }
            Backend::Pixhawk { baud, reply_timeout_s, .. } => {
                if *baud == 0 {
                    return bad("backend", "baud", "a baud rate such as 921600");
                }
                if !timeout_ok(*reply_timeout_s) {
                    return bad("backend", "reply_timeout_s", "seconds, above 0 and at most 3600");
                }
            }
            Backend::Attach { address, telemetry_timeout_s } => {
                if crate::run::backend::attach::AttachAddress::parse(address).is_none() {
                    return bad("backend", "address", "udpin:HOST:PORT or udpout:HOST:PORT, HOST an IP address");
                }
                if !timeout_ok(*telemetry_timeout_s) {
                    return bad("backend", "telemetry_timeout_s", "seconds, above 0 and at most 3600");
                }
            }
        }
        crate::run::faults::validate(&self.faults, self.duration_s, self.backend.name(), text, file)?;
        let builtin_params = matches!(self.backend, Backend::Builtin).then(crate::vehicle::params::ParamStore::default);
        crate::run::steps::validate(&self.steps, self.duration_s, builtin_params.as_ref(), &self.faults, self.backend.name(), self.flies_agent(), text, file)?;
        // The world's own rules, with this file's name.
        self.sim().validate(file)?;
        Ok(())
    }

    pub fn sim(&self) -> SimConfig {
        SimConfig { seed: self.seed, vehicle: self.vehicle.clone(), wind: self.wind.clone(), platform: self.platform.clone() }
    }

    pub fn lighting(&self) -> Lighting {
        match &self.camera.lighting {
            LightingChoice::Preset(p) => p.lighting(),
            LightingChoice::Custom(l) => *l,
        }
    }
}

pub fn schema() -> serde_json::Value {
    serde_json::to_value(schemars::schema_for!(Scenario)).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    const GOOD: &str = "name = \"t\"\nduration_s = 10\n\n[camera]\nmodel = \"c.toml\"\npad = \"p.toml\"\n\n[criteria]\nlanded_on_pad = true\ntouchdown_error_m = \"< 0.15\"\n";

    #[test]
    fn parses_and_resolves_paths() {
        let s = Scenario::parse(GOOD, Path::new("/x/s.toml")).unwrap();
        assert_eq!(s.camera.model, PathBuf::from("/x/c.toml"));
        assert_eq!(parse_comparison(">= 0.9"), Some((Op::Ge, 0.9)));
    }

    #[test]
    fn errors_name_file_line_and_field() {
        let f = Path::new("scen.toml");
        let err = Scenario::parse(&GOOD.replace("\"< 0.15\"", "\"about 0.15\""), f).unwrap_err().to_string();
        assert!(err.contains("scen.toml") && err.contains("criteria.touchdown_error_m (line 10)"), "{err}");
        let err = Scenario::parse(&GOOD.replace("landed_on_pad", "landed"), f).unwrap_err().to_string();
        assert!(err.contains("criteria.landed (line 9)") && err.contains("one of the metrics"), "{err}");
        let err = Scenario::parse(&GOOD.replace("duration_s = 10", "duration_s = -1"), f).unwrap_err().to_string();
        assert!(err.contains("duration_s (line 2)"), "{err}");
        let err = Scenario::parse(&GOOD.replace("pad = ", "pads = "), f).unwrap_err().to_string();
        assert!(err.contains("scen.toml") && err.contains("line 6") && err.contains("pads"), "{err}");
    }
}
