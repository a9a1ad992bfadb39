//! Records (MCAP) through every reader the rig has: the bounded reader itself
//! (record::read::read_bytes), `rig eval` (eval::evaluate),
//! `rig review` (review::data), and the dashboard's index (serve::index::entry_of).
//! Inputs are valid records, written by the rig's recorder (zstd chunks) and by the mcap
//! crate's writer (uncompressed, small chunks, no chunks), then damaged where readers
//! trust the file: record lengths, a chunk's uncompressed size, CRC, compression name,
//! and anywhere (flipped bits, zeroed 4 kB, cut short).

use std::collections::BTreeMap;
use std::path::PathBuf;

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use serde_json::json;

use rig::record::topics::{CameraFrame, CompressedImage, Contact, EndCause, RunEnd, Surface, Time, TruthState, Wind};
use rig::record::{Recorder, Topic};

use super::{interesting_u64, mutate_bytes, scratch_dir, Target};

pub struct McapTarget {
    scratch: tempfile::TempDir,
    seeds: Vec<Vec<u8>>,
}

const SCENARIO: &str = include_str!("../../../fixtures/scenarios/default.toml");

/// One recorded message, typed as the recorder writes it.
enum Recorded {
    Truth(TruthState),
    Frame(CameraFrame),
    Wind(Wind),
    Image(CompressedImage),
    Contact(Contact),
    End(RunEnd),
    /// /mavlink as JSON (the agent's stage, which the review reads).
    Mavlink(serde_json::Value),
}

impl Recorded {
    fn topic(&self) -> Topic {
        match self {
            Recorded::Truth(_) => Topic::TruthState,
            Recorded::Frame(_) => Topic::CameraFrames,
            Recorded::Wind(_) => Topic::Wind,
            Recorded::Image(_) => Topic::CameraImage,
            Recorded::Contact(_) => Topic::TruthContact,
            Recorded::End(_) => Topic::RunEnd,
            Recorded::Mavlink(_) => Topic::Mavlink,
        }
    }

    fn json(&self) -> serde_json::Value {
        let v = match self {
            Recorded::Truth(m) => serde_json::to_value(m),
            Recorded::Frame(m) => serde_json::to_value(m),
            Recorded::Wind(m) => serde_json::to_value(m),
            Recorded::Image(m) => serde_json::to_value(m),
            Recorded::Contact(m) => serde_json::to_value(m),
            Recorded::End(m) => serde_json::to_value(m),
            Recorded::Mavlink(v) => Ok(v.clone()),
        };
        v.unwrap_or_default()
    }

    fn write(&self, rec: &mut Recorder, t: u64) -> rig::Result<()> {
        let topic = self.topic();
        match self {
            Recorded::Truth(m) => rec.write(topic, t, m),
            Recorded::Frame(m) => rec.write(topic, t, m),
            Recorded::Wind(m) => rec.write(topic, t, m),
            Recorded::Image(m) => rec.write(topic, t, m),
            Recorded::Contact(m) => rec.write(topic, t, m),
            Recorded::End(m) => rec.write(topic, t, m),
            // The recorder takes /mavlink as decoded frames only; the other writer has it.
            Recorded::Mavlink(_) => Ok(()),
        }
    }
}

