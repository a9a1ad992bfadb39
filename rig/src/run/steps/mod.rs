//! Scripted steps: a scenario's `[[steps]]`, each an action the rig takes as a ground
//! station or companion computer would (arm, take off, set a parameter, stream
//! setpoints...) and expectations checked on what the vehicle says, with a deadline.
//! This file reads and checks them before anything runs (every field named by file,
//! line and entry); `runner` plays them on simulated time without I/O.

pub(crate) mod drive;
pub mod runner;
pub mod suite;

use std::collections::BTreeMap;
use std::path::Path;

use mavlink::dialects::common::{MavCmd, MavMessage, MavResult};
use mavlink::Message;
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::run::faults::{FaultKind, FaultParams, FaultSpec};
use crate::scenario::{parse_comparison, Criterion, Op, METRICS};
use crate::vehicle::modes::{px4_main_sub_of, px4_mode_names};

/// One `[[steps]]` entry of a scenario.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct StepSpec {
    pub action: Action,
    /// Seconds from the step's start within which its expectations must hold (and,
    /// with `hold_s`, keep holding); default 10.
    #[serde(default = "default_within_s")]
    #[schemars(range(min = 0, max = 3600))]
    pub within_s: f64,
    /// Seconds the expectations must keep holding before the step passes; a step
    /// without expectations (a plain `wait`) passes after this long.
    #[serde(default)]
    #[schemars(range(min = 0, max = 3600))]
    pub hold_s: f64,
    /// Seconds from the step's start before which the expectations must not hold yet:
    /// a failsafe that acts before COM_OF_LOSS_T is a failure too.
    #[serde(default)]
    #[schemars(range(min = 0, max = 3600))]
    pub after_s: f64,
    /// `arm`, `disarm`: force it (PX4's magic 21196), past the pre-arm checks.
    #[serde(default)]
    pub force: bool,
    /// `takeoff`: metres above home (default: the vehicle's MIS_TAKEOFF_ALT).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub altitude_m: Option<f64>,
    /// `mode`: PX4's mode name (`OFFBOARD`, `AUTO.LOITER`, ...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
    /// `setpoint`: the frame of position and velocity (default `local_ned`).
    #[serde(default)]
    pub frame: SetpointFrame,
    /// `setpoint`: north, east, down in metres (body: forward, right, down).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_m: Option<[f64; 3]>,
    /// `setpoint`: metres per second in the same frame.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub velocity_mps: Option<[f64; 3]>,
    /// `setpoint`: how often it is sent (default 20 Hz; PX4 needs at least 2 Hz).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0, max = 1000))]
    pub rate_hz: Option<f64>,
    /// `param_set`: the parameter's name; `command`: the MAV_CMD's name.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub name: Option<String>,
    /// `param_set`: the value; an integer for PX4's INT32 parameters, a number with a
    /// point for REAL32 ones.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub value: Option<ParamNumber>,
    /// `command`: param1 to param7 (missing ones are 0).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub params: Vec<f64>,
    /// `fault`: the fault it starts, the index of a `[[faults]]` entry with no time of
    /// its own (no at_s, no trigger) or one given inline (kind, target, params).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fault: Option<StepFault>,
    /// `fault`: how long the fault lasts from the step's start (default: to the end
    /// of the run, or the `[[faults]]` entry's own duration_s).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    #[schemars(range(min = 0, max = 3600))]
    pub duration_s: Option<f64>,
    #[serde(default)]
    pub expect: Expect,
}

/// The fault a `fault` step starts.
#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum StepFault {
    /// The index of a `[[faults]]` entry.
    Entry(usize),
    Inline(InlineFault),
}

/// By hand rather than untagged: serde's untagged enum says only "data did not match
/// any variant"; this one says what was expected, or what in the table was wrong.
impl<'de> Deserialize<'de> for StepFault {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct StepFaultVisitor;
        impl<'de> serde::de::Visitor<'de> for StepFaultVisitor {
            type Value = StepFault;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("the index of a [[faults]] entry (0, 1, ...) or a fault table { kind = ..., target = ..., params = { ... } }")
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<StepFault, E> {
                usize::try_from(v).map(StepFault::Entry).map_err(|_| E::invalid_value(serde::de::Unexpected::Unsigned(v), &self))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<StepFault, E> {
                usize::try_from(v).map(StepFault::Entry).map_err(|_| E::invalid_value(serde::de::Unexpected::Signed(v), &self))
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(self, map: A) -> Result<StepFault, A::Error> {
                InlineFault::deserialize(serde::de::value::MapAccessDeserializer::new(map)).map(StepFault::Inline)
            }
        }
        deserializer.deserialize_any(StepFaultVisitor)
    }
}

/// A fault given in the step, as a `[[faults]]` entry without its time.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct InlineFault {
    pub kind: FaultKind,
    pub target: String,
    #[serde(default)]
    pub params: FaultParams,
}

