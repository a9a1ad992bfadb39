//! The step runner: a scenario's steps played on simulated time, without I/O. It is
//! fed every message the vehicle sends (`observe`) and the time (`poll`); `poll`
//! hands back the MAVLink messages to send as a ground station would (commands, with
//! retries until acknowledged; parameter writes and reads; a setpoint stream), and
//! each step's outcome once it ends (`take_results`). Steps run one after another; a
//! failed step ends the script and the steps after it are skipped.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use mavlink::dialects::common::*;
use mavlink::{MavHeader, Message};
use regex::Regex;

use super::{enum_name, mav_cmd, mav_result, mode_by_name, result_name, Action, NumberCheck, ParamNumber, SetpointFrame, StepSpec, RATE_WINDOW_S};
use crate::record::topics::{SeenValue, StepResult, StepVerdict};
use crate::scenario::{parse_comparison, Criterion};
use crate::vehicle::modes::px4_mode_name;
use vision_contract::vehicle::PX4_FORCE_MAGIC;

/// A command unacknowledged this long is sent again (as QGroundControl and MAVSDK do),
/// at most `COMMAND_SENDS` times in all.
const COMMAND_RETRY_US: u64 = 1_000_000;
const COMMAND_SENDS: u32 = 3;
/// A parameter not reported yet is asked for again this often.
const PARAM_RETRY_US: u64 = 1_000_000;
const DEFAULT_SETPOINT_HZ: f64 = 20.0;
/// A STATUSTEXT's text field; a chunk shorter than this is a text's last.
const STATUSTEXT_BYTES: usize = 50;

/// What the vehicle said last, and when (simulated µs).
#[derive(Debug, Default)]
struct Seen {
    /// From HEARTBEAT: armed, custom_mode.
    heartbeat: Option<(u64, bool, u32)>,
    /// GLOBAL_POSITION_INT relative_alt, metres.
    altitude: Option<(u64, f64)>,
    /// Home's altitude above mean sea level (GLOBAL_POSITION_INT alt - relative_alt).
    home_amsl_m: Option<f64>,
    /// LOCAL_POSITION_NED, metres.
    position: Option<(u64, [f64; 3])>,
    /// HOME_POSITION's place in the local frame (x, y, z), metres: PX4's local origin is
    /// where its estimator started, which on PX4 SITL sat 0.7 m above the ground, so
    /// positions are judged from home.
    home_local: Option<[f64; 3]>,
    landed: Option<(u64, MavLandedState)>,
    params: BTreeMap<String, (u64, f64)>,
    /// Arrival times of the messages some step's rate expectation names.
    arrivals: BTreeMap<String, VecDeque<u64>>,
    /// A chunked STATUSTEXT so far: its id and the text of its chunks.
    statustext_chunks: Option<(u16, String)>,
    /// The metrics of the run's record so far, as of when they were computed.
    metrics: Option<(u64, crate::eval::Metrics)>,
}

/// The step now running.
#[derive(Debug)]
struct Running {
    index: usize,
    start_us: u64,
    command: Option<(MavCmd, [f32; 7])>,
    sends: u32,
    last_sent_us: u64,
    ack: Option<(u64, MavResult)>,
    /// The last STATUSTEXT since the step started, and the first that matched (its time
    /// and text: what the step's record says it saw).
    statustext: Option<(u64, String)>,
    statustext_matched: Option<(u64, String)>,
    /// The last message of the expected name since the step started, and the first
    /// whose fields matched.
    message: Option<(u64, String)>,
    message_matched: Option<u64>,
    param_asked_us: Option<u64>,
    holding_since_us: Option<u64>,
}

/// A setpoint stream, on until stopped.
#[derive(Debug, Clone, Copy)]
struct Stream {
    frame: SetpointFrame,
    position_m: Option<[f64; 3]>,
    velocity_mps: Option<[f64; 3]>,
    every_us: u64,
    next_us: u64,
}

/// One expectation checked now: its name, what was expected, whether it holds, what
/// was seen.
struct Check {
    key: String,
    expected: String,
    holds: bool,
    seen: SeenValue,
}

pub struct StepRunner {
    specs: Vec<StepSpec>,
    statustext: Vec<Option<Regex>>,
    next: usize,
    running: Option<Running>,
    /// A step failed: the rest are skipped.
    stopped: bool,
    results: Vec<StepResult>,
    seen: Seen,
    stream: Option<Stream>,
    /// The vehicle's autopilot (system, component), from its HEARTBEAT.
    target: (u8, u8),
    rate_names: BTreeSet<String>,
    /// The `fault` steps started since last asked (their indices among the steps).
    fault_starts: Vec<usize>,
    /// The `start_agent` and `stop_agent` steps started since last asked.
    agent_actions: Vec<usize>,
}

fn us_s(us: u64) -> f64 {
    us as f64 * 1e-6
}

fn s_us(s: f64) -> u64 {
    (s * 1e6).round().max(0.0) as u64
}

/// A value seen at `t_us`.
fn seen_at(value: String, t_us: u64) -> SeenValue {
    SeenValue { value, time_s: Some(us_s(t_us)) }
}

fn never() -> SeenValue {
    SeenValue { value: "nothing".into(), time_s: None }
}

/// A PARAM_VALUE's value: PX4 sends integers byte-wise in the float's bits.
fn param_value(v: &PARAM_VALUE_DATA) -> f64 {
    use MavParamType::*;
    let bits = v.param_value.to_bits();
    match v.param_type {
        MAV_PARAM_TYPE_INT32 => bits as i32 as f64,
        MAV_PARAM_TYPE_UINT32 => bits as f64,
        MAV_PARAM_TYPE_INT16 => bits as i16 as f64,
        MAV_PARAM_TYPE_UINT16 => bits as u16 as f64,
        MAV_PARAM_TYPE_INT8 => bits as i8 as f64,
        MAV_PARAM_TYPE_UINT8 => bits as u8 as f64,
        _ => v.param_value as f64,
    }
}

fn param_name(id: &mavlink::types::CharArray<16>) -> String {
    id.to_str().unwrap_or_default().trim_end_matches('\0').to_string()
}