/// A short run's messages: (time ns, message).
fn run_messages() -> Vec<(u64, Recorded)> {
    let mut out = Vec::new();
    for i in 0..60u64 {
        let t = i * 50_000_000;
        let ts = t as f64 * 1e-9;
        let z = (-3.0 + ts * 0.9_f64).min(-0.1);
        let feet = if i > 55 { 4 } else { 0 };
        out.push((t, Recorded::Truth(TruthState { time_s: ts, drone_pos_ned: [0.1 * ts, 0.0, z], drone_vel_ned: [0.1, 0.0, 0.9], drone_quat_wxyz: [1.0, 0.0, 0.0, 0.0], platform_pos_ned: [0.1 * ts, 0.05, -0.3], platform_vel_ned: [0.5, 0.0, 0.0], platform_heading: 0.0, feet_in_contact: feet, feet_on_pad: feet, armed: true, mode: "OFFBOARD".into() })));
        out.push((t, Recorded::Frame(CameraFrame { sequence: i, capture_time_s: ts, delivered_time_s: ts + 0.03, tags_in_view: vec![0, 1, 2], answered: true, detected: i % 7 != 3, dropped: i % 11 == 5, blur_px: [0.5, 0.1], fault: None })));
        if i % 5 == 0 {
            out.push((t, Recorded::Wind(Wind { time_s: ts, air_vel_ned: [1.0, 0.5, 0.0] })));
            out.push((t, Recorded::Mavlink(json!({ "source": "agent", "destination": "vehicle", "system_id": 255, "component_id": 190, "sequence": i, "message_id": 251, "name": "NAMED_VALUE_FLOAT", "fields": { "type": "NAMED_VALUE_FLOAT", "time_boot_ms": i, "name": vision_contract::telemetry::STAGE_VALUE, "value": (i / 10) as f64 }, "raw": "/Q==" }))));
        }
    }
    out.push((1_000_000_000, Recorded::Image(CompressedImage { timestamp: Time { sec: 1, nsec: 0 }, frame_id: "camera".into(), data: "/9j/4AAQSkZJRgABAQ==".into(), format: "jpeg".into() })));
    out.push((2_900_000_000, Recorded::Contact(Contact::Touchdown { time_s: 2.9, surface: Surface::Pad, pos_ned: [0.3, 0.0, -0.3], offset_in_pad_m: Some([0.05, -0.02]), impact_speed_mps: 0.4, slip_speed_mps: 0.1 })));
    let mut end = RunEnd::rig_error(3_000_000_000, "");
    end.cause = EndCause::AgentFinished;
    end.agent_exit_code = Some(0);
    out.push((3_000_000_000, Recorded::End(end)));
    out
}

fn metadata() -> BTreeMap<String, String> {
    BTreeMap::from([("scenario".into(), "default-landing".into()), ("seed".into(), "1".into()), ("start_time_utc".into(), "2026-12-15T20:00:00Z".into()), ("backend".into(), "builtin".into())])
}

/// With the mcap crate's writer: chunks of `chunk_size` bytes (None: no chunks).
fn write_with_mcap(compression: Option<mcap::Compression>, chunk_size: Option<u64>) -> anyhow::Result<Vec<u8>> {
    let mut out = std::io::Cursor::new(Vec::new());
    {
        let mut w = mcap::WriteOptions::new().compression(compression).chunk_size(chunk_size).use_chunks(chunk_size.is_some()).profile("").create(&mut out)?;
        w.write_metadata(&mcap::records::Metadata { name: "run".into(), metadata: metadata() })?;
        let mut channels = BTreeMap::new();
        for (seq, (t, m)) in run_messages().into_iter().enumerate() {
            let topic = m.topic();
            let id = match channels.get(topic.name()) {
                Some(&id) => id,
                None => {
                    let schema = w.add_schema(topic.schema_name(), "jsonschema", b"{}")?;
                    let id = w.add_channel(schema, topic.name(), "json", &BTreeMap::new())?;
                    channels.insert(topic.name(), id);
                    id
                }
            };
            let header = mcap::records::MessageHeader { channel_id: id, sequence: seq as u32, log_time: t, publish_time: t };
            w.write_to_known_channel(&header, &serde_json::to_vec(&m.json())?)?;
        }
        w.attach(&mcap::Attachment { log_time: 0, create_time: 0, name: "scenario.toml".into(), media_type: "application/toml".into(), data: SCENARIO.as_bytes().into() })?;
        w.finish()?;
    }
    Ok(out.into_inner())
}

/// With the rig's own recorder, as a run writes.
fn write_with_recorder(dir: &std::path::Path) -> anyhow::Result<Vec<u8>> {
    let path = dir.join("recorded.mcap");
    let mut rec = Recorder::create(&path, metadata())?;
    rec.attach("scenario.toml", "application/toml", SCENARIO.as_bytes())?;
    for (t, m) in run_messages() {
        m.write(&mut rec, t)?;
    }
    rec.finish()?;
    Ok(std::fs::read(&path)?)
}