/// The faults of a run with steps: the scenario's `[[faults]]` (each entry a step names
/// taking the step's duration_s when it gives one), then each step's inline fault in
/// the order of the steps; and for each step, the index among them of the fault it
/// starts (the record's `/faults` index).
pub fn fault_plan(faults: &[FaultSpec], steps: &[StepSpec]) -> (Vec<FaultSpec>, Vec<Option<usize>>) {
    let mut all = faults.to_vec();
    let mut starts = Vec::with_capacity(steps.len());
    for s in steps {
        let index = match (&s.fault, s.action) {
            (Some(StepFault::Entry(i)), Action::Fault) if *i < faults.len() => {
                if s.duration_s.is_some() {
                    all[*i].duration_s = s.duration_s;
                }
                Some(*i)
            }
            (Some(StepFault::Inline(f)), Action::Fault) => {
                all.push(FaultSpec { kind: f.kind, target: f.target.clone(), at_s: None, duration_s: s.duration_s, trigger: None, params: f.params.clone() });
                Some(all.len() - 1)
            }
            _ => None,
        };
        starts.push(index);
    }
    (all, starts)
}

fn default_within_s() -> f64 {
    10.0
}

/// What a step does.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Action {
    /// Nothing: only the expectations (or `hold_s` of time).
    Wait,
    Arm,
    Disarm,
    /// MAV_CMD_NAV_TAKEOFF to `altitude_m` above home.
    Takeoff,
    Land,
    Rtl,
    /// MAV_CMD_DO_SET_MODE to PX4's `mode`.
    Mode,
    /// Streams SET_POSITION_TARGET_LOCAL_NED at `rate_hz` until `stop_setpoints` (or
    /// the next `setpoint`).
    Setpoint,
    StopSetpoints,
    ParamSet,
    /// A COMMAND_LONG of MAV_CMD `name` with `params`.
    Command,
    /// Starts a sensor, vehicle, link or camera fault (`fault`), ended after
    /// `duration_s` if given.
    Fault,
    /// Starts the scenario's agent (which then is not started with the run).
    StartAgent,
    /// Stops the agent (SIGTERM, then SIGKILL after a grace), its exit recorded; the
    /// run goes on with the steps.
    StopAgent,
}

impl Action {
    pub fn name(self) -> String {
        serde_json::to_value(self).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum SetpointFrame {
    /// MAV_FRAME_LOCAL_NED (1): north, east, down from home.
    #[default]
    LocalNed,
    /// MAV_FRAME_BODY_NED (8): forward, right, down, turned by the vehicle's yaw.
    BodyNed,
}

/// A parameter's value: PX4's INT32 or REAL32.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum ParamNumber {
    Int(i64),
    Real(f64),
}

impl ParamNumber {
    pub fn as_f64(self) -> f64 {
        match self {
            ParamNumber::Int(v) => v as f64,
            ParamNumber::Real(v) => v,
        }
    }
}

/// What must hold for a step to pass. Every one given must hold at once.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Expect {
    /// The COMMAND_ACK of the step's command: a MAV_RESULT without its prefix
    /// (`ACCEPTED`, `DENIED`, `TEMPORARILY_REJECTED`...), alternatives with `|`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub ack: Option<String>,
    /// The HEARTBEAT's armed flag.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub armed: Option<bool>,
    /// The HEARTBEAT's PX4 mode by name (`OFFBOARD`, `AUTO.LAND`...).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub mode: Option<String>,
    /// Height above home (GLOBAL_POSITION_INT relative_alt): `"4.0 +- 0.3"` or a
    /// comparison such as `"> 3"`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub altitude_m: Option<String>,
    /// LOCAL_POSITION_NED within a distance of a point.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub position_ned_m: Option<PositionExpect>,
    /// EXTENDED_SYS_STATE's landed state is ON_GROUND (true) or not (false).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub landed: Option<bool>,
    /// PARAM_VALUE of each parameter (the rig asks for it with PARAM_REQUEST_READ).
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub param: BTreeMap<String, ParamNumber>,
    /// Messages per second by name, over the last `RATE_WINDOW_S`: `">= 50"`.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub rate_hz: BTreeMap<String, String>,
    /// A STATUSTEXT since the step started whose text matches this regular expression.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub statustext: Option<String>,
    /// A message since the step started, by name, whose fields have these values
    /// (numbers or comparisons such as `"> 0"`, enum names as strings).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub message: Option<MessageExpect>,
    /// Metrics `rig eval` computes, by their criteria names, over the run's record so
    /// far (from its start to the moment checked): flags as true or false, numbers as
    /// comparisons such as `">= 0.6"`. A metric not measured yet (no detection yet, no
    /// touchdown yet) does not hold.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub metric: BTreeMap<String, Criterion>,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct PositionExpect {
    /// North, east, down in metres, in the vehicle's local frame (origin at home).
    pub at: [f64; 3],
    pub within_m: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct MessageExpect {
    /// The MAVLink message's name (`AUTOPILOT_VERSION`).
    pub name: String,
    /// Its fields as rust-mavlink's serde names them (`autopilot`, `mavtype`...).
    #[serde(default)]
    #[schemars(with = "BTreeMap<String, serde_json::Value>")]
    pub fields: BTreeMap<String, serde_json::Value>,
}

/// The metrics that come from the agent's answers to camera frames (`rig eval`).
const FRAME_METRICS: [&str; 7] = ["tracking_efficiency", "pad_losses", "lost_for_good", "aborts", "tracking_rmse_m", "settling_time_s", "frames_dropped"];

/// How long a message rate is measured over.
pub const RATE_WINDOW_S: f64 = 2.0;
/// Faster than any MAVLink stream (an expected rate above it can never hold).
const RATE_MAX_HZ: f64 = 1000.0;

/// A number to check: near a value, or compared with one.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum NumberCheck {
    Near { value: f64, tolerance: f64 },
    Compare(Op, f64),
}