/// Whether a message's field has the expected value: a number (or a comparison for a
/// number), an enum's name, a flag, or anything else equal as JSON.
fn field_matches(got: &serde_json::Value, want: &serde_json::Value) -> bool {
    match (got, want) {
        (serde_json::Value::Number(g), serde_json::Value::Number(w)) => {
            let (g, w) = (g.as_f64().unwrap_or(f64::NAN), w.as_f64().unwrap_or(f64::NAN));
            (g - w).abs() <= 1e-6 * w.abs().max(1.0)
        }
        (serde_json::Value::Number(g), serde_json::Value::String(w)) => NumberCheck::parse(w).is_some_and(|c| c.holds(g.as_f64().unwrap_or(f64::NAN))),
        (_, serde_json::Value::String(w)) => enum_name(got) == *w || got.as_str().is_some_and(|g| g.trim_end_matches('\0') == w),
        _ => got == want,
    }
}

impl StepRunner {
    /// The steps of a scenario (checked already by `steps::validate`).
    pub fn new(specs: &[StepSpec]) -> Self {
        let statustext = specs.iter().map(|s| s.expect.statustext.as_deref().and_then(|r| Regex::new(r).ok())).collect();
        let rate_names = specs.iter().flat_map(|s| s.expect.rate_hz.keys().cloned()).collect();
        Self { specs: specs.to_vec(), statustext, next: 0, running: None, stopped: false, results: Vec::new(), seen: Seen::default(), stream: None, target: (1, 1), rate_names, fault_starts: Vec::new(), agent_actions: Vec::new() }
    }

    pub fn is_empty(&self) -> bool {
        self.specs.is_empty()
    }

    /// Every step has ended (or the script stopped at a failure).
    pub fn is_done(&self) -> bool {
        self.running.is_none() && (self.stopped || self.next >= self.specs.len())
    }

    /// Whether every step that ran passed so far.
    pub fn failed(&self) -> bool {
        self.stopped
    }

    /// Whether the step running now, or the one to start next, expects a metric (the
    /// flight then hands it the record's metrics, `observe_metrics`).
    pub fn wants_metrics(&self) -> bool {
        let index = match &self.running {
            Some(run) => run.index,
            None if !self.stopped => self.next,
            None => return false,
        };
        self.specs.get(index).is_some_and(|s| !s.expect.metric.is_empty())
    }

    /// The metrics `rig eval` computes of the run's record up to simulated `t_us`.
    pub fn observe_metrics(&mut self, t_us: u64, metrics: crate::eval::Metrics) {
        self.seen.metrics = Some((t_us, metrics));
    }

    /// A message from the vehicle at simulated `t_us`.
    pub fn observe(&mut self, t_us: u64, header: &MavHeader, message: &MavMessage) {
        let name = message.message_name();
        if self.rate_names.contains(name) {
            let q = self.seen.arrivals.entry(name.to_string()).or_default();
            q.push_back(t_us);
            while q.front().is_some_and(|t| *t + s_us(RATE_WINDOW_S) < t_us) {
                q.pop_front();
            }
        }
        match message {
            MavMessage::HEARTBEAT(h) if h.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID => {
                self.target = (header.system_id as u8, header.component_id);
                let armed = h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.seen.heartbeat = Some((t_us, armed, h.custom_mode));
            }
            MavMessage::GLOBAL_POSITION_INT(g) => {
                let relative = g.relative_alt as f64 * 1e-3;
                self.seen.altitude = Some((t_us, relative));
                self.seen.home_amsl_m = Some(g.alt as f64 * 1e-3 - relative);
            }
            MavMessage::LOCAL_POSITION_NED(p) => self.seen.position = Some((t_us, [p.x as f64, p.y as f64, p.z as f64])),
            MavMessage::HOME_POSITION(h) if [h.x, h.y, h.z].iter().all(|v| v.is_finite()) => self.seen.home_local = Some([h.x as f64, h.y as f64, h.z as f64]),
            MavMessage::EXTENDED_SYS_STATE(e) => self.seen.landed = Some((t_us, e.landed_state)),
            MavMessage::PARAM_VALUE(v) => {
                self.seen.params.insert(param_name(&v.param_id), (t_us, param_value(v)));
            }
            _ => {}
        }
        // A text longer than a STATUSTEXT's 50 bytes comes in chunks (PX4's failsafe
        // messages do): the steps see it whole, once its last chunk came.
        let whole_text = match message {
            MavMessage::STATUSTEXT(s) => {
                let part = s.text.to_str().unwrap_or_default().trim_end_matches('\0').to_string();
                let last = part.len() < STATUSTEXT_BYTES;
                if s.id == 0 {
                    Some(part)
                } else {
                    if s.chunk_seq == 0 || self.seen.statustext_chunks.as_ref().is_none_or(|(id, _)| *id != s.id) {
                        self.seen.statustext_chunks = Some((s.id, String::new()));
                    }
                    if let Some((_, text)) = &mut self.seen.statustext_chunks {
                        text.push_str(&part);
                    }
                    if last { self.seen.statustext_chunks.take().map(|(_, text)| text) } else { None }
                }
            }
            _ => None,
        };
        let Some(run) = &mut self.running else { return };
        let spec = &self.specs[run.index];
        if let Some(text) = whole_text {
            if run.statustext_matched.is_none() && self.statustext[run.index].as_ref().is_some_and(|r| r.is_match(&text)) {
                run.statustext_matched = Some((t_us, text.clone()));
            }
            run.statustext = Some((t_us, text));
        }
        match message {
            MavMessage::COMMAND_ACK(a) => {
                if run.command.is_some_and(|(c, _)| c == a.command) && a.result != MavResult::MAV_RESULT_IN_PROGRESS {
                    run.ack = Some((t_us, a.result));
                }
            }
            _ => {}
        }
        if let Some(want) = spec.expect.message.as_ref().filter(|m| m.name == name) {
            let fields = serde_json::to_value(message).unwrap_or_default();
            if run.message_matched.is_none() && want.fields.iter().all(|(k, v)| fields.get(k).is_some_and(|g| field_matches(g, v))) {
                run.message_matched = Some(t_us);
            }
            let shown: serde_json::Map<String, serde_json::Value> = want.fields.keys().filter_map(|k| fields.get(k).map(|v| (k.clone(), v.clone()))).collect();
            run.message = Some((t_us, serde_json::Value::Object(shown).to_string()));
        }
    }

