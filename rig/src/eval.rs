//! Metrics and verdicts from a run's MCAP file alone (`rig eval`): the paper's
//! tracking efficiency, landing on the pad, touchdown error and speed, time to land,
//! tracking error and settling, crashes; a scenario's criteria turn them into a
//! verdict. A file cut short (a killed rig) is read up to its last complete chunk.

use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::{Error, Result};
use crate::landing::{LandingRule, LandingSample, LandingTouchdown};
use crate::record::topics::{decode, CameraFrame, Contact, MavlinkMessage, Party, RunEnd, StepResult, StepVerdict, Surface, Topic, TruthState};
use crate::scenario::{parse_comparison, Criterion, Scenario};

/// A horizontal error below this counts as settled over the pad.
const SETTLED_M: f64 = 0.25;
/// A detection gap longer than this is a loss (the agent's own grace is 0.25 s).
const LOSS_GAP_S: f64 = 0.25;
/// Not seen over a run's last seconds, and not landed: the target was lost for good.
const LOST_FOR_GOOD_S: f64 = 3.0;

#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct Metrics {
    pub scenario: Option<String>,
    /// The run ended as the rig meant it to (its /run/end record is there).
    pub completed: bool,
    pub cause: Option<String>,
    pub detail: Option<String>,
    pub agent_exit_code: Option<i64>,
    pub armed: bool,
    pub landed_on_pad: bool,
    /// The rule `landed_on_pad` was judged by: the one the record names in `/run/end`
    /// (`landing_rule`), else its backend's (`/run/end`, else the metadata), else
    /// `resting_on_pad`; none for a run without a record.
    pub landing_rule: Option<LandingRule>,
    pub crashed: bool,
    pub tracking_efficiency: Option<f64>,
    pub touchdown_error_m: Option<f64>,
    pub touchdown_speed_mps: Option<f64>,
    pub time_to_land_s: Option<f64>,
    pub tracking_rmse_m: Option<f64>,
    pub settling_time_s: Option<f64>,
    /// Detection gaps longer than 0.25 s after the first detection (one that lasts to
    /// the end counts too).
    pub pad_losses: u64,
    /// Seen, then not seen over the run's last 3 s, and not landed on the pad.
    pub lost_for_good: bool,
    /// Landings the agent abandoned (its landing gate failed below the commit height
    /// and it climbed away), as its `aborts` telemetry last said; none for an agent
    /// that does not report it.
    pub aborts: Option<u64>,
    pub frames: u64,
    pub frames_dropped: u64,
    pub duration_s: f64,
    /// The scenario's steps, each as it ended (`/steps`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub steps: Vec<StepResult>,
}

