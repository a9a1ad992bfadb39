//! What a review shows, read from a run's MCAP alone (also one cut short): the true
//! trajectories, each frame's detection, the agent's stage, the wind, the contacts
//! and the recorded camera images.

use std::collections::BTreeMap;
use std::path::Path;

use crate::error::{Error, Result};
use crate::record::topics::{decode, CameraFrame, CompressedImage, Contact, FaultEvent, FaultPhase, MavlinkMessage, Party, RunEnd, Surface, Topic, TruthState, Wind};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    pub t: f64,
    pub drone_ned: [f64; 3],
    pub platform_ned: [f64; 3],
    /// The pad's heading, radians clockwise from north.
    pub platform_heading: f64,
}

/// Where `drone_ned` is in the pad's own frame: [forward along the pad's heading,
/// right of it], metres from the pad's centre.
pub fn pos_in_pad(drone_ned: &[f64; 3], platform_ned: &[f64; 3], platform_heading: f64) -> [f64; 2] {
    let (north, east) = (drone_ned[0] - platform_ned[0], drone_ned[1] - platform_ned[1]);
    let (sin, cos) = platform_heading.sin_cos();
    [north * cos + east * sin, -north * sin + east * cos]
}

#[derive(Debug, Clone, Default)]
pub struct RunData {
    pub metadata: BTreeMap<String, String>,
    /// The `px4` metadata of a run that started PX4 (its ULog, instance, system id).
    pub px4: BTreeMap<String, String>,
    pub truth: Vec<TruthSample>,
    /// (capture time, detected) of every frame.
    pub frames: Vec<(f64, bool)>,
    /// (time, stage code) whenever the agent's stage changes.
    pub stages: Vec<(f64, f64)>,
    pub wind: Vec<(f64, [f64; 3])>,
    /// (time, where in NED) of every touchdown on the pad.
    pub touchdowns: Vec<(f64, [f64; 3])>,
    pub crash: Option<(f64, [f64; 3])>,
    /// (time, JPEG) of the recorded camera images.
    pub images: Vec<(f64, Vec<u8>)>,
    pub end_time_s: f64,
    pub run_end: Option<RunEnd>,
    /// The pad's side, from the recorded scenario (the world's default without one).
    pub pad_size_m: f64,
    /// The scenario's faults as `/faults` recorded them, in the order they started.
    pub faults: Vec<FaultWindow>,
}

/// When a fault was on (no end: to the end of the run).
#[derive(Debug, Clone, PartialEq)]
pub struct FaultWindow {
    pub index: usize,
    pub kind: String,
    pub target: String,
    pub params: serde_json::Value,
    pub reason: String,
    pub start_s: f64,
    pub end_s: Option<f64>,
}

/// The agent's stage from a recorded MAVLink message, when it is one.
fn stage_of(data: &[u8]) -> std::result::Result<Option<f64>, String> {
    // Most of /mavlink is telemetry: look before parsing.
    let marker = b"NAMED_VALUE_FLOAT";
    if !data.windows(marker.len()).any(|w| w == marker) {
        return Ok(None);
    }
    let message: MavlinkMessage = decode(Topic::Mavlink.name(), data)?;
    if message.source != Party::Agent {
        return Ok(None);
    }
    Ok(message.named_value(vision_contract::telemetry::STAGE_VALUE))
}

/// The record's `run` metadata (scenario, seed, start time ...), written before any
/// message; empty when there is none or it cannot be read.
pub fn metadata(bytes: &[u8]) -> BTreeMap<String, String> {
    named_metadata(bytes, "run")
}

/// The record's metadata named `name` (`run` first, `px4` at the end of a PX4 run);
/// empty when there is none or it cannot be read.
pub fn named_metadata(bytes: &[u8], name: &str) -> BTreeMap<String, String> {
    crate::record::read::read_bytes_where(bytes, |_| false).metadata(name).cloned().unwrap_or_default()
}

impl RunData {
    /// One message of the file, decoded into its topic's type when the review uses it.
    fn take(&mut self, topic: &str, log_time_ns: u64, data: &[u8]) -> std::result::Result<(), String> {
        let t = log_time_ns as f64 * 1e-9;
        match Topic::from_name(topic) {
            Some(Topic::Mavlink) => {
                if let Some(code) = stage_of(data)? {
                    if self.stages.last().is_none_or(|(_, c)| *c != code) {
                        self.stages.push((t, code));
                    }
                }
            }
            Some(Topic::TruthState) => {
                let s: TruthState = decode(topic, data)?;
                self.truth.push(TruthSample { t: s.time_s, drone_ned: s.drone_pos_ned, platform_ned: s.platform_pos_ned, platform_heading: s.platform_heading });
            }
            Some(Topic::CameraFrames) => {
                let f: CameraFrame = decode(topic, data)?;
                self.frames.push((f.capture_time_s, f.detected));
            }
            Some(Topic::Wind) => {
                let w: Wind = decode(topic, data)?;
                self.wind.push((w.time_s, w.air_vel_ned));
            }
            Some(Topic::TruthContact) => match decode(topic, data)? {
                Contact::Touchdown { time_s, surface: Surface::Pad, pos_ned, .. } => self.touchdowns.push((time_s, pos_ned)),
                // A crash has no point of its own: it is placed on the drone's track below.
                Contact::Crash { time_s, .. } => self.crash = self.crash.or(Some((time_s, [0.0; 3]))),
                Contact::Touchdown { .. } => {}
            },
            Some(Topic::CameraImage) => {
                use base64::Engine;
                let image: CompressedImage = decode(topic, data)?;
                let jpeg = base64::engine::general_purpose::STANDARD.decode(&image.data).map_err(|e| format!("a {topic} message's data is not base64: {e}"))?;
                self.images.push((t, jpeg));
            }
            Some(Topic::RunEnd) => self.run_end = Some(decode(topic, data)?),
            Some(Topic::Faults) => {
                let e: FaultEvent = decode(topic, data)?;
                match e.event {
                    FaultPhase::Start => self.faults.push(FaultWindow { index: e.index, kind: e.kind, target: e.target, params: e.params, reason: e.reason, start_s: e.time_s, end_s: None }),
                    FaultPhase::End => {
                        if let Some(w) = self.faults.iter_mut().rev().find(|w| w.index == e.index && w.end_s.is_none()) {
                            w.end_s = Some(e.time_s);
                        }
                    }
                }
            }
            _ => {}
        }
        Ok(())
    }
}