    /// Advances to `now_us`: starts the next step, judges the running one, and returns
    /// what to send to the vehicle now.
    pub fn poll(&mut self, now_us: u64) -> Vec<MavMessage> {
        let mut out = Vec::new();
        if self.running.is_none() && !self.stopped && self.next < self.specs.len() {
            self.start(now_us, &mut out);
        }
        if let Some(run) = &mut self.running {
            // A command not acknowledged yet goes again, as a ground station retries.
            if let (Some((command, p)), None) = (run.command, run.ack) {
                if run.sends < COMMAND_SENDS && now_us >= run.last_sent_us + COMMAND_RETRY_US {
                    out.push(command_long(self.target, command, p, run.sends as u8));
                    run.sends += 1;
                    run.last_sent_us = now_us;
                }
            }
        }
        self.judge(now_us, &mut out);
        if let Some(s) = &mut self.stream {
            if now_us >= s.next_us {
                out.push(setpoint(self.target, s, self.seen.home_local.unwrap_or_default(), now_us));
                s.next_us = now_us + s.every_us;
            }
        }
        out
    }

    fn start(&mut self, now_us: u64, out: &mut Vec<MavMessage>) {
        let index = self.next;
        self.next += 1;
        let spec = &self.specs[index];
        let home = self.seen.home_amsl_m;
        let command = match spec.action {
            Action::Arm => Some((MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, if spec.force { PX4_FORCE_MAGIC } else { 0.0 }, 0.0, 0.0, 0.0, 0.0, 0.0])),
            Action::Disarm => Some((MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0, if spec.force { PX4_FORCE_MAGIC } else { 0.0 }, 0.0, 0.0, 0.0, 0.0, 0.0])),
            Action::Takeoff => {
                // PX4 takes the altitude above mean sea level; NaN: its MIS_TAKEOFF_ALT.
                let amsl = match (spec.altitude_m, home) {
                    (Some(a), Some(h)) => (h + a) as f32,
                    _ => f32::NAN,
                };
                Some((MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, amsl]))
            }
            Action::Land => Some((MavCmd::MAV_CMD_NAV_LAND, [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN])),
            Action::Rtl => Some((MavCmd::MAV_CMD_NAV_RETURN_TO_LAUNCH, [0.0; 7])),
            Action::Mode => spec.mode.as_deref().and_then(mode_by_name).map(|(main, sub)| {
                // param1: MAV_MODE_FLAG_CUSTOM_MODE_ENABLED; PX4's main and sub mode.
                (MavCmd::MAV_CMD_DO_SET_MODE, [1.0, main as f32, sub as f32, 0.0, 0.0, 0.0, 0.0])
            }),
            Action::Command => spec.name.as_deref().and_then(mav_cmd).map(|c| {
                let mut p = [0.0f32; 7];
                for (slot, v) in p.iter_mut().zip(&spec.params) {
                    *slot = *v as f32;
                }
                (c, p)
            }),
            Action::Wait | Action::Setpoint | Action::StopSetpoints | Action::ParamSet | Action::Fault | Action::StartAgent | Action::StopAgent => None,
        };
        match spec.action {
            Action::Setpoint => {
                let every_us = s_us(1.0 / spec.rate_hz.unwrap_or(DEFAULT_SETPOINT_HZ));
                self.stream = Some(Stream { frame: spec.frame, position_m: spec.position_m, velocity_mps: spec.velocity_mps, every_us, next_us: now_us });
            }
            Action::StopSetpoints => self.stream = None,
            // The flight's fault schedule starts it (the runner does no I/O).
            Action::Fault => self.fault_starts.push(index),
            // The flight starts and stops the agent's process.
            Action::StartAgent | Action::StopAgent => self.agent_actions.push(index),
            Action::ParamSet => {
                if let (Some(name), Some(value)) = (&spec.name, spec.value) {
                    out.push(param_set(self.target, name, value));
                }
            }
            _ => {}
        }
        if let Some((c, p)) = command {
            out.push(command_long(self.target, c, p, 0));
        }
        self.running = Some(Running {
            index,
            start_us: now_us,
            command,
            sends: u32::from(command.is_some()),
            last_sent_us: now_us,
            ack: None,
            statustext: None,
            statustext_matched: None,
            message: None,
            message_matched: None,
            param_asked_us: None,
            holding_since_us: None,
        });
    }

    /// Every expectation of the running step, checked at `now_us`.
    fn checks(&self, run: &Running, now_us: u64) -> Vec<Check> {
        let spec = &self.specs[run.index];
        let e = &spec.expect;
        let seen = &self.seen;
        let mut out = Vec::new();
        let since_start = |t: u64| t >= run.start_us;
        if let Some(want) = &e.ack {
            let (holds, value) = match run.ack {
                Some((t, r)) => (want.split('|').any(|w| mav_result(w) == Some(r)), seen_at(result_name(r), t)),
                None => (false, SeenValue { value: "no COMMAND_ACK".into(), time_s: None }),
            };
            out.push(Check { key: "ack".into(), expected: want.clone(), holds, seen: value });
        }
        if let Some(want) = e.armed {
            let (holds, value) = match seen.heartbeat {
                Some((t, armed, _)) => (armed == want, seen_at(armed.to_string(), t)),
                None => (false, never()),
            };
            out.push(Check { key: "armed".into(), expected: want.to_string(), holds, seen: value });
        }
        if let Some(want) = &e.mode {
            let (holds, value) = match seen.heartbeat {
                Some((t, _, custom)) => (px4_mode_name(custom) == *want, seen_at(px4_mode_name(custom), t)),
                None => (false, never()),
            };
            out.push(Check { key: "mode".into(), expected: want.clone(), holds, seen: value });
        }
        if let Some(want) = &e.altitude_m {
            let check = NumberCheck::parse(want);
            let (holds, value) = match seen.altitude {
                Some((t, a)) => (check.is_some_and(|c| c.holds(a)), seen_at(format!("{a:.2}"), t)),
                None => (false, never()),
            };
            out.push(Check { key: "altitude_m".into(), expected: want.clone(), holds, seen: value });
        }
        if let Some(want) = &e.position_ned_m {
            let (holds, value) = match seen.position {
                Some((t, local)) => {
                    let home = seen.home_local.unwrap_or_default();
                    let p = [local[0] - home[0], local[1] - home[1], local[2] - home[2]];
                    let d = ((p[0] - want.at[0]).powi(2) + (p[1] - want.at[1]).powi(2) + (p[2] - want.at[2]).powi(2)).sqrt();
                    (d <= want.within_m, seen_at(format!("[{:.2}, {:.2}, {:.2}] ({d:.2} m away)", p[0], p[1], p[2]), t))
                }
                None => (false, never()),
            };
            out.push(Check { key: "position_ned_m".into(), expected: format!("within {} m of {:?}", want.within_m, want.at), holds, seen: value });
        }
        if let Some(want) = e.landed {
            let (holds, value) = match seen.landed {
                Some((t, state)) => {
                    let on_ground = state == MavLandedState::MAV_LANDED_STATE_ON_GROUND;
                    (on_ground == want, seen_at(enum_name(&serde_json::to_value(state).unwrap_or_default()).trim_start_matches("MAV_LANDED_STATE_").to_string(), t))
                }
                None => (false, never()),
            };
            out.push(Check { key: "landed".into(), expected: if want { "ON_GROUND".into() } else { "not ON_GROUND".into() }, holds, seen: value });
        }
        for (name, want) in &e.param {
            // Only a report since the step started counts: a write must be confirmed.
            let (holds, value) = match seen.params.get(name).filter(|(t, _)| since_start(*t)) {
                Some((t, v)) => ((v - want.as_f64()).abs() <= 1e-5 * want.as_f64().abs().max(1.0), seen_at(format!("{v}"), *t)),
                None => (false, seen.params.get(name).map_or_else(never, |(t, v)| seen_at(format!("{v} (before the step)"), *t))),
            };
            let expected = match want {
                ParamNumber::Int(v) => v.to_string(),
                ParamNumber::Real(v) => format!("{v}"),
            };
            out.push(Check { key: format!("param.{name}"), expected, holds, seen: value });
        }
        for (name, want) in &e.rate_hz {
            let window_us = s_us(RATE_WINDOW_S);
            let measured = now_us >= run.start_us + window_us;
            let count = seen.arrivals.get(name).map_or(0, |q| q.iter().filter(|t| **t + window_us >= now_us && since_start(**t)).count());
            let rate = count as f64 / RATE_WINDOW_S;
            let holds = measured && NumberCheck::parse(want).is_some_and(|c| c.holds(rate));
            let value = if measured { seen_at(format!("{rate:.1} Hz over {RATE_WINDOW_S} s"), now_us) } else { SeenValue { value: format!("{count} so far (measuring)"), time_s: Some(us_s(now_us)) } };
            out.push(Check { key: format!("rate_hz.{name}"), expected: want.clone(), holds, seen: value });
        }
        if let Some(want) = &e.statustext {
            let value = match (&run.statustext_matched, &run.statustext) {
                (Some((t, text)), _) => seen_at(format!("{text:?}"), *t),
                (None, Some((t, text))) => seen_at(format!("{text:?}"), *t),
                (None, None) => SeenValue { value: "no STATUSTEXT".into(), time_s: None },
            };
            out.push(Check { key: "statustext".into(), expected: format!("/{want}/"), holds: run.statustext_matched.is_some(), seen: value });
        }
        for (name, want) in &e.metric {
            let (expected, holds_for): (String, Box<dyn Fn(f64) -> bool>) = match want {
                Criterion::Flag(flag) => (flag.to_string(), Box::new(move |v| (v != 0.0) == *flag)),
                Criterion::Compare(text) => {
                    let check = parse_comparison(text);
                    (text.clone(), Box::new(move |v| check.is_some_and(|(op, limit)| op.holds(v, limit))))
                }
            };
            let is_flag = matches!(want, Criterion::Flag(_));
            let (holds, value) = match &seen.metrics {
                Some((t, m)) => match m.value(name) {
                    Some(v) => (holds_for(v), seen_at(if is_flag { (v != 0.0).to_string() } else { format!("{v:.4}") }, *t)),
                    None => (false, seen_at("not measured yet".into(), *t)),
                },
                None => (false, never()),
            };
            out.push(Check { key: format!("metric.{name}"), expected, holds, seen: value });
        }
        if let Some(want) = &e.message {
            let value = match &run.message {
                Some((t, fields)) => seen_at(fields.clone(), *t),
                None => SeenValue { value: format!("no {}", want.name), time_s: None },
            };
            let fields = serde_json::to_string(&want.fields).unwrap_or_default();
            out.push(Check { key: "message".into(), expected: format!("{} {fields}", want.name), holds: run.message_matched.is_some(), seen: value });
        }
        out
    }

    fn judge(&mut self, now_us: u64, out: &mut Vec<MavMessage>) {
        let Some(run) = self.running.take() else { return };
        let spec = &self.specs[run.index];
        let checks = self.checks(&run, now_us);
        let mut run = run;
        // Parameters not reported since the step started are asked for.
        let unreported: Vec<&String> = spec.expect.param.keys().filter(|n| !checks.iter().any(|c| c.key == format!("param.{n}") && c.holds)).collect();
        if !unreported.is_empty() && run.param_asked_us.is_none_or(|t| now_us >= t + PARAM_RETRY_US) {
            for name in unreported {
                match (spec.action, &spec.name, spec.value) {
                    // A write not confirmed yet goes again, as QGroundControl retries
                    // one (PX4 drops parameter messages until its startup script has
                    // finished; its PARAM_VALUE answers the write).
                    (Action::ParamSet, Some(set), Some(value)) if set == name && run.param_asked_us.is_some() => out.push(param_set(self.target, name, value)),
                    _ => out.push(param_request(self.target, name)),
                }
            }
            run.param_asked_us = Some(now_us);
        }
        let elapsed = now_us - run.start_us;
        let all_hold = checks.iter().all(|c| c.holds);
        let mut verdict = None;
        if all_hold && !checks.is_empty() && elapsed < s_us(spec.after_s) {
            verdict = Some((StepVerdict::Failed, format!("the expectations held {:.2} s after the step started, before after_s = {} s", us_s(elapsed), spec.after_s)));
        } else if all_hold && elapsed >= s_us(spec.after_s) {
            let since = *run.holding_since_us.get_or_insert(now_us);
            if now_us - since >= s_us(spec.hold_s) {
                verdict = Some((StepVerdict::Passed, String::new()));
            }
        } else {
            if run.holding_since_us.is_some() && spec.hold_s > 0.0 {
                // It held, then stopped holding before hold_s was over: start again.
                run.holding_since_us = None;
            }
        }
        if verdict.is_none() && elapsed >= s_us(spec.within_s) {
            let unmet = checks.iter().any(|c| !c.holds);
            let detail = if unmet { format!("not met within {} s", spec.within_s) } else { format!("the expectations did not keep holding for {} s within {} s", spec.hold_s, spec.within_s) };
            verdict = Some((StepVerdict::Failed, detail));
        }
        match verdict {
            None => self.running = Some(run),
            Some((verdict, detail)) => {
                if verdict == StepVerdict::Failed {
                    self.stopped = true;
                    self.stream = None;
                }
                self.results.push(result(spec, run.index, run.start_us, now_us, verdict, detail, &checks));
            }
        }
    }

    /// The outcomes of the steps that ended since the last call.
    /// The `fault` steps that started since the last call, by their index among the
    /// steps: the flight starts their faults.
    pub fn take_fault_starts(&mut self) -> Vec<usize> {
        std::mem::take(&mut self.fault_starts)
    }

    /// The `start_agent` and `stop_agent` steps that started since the last call: each
    /// step's index and whether it starts the agent (true) or stops it.
    pub fn take_agent_actions(&mut self) -> Vec<(usize, bool)> {
        std::mem::take(&mut self.agent_actions).into_iter().map(|i| (i, self.specs[i].action == Action::StartAgent)).collect()
    }

    pub fn take_results(&mut self) -> Vec<StepResult> {
        std::mem::take(&mut self.results)
    }

    /// The run is over at `now_us`: the running step fails, the rest are skipped.
    pub fn finish(&mut self, now_us: u64) -> Vec<StepResult> {
        if let Some(run) = self.running.take() {
            let checks = self.checks(&run, now_us);
            let spec = &self.specs[run.index];
            self.results.push(result(spec, run.index, run.start_us, now_us, StepVerdict::Failed, "the run ended before the step did".into(), &checks));
            self.stopped = true;
        }
        for index in self.next..self.specs.len() {
            let spec = &self.specs[index];
            let why = if self.stopped { "an earlier step failed" } else { "the run ended first" };
            let mut r = result(spec, index, now_us, now_us, StepVerdict::Skipped, why.into(), &[]);
            r.expected = expected_of(spec);
            self.results.push(r);
        }
        self.next = self.specs.len();
        self.take_results()
    }
}