impl NumberCheck {
    /// `"4.0 +- 0.3"` (also `±`) or a comparison such as `"> 3"`.
    pub fn parse(text: &str) -> Option<Self> {
        if let Some((v, t)) = text.split_once("+-").or_else(|| text.split_once('±')) {
            let (value, tolerance) = (v.trim().parse::<f64>().ok()?, t.trim().parse::<f64>().ok()?);
            return (value.is_finite() && tolerance.is_finite() && tolerance >= 0.0).then_some(NumberCheck::Near { value, tolerance });
        }
        parse_comparison(text).map(|(op, v)| NumberCheck::Compare(op, v))
    }

    pub fn holds(self, x: f64) -> bool {
        match self {
            NumberCheck::Near { value, tolerance } => (x - value).abs() <= tolerance,
            NumberCheck::Compare(op, v) => op.holds(x, v),
        }
    }

    /// The largest value that satisfies it (None: no upper bound).
    fn upper(self) -> Option<f64> {
        match self {
            NumberCheck::Near { value, tolerance } => Some(value + tolerance),
            NumberCheck::Compare(Op::Lt | Op::Le | Op::Eq, v) => Some(v),
            NumberCheck::Compare(..) => None,
        }
    }

    /// The smallest value that satisfies it (None: no lower bound).
    fn lower(self) -> Option<f64> {
        match self {
            NumberCheck::Near { value, tolerance } => Some(value - tolerance),
            NumberCheck::Compare(Op::Gt | Op::Ge | Op::Eq, v) => Some(v),
            NumberCheck::Compare(..) => None,
        }
    }
}

/// A MAV_CMD by its name (`MAV_CMD_NAV_TAKEOFF`, or without the prefix).
pub fn mav_cmd(name: &str) -> Option<MavCmd> {
    let full = if name.starts_with("MAV_CMD_") { name.to_string() } else { format!("MAV_CMD_{name}") };
    enum_by_name(&full)
}

/// A MAV_RESULT by its name without the prefix (`ACCEPTED`).
pub fn mav_result(name: &str) -> Option<MavResult> {
    enum_by_name(&format!("MAV_RESULT_{}", name.trim()))
}

/// The MAV_RESULT's name without its prefix.
pub fn result_name(result: MavResult) -> String {
    enum_name(&serde_json::to_value(result).unwrap_or_default()).trim_start_matches("MAV_RESULT_").to_string()
}

/// A MAVLink enum by its variant's name (rust-mavlink's serde tags unit variants as
/// `{"type": NAME}`).
fn enum_by_name<T: serde::de::DeserializeOwned>(name: &str) -> Option<T> {
    serde_json::from_value(serde_json::json!({ "type": name })).or_else(|_| serde_json::from_value(serde_json::Value::String(name.into()))).ok()
}

/// The name of a MAVLink enum's value as serde gives it (`{"type": NAME}` or `NAME`).
pub fn enum_name(value: &serde_json::Value) -> String {
    value.get("type").unwrap_or(value).as_str().unwrap_or_default().to_string()
}

/// The main and sub mode of a mode a step names, by PX4's name for it (every mode PX4
/// reports; the built-in vehicle denies those it does not fly, as PX4 denies a mission
/// it does not have).
pub fn mode_by_name(name: &str) -> Option<(u8, u8)> {
    px4_main_sub_of(name)
}

fn mode_names() -> String {
    px4_mode_names().join(", ")
}

/// Whether `name` reads as a PX4 parameter name (at most 16 of A-Z, 0-9 and _).
fn is_param_name(name: &str) -> bool {
    !name.is_empty() && name.len() <= 16 && name.bytes().all(|b| b.is_ascii_uppercase() || b.is_ascii_digit() || b == b'_')
}

/// The lines of entry `index` of `[[steps]]` (1-based line numbers), trimmed.
fn entry_lines(text: &str, index: usize) -> impl Iterator<Item = (usize, &str)> {
    let mut entry = None;
    let mut seen = 0usize;
    text.lines().enumerate().filter_map(move |(i, line)| {
        let l = line.trim();
        if l == "[[steps]]" {
            entry = Some(seen);
            seen += 1;
        } else if l.starts_with("[[") || (l.starts_with('[') && !l.starts_with("[steps.")) {
            entry = None;
        }
        (entry == Some(index)).then_some((i + 1, l))
    })
}