impl McapTarget {
    pub fn new() -> anyhow::Result<Self> {
        let scratch = scratch_dir()?;
        let seeds = vec![
            write_with_recorder(scratch.path())?,
            write_with_mcap(None, Some(700))?,
            write_with_mcap(Some(mcap::Compression::Zstd), Some(2000))?,
            write_with_mcap(None, None)?,
        ];
        Ok(Self { scratch, seeds })
    }
}

/// Where a record's fields start: (offset of the opcode, opcode, body length).
fn records(bytes: &[u8], from: usize, to: usize) -> Vec<(usize, u8, u64)> {
    let mut out = Vec::new();
    let mut at = from;
    while at + 9 <= to.min(bytes.len()) {
        let op = bytes[at];
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap_or_default());
        out.push((at, op, len));
        let Some(next) = (at as u64 + 9).checked_add(len) else { break };
        if next > to as u64 {
            break;
        }
        at = next as usize;
    }
    out
}

const OP_CHUNK: u8 = 0x06;

fn set_u64(bytes: &mut [u8], at: usize, v: u64) {
    if at + 8 <= bytes.len() {
        bytes[at..at + 8].copy_from_slice(&v.to_le_bytes());
    }
}

fn set_u32(bytes: &mut [u8], at: usize, v: u32) {
    if at + 4 <= bytes.len() {
        bytes[at..at + 4].copy_from_slice(&v.to_le_bytes());
    }
}

/// One damage a reader must survive, aimed at the fields it trusts.
fn damage(rng: &mut ChaCha8Rng, bytes: &mut Vec<u8>) {
    let top = records(bytes, 8, bytes.len());
    let chunks: Vec<&(usize, u8, u64)> = top.iter().filter(|r| r.1 == OP_CHUNK).collect();
    match rng.random_range(0..12) {
        0 if !top.is_empty() => {
            let (at, _, _) = top[rng.random_range(0..top.len())];
            set_u64(bytes, at + 1, interesting_u64(rng));
        }
        1 | 2 if !chunks.is_empty() => {
            // A chunk's body: start, end, uncompressed size, CRC, compression, records.
            let &&(at, _, _) = &chunks[rng.random_range(0..chunks.len())];
            let body = at + 9;
            match rng.random_range(0..6) {
                0 => set_u64(bytes, body + 16, interesting_u64(rng)),
                1 => set_u32(bytes, body + 24, 0),
                2 => set_u32(bytes, body + 28, interesting_u64(rng) as u32),
                3 => {
                    let name_len = u32::from_le_bytes(bytes.get(body + 28..body + 32).and_then(|b| b.try_into().ok()).unwrap_or_default()) as usize;
                    set_u64(bytes, body + 32 + name_len.min(16), interesting_u64(rng));
                }
                4 => {
                    set_u32(bytes, body + 24, 0);
                    set_u64(bytes, body + 16, interesting_u64(rng));
                }
                _ => {
                    // Inside an uncompressed chunk: an inner record's length.
                    let name_len = u32::from_le_bytes(bytes.get(body + 28..body + 32).and_then(|b| b.try_into().ok()).unwrap_or_default()) as usize;
                    let inner = body + 32 + name_len.min(16) + 8;
                    let inner_records = records(bytes, inner, bytes.len());
                    if !inner_records.is_empty() {
                        let (at, _, _) = inner_records[rng.random_range(0..inner_records.len())];
                        set_u64(bytes, at + 1, interesting_u64(rng));
                    }
                    set_u32(bytes, body + 24, 0);
                }
            }
        }
        3 => {
            // Half-way through, one bit (the probe).
            let at = bytes.len() / 2;
            if at < bytes.len() {
                bytes[at] ^= 1 << rng.random_range(0..8);
            }
        }
        4 => {
            let at = rng.random_range(0..bytes.len().max(1));
            let end = (at + 4096).min(bytes.len());
            bytes[at..end].fill(0);
        }
        5 => {
            for _ in 0..50 {
                let at = rng.random_range(0..bytes.len().max(1));
                if at < bytes.len() {
                    bytes[at] ^= 1 << rng.random_range(0..8);
                }
            }
        }
        6 => {
            let at = rng.random_range(0..bytes.len().max(1));
            bytes.truncate(at);
        }
        7 if !top.is_empty() => {
            // A record repeated (a second header, a second summary ...).
            let (at, _, len) = top[rng.random_range(0..top.len())];
            let end = (at as u64 + 9 + len.min(1 << 16)).min(bytes.len() as u64) as usize;
            let copy = bytes[at..end].to_vec();
            let to = top[rng.random_range(0..top.len())].0;
            bytes.splice(to..to, copy);
        }
        8 if !top.is_empty() => {
            let (at, _, _) = top[rng.random_range(0..top.len())];
            bytes[at] = rng.random_range(0..0x12);
        }
        _ => {
            let rounds = rng.random_range(1..6);
            mutate_bytes(rng, bytes, rounds)
        }
    }
}