/// Each expectation of a step in words, before it ran.
fn expected_of(spec: &StepSpec) -> BTreeMap<String, String> {
    let value = serde_json::to_value(&spec.expect).unwrap_or_default();
    let mut out = BTreeMap::new();
    for (k, v) in value.as_object().into_iter().flatten() {
        match v {
            serde_json::Value::Object(inner) if k == "param" || k == "rate_hz" || k == "metric" => {
                for (name, want) in inner {
                    out.insert(format!("{k}.{name}"), want.as_str().map_or_else(|| want.to_string(), str::to_string));
                }
            }
            _ => {
                out.insert(k.clone(), v.as_str().map_or_else(|| v.to_string(), str::to_string));
            }
        }
    }
    out
}

#[allow(clippy::too_many_arguments)]
fn result(spec: &StepSpec, index: usize, start_us: u64, end_us: u64, verdict: StepVerdict, detail: String, checks: &[Check]) -> StepResult {
    StepResult {
        index,
        action: spec.action.name(),
        start_s: us_s(start_us),
        end_s: us_s(end_us),
        verdict,
        expected: checks.iter().map(|c| (c.key.clone(), c.expected.clone())).collect(),
        seen: checks.iter().map(|c| (c.key.clone(), c.seen.clone())).collect(),
        unmet: if verdict == StepVerdict::Failed { checks.iter().filter(|c| !c.holds).map(|c| c.key.clone()).collect() } else { Vec::new() },
        detail,
    }
}