/// What a record says of the run itself rather than of the flight: not metrics, since
/// two runs of one scenario and seed differ in them.
#[derive(Debug, Clone, Default, PartialEq, Serialize)]
pub struct RunFacts {
    /// The seed the run flew with (the record's metadata).
    pub seed: Option<u64>,
    /// When the run started, UTC (RFC 3339, the record's metadata).
    pub started_utc: Option<String>,
    /// The run's wall-clock seconds, record opened to run ended (`/run/end` `wall_s`;
    /// records from before it was written: the flight's, `flight_wall_s`).
    pub wall_s: Option<f64>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Verdict {
    pub passed: bool,
    pub failures: Vec<String>,
}

/// What an MCAP holds for evaluation: the messages of interest, the scenario text.
struct Record {
    scenario_text: Option<String>,
    frames: Vec<CameraFrame>,
    truth: Vec<TruthState>,
    contacts: Vec<Contact>,
    steps: Vec<StepResult>,
    run_end: Option<RunEnd>,
    /// The agent's last `aborts` telemetry.
    aborts: Option<f64>,
    last_time_ns: u64,
    metadata: std::collections::BTreeMap<String, String>,
}

impl Record {
    /// One message of the file, decoded into its topic's type when eval uses it.
    fn take(&mut self, topic: &str, log_time_ns: u64, data: &[u8]) -> std::result::Result<(), String> {
        self.last_time_ns = self.last_time_ns.max(log_time_ns);
        match Topic::from_name(topic) {
            Some(Topic::CameraFrames) => self.frames.push(decode(topic, data)?),
            Some(Topic::TruthState) => self.truth.push(decode(topic, data)?),
            Some(Topic::TruthContact) => self.contacts.push(decode(topic, data)?),
            Some(Topic::RunEnd) => self.run_end = Some(decode(topic, data)?),
            Some(Topic::Steps) => self.steps.push(decode(topic, data)?),
            Some(Topic::Mavlink) => {
                if let Some(aborts) = agent_value(data, vision_contract::telemetry::ABORTS_VALUE)? {
                    self.aborts = Some(aborts);
                }
            }
            _ => {}
        }
        Ok(())
    }
}

/// The value of the agent's NAMED_VALUE_FLOAT `name` in a recorded MAVLink message,
/// when it is one.
fn agent_value(data: &[u8], name: &str) -> std::result::Result<Option<f64>, String> {
    // Most of /mavlink is telemetry: look before parsing.
    let has = |marker: &[u8]| data.windows(marker.len()).any(|w| w == marker);
    if !has(b"NAMED_VALUE_FLOAT") || !has(name.as_bytes()) {
        return Ok(None);
    }
    let message: MavlinkMessage = decode(Topic::Mavlink.name(), data)?;
    Ok(if message.source == Party::Agent { message.named_value(name) } else { None })
}

/// The record's contents through the one safe reader: a damaged record is an error
/// (it is not judged on part of its data); one cut short is read up to its last
/// complete chunk.
fn read(path: &Path) -> Result<Record> {
    let used = |topic: &str| Topic::from_name(topic).is_some_and(SoFar::keeps);
    let contents = crate::record::read::read_file_where(path, used)?.undamaged(path)?;
    let bad = |m: String| Error::Record { path: path.to_path_buf(), message: m };
    let mut record = Record { scenario_text: None, frames: Vec::new(), truth: Vec::new(), contacts: Vec::new(), steps: Vec::new(), run_end: None, aborts: None, last_time_ns: contents.last_log_time, metadata: Default::default() };
    for message in &contents.messages {
        record.take(&message.topic, message.log_time, &message.data).map_err(bad)?;
    }
    for m in &contents.metadata {
        record.metadata.extend(m.entries.clone());
    }
    record.scenario_text = contents.attachment("scenario.toml").map(|data| String::from_utf8_lossy(data).into_owned());
    Ok(record)
}

/// Reads a run's MCAP and computes its metrics.
pub fn metrics(path: &Path) -> Result<(Metrics, Option<String>)> {
    metrics_and_facts(path).map(|(m, text, _)| (m, text))
}

/// A run's metrics, its scenario text and the facts of the run.
fn metrics_and_facts(path: &Path) -> Result<(Metrics, Option<String>, RunFacts)> {
    let r = read(path)?;
    let facts = RunFacts {
        seed: r.metadata.get("seed").and_then(|s| s.parse().ok()),
        started_utc: r.metadata.get("start_time_utc").cloned(),
        wall_s: r.run_end.as_ref().and_then(|end| end.wall_s.or(end.flight_wall_s)),
    };
    let m = metrics_of(&r);
    Ok((m, r.scenario_text, facts))
}

/// A record's metrics: of a whole file (`rig eval`), or of a run's record so far (a
/// step's metric expectation, `SoFar`).
fn metrics_of(r: &Record) -> Metrics {
    let mut m = Metrics { duration_s: r.last_time_ns as f64 * 1e-9, ..Default::default() };
    m.frames = r.frames.len() as u64;
    m.frames_dropped = r.frames.iter().filter(|f| f.dropped).count() as u64;
    if let Some(end) = &r.run_end {
        m.completed = true;
        m.cause = Some(end.cause.name());
        m.detail = Some(end.detail.clone());
        m.agent_exit_code = end.agent_exit_code.map(i64::from);
    }
    m.armed = r.truth.iter().any(|t| t.armed);
    m.steps = r.steps.clone();
    m.aborts = r.aborts.filter(|v| v.is_finite() && *v >= 0.0).map(|v| v.round() as u64);
    m.crashed = r.contacts.iter().any(|c| matches!(c, Contact::Crash { .. }));

    // The paper's tracking efficiency: from the first detection to the end, the share
    // of frames in which the marker was detected.
    let detected = |f: &CameraFrame| f.detected;
    let first = r.frames.iter().position(detected);
    if let Some(i) = first {
        let window = &r.frames[i..];
        m.tracking_efficiency = Some(window.iter().filter(|f| detected(f)).count() as f64 / window.len() as f64);
    }
    let first_detection_s = first.map(|i| r.frames[i].capture_time_s);
    let seen_at: Vec<f64> = r.frames.iter().filter(|fr| detected(fr)).map(|fr| fr.capture_time_s).collect();
    let last_frame_s = r.frames.last().map(|fr| fr.capture_time_s);
    if let (Some(&last_seen), Some(end)) = (seen_at.last(), last_frame_s) {
        let trailing = end - last_seen;
        m.pad_losses = seen_at.windows(2).filter(|w| w[1] - w[0] > LOSS_GAP_S).count() as u64 + u64::from(trailing > LOSS_GAP_S);
        m.lost_for_good = trailing > LOST_FOR_GOOD_S;
    }

    // The landing is the last touchdown on the pad (an earlier one may be a bounce, or
    // the deck passing under a vehicle that had not yet climbed).
    let touchdown = r.contacts.iter().rev().find_map(|c| match c {
        Contact::Touchdown { time_s, surface: Surface::Pad, offset_in_pad_m, impact_speed_mps, .. } => Some((*time_s, *offset_in_pad_m, *impact_speed_mps)),
        _ => None,
    });
    if let Some((time_s, offset_in_pad_m, impact_speed_mps)) = touchdown {
        m.time_to_land_s = Some(time_s);
        m.touchdown_speed_mps = Some(impact_speed_mps);
        m.touchdown_error_m = offset_in_pad_m.map(|[x, y]| (x.powi(2) + y.powi(2)).sqrt());
    }
    let rule = landing_rule_of(&r);
    let touchdowns: Vec<LandingTouchdown> = r
        .contacts
        .iter()
        .filter_map(|c| match c {
            Contact::Touchdown { time_s, surface, .. } => Some(LandingTouchdown { time_s: *time_s, on_pad: *surface == Surface::Pad }),
            Contact::Crash { .. } => None,
        })
        .collect();
    let samples: Vec<LandingSample> = r.truth.iter().map(LandingSample::from).collect();
    m.landed_on_pad = crate::landing::landed_on_pad(rule, &touchdowns, &samples, m.crashed);
    m.landing_rule = Some(rule);
    m.lost_for_good &= !m.landed_on_pad;

    // Horizontal tracking error from the first detection to the touchdown (or the end).
    if let Some(start) = first_detection_s {
        let stop = m.time_to_land_s.unwrap_or(f64::INFINITY);
        let errors: Vec<(f64, f64)> = r
            .truth
            .iter()
            .filter_map(|s| {
                let (t, d, p) = (s.time_s, s.drone_pos_ned, s.platform_pos_ned);
                (t >= start && t <= stop).then(|| (t, ((d[0] - p[0]).powi(2) + (d[1] - p[1]).powi(2)).sqrt()))
            })
            .collect();
        if !errors.is_empty() {
            m.tracking_rmse_m = Some((errors.iter().map(|(_, e)| e * e).sum::<f64>() / errors.len() as f64).sqrt());
            let last_unsettled = errors.iter().rposition(|(_, e)| *e >= SETTLED_M);
            m.settling_time_s = match last_unsettled {
                None => Some(0.0),
                Some(i) if i + 1 < errors.len() => Some(errors[i + 1].0 - start),
                Some(_) => None,
            };
        }
    }
    m.scenario = r.scenario_text.as_deref().and_then(|t| toml::from_str::<toml::Value>(t).ok()).and_then(|v| v.get("name").and_then(|n| n.as_str()).map(str::to_string));
    m
}

/// A run's record as it is being written, kept for its metrics: the recorder hands it
/// every message it writes, decoded as `rig eval` decodes the file, so that a step's
/// metric expectation sees the figures eval would compute of the record up to now.
pub struct SoFar(Record);

impl SoFar {
    /// `metadata`: the record's (its backend names the landing rule until `/run/end`).
    pub fn new(metadata: std::collections::BTreeMap<String, String>) -> Self {
        SoFar(Record { scenario_text: None, frames: Vec::new(), truth: Vec::new(), contacts: Vec::new(), steps: Vec::new(), run_end: None, aborts: None, last_time_ns: 0, metadata })
    }