/// The line of `key` inside step `index` (a key of a sub-table or inline table too).
fn key_line(text: &str, index: usize, key: &str) -> Option<usize> {
    let inline = [format!("{key} "), format!("{key}="), format!("{{ {key} "), format!("{{{key} "), format!(", {key} "), format!(",{key} ")];
    entry_lines(text, index).find(|(_, l)| l.starts_with(&inline[0]) || l.starts_with(&inline[1]) || inline[2..].iter().any(|p| l.contains(p.as_str()))).map(|(n, _)| n)
}

/// Checks a scenario's steps: every field named by file, line and entry.
/// `builtin_params`: the built-in vehicle's parameters, when that is the backend (a
/// name it does not have is refused; other backends check the form of the name only).
/// `faults` and `backend`: the scenario's `[[faults]]` and its backend's name, which a
/// `fault` step's fault is checked against as `faults::validate` checks an entry.
/// `with_agent`: whether an agent flies (the scenario has `[agent]`).
#[allow(clippy::too_many_arguments)]
pub fn validate(steps: &[StepSpec], duration_s: f64, builtin_params: Option<&crate::vehicle::params::ParamStore>, faults: &[FaultSpec], backend: &str, with_agent: bool, text: &str, file: &Path) -> Result<()> {
    let mut total_s = 0.0;
    let mut named_entries: Vec<usize> = Vec::new();
    // Whether the agent runs when each step starts: from the run's start unless a step
    // starts it.
    let mut agent_running = with_agent && !steps.iter().any(|s| s.action == Action::StartAgent);
    for (i, s) in steps.iter().enumerate() {
        let at = |field: &str| {
            let name = format!("steps[{i}].{field}");
            let last = field.rsplit('.').next().unwrap_or(field);
            let first = field.split('.').next().unwrap_or(field);
            let line = key_line(text, i, last).or_else(|| key_line(text, i, first)).or_else(|| entry_lines(text, i).next().map(|(n, _)| n));
            match line {
                Some(line) => format!("{name} (line {line})"),
                None => name,
            }
        };
        let bad = |field: &str, expected: String| Err(Error::invalid(file, at(field), expected));
        let action = s.action.name();
        let seconds_ok = |v: f64| v.is_finite() && (0.0..=3600.0).contains(&v);
        if !(seconds_ok(s.within_s) && s.within_s > 0.0) {
            return bad("within_s", "seconds above 0, at most 3600".into());
        }
        if !seconds_ok(s.hold_s) || s.hold_s > s.within_s {
            return bad("hold_s", format!("seconds from 0 to the step's within_s ({})", s.within_s));
        }
        if !seconds_ok(s.after_s) || s.after_s + s.hold_s > s.within_s {
            return bad("after_s", format!("seconds from 0 such that after_s + hold_s is at most within_s ({})", s.within_s));
        }
        total_s += s.within_s;
        if total_s > duration_s {
            return bad("within_s", format!("a deadline within the scenario's duration_s ({duration_s}): the steps up to this one may take {total_s} s"));
        }
        // What each action takes: the fields of other actions are refused.
        let takes: &[&str] = match s.action {
            Action::Arm | Action::Disarm => &["force"],
            Action::Takeoff => &["altitude_m"],
            Action::Mode => &["mode"],
            Action::Setpoint => &["frame", "position_m", "velocity_mps", "rate_hz"],
            Action::ParamSet => &["name", "value"],
            Action::Command => &["name", "params"],
            Action::Fault => &["fault", "duration_s"],
            Action::Wait | Action::Land | Action::Rtl | Action::StopSetpoints | Action::StartAgent | Action::StopAgent => &[],
        };
        let given = [
            ("force", s.force),
            ("altitude_m", s.altitude_m.is_some()),
            ("mode", s.mode.is_some()),
            ("frame", s.frame != SetpointFrame::default()),
            ("position_m", s.position_m.is_some()),
            ("velocity_mps", s.velocity_mps.is_some()),
            ("rate_hz", s.rate_hz.is_some()),
            ("name", s.name.is_some()),
            ("value", s.value.is_some()),
            ("params", !s.params.is_empty()),
            ("fault", s.fault.is_some()),
            ("duration_s", s.duration_s.is_some()),
        ];
        for (field, is_given) in given {
            if is_given && !takes.contains(&field) {
                let expected = if takes.is_empty() { format!("nothing: a {action} step takes no {field}") } else { format!("only {} for a {action} step", takes.join(", ")) };
                return bad(field, expected);
            }
        }
        match s.action {
            Action::Takeoff => {
                if s.altitude_m.is_some_and(|a| !(a.is_finite() && a > 0.0 && a <= 10_000.0)) {
                    return bad("altitude_m", "metres above home, above 0".into());
                }
            }
            Action::Mode => match &s.mode {
                Some(m) if mode_by_name(m).is_some() => {}
                Some(m) => return bad("mode", format!("one of PX4's modes {} (not {m:?})", mode_names())),
                None => return bad("mode", format!("the mode to switch to: one of {}", mode_names())),
            },
            Action::Setpoint => {
                if s.position_m.is_none() && s.velocity_mps.is_none() {
                    return bad("position_m", "a position_m, a velocity_mps or both".into());
                }
                for (field, v, max) in [("position_m", s.position_m, 100_000.0), ("velocity_mps", s.velocity_mps, 1_000.0)] {
                    if v.is_some_and(|v| !v.iter().all(|x| x.is_finite() && x.abs() <= max)) {
                        return bad(field, format!("three finite numbers of at most {max} each"));
                    }
                }
                if s.rate_hz.is_some_and(|r| !(r.is_finite() && (2.0..=RATE_MAX_HZ).contains(&r))) {
                    return bad("rate_hz", "2 to 1000 Hz (PX4's offboard mode needs setpoints at 2 Hz at least)".into());
                }
            }
            Action::ParamSet => {
                let Some(name) = &s.name else { return bad("name", "the parameter's name".into()) };
                if !is_param_name(name) {
                    return bad("name", "a PX4 parameter name: up to 16 of A-Z, 0-9 and _".into());
                }
                if let Some(store) = builtin_params {
                    match store.get(name) {
                        None => return bad("name", format!("one of the built-in vehicle's parameters (`rig params` lists them), not {name}")),
                        Some(v) => {
                            let is_int = matches!(v, crate::vehicle::params::ParamValue::Int(_));
                            match s.value {
                                Some(ParamNumber::Real(_)) if is_int => return bad("value", format!("an integer: {name} is an INT32 parameter")),
                                Some(ParamNumber::Int(_)) if !is_int => return bad("value", format!("a number with a point (such as 1.0): {name} is a REAL32 parameter")),
                                _ => {}
                            }
                        }
                    }
                }
                match s.value {
                    None => return bad("value", "the value to set".into()),
                    Some(ParamNumber::Int(v)) if i32::try_from(v).is_err() => return bad("value", "an INT32 (a 32-bit integer)".into()),
                    Some(ParamNumber::Real(v)) if !(v.is_finite() && v.abs() <= f32::MAX as f64) => return bad("value", "a finite REAL32".into()),
                    _ => {}
                }
            }
            Action::Command => {
                let Some(name) = &s.name else { return bad("name", "a MAV_CMD's name, such as MAV_CMD_REQUEST_MESSAGE".into()) };
                if mav_cmd(name).is_none() {
                    return bad("name", format!("a MAV_CMD of MAVLink's common dialect, such as MAV_CMD_REQUEST_MESSAGE (not {name})"));
                }
                if s.params.len() > 7 || !s.params.iter().all(|p| p.is_finite()) {
                    return bad("params", "at most seven finite numbers (param1 to param7)".into());
                }
            }
            Action::Fault => {
                if s.duration_s.is_some_and(|d| !(seconds_ok(d) && d > 0.0)) {
                    return bad("duration_s", "seconds above 0, at most 3600 (or absent: to the end of the run)".into());
                }
                match &s.fault {
                    None => return bad("fault", "the fault to start: the index of a [[faults]] entry, or { kind, target, params }".into()),
                    Some(StepFault::Entry(n)) => {
                        let Some(entry) = faults.get(*n) else {
                            return bad("fault", format!("the index of a [[faults]] entry: 0 to {} (the scenario has {})", faults.len().saturating_sub(1), faults.len()));
                        };
                        if entry.at_s.is_some() || entry.trigger.is_some() {
                            return bad("fault", format!("a [[faults]] entry with no time of its own: faults[{n}] has an at_s or a trigger (leave them out for a step to start it)"));
                        }
                        if named_entries.contains(n) {
                            return bad("fault", format!("a [[faults]] entry no other step starts: an earlier step starts faults[{n}] already"));
                        }
                        if s.duration_s.is_some() && entry.duration_s.is_some() {
                            return bad("duration_s", format!("nothing: faults[{n}] has a duration_s of its own"));
                        }
                        if entry.kind == FaultKind::CameraDeath && s.duration_s.is_some() {
                            return bad("duration_s", "nothing: a camera that died stays dead (leave duration_s out)".into());
                        }
                        named_entries.push(*n);
                    }
                    Some(StepFault::Inline(f)) => {
                        let spec = FaultSpec { kind: f.kind, target: f.target.clone(), at_s: None, duration_s: s.duration_s, trigger: None, params: f.params.clone() };
                        let in_step = |_key: &str, field: &str, expected: String| if field == "duration_s" { bad("duration_s", expected) } else { bad(&format!("fault.{field}"), expected) };
                        crate::run::faults::check_entry(&spec, duration_s, backend, &in_step)?;
                    }
                }
            }
            Action::StartAgent | Action::StopAgent if !with_agent => {
                return bad("action", format!("an action of a scenario with an agent: {action} needs an [agent] table (this scenario flies the steps alone)"));
            }
            Action::StartAgent if agent_running => {
                return bad("action", "start_agent only while the agent is not running: it is running here (started with the run or by an earlier step, and not stopped since)".into());
            }
            Action::StopAgent if !agent_running => {
                return bad("action", "stop_agent only while the agent runs: it is not running here (a start_agent step starts it; an earlier stop_agent stopped it)".into());
            }
            Action::StartAgent => agent_running = true,
            Action::StopAgent => agent_running = false,
            Action::Wait if s.expect == Expect::default() && s.hold_s == 0.0 => {
                return bad("hold_s", "how long to wait (a wait without expectations needs hold_s)".into());
            }
            _ => {}
        }
        validate_expect(s, with_agent, &bad)?;
    }
    Ok(())
}