fn command_long(target: (u8, u8), command: MavCmd, p: [f32; 7], confirmation: u8) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        target_system: target.0,
        target_component: target.1,
        command,
        confirmation,
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
    })
}

fn param_set(target: (u8, u8), name: &str, value: ParamNumber) -> MavMessage {
    let (param_value, param_type) = match value {
        // PX4 takes integers byte-wise in the float's bits.
        ParamNumber::Int(v) => (f32::from_bits(v as i32 as u32), MavParamType::MAV_PARAM_TYPE_INT32),
        ParamNumber::Real(v) => (v as f32, MavParamType::MAV_PARAM_TYPE_REAL32),
    };
    MavMessage::PARAM_SET(PARAM_SET_DATA { param_value, target_system: target.0, target_component: target.1, param_id: name.into(), param_type })
}

fn param_request(target: (u8, u8), name: &str) -> MavMessage {
    MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA { param_index: -1, target_system: target.0, target_component: target.1, param_id: name.into() })
}

/// A local position is from home (as the steps' positions are judged), and sent in the
/// vehicle's local frame: plus home's place there (`home_local`, HOME_POSITION's x, y, z;
/// PX4 SITL's estimator origin can sit 0.7 m off the ground, so `[0, 0, -4]` sent as it
/// is flew 3.3 m above home).
#[allow(deprecated)]
fn setpoint(target: (u8, u8), s: &Stream, home_local: [f64; 3], now_us: u64) -> MavMessage {
    // Bits set: ignored. Accelerations, yaw and yaw rate are never sent.
    let mut mask: u16 = 64 | 128 | 256 | 1024 | 2048;
    if s.position_m.is_none() {
        mask |= 1 | 2 | 4;
    }
    if s.velocity_mps.is_none() {
        mask |= 8 | 16 | 32;
    }
    let origin = match s.frame {
        SetpointFrame::LocalNed => home_local,
        SetpointFrame::BodyNed => [0.0; 3],
    };
    let p = s.position_m.unwrap_or_default();
    let p = [p[0] + origin[0], p[1] + origin[1], p[2] + origin[2]].map(|v| v as f32);
    let v = s.velocity_mps.unwrap_or_default().map(|v| v as f32);
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms: (now_us / 1000) as u32,
        target_system: target.0,
        target_component: target.1,
        coordinate_frame: match s.frame {
            SetpointFrame::LocalNed => MavFrame::MAV_FRAME_LOCAL_NED,
            SetpointFrame::BodyNed => MavFrame::MAV_FRAME_BODY_NED,
        },
        type_mask: PositionTargetTypemask::from_bits_truncate(mask),
        x: p[0],
        y: p[1],
        z: p[2],
        vx: v[0],
        vy: v[1],
        vz: v[2],
        ..Default::default()
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::modes::FlightMode;

    const VEHICLE: MavHeader = MavHeader { system_id: 1, component_id: 1, sequence: 0 };

    fn runner(text: &str) -> StepRunner {
        #[derive(serde::Deserialize)]
        struct Doc {
            steps: Vec<StepSpec>,
            #[serde(default)]
            faults: Vec<crate::run::faults::FaultSpec>,
        }
        let doc: Doc = toml::from_str(text).unwrap();
        super::super::validate(&doc.steps, 600.0, None, &doc.faults, "builtin", true, text, std::path::Path::new("s.toml")).unwrap();
        StepRunner::new(&doc.steps)
    }

    fn heartbeat(armed: bool, mode: FlightMode) -> MavMessage {
        let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if armed {
            base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        MavMessage::HEARTBEAT(HEARTBEAT_DATA { custom_mode: mode.custom_mode(), mavtype: MavType::MAV_TYPE_QUADROTOR, autopilot: MavAutopilot::MAV_AUTOPILOT_PX4, base_mode, system_status: MavState::MAV_STATE_STANDBY, mavlink_version: 3 })
    }

    fn ack(command: MavCmd, result: MavResult) -> MavMessage {
        MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result, ..Default::default() })
    }

    fn commands(out: &[MavMessage]) -> Vec<MavCmd> {
        out.iter().filter_map(|m| if let MavMessage::COMMAND_LONG(c) = m { Some(c.command) } else { None }).collect()
    }

    #[test]
    fn an_arm_step_sends_the_command_retries_it_and_passes_on_the_ack_and_heartbeat() {
        let mut r = runner("[[steps]]\naction = \"arm\"\nwithin_s = 5\nexpect = { ack = \"ACCEPTED\", armed = true }\n");
        assert_eq!(commands(&r.poll(0)), vec![MavCmd::MAV_CMD_COMPONENT_ARM_DISARM]);
        assert!(r.poll(500_000).is_empty(), "no retry before a second");
        assert_eq!(commands(&r.poll(1_000_000)).len(), 1, "retried without an ack");
        r.observe(1_100_000, &VEHICLE, &ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, MavResult::MAV_RESULT_ACCEPTED));
        assert!(r.poll(1_200_000).is_empty() && !r.is_done(), "acknowledged, but not armed yet");
        r.observe(1_300_000, &VEHICLE, &heartbeat(true, FlightMode::Hold));
        r.poll(1_300_000);
        let results = r.take_results();
        assert_eq!(results.len(), 1);
        assert_eq!(results[0].verdict, StepVerdict::Passed, "{results:?}");
        assert_eq!(results[0].end_s, 1.3);
        assert!(r.is_done());
    }

    #[test]
    fn a_failed_step_says_what_was_expected_and_what_was_last_seen_when() {
        let mut r = runner("[[steps]]\naction = \"mode\"\nmode = \"AUTO.LAND\"\nwithin_s = 2\nexpect = { mode = \"AUTO.LAND\" }\n\n[[steps]]\naction = \"land\"\n");
        r.poll(0);
        r.observe(500_000, &VEHICLE, &heartbeat(true, FlightMode::Hold));
        r.poll(1_999_999);
        assert!(r.take_results().is_empty());
        r.poll(2_000_000);
        let failed = r.take_results();
        assert_eq!(failed[0].verdict, StepVerdict::Failed);
        let text = failed[0].describe_failure();
        assert!(text.contains("step 1 mode") && text.contains("mode: expected AUTO.LAND, last seen AUTO.LOITER at 0.50 s"), "{text}");
        assert!(r.is_done() && r.failed());
        let rest = r.finish(3_000_000);
        assert_eq!(rest.len(), 1);
        assert_eq!(rest[0].verdict, StepVerdict::Skipped);
    }

    #[test]
    fn an_expectation_must_not_hold_before_after_s_and_must_keep_holding_for_hold_s() {
        let text = "[[steps]]\naction = \"stop_setpoints\"\nafter_s = 1.0\nwithin_s = 5\nexpect = { mode = \"AUTO.LAND\" }\n";
        let mut early = runner(text);
        early.poll(0);
        early.observe(300_000, &VEHICLE, &heartbeat(true, FlightMode::Land));
        early.poll(300_000);
        let r = early.take_results();
        assert_eq!(r[0].verdict, StepVerdict::Failed);
        assert!(r[0].detail.contains("before after_s"), "{}", r[0].detail);
        let mut on_time = runner(text);
        on_time.poll(0);
        on_time.observe(1_200_000, &VEHICLE, &heartbeat(true, FlightMode::Land));
        on_time.poll(1_200_000);
        assert_eq!(on_time.take_results()[0].verdict, StepVerdict::Passed);

        let mut hover = runner("[[steps]]\naction = \"wait\"\nhold_s = 2\nwithin_s = 10\nexpect = { altitude_m = \"4.0 +- 0.3\" }\n");
        let at = |alt_m: f64| MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA { relative_alt: (alt_m * 1000.0) as i32, alt: ((488.0 + alt_m) * 1000.0) as i32, ..Default::default() });
        hover.poll(0);
        hover.observe(100_000, &VEHICLE, &at(4.1));
        hover.poll(100_000);
        hover.observe(1_000_000, &VEHICLE, &at(3.5));
        hover.poll(1_000_000);
        hover.observe(1_500_000, &VEHICLE, &at(4.0));
        hover.poll(1_500_000);
        hover.poll(3_000_000);
        assert!(hover.take_results().is_empty(), "held again only from 1.5 s");
        hover.poll(3_500_000);
        assert_eq!(hover.take_results()[0].verdict, StepVerdict::Passed);
    }

    #[test]
    fn param_set_writes_then_waits_for_the_vehicles_report_asking_for_it() {
        let mut r = runner("[[steps]]\naction = \"param_set\"\nname = \"COM_OBL_RC_ACT\"\nvalue = 4\n[steps.expect.param]\nCOM_OBL_RC_ACT = 4\n");
        let out = r.poll(0);
        let MavMessage::PARAM_SET(set) = &out[0] else { panic!("{out:?}") };
        assert_eq!((set.param_value.to_bits(), set.param_type), (4, MavParamType::MAV_PARAM_TYPE_INT32), "INT32 byte-wise");
        assert!(matches!(out[1], MavMessage::PARAM_REQUEST_READ(_)));
        let report = |v: i32| MavMessage::PARAM_VALUE(PARAM_VALUE_DATA { param_value: f32::from_bits(v as u32), param_count: 1, param_index: 0, param_id: "COM_OBL_RC_ACT".into(), param_type: MavParamType::MAV_PARAM_TYPE_INT32 });
        r.observe(100_000, &VEHICLE, &report(0));
        r.poll(100_000);
        assert!(r.take_results().is_empty(), "still 0");
        assert!(matches!(r.poll(1_000_000).as_slice(), [MavMessage::PARAM_SET(_)]), "a write not confirmed goes again");
        r.observe(1_100_000, &VEHICLE, &report(4));
        r.poll(1_100_000);
        assert_eq!(r.take_results()[0].verdict, StepVerdict::Passed);
    }

    #[test]
    fn a_fault_step_asks_for_its_fault_once_and_passes_on_what_the_vehicle_says() {
        let mut r = runner("[[steps]]\naction = \"wait\"\nhold_s = 1\n\n[[steps]]\naction = \"fault\"\nfault = { kind = \"gps_loss\", target = \"gps\" }\nwithin_s = 7\nexpect = { statustext = \"switching to Descend\" }\n");
        assert!(r.poll(0).is_empty() && r.take_fault_starts().is_empty(), "the wait first");
        r.poll(1_000_000);
        assert_eq!(r.take_results()[0].verdict, StepVerdict::Passed);
        assert!(r.poll(1_000_000).is_empty(), "a fault step sends nothing itself");
        assert_eq!(r.take_fault_starts(), vec![1]);
        r.poll(2_000_000);
        assert!(r.take_fault_starts().is_empty(), "asked for once");
        let text = |t: &str| MavMessage::STATUSTEXT(STATUSTEXT_DATA { severity: MavSeverity::MAV_SEVERITY_CRITICAL, text: t.into(), ..Default::default() });
        // PX4's failsafe text is longer than 50 bytes: it comes in two chunks of id 7.
        let chunk = |t: &str, seq: u8| MavMessage::STATUSTEXT(STATUSTEXT_DATA { severity: MavSeverity::MAV_SEVERITY_CRITICAL, text: t.into(), id: 7, chunk_seq: seq });
        r.observe(6_500_000, &VEHICLE, &chunk("Failsafe activated: Autopilot disengaged, switchin", 0));
        r.poll(6_500_000);
        assert!(r.take_results().is_empty(), "half a text matches nothing");
        r.observe(6_500_000, &VEHICLE, &chunk("g to Descend", 1));
        r.poll(6_500_000);
        let done = r.take_results();
        assert_eq!(done[0].verdict, StepVerdict::Passed, "{done:?}");
        assert_eq!(done[0].start_s, 1.0);
        // Without the failsafe's text within 7 s, it fails saying so.
        let mut silent = runner("[[steps]]\naction = \"fault\"\nfault = { kind = \"gps_loss\", target = \"gps\" }\nwithin_s = 7\nexpect = { statustext = \"switching to Descend\" }\n");
        silent.poll(0);
        silent.observe(1_000_000, &VEHICLE, &text("GPS lost"));
        silent.poll(7_000_001);
        let failed = silent.take_results();
        assert_eq!(failed[0].verdict, StepVerdict::Failed);
        assert!(failed[0].seen["statustext"].value.contains("GPS lost"), "{:?}", failed[0].seen);
    }

    #[test]
    fn rates_statustext_and_message_fields_are_checked_on_what_came() {
        let mut r = runner("[[steps]]\naction = \"wait\"\nwithin_s = 5\n[steps.expect.rate_hz]\nATTITUDE = \">= 50\"\n");
        r.poll(0);
        // 40 Hz: too slow.
        for i in 0..=200u64 {
            r.observe(i * 25_000, &VEHICLE, &MavMessage::ATTITUDE(Default::default()));
            r.poll(i * 25_000);
        }
        let slow = r.take_results();
        assert_eq!(slow[0].verdict, StepVerdict::Failed);
        assert!(slow[0].seen["rate_hz.ATTITUDE"].value.starts_with("40"), "{:?}", slow[0].seen);
        let mut fast = runner("[[steps]]\naction = \"wait\"\nwithin_s = 5\n[steps.expect.rate_hz]\nATTITUDE = \">= 50\"\n");
        fast.poll(0);
        for i in 0..=200u64 {
            fast.observe(i * 10_000, &VEHICLE, &MavMessage::ATTITUDE(Default::default()));
            fast.poll(i * 10_000);
        }
        assert_eq!(fast.take_results()[0].verdict, StepVerdict::Passed);

        let mut refused = runner("[[steps]]\naction = \"arm\"\nexpect = { ack = \"DENIED|TEMPORARILY_REJECTED\", statustext = \"^Arming denied\", armed = false }\n");
        refused.poll(0);
        refused.observe(10_000, &VEHICLE, &heartbeat(false, FlightMode::Land));
        let text = |t: &str| MavMessage::STATUSTEXT(STATUSTEXT_DATA { severity: MavSeverity::MAV_SEVERITY_CRITICAL, text: t.into(), ..Default::default() });
        refused.observe(20_000, &VEHICLE, &text("Armed by external command"));
        refused.observe(20_000, &VEHICLE, &ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, MavResult::MAV_RESULT_TEMPORARILY_REJECTED));
        refused.poll(30_000);
        assert!(refused.take_results().is_empty(), "no matching STATUSTEXT yet");
        refused.observe(40_000, &VEHICLE, &text("Arming denied: mode not suitable for arming"));
        refused.poll(40_000);
        assert_eq!(refused.take_results()[0].verdict, StepVerdict::Passed);

        let mut version = runner("[[steps]]\naction = \"command\"\nname = \"MAV_CMD_REQUEST_MESSAGE\"\nparams = [148]\nexpect = { ack = \"ACCEPTED\", message = { name = \"HEARTBEAT\", fields = { autopilot = \"MAV_AUTOPILOT_PX4\", mavlink_version = \">= 3\" } } }\n");
        let out = version.poll(0);
        let MavMessage::COMMAND_LONG(c) = &out[0] else { panic!() };
        assert_eq!((c.command, c.param1), (MavCmd::MAV_CMD_REQUEST_MESSAGE, 148.0));
        version.observe(10_000, &VEHICLE, &ack(MavCmd::MAV_CMD_REQUEST_MESSAGE, MavResult::MAV_RESULT_ACCEPTED));
        let mut other = heartbeat(false, FlightMode::Hold);
        if let MavMessage::HEARTBEAT(h) = &mut other {
            h.autopilot = MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA;
        }
        version.observe(20_000, &VEHICLE, &other);
        version.poll(20_000);
        assert!(version.take_results().is_empty(), "an ArduPilot heartbeat does not match");
        version.observe(30_000, &VEHICLE, &heartbeat(false, FlightMode::Hold));
        version.poll(30_000);
        assert_eq!(version.take_results()[0].verdict, StepVerdict::Passed);
    }

    #[test]
    fn a_metric_expectation_reads_the_records_metrics_so_far_and_fails_saying_what_and_when() {
        let text = "[[steps]]\naction = \"wait\"\nwithin_s = 5\nexpect = { metric = { tracking_efficiency = \">= 0.6\", crashed = false } }\n";
        let mut r = runner(text);
        assert!(r.wants_metrics(), "the first step, before it starts");
        r.poll(0);
        r.observe_metrics(100_000, crate::eval::Metrics::default());
        r.poll(100_000);
        assert!(r.take_results().is_empty(), "no detection yet: not measured");
        r.observe_metrics(200_000, crate::eval::Metrics { tracking_efficiency: Some(0.4), ..Default::default() });
        r.poll(200_000);
        assert!(r.take_results().is_empty(), "0.4 is below 0.6");
        r.observe_metrics(300_000, crate::eval::Metrics { tracking_efficiency: Some(0.75), ..Default::default() });
        r.poll(300_000);
        let passed = r.take_results();
        assert_eq!(passed[0].verdict, StepVerdict::Passed, "{passed:?}");
        assert_eq!(passed[0].seen["metric.tracking_efficiency"].value, "0.7500");
        assert!(!r.wants_metrics(), "no step left that expects one");

        let mut low = runner(text);
        low.poll(0);
        low.observe_metrics(1_500_000, crate::eval::Metrics { tracking_efficiency: Some(0.31), crashed: true, ..Default::default() });
        low.poll(5_000_000);
        let failed = low.take_results();
        assert_eq!(failed[0].verdict, StepVerdict::Failed);
        let words = failed[0].describe_failure();
        assert!(words.contains("metric.tracking_efficiency: expected >= 0.6, last seen 0.3100 at 1.50 s") && words.contains("metric.crashed: expected false, last seen true"), "{words}");
    }

    #[test]
    fn a_setpoint_stream_runs_at_its_rate_until_stopped() {
        let mut r = runner("[[steps]]\naction = \"setpoint\"\nposition_m = [0, 0, -4]\nrate_hz = 10\nhold_s = 1\n\n[[steps]]\naction = \"stop_setpoints\"\nhold_s = 1\n");
        let mut sent = Vec::new();
        for t in (0..=3_000_000u64).step_by(10_000) {
            for m in r.poll(t) {
                if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) = m {
                    assert_eq!((sp.z, sp.type_mask.bits() & 0b111), (-4.0, 0), "position used");
                    sent.push(t);
                }
            }
        }
        // 0, 0.1, ..., 1.0 s: the stream stops when step 2 starts at 1.0 s.
        assert_eq!(sent.len(), 11, "{sent:?}");
        let results = r.take_results();
        assert!(results.iter().all(|s| s.verdict == StepVerdict::Passed) && results.len() == 2, "{results:?}");
    }

    #[test]
    fn takeoff_asks_for_the_altitude_above_sea_level_and_landed_reads_extended_sys_state() {
        let mut r = runner("[[steps]]\naction = \"wait\"\nexpect = { landed = true }\n\n[[steps]]\naction = \"takeoff\"\naltitude_m = 4.0\nexpect = { altitude_m = \"4.0 +- 0.3\", position_ned_m = { at = [0, 0, -4], within_m = 0.5 } }\n");
        r.poll(0);
        r.observe(10_000, &VEHICLE, &MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA { relative_alt: 0, alt: 488_000, ..Default::default() }));
        r.observe(10_000, &VEHICLE, &MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA { landed_state: MavLandedState::MAV_LANDED_STATE_ON_GROUND, ..Default::default() }));
        r.poll(10_000);
        assert_eq!(r.take_results()[0].verdict, StepVerdict::Passed);
        let out = r.poll(20_000);
        let MavMessage::COMMAND_LONG(c) = &out[0] else { panic!("{out:?}") };
        assert_eq!((c.command, c.param7), (MavCmd::MAV_CMD_NAV_TAKEOFF, 492.0));
        r.observe(5_000_000, &VEHICLE, &MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA { relative_alt: 3_950, alt: 491_950, ..Default::default() }));
        r.observe(5_000_000, &VEHICLE, &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { x: 0.9, z: -3.95, ..Default::default() }));
        r.poll(5_000_000);
        assert!(r.take_results().is_empty(), "0.9 m off");
        r.observe(6_000_000, &VEHICLE, &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { x: 0.1, z: -3.95, ..Default::default() }));
        r.poll(6_000_000);
        assert_eq!(r.take_results()[0].verdict, StepVerdict::Passed);
    }

    #[test]
    fn a_local_setpoint_is_from_home_and_a_body_one_is_not() {
        let mut r = runner("[[steps]]\naction = \"setpoint\"\nposition_m = [1, 2, -4]\nhold_s = 1\n\n[[steps]]\naction = \"setpoint\"\nframe = \"body_ned\"\nposition_m = [1, 0, 0]\nhold_s = 1\n");
        let z_sent = |out: Vec<MavMessage>| out.into_iter().find_map(|m| if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) = m { Some((sp.x, sp.y, sp.z)) } else { None });
        assert_eq!(z_sent(r.poll(0)), Some((1.0, 2.0, -4.0)), "home not known yet: as written");
        r.observe(10_000, &VEHICLE, &MavMessage::HOME_POSITION(HOME_POSITION_DATA { x: 0.5, y: -0.25, z: -0.75, ..Default::default() }));
        assert_eq!(z_sent(r.poll(500_000)), Some((1.5, 1.75, -4.75)), "4 m above home is 4.75 m above the local origin");
        let last = (1_000_000..2_000_000u64).step_by(10_000).filter_map(|t| z_sent(r.poll(t))).last();
        assert_eq!(last, Some((1.0, 0.0, 0.0)), "a body setpoint is the vehicle's own offset");
    }

    #[test]
    fn a_position_is_judged_from_home_not_from_the_local_origin() {
        // PX4 SITL: its estimator's origin 0.72 m above the ground, home there in the
        // local frame; 4 m above home reads z = -4.72.
        let mut r = runner("[[steps]]\naction = \"wait\"\nexpect = { position_ned_m = { at = [0, 0, -4], within_m = 0.3 } }\n");
        r.poll(0);
        r.observe(10_000, &VEHICLE, &MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA { z: -4.72, ..Default::default() }));
        r.poll(10_000);
        assert!(r.take_results().is_empty(), "0.72 m off without home");
        r.observe(20_000, &VEHICLE, &MavMessage::HOME_POSITION(HOME_POSITION_DATA { z: -0.72, ..Default::default() }));
        r.poll(20_000);
        assert_eq!(r.take_results()[0].verdict, StepVerdict::Passed);
    }
}