/// What a review shows, through the one safe reader: a damaged record is an error.
pub fn read(path: &Path) -> Result<RunData> {
    let used = |topic: &str| matches!(Topic::from_name(topic), Some(Topic::Mavlink | Topic::TruthState | Topic::CameraFrames | Topic::Wind | Topic::TruthContact | Topic::CameraImage | Topic::Faults | Topic::RunEnd));
    let contents = crate::record::read::read_file_where(path, used)?.undamaged(path)?;
    let bad = |m: String| Error::Record { path: path.to_path_buf(), message: m };
    let mut data = RunData { metadata: contents.metadata("run").cloned().unwrap_or_default(), px4: contents.metadata("px4").cloned().unwrap_or_default(), ..Default::default() };
    for message in &contents.messages {
        data.take(&message.topic, message.log_time, &message.data).map_err(bad)?;
    }
    if let Some((time_s, at)) = &mut data.crash {
        if let Some(sample) = data.truth.iter().rev().find(|s| s.t <= *time_s).or(data.truth.first()) {
            *at = sample.drone_ned;
        }
    }
    data.end_time_s = contents.last_log_time as f64 * 1e-9;
    let scenario = contents.attachment("scenario.toml").and_then(|text| toml::from_str::<toml::Value>(&String::from_utf8_lossy(text)).ok());
    data.pad_size_m = scenario
        .as_ref()
        .and_then(|s| s.get("platform")?.get("pad_size_m")?.as_float())
        .unwrap_or_else(|| crate::world::platform::PlatformConfig::default().pad_size_m);
    Ok(data)
}

/// The moments a reviewer wants to see the camera at.
#[derive(Debug, Clone, PartialEq)]
pub struct Moment {
    pub name: String,
    pub caption: String,
    pub t: f64,
}

/// A detection gap longer than this is a loss (as in the metrics).
const LOSS_GAP_S: f64 = 0.25;
/// More losses than this are summed up, not pictured.
const MAX_LOSS_MOMENTS: usize = 8;

pub fn moments(data: &RunData) -> Vec<Moment> {
    let mut out = Vec::new();
    let seen: Vec<f64> = data.frames.iter().filter(|(_, d)| *d).map(|(t, _)| *t).collect();
    if let Some(&first) = seen.first() {
        out.push(Moment { name: "first-detection".into(), caption: format!("first detection, {first:.2} s"), t: first });
    }
    let mut losses = 0;
    for w in seen.windows(2) {
        if w[1] - w[0] > LOSS_GAP_S {
            losses += 1;
            if losses <= MAX_LOSS_MOMENTS {
                out.push(Moment { name: format!("loss-{losses}"), caption: format!("loss {losses}: last seen {:.2} s, found again {:.2} s", w[0], w[1]), t: w[0] + LOSS_GAP_S });
            }
        }
    }
    if let (Some(&last), Some(&(end, _))) = (seen.last(), data.frames.last()) {
        if end - last > LOSS_GAP_S && losses < MAX_LOSS_MOMENTS {
            out.push(Moment { name: format!("loss-{}", losses + 1), caption: format!("loss {}: last seen {last:.2} s, not found again", losses + 1), t: last + LOSS_GAP_S });
        }
    }
    if let Some(&(t, _)) = data.touchdowns.last() {
        out.push(Moment { name: "touchdown".into(), caption: format!("touchdown, {t:.2} s"), t });
    }
    if let Some((t, _)) = data.crash {
        out.push(Moment { name: "crash".into(), caption: format!("crash, {t:.2} s"), t });
    }
    out
}

/// The recorded image nearest to `t`.
pub fn image_at(data: &RunData, t: f64) -> Option<&(f64, Vec<u8>)> {
    data.images.iter().min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()))
}

#[cfg(test)]
mod pad_frame_tests {
    use super::pos_in_pad;

    #[test]
    fn a_drone_behind_and_right_of_a_pad_heading_east() {
        // The pad at (10, 20) heading east (90 degrees); the drone 1 m west (behind it)
        // and 0.5 m south (right of an eastbound heading).
        let [forward, right] = pos_in_pad(&[9.5, 19.0, -2.0], &[10.0, 20.0, -0.3], std::f64::consts::FRAC_PI_2);
        assert!((forward + 1.0).abs() < 1e-12 && (right - 0.5).abs() < 1e-12, "{forward} {right}");
        // Heading north, the frames agree with north and east.
        assert_eq!(pos_in_pad(&[1.0, 2.0, 0.0], &[0.0, 0.0, 0.0], 0.0), [1.0, 2.0]);
    }
}
