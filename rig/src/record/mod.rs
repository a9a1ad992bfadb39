//! The recorder: one MCAP file per run, with the topics `schemas/topics.md` lists.
//! Chunks are zstd and closed every simulated second, so a killed run stays readable
//! up to its last chunk.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use serde::Serialize;

use crate::error::{Error, Result};

pub mod topics;

pub use topics::Topic;

pub struct Recorder {
    writer: mcap::Writer<BufWriter<File>>,
    channels: HashMap<Topic, u16>,
    sequence: u32,
    path: PathBuf,
    buf: Vec<u8>,
    last_flush_ns: u64,
    /// Recording off: nothing is written (for the cost-of-recording benchmark).
    enabled: bool,
    /// Where a live view listens (`rig serve`): every message written, as written.
    tap: Option<Tap>,
}

/// One recorded message, for live views.
#[derive(Debug, Clone)]
pub struct Tapped {
    pub topic: Topic,
    pub time_ns: u64,
    pub json: std::sync::Arc<[u8]>,
}

pub type Tap = tokio::sync::broadcast::Sender<Tapped>;

fn mcap_err(path: &Path) -> impl Fn(mcap::McapError) -> Error + '_ {
    move |e| Error::Record { path: path.to_path_buf(), message: e.to_string() }
}

/// Nanoseconds of simulated time as Foxglove's `{sec, nsec}`.
pub fn stamp(time_ns: u64) -> serde_json::Value {
    serde_json::json!({ "sec": time_ns / 1_000_000_000, "nsec": time_ns % 1_000_000_000 })
}

impl Recorder {
    pub fn create(path: &Path, metadata: BTreeMap<String, String>) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let file = File::create(path).map_err(|e| Error::io(path, e))?;
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(4 << 20))
            .profile("")
            .library(format!("landing-rig {}", env!("CARGO_PKG_VERSION")));
        let mut writer = options.create(BufWriter::new(file)).map_err(mcap_err(path))?;
        writer.write_metadata(&mcap::records::Metadata { name: "run".into(), metadata }).map_err(mcap_err(path))?;
        Ok(Self { writer, channels: HashMap::new(), sequence: 0, path: path.to_path_buf(), buf: Vec::with_capacity(4096), last_flush_ns: 0, enabled: true, tap: None })
    }

    /// Sends every message written to `tap` too (slow listeners miss messages; the
    /// record never waits for them).
    pub fn set_tap(&mut self, tap: Tap) {
        self.tap = Some(tap);
    }

    /// A recorder that writes nothing (the file still holds a valid, empty MCAP).
    pub fn disable(&mut self) {
        self.enabled = false;
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// A metadata record besides the `run` one written at the start (MCAP allows
    /// several; the `px4` one is written at the end, when PX4's log is known).
    pub fn write_metadata(&mut self, name: &str, metadata: BTreeMap<String, String>) -> Result<()> {
        self.writer.write_metadata(&mcap::records::Metadata { name: name.into(), metadata }).map_err(mcap_err(&self.path))
    }

    pub fn attach(&mut self, name: &str, media_type: &str, data: &[u8]) -> Result<()> {
        let attachment = mcap::Attachment { log_time: 0, create_time: 0, name: name.into(), media_type: media_type.into(), data: data.into() };
        self.writer.attach(&attachment).map_err(mcap_err(&self.path))
    }

    fn channel(&mut self, topic: Topic) -> Result<u16> {
        if let Some(&id) = self.channels.get(&topic) {
            return Ok(id);
        }
        let path = self.path.clone();
        let schema = self.writer.add_schema(topic.schema_name(), "jsonschema", topic.schema_json().as_bytes()).map_err(mcap_err(&path))?;
        let id = self.writer.add_channel(schema, topic.name(), "json", &BTreeMap::new()).map_err(mcap_err(&path))?;
        self.channels.insert(topic, id);
        Ok(id)
    }

    /// Writes one message at `time_ns` of simulated time.
    pub fn write(&mut self, topic: Topic, time_ns: u64, message: &impl Serialize) -> Result<()> {
        // Disabled, only the run's end is kept (so that the run can still be judged).
        if !self.enabled && topic != Topic::RunEnd {
            return Ok(());
        }
        let channel_id = self.channel(topic)?;
        self.buf.clear();
        serde_json::to_writer(&mut self.buf, message).map_err(|e| Error::Record { path: self.path.clone(), message: e.to_string() })?;
        if let Some(tap) = &self.tap {
            if tap.receiver_count() > 0 && topic != Topic::Mavlink {
                let _ = tap.send(Tapped { topic, time_ns, json: self.buf.as_slice().into() });
            }
        }
        self.sequence += 1;
        let header = mcap::records::MessageHeader { channel_id, sequence: self.sequence, log_time: time_ns, publish_time: time_ns };
        let path = self.path.clone();
        self.writer.write_to_known_channel(&header, &self.buf).map_err(mcap_err(&path))?;
        if time_ns >= self.last_flush_ns + 1_000_000_000 {
            self.last_flush_ns = time_ns;
            self.writer.flush().map_err(mcap_err(&path))?;
        }
        Ok(())
    }

    /// Writes the summary and indexes and closes the file.
    pub fn finish(mut self) -> Result<PathBuf> {
        let path = self.path.clone();
        self.writer.finish().map_err(mcap_err(&path))?;
        Ok(path)
    }
}

