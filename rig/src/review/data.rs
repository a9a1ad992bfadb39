//! What a review shows, read from a run's MCAP alone (also one cut short): the true
//! trajectories, each frame's detection, the agent's stage, the wind, the contacts
//! and the recorded camera images.

use std::collections::BTreeMap;
use std::path::Path;

use serde_json::Value;

use crate::error::{Error, Result};

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthSample {
    pub t: f64,
    pub drone_ned: [f64; 3],
    pub platform_ned: [f64; 3],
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
    pub run_end: Option<Value>,
}

fn vec3(v: &Value, key: &str) -> Option<[f64; 3]> {
    let a = v.get(key)?.as_array()?;
    Some([a.first()?.as_f64()?, a.get(1)?.as_f64()?, a.get(2)?.as_f64()?])
}

fn num(v: &Value, key: &str) -> Option<f64> {
    v.get(key).and_then(Value::as_f64)
}

/// The agent's stage from a recorded MAVLink message, when it is one.
fn stage_of(data: &[u8]) -> Option<f64> {
    // Most of /mavlink is telemetry: look before parsing.
    let marker = b"NAMED_VALUE_FLOAT";
    if !data.windows(marker.len()).any(|w| w == marker) {
        return None;
    }
    let v: Value = serde_json::from_slice(data).ok()?;
    if v.get("source").and_then(Value::as_str) != Some("agent") {
        return None;
    }
    let fields = v.get("fields")?;
    let name = fields.get("name")?.as_str()?.trim_end_matches('\0');
    (name == vision_contract::telemetry::STAGE_VALUE).then(|| num(fields, "value")).flatten()
}

/// The record's `run` metadata (scenario, seed, start time ...), written before any
/// message; empty when there is none.
pub fn metadata(bytes: &[u8]) -> BTreeMap<String, String> {
    named_metadata(bytes, "run")
}

/// The record's metadata named `name` (`run` first, `px4` at the end of a PX4 run);
/// empty when there is none.
pub fn named_metadata(bytes: &[u8], name: &str) -> BTreeMap<String, String> {
    let options = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
    let Ok(reader) = mcap::read::LinearReader::new_with_options(bytes, options) else { return BTreeMap::new() };
    for r in reader {
        match r {
            Ok(mcap::records::Record::Metadata(m)) if m.name == name => return m.metadata,
            Ok(_) => {}
            Err(_) => break,
        }
    }
    BTreeMap::new()
}

pub fn read(path: &Path) -> Result<RunData> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let bad = |m: String| Error::Record { path: path.to_path_buf(), message: m };
    if bytes.len() < 8 || &bytes[..8] != mcap::MAGIC {
        return Err(bad("not an MCAP file (no magic at its start)".into()));
    }
    let options = enumset::EnumSet::only(mcap::read::Options::IgnoreEndMagic);
    let mut data = RunData { metadata: metadata(&bytes), px4: named_metadata(&bytes, "px4"), ..Default::default() };
    let mut last_ns = 0u64;
    let stream = mcap::MessageStream::new_with_options(&bytes, options).map_err(|e| bad(e.to_string()))?;
    for message in stream {
        // A file cut short ends in an incomplete record: stop there.
        let Ok(message) = message else { break };
        last_ns = last_ns.max(message.log_time);
        let t = message.log_time as f64 * 1e-9;
        let topic = message.channel.topic.as_str();
        if topic == "/mavlink" {
            if let Some(code) = stage_of(&message.data) {
                if data.stages.last().is_none_or(|(_, c)| *c != code) {
                    data.stages.push((t, code));
                }
            }
            continue;
        }
        if !matches!(topic, "/truth/state" | "/camera/frames" | "/wind" | "/truth/contact" | "/camera/image" | "/run/end") {
            continue;
        }
        let Ok(v) = serde_json::from_slice::<Value>(&message.data) else { continue };
        match topic {
            "/truth/state" => {
                if let (Some(d), Some(p)) = (vec3(&v, "drone_pos_ned"), vec3(&v, "platform_pos_ned")) {
                    data.truth.push(TruthSample { t: num(&v, "time_s").unwrap_or(t), drone_ned: d, platform_ned: p });
                }
            }
            "/camera/frames" => {
                let detected = v.get("detected") == Some(&Value::Bool(true));
                data.frames.push((num(&v, "capture_time_s").unwrap_or(t), detected));
            }
            "/wind" => {
                if let Some(w) = vec3(&v, "air_vel_ned") {
                    data.wind.push((num(&v, "time_s").unwrap_or(t), w));
                }
            }
            "/truth/contact" => {
                let at = (num(&v, "time_s").unwrap_or(t), vec3(&v, "pos_ned").unwrap_or_default());
                match (v.get("kind").and_then(Value::as_str), v.get("surface").and_then(Value::as_str)) {
                    (Some("touchdown"), Some("pad")) => data.touchdowns.push(at),
                    (Some("crash"), _) => data.crash = data.crash.or(Some(at)),
                    _ => {}
                }
            }
            "/camera/image" => {
                use base64::Engine;
                if let Some(jpeg) = v.get("data").and_then(Value::as_str).and_then(|d| base64::engine::general_purpose::STANDARD.decode(d).ok()) {
                    data.images.push((t, jpeg));
                }
            }
            _ => data.run_end = Some(v),
        }
    }
    data.end_time_s = last_ns as f64 * 1e-9;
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
