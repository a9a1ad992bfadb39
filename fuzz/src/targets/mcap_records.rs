//! Records (MCAP) through every reader the rig has: `rig eval` (eval::evaluate),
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

use super::{interesting_u64, mutate_bytes, scratch_dir, Target};

pub struct McapTarget {
    scratch: tempfile::TempDir,
    seeds: Vec<Vec<u8>>,
}

const SCENARIO: &str = include_str!("../../../fixtures/scenarios/default.toml");

/// A short run's messages: (topic, time ns, JSON).
fn run_messages() -> Vec<(&'static str, u64, serde_json::Value)> {
    let mut out = Vec::new();
    for i in 0..60u64 {
        let t = i * 50_000_000;
        let ts = t as f64 * 1e-9;
        let z = -3.0 + ts * 0.9;
        out.push(("/truth/state", t, json!({ "time_s": ts, "drone_pos_ned": [0.1 * ts, 0.0, z.min(-0.1)], "drone_vel_ned": [0.1, 0.0, 0.9], "drone_quat_wxyz": [1.0, 0.0, 0.0, 0.0], "platform_pos_ned": [0.1 * ts, 0.05, -0.3], "platform_vel_ned": [0.5, 0.0, 0.0], "platform_heading": 0.0, "feet_in_contact": if i > 55 { 4 } else { 0 }, "feet_on_pad": if i > 55 { 4 } else { 0 }, "armed": true, "mode": "OFFBOARD" })));
        out.push(("/camera/frames", t, json!({ "sequence": i, "capture_time_s": ts, "detected": i % 7 != 3, "dropped": i % 11 == 5 })));
        if i % 5 == 0 {
            out.push(("/wind", t, json!({ "time_s": ts, "air_vel_ned": [1.0, 0.5, 0.0] })));
            out.push(("/mavlink", t, json!({ "source": "agent", "destination": "vehicle", "system_id": 255, "component_id": 190, "sequence": i, "message_id": 251, "name": "NAMED_VALUE_FLOAT", "fields": { "type": "NAMED_VALUE_FLOAT", "time_boot_ms": i, "name": vision_contract::telemetry::STAGE_VALUE, "value": (i / 10) as f64 }, "raw": "/Q==" })));
        }
    }
    out.push(("/camera/image", 1_000_000_000, json!({ "timestamp": { "sec": 1, "nsec": 0 }, "frame_id": "camera", "format": "jpeg", "data": "/9j/4AAQSkZJRgABAQ==" })));
    out.push(("/truth/contact", 2_900_000_000, json!({ "time_s": 2.9, "kind": "touchdown", "surface": "pad", "impact_speed_mps": 0.4, "offset_in_pad_m": [0.05, -0.02], "pos_ned": [0.3, 0.0, -0.3] })));
    out.push(("/run/end", 3_000_000_000, json!({ "cause": "landed", "detail": "on the pad", "agent_exit_code": 0 })));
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
        for (seq, (topic, t, v)) in run_messages().into_iter().enumerate() {
            let id = match channels.get(topic) {
                Some(&id) => id,
                None => {
                    let schema = w.add_schema(topic, "jsonschema", b"{}")?;
                    let id = w.add_channel(schema, topic, "json", &BTreeMap::new())?;
                    channels.insert(topic, id);
                    id
                }
            };
            let header = mcap::records::MessageHeader { channel_id: id, sequence: seq as u32, log_time: t, publish_time: t };
            w.write_to_known_channel(&header, &serde_json::to_vec(&v)?)?;
        }
        w.attach(&mcap::Attachment { log_time: 0, create_time: 0, name: "scenario.toml".into(), media_type: "application/toml".into(), data: SCENARIO.as_bytes().into() })?;
        w.finish()?;
    }
    Ok(out.into_inner())
}

/// With the rig's own recorder, as a run writes.
fn write_with_recorder(dir: &std::path::Path) -> anyhow::Result<Vec<u8>> {
    use rig::record::{Recorder, Topic};
    let path = dir.join("recorded.mcap");
    let mut rec = Recorder::create(&path, metadata())?;
    rec.attach("scenario.toml", "application/toml", SCENARIO.as_bytes())?;
    for (topic, t, v) in run_messages() {
        let topic = Topic::from_name(topic).ok_or_else(|| anyhow::anyhow!("the recorder has no topic {topic}"))?;
        rec.write(topic, t, &v)?;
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