#[derive(Serialize)]
struct MavRecord<'a> {
    source: &'a str,
    destination: &'a str,
    system_id: u32,
    component_id: u8,
    sequence: u8,
    message_id: u32,
    name: &'a str,
    fields: serde_json::Value,
    raw: String,
}

/// One MAVLink message on `/mavlink`: who sent it to whom, its fields and raw frame.
pub fn record_mavlink(rec: &mut Recorder, t_ns: u64, source: &str, destination: &str, decoded: &crate::link::codec::Decoded, raw: &[u8]) -> Result<()> {
    use base64::Engine;
    use mavlink::Message;
    let (header, id, name, fields) = match decoded {
        crate::link::codec::Decoded::Message(h, m) => (*h, m.message_id(), m.message_name(), serde_json::to_value(m).unwrap_or_default()),
        crate::link::codec::Decoded::UnknownCommand { header, command_id, .. } => (*header, 76, "COMMAND_LONG", serde_json::json!({ "command": command_id, "unknown_command": true })),
    };
    let record = MavRecord {
        source,
        destination,
        system_id: header.system_id,
        component_id: header.component_id,
        sequence: header.sequence,
        message_id: id,
        name,
        fields,
        raw: base64::engine::general_purpose::STANDARD.encode(raw),
    };
    rec.write(Topic::Mavlink, t_ns, &record)
}

/// The `/truth/state` message of the world now (`rig.TruthState`).
pub fn truth_state(world: &crate::world::World, t_ns: u64, armed: bool, mode: &str) -> serde_json::Value {
    let s = &world.vehicle.state;
    let p = &world.platform.state;
    let q = s.ned_from_body;
    let c = &world.last_contact;
    serde_json::json!({
        "time_s": t_ns as f64 * 1e-9,
        "drone_pos_ned": [s.pos_in_ned.x, s.pos_in_ned.y, s.pos_in_ned.z],
        "drone_vel_ned": [s.vel_in_ned.x, s.vel_in_ned.y, s.vel_in_ned.z],
        "drone_quat_wxyz": [q.w, q.i, q.j, q.k],
        "platform_pos_ned": [p.pad_centre_in_ned.x, p.pad_centre_in_ned.y, p.pad_centre_in_ned.z],
        "platform_vel_ned": [p.vel_in_ned.x, p.vel_in_ned.y, p.vel_in_ned.z],
        "platform_heading": p.heading,
        "feet_in_contact": c.feet_in_contact,
        "feet_on_pad": c.on_pad_feet,
        "armed": armed,
        "mode": mode,
    })
}