fn validate_expect(s: &StepSpec, with_agent: bool, bad: &dyn Fn(&str, String) -> Result<()>) -> Result<()> {
    let e = &s.expect;
    let sends_command = matches!(s.action, Action::Arm | Action::Disarm | Action::Takeoff | Action::Land | Action::Rtl | Action::Mode | Action::Command);
    if let Some(ack) = &e.ack {
        if !sends_command {
            return bad("expect.ack", format!("nothing: a {} step sends no command to acknowledge", s.action.name()));
        }
        if ack.split('|').any(|a| mav_result(a).is_none()) {
            return bad("expect.ack", "MAV_RESULT names without the prefix, such as ACCEPTED, DENIED, TEMPORARILY_REJECTED, UNSUPPORTED, FAILED (alternatives with |)".into());
        }
    }
    if let Some(m) = &e.mode {
        if mode_by_name(m).is_none() {
            return bad("expect.mode", format!("one of PX4's modes {} (not {m:?})", mode_names()));
        }
    }
    // Expectations that contradict the step's own action, or each other, can never
    // hold: refused before anything runs.
    match (s.action, e.armed, s.force) {
        (Action::Arm, Some(false), _) if e.ack.as_deref() == Some("ACCEPTED") => return bad("expect.armed", "true, or no ACCEPTED ack: an accepted arming leaves the vehicle armed".into()),
        (Action::Disarm, Some(true), _) if e.ack.as_deref() == Some("ACCEPTED") => return bad("expect.armed", "false, or no ACCEPTED ack: an accepted disarming leaves the vehicle disarmed".into()),
        (Action::Disarm, Some(true), true) => return bad("expect.armed", "false: a forced disarm always disarms".into()),
        _ => {}
    }
    if let (Action::Mode, Some(to), Some(want)) = (s.action, &s.mode, &e.mode) {
        if to != want && e.ack.as_deref() == Some("ACCEPTED") {
            return bad("expect.mode", format!("{to}, or no ACCEPTED ack: an accepted switch to {to} is in {to}"));
        }
    }
    let altitude = match &e.altitude_m {
        Some(text) => match NumberCheck::parse(text) {
            Some(c) => Some(c),
            None => return bad("expect.altitude_m", "\"VALUE +- TOLERANCE\" (such as \"4.0 +- 0.3\") or a comparison such as \"> 3\"".into()),
        },
        None => None,
    };
    if let Some(c) = altitude {
        if c.upper().is_some_and(|u| u < -1000.0) {
            return bad("expect.altitude_m", "a height the vehicle can reach (above -1000 m)".into());
        }
        if e.landed == Some(true) && c.lower().is_some_and(|l| l > 1.0) {
            return bad("expect.altitude_m", "at most about the ground's height: the step also expects landed = true".into());
        }
    }
    if let Some(p) = &e.position_ned_m {
        if !(p.at.iter().all(|x| x.is_finite()) && p.within_m.is_finite() && p.within_m > 0.0) {
            return bad("expect.position_ned_m", "at = [north, east, down] in metres and within_m above 0".into());
        }
    }
    for (name, v) in &e.param {
        if !is_param_name(name) {
            return bad(&format!("expect.param.{name}"), "a PX4 parameter name: up to 16 of A-Z, 0-9 and _".into());
        }
        if !v.as_f64().is_finite() {
            return bad(&format!("expect.param.{name}"), "a finite number".into());
        }
        if let (Action::ParamSet, Some(set), Some(value)) = (s.action, &s.name, s.value) {
            if set == name && (value.as_f64() - v.as_f64()).abs() > 1e-6 * value.as_f64().abs().max(1.0) {
                return bad(&format!("expect.param.{name}"), format!("{}: the value the step sets (a vehicle that took it reports it)", value.as_f64()));
            }
        }
    }
    for (name, text) in &e.rate_hz {
        let field = format!("expect.rate_hz.{name}");
        if MavMessage::message_id_from_name(name).is_none() {
            return bad(&field, format!("a MAVLink message of the common dialect by name, such as ATTITUDE (not {name})"));
        }
        let Some((op, v)) = parse_comparison(text) else { return bad(&field, "a comparison of messages per second, such as \">= 50\"".into()) };
        let check = NumberCheck::Compare(op, v);
        if check.lower().is_some_and(|l| l > RATE_MAX_HZ) || check.upper().is_some_and(|u| u < 0.0) || (op == Op::Lt && v <= 0.0) {
            return bad(&field, format!("a rate that can be met: from 0 to {RATE_MAX_HZ} messages per second"));
        }
        if s.within_s < RATE_WINDOW_S {
            return bad("within_s", format!("at least {RATE_WINDOW_S} s: a rate is measured over {RATE_WINDOW_S} s"));
        }
    }
    if let Some(re) = &e.statustext {
        if let Err(err) = regex::Regex::new(re) {
            return bad("expect.statustext", format!("a regular expression ({err})"));
        }
    }
    for (name, want) in &e.metric {
        let field = format!("expect.metric.{name}");
        let Some(&(_, is_flag)) = METRICS.iter().find(|(m, _)| m == name) else {
            let known: Vec<&str> = METRICS.iter().map(|(m, _)| *m).collect();
            return bad(&field, format!("one of the metrics rig eval computes: {} (not {name})", known.join(", ")));
        };
        match (want, is_flag) {
            (Criterion::Flag(_), true) => {}
            (Criterion::Flag(_), false) => return bad(&field, "a comparison such as \">= 0.6\" (this metric is a number)".into()),
            (Criterion::Compare(_), true) => return bad(&field, "true or false (this metric is a flag)".into()),
            (Criterion::Compare(text), false) => {
                if parse_comparison(text).is_none() {
                    return bad(&field, "a comparison: <, <=, >, >=, == or != and a number, such as \">= 0.6\"".into());
                }
            }
        }
        // Metrics of the camera frames are measured only while an agent answers them.
        if FRAME_METRICS.contains(&name.as_str()) && !with_agent {
            return bad(&field, format!("a metric a flight without an agent measures: {name} comes from the agent's answers to camera frames, and this scenario has no [agent]"));
        }
        // The record so far never holds the run's end: `completed` is false until then.
        if name == "completed" {
            return bad(&field, "a metric of the run so far: completed is true only once the run has ended (use criteria for it)".into());
        }
    }
    if let Some(m) = &e.message {
        let Some(id) = MavMessage::message_id_from_name(&m.name) else {
            return bad("expect.message.name", format!("a MAVLink message of the common dialect by name, such as AUTOPILOT_VERSION (not {})", m.name));
        };
        let Some(default) = MavMessage::default_message_from_id(id) else { return bad("expect.message.name", "a message the rig can decode".into()) };
        let known = serde_json::to_value(&default).unwrap_or_default();
        for (field, want) in &m.fields {
            if known.get(field).is_none() {
                let names: Vec<&str> = known.as_object().map(|o| o.keys().map(String::as_str).filter(|k| *k != "type").collect()).unwrap_or_default();
                return bad(&format!("expect.message.fields.{field}"), format!("a field of {}: {}", m.name, names.join(", ")));
            }
            if let serde_json::Value::String(t) = want {
                // A comparison string is checked when it compares numbers.
                if known[field].is_number() && NumberCheck::parse(t).is_none() {
                    return bad(&format!("expect.message.fields.{field}"), "a number, or a comparison such as \"> 0\" (the field is a number)".into());
                }
            }
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn steps(text: &str) -> std::result::Result<Vec<StepSpec>, String> {
        #[derive(Deserialize)]
        struct Doc {
            steps: Vec<StepSpec>,
        }
        let doc: Doc = toml::from_str(text).map_err(|e| e.to_string())?;
        validate(&doc.steps, 120.0, Some(&Default::default()), &[], "builtin", text.contains("[agent]"), text, Path::new("s.toml")).map_err(|e| e.to_string())?;
        Ok(doc.steps)
    }

    #[test]
    fn good_steps_read() {
        let s = steps("[[steps]]\naction = \"arm\"\nexpect = { ack = \"ACCEPTED\", armed = true }\n\n[[steps]]\naction = \"param_set\"\nname = \"COM_OBL_RC_ACT\"\nvalue = 4\n[steps.expect.param]\nCOM_OBL_RC_ACT = 4\n").unwrap();
        assert_eq!(s[0].expect.armed, Some(true));
        assert_eq!(s[1].value, Some(ParamNumber::Int(4)));
        assert_eq!(mav_cmd("REQUEST_MESSAGE"), Some(MavCmd::MAV_CMD_REQUEST_MESSAGE));
        assert_eq!(result_name(MavResult::MAV_RESULT_TEMPORARILY_REJECTED), "TEMPORARILY_REJECTED");
        assert_eq!(NumberCheck::parse("4.0 +- 0.3"), Some(NumberCheck::Near { value: 4.0, tolerance: 0.3 }));
        assert!(NumberCheck::parse("4.0 +- 0.3").unwrap().holds(4.29) && !NumberCheck::parse("4.0 +- 0.3").unwrap().holds(3.6));
        // Any mode PX4 has, not only those the built-in vehicle flies: on a board
        // without a mission, AUTO.MISSION is denied, and a bench test may say so.
        let s = steps("[[steps]]\naction = \"mode\"\nmode = \"AUTO.MISSION\"\nexpect = { ack = \"DENIED\" }\n\n[[steps]]\naction = \"wait\"\nhold_s = 1\nexpect = { mode = \"POSCTL.ORBIT\" }\n").unwrap();
        assert_eq!(mode_by_name(s[0].mode.as_deref().unwrap()), Some((4, 4)));
    }

    #[test]
    fn bad_steps_name_the_entry_the_field_and_the_line() {
        let check = |text: &str, wants: &[&str]| {
            let e = steps(text).unwrap_err();
            assert!(wants.iter().all(|w| e.contains(w)), "{e}");
        };
        check("[[steps]]\naction = \"jump\"\n", &["line 2", "jump"]);
        check("[[steps]]\naction = \"arm\"\nwithin_s = \"soon\"\n", &["line 3", "within_s"]);
        check("[[steps]]\naction = \"mode\"\nmode = \"OFFBORD\"\n", &["steps[0].mode (line 3)", "OFFBOARD"]);
        check("[[steps]]\naction = \"wait\"\nhold_s = 1\n\n[[steps]]\naction = \"param_set\"\nname = \"MPC_XY_VEL_MAXX\"\nvalue = 12.0\n", &["steps[1].name (line 7)", "built-in vehicle's parameters"]);
        check("[[steps]]\naction = \"param_set\"\nname = \"COM_OBL_RC_ACT\"\nvalue = 4.5\n", &["steps[0].value (line 4)", "integer"]);
        check("[[steps]]\naction = \"command\"\nname = \"MAV_CMD_FLY_TO_MOON\"\n", &["steps[0].name (line 3)", "MAV_CMD"]);
        check("[[steps]]\naction = \"arm\"\nexpect = { ack = \"ACCEPTED\", armed = false }\n", &["steps[0].expect.armed (line 3)", "accepted arming"]);
        check("[[steps]]\naction = \"wait\"\nexpect = { landed = true, altitude_m = \"4.0 +- 0.3\" }\n", &["steps[0].expect.altitude_m (line 3)", "landed"]);
        check("[[steps]]\naction = \"wait\"\n[steps.expect.rate_hz]\nATTITUDE = \">= 5000\"\n", &["steps[0].expect.rate_hz.ATTITUDE (line 4)", "can be met"]);
        check("[[steps]]\naction = \"wait\"\n[steps.expect.rate_hz]\nATTITUDES = \">= 50\"\n", &["steps[0].expect.rate_hz.ATTITUDES (line 4)"]);
        check("[[steps]]\naction = \"wait\"\nexpect = { statustext = \"Arming (denied\" }\n", &["steps[0].expect.statustext (line 3)", "regular expression"]);
        check("[[steps]]\naction = \"wait\"\nexpect = { message = { name = \"HEARTBEAT\", fields = { colour = 1 } } }\n", &["steps[0].expect.message.fields.colour (line 3)", "autopilot"]);
        check("[[steps]]\naction = \"wait\"\nexpect = { ack = \"ACCEPTED\" }\n", &["steps[0].expect.ack", "no command"]);
        check("[[steps]]\naction = \"land\"\naltitude_m = 3\n", &["steps[0].altitude_m (line 3)", "takes no altitude_m"]);
        check("[[steps]]\naction = \"wait\"\n", &["steps[0].hold_s (line 1)"]);
        check("[[steps]]\naction = \"wait\"\nhold_s = 1\nwithin_s = 100\n\n[[steps]]\naction = \"wait\"\nhold_s = 1\nwithin_s = 30\n", &["steps[1].within_s (line 9)", "duration_s (120)"]);
        check("[[steps]]\naction = \"wait\"\nexpect = { metric = { tracking_eficiency = \">= 0.6\" } }\n[agent]\n", &["steps[0].expect.metric.tracking_eficiency (line 3)", "tracking_efficiency, touchdown_error_m"]);
        check("[[steps]]\naction = \"wait\"\nexpect = { metric = { crashed = \"< 1\" } }\n", &["steps[0].expect.metric.crashed (line 3)", "true or false"]);
        check("[[steps]]\naction = \"wait\"\nexpect = { metric = { pad_losses = true } }\n[agent]\n", &["steps[0].expect.metric.pad_losses (line 3)", "a comparison"]);
        check("[[steps]]\naction = \"wait\"\nexpect = { metric = { tracking_efficiency = \">= 0.6\" } }\n", &["steps[0].expect.metric.tracking_efficiency (line 3)", "no [agent]"]);
        check("[[steps]]\naction = \"stop_agent\"\n", &["steps[0].action (line 2)", "needs an [agent] table"]);
        check("[[steps]]\naction = \"start_agent\"\n\n[[steps]]\naction = \"start_agent\"\n[agent]\n", &["steps[1].action (line 5)", "it is running here"]);
        check("[[steps]]\naction = \"start_agent\"\n\n[[steps]]\naction = \"stop_agent\"\n\n[[steps]]\naction = \"stop_agent\"\n[agent]\n", &["steps[2].action (line 8)", "not running here"]);
        check("[[steps]]\naction = \"stop_agent\"\nmode = \"OFFBOARD\"\n[agent]\n", &["steps[0].mode (line 3)", "takes no mode"]);
        check("[[steps]]\naction = \"setpoint\"\nrate_hz = 1\nvelocity_mps = [0, 0, 0]\n", &["steps[0].rate_hz (line 3)", "2 Hz"]);
    }
}