    /// Whether eval reads this topic (the others are not kept).
    pub fn keeps(topic: Topic) -> bool {
        matches!(topic, Topic::CameraFrames | Topic::TruthState | Topic::TruthContact | Topic::Steps | Topic::RunEnd | Topic::Mavlink)
    }

    /// One message as written (its JSON); a message eval could not decode is an error
    /// of the rig's own, said as eval would.
    pub fn take(&mut self, topic: Topic, log_time_ns: u64, json: &[u8]) -> std::result::Result<(), String> {
        self.0.take(topic.name(), log_time_ns, json)
    }

    pub fn metrics(&self) -> Metrics {
        metrics_of(&self.0)
    }
}

/// The rule the record names; a record from before it was written: its backend's.
fn landing_rule_of(r: &Record) -> LandingRule {
    let end = r.run_end.as_ref();
    end.and_then(|e| e.landing_rule)
        .or_else(|| end.and_then(|e| e.backend.as_deref()).map(LandingRule::of_backend))
        // A run cut short before its end: the backend it was started on.
        .or_else(|| r.metadata.get("backend").map(|b| LandingRule::of_backend(b)))
        .unwrap_or(LandingRule::RestingOnPad)
}

impl Metrics {
    /// A metric by its criteria name: numbers as they are, flags as 0 or 1.
    pub fn value(&self, name: &str) -> Option<f64> {
        flag(self, name).map(|b| f64::from(u8::from(b))).or_else(|| number(self, name))
    }
}

fn flag(m: &Metrics, name: &str) -> Option<bool> {
    Some(match name {
        "landed_on_pad" => m.landed_on_pad,
        "crashed" => m.crashed,
        "lost_for_good" => m.lost_for_good,
        "armed" => m.armed,
        "completed" => m.completed,
        _ => return None,
    })
}

fn number(m: &Metrics, name: &str) -> Option<f64> {
    match name {
        "tracking_efficiency" => m.tracking_efficiency,
        "touchdown_error_m" => m.touchdown_error_m,
        "touchdown_speed_mps" => m.touchdown_speed_mps,
        "time_to_land_s" => m.time_to_land_s,
        "tracking_rmse_m" => m.tracking_rmse_m,
        "settling_time_s" => m.settling_time_s,
        "frames_dropped" => Some(m.frames_dropped as f64),
        "pad_losses" => Some(m.pad_losses as f64),
        "aborts" => m.aborts.map(|n| n as f64),
        _ => None,
    }
}

/// The verdict: every criterion, a run that ended as meant, and a record that is whole.
pub fn verdict(m: &Metrics, scenario: &Scenario) -> Verdict {
    let mut failures = Vec::new();
    if !m.completed {
        failures.push("the run was cut short: its record has no /run/end".into());
    }
    if let Some(cause) = &m.cause {
        let passes = scenario.passing_ends.iter().any(|end| serde_json::to_value(end).ok().and_then(|v| v.as_str().map(|s| s == cause)).unwrap_or(false));
        if !passes {
            failures.push(format!("run ended: {cause}: {}", m.detail.as_deref().unwrap_or("")));
        }
    }
    // Every step must pass: a failed one says what it expected and what it saw, when.
    for step in &m.steps {
        match step.verdict {
            StepVerdict::Passed => {}
            StepVerdict::Failed => failures.push(step.describe_failure()),
            StepVerdict::Skipped => failures.push(format!("{} skipped: {}", step.name(), step.detail)),
        }
    }
    // A record of a scenario with steps that has none of them (cut short before the
    // first ended, or flown by a rig without steps) cannot pass.
    if !scenario.steps.is_empty() && m.steps.len() < scenario.steps.len() && m.completed {
        failures.push(format!("the record has {} of the scenario's {} steps", m.steps.len(), scenario.steps.len()));
    }
    for (name, criterion) in &scenario.criteria {
        match criterion {
            Criterion::Flag(want) => match flag(m, name) {
                Some(got) if got == *want => {}
                Some(got) => failures.push(format!("{name} = {got}, expected {want}")),
                None => failures.push(format!("{name}: not a flag metric")),
            },
            Criterion::Compare(text) => match (parse_comparison(text), number(m, name)) {
                (Some((op, limit)), Some(v)) if op.holds(v, limit) => {}
                (Some(_), Some(v)) => failures.push(format!("{name} = {v:.4}, expected {text}")),
                (Some(_), None) => failures.push(format!("{name}: not measured in this run, expected {text}")),
                (None, _) => failures.push(format!("{name}: bad criterion {text:?}")),
            },
        }
    }
    Verdict { passed: failures.is_empty(), failures }
}

/// One evaluated run.
#[derive(Debug, Clone, Serialize)]
pub struct Evaluation {
    pub file: PathBuf,
    pub scenario: String,
    pub metrics: Metrics,
    pub verdict: Verdict,
    pub run: RunFacts,
}

/// Evaluates a run's file with the scenario it carries (or the one given).
pub fn evaluate(path: &Path, scenario: Option<&Scenario>) -> Result<Evaluation> {
    let (metrics, text, run) = metrics_and_facts(path)?;
    let attached;
    let scenario = match scenario {
        Some(s) => s,
        None => {
            let text = text.ok_or_else(|| Error::Record { path: path.to_path_buf(), message: "no scenario.toml attachment (cut short before it was written?)".into() })?;
            let scenario_path = path.with_extension("scenario.toml");
            attached = Scenario::parse_unresolved(&text, &scenario_path)?;
            &attached
        }
    };
    let verdict = verdict(&metrics, scenario);
    Ok(Evaluation { file: path.to_path_buf(), scenario: scenario.name.clone(), metrics, verdict, run })
}

/// Text made safe inside XML and HTML (elements and quoted attributes).
pub fn xml_escape(s: &str) -> String {
    s.replace('&', "&amp;").replace('<', "&lt;").replace('>', "&gt;").replace('"', "&quot;").replace('\'', "&#39;")
}

/// The human table of evaluated runs.
pub fn table(evaluations: &[Evaluation]) -> String {
    let num = |v: Option<f64>, unit: &str| v.map_or("-".to_string(), |v| format!("{v:.3}{unit}"));
    let mut out = format!("{:<28} {:<6} {:>8} {:<15} {:>10} {:>10} {:>9} {:>9}  {}\n", "scenario", "result", "landed", "landing_rule", "error", "track_eff", "t_land", "rmse", "cause");
    for e in evaluations {
        let m = &e.metrics;
        out += &format!(
            "{:<28} {:<6} {:>8} {:<15} {:>10} {:>10} {:>9} {:>9}  {}\n",
            e.scenario,
            if e.verdict.passed { "PASS" } else { "FAIL" },
            m.landed_on_pad,
            m.landing_rule.map_or("-", LandingRule::name),
            num(m.touchdown_error_m, " m"),
            num(m.tracking_efficiency, ""),
            num(m.time_to_land_s, " s"),
            num(m.tracking_rmse_m, " m"),
            m.cause.as_deref().unwrap_or("cut short"),
        );
        for f in &e.verdict.failures {
            out += &format!("    - {f}\n");
        }
    }
    out
}