impl Target for McapTarget {
    fn generate(&mut self, rng: &mut ChaCha8Rng) -> Vec<u8> {
        let mut bytes = self.seeds[rng.random_range(0..self.seeds.len())].clone();
        for _ in 0..rng.random_range(1..4) {
            damage(rng, &mut bytes);
        }
        bytes
    }

    fn run(&mut self, input: &[u8]) {
        let rel = "case.mcap";
        let path: PathBuf = self.scratch.path().join(rel);
        std::fs::write(&path, input).expect("the scratch folder takes a file");
        // The bounded reader itself, from bytes: its catch_unwind is a safety net the
        // fuzzer must never see used.
        let contents = rig::record::read::read_bytes(input);
        if let rig::record::read::Status::Damaged { what, .. } = &contents.status {
            assert!(!what.contains("a panic, caught"), "record::read caught a panic of its own: {}", contents.status);
        }
        if let Err(e) = contents.undamaged(&path) {
            let message = e.to_string();
            assert!(message.contains("case."), "an error that names no file: {message}");
        }
        if let Err(e) = rig::eval::evaluate(&path, None) {
            let message = e.to_string();
            assert!(message.contains("case."), "an error that names no file: {message}");
        }
        if let Ok(data) = rig::review::data::read(&path) {
            let moments = rig::review::data::moments(&data);
            for m in &moments {
                let _ = rig::review::data::image_at(&data, m.t);
            }
        }
        let _ = rig::review::data::metadata(input);
        let _ = rig::serve::index::entry_of(self.scratch.path(), rel, input.len() as u64, 0);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The kept inputs that aborted and panicked the mcap crate's readers (issue 18
    /// item 1): the bounded reader reads them and names the damage (or where they are
    /// cut short); eval and review give an error naming the file or a result, never a
    /// crash.
    #[test]
    fn the_kept_inputs_that_crashed_the_old_readers_are_read_and_their_damage_named() {
        let corpus = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("corpus/mcap");
        let mut target = McapTarget::new().unwrap();
        for name in ["chunk-allocates-4gb", "chunk-allocates-2e18-bytes", "linear-reader-slice-panic"] {
            let input = std::fs::read(corpus.join(name)).unwrap();
            let contents = rig::record::read::read_bytes(&input);
            assert_ne!(contents.status, rig::record::read::Status::Complete, "{name}: its damage unseen");
            target.run(&input);
        }
    }

    #[test]
    fn the_undamaged_records_are_read_whole_by_every_reader() {
        let target = McapTarget::new().unwrap();
        for (i, seed) in target.seeds.iter().enumerate() {
            let path = target.scratch.path().join(format!("seed{i}.mcap"));
            std::fs::write(&path, seed).unwrap();
            let e = rig::eval::evaluate(&path, None).unwrap_or_else(|e| panic!("seed {i}: {e}"));
            assert_eq!(e.metrics.frames, 60, "seed {i}: {:?}", e.metrics);
            assert!(e.metrics.completed && e.metrics.time_to_land_s.is_some(), "seed {i}: {:?}", e.metrics);
            let data = rig::review::data::read(&path).unwrap();
            assert_eq!(data.frames.len(), 60, "seed {i}");
            assert_eq!(rig::review::data::metadata(seed).get("seed").map(String::as_str), Some("1"), "seed {i}");
        }
    }
}
