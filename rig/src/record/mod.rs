//! The recorder: one MCAP file per run, with the topics `schemas/topics.md` lists.
//! Chunks are zstd and closed every simulated second, so a killed run stays readable
//! up to its last chunk; the metadata and attachments are on disk before the file
//! appears under its name, and the first chunk closes when the flight's time moves on.
//! The messages are serialised here (the live view and the metrics so far read them)
//! and written, chunked and compressed on the recorder thread (`writer`).

use std::collections::BTreeMap;
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

pub mod read;
pub mod topics;
mod writer;

use writer::{mcap_err, WriterThread};

pub use topics::{Payload, Topic};

pub struct Recorder {
    writer: WriterThread,
    sequence: u32,
    path: PathBuf,
    last_flush_ns: u64,
    first_chunk_closed: bool,
    /// The latest log time written, so that the run's end never comes before it.
    last_time_ns: u64,
    /// Recording off: nothing is written (for the cost-of-recording benchmark).
    enabled: bool,
    /// Where a live view listens (`rig serve`): every message written, as written.
    tap: Option<Tap>,
    /// When the record was opened: the run's wall-clock start (`/run/end` `wall_s`).
    opened: std::time::Instant,
    /// The `run` metadata written (what `keep_metrics` starts from).
    metadata: BTreeMap<String, String>,
    /// What eval reads of the record so far, kept when a step expects a metric.
    so_far: Option<crate::eval::SoFar>,
}

/// One recorded message, for live views.
#[derive(Debug, Clone)]
pub struct Tapped {
    pub topic: Topic,
    pub time_ns: u64,
    pub json: std::sync::Arc<[u8]>,
}

pub type Tap = tokio::sync::broadcast::Sender<Tapped>;

impl Recorder {
    /// A record with its `run` metadata and nothing else yet (see `create_with`).
    pub fn create(path: &Path, metadata: BTreeMap<String, String>) -> Result<Self> {
        Self::create_with(path, metadata, &[])
    }

    /// A record that says what it is from its first moment: the `run` metadata and the
    /// attachments (name, media type, bytes) are written to a hidden file beside `path`
    /// (`.NAME.partial`, which listings skip), flushed, and only then renamed to `path`.
    /// So a record that exists holds them, however early the rig is killed; messages
    /// follow in chunks closed every simulated second.
    pub fn create_with(path: &Path, metadata: BTreeMap<String, String>, attachments: &[(&str, &str, &[u8])]) -> Result<Self> {
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        }
        let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
        let partial = path.with_file_name(format!(".{name}.partial"));
        let file = File::create(&partial).map_err(|e| Error::io(&partial, e))?;
        let options = mcap::WriteOptions::new()
            .compression(Some(mcap::Compression::Zstd))
            .chunk_size(Some(4 << 20))
            .profile("")
            .library(format!("landing-rig {}", env!("CARGO_PKG_VERSION")));
        let mut writer = options.create(BufWriter::new(file)).map_err(mcap_err(path))?;
        writer.write_metadata(&mcap::records::Metadata { name: "run".into(), metadata: metadata.clone() }).map_err(mcap_err(path))?;
        for (name, media_type, data) in attachments {
            let attachment = mcap::Attachment { log_time: 0, create_time: 0, name: (*name).into(), media_type: (*media_type).into(), data: (*data).into() };
            writer.attach(&attachment).map_err(mcap_err(path))?;
        }
        writer.flush().map_err(mcap_err(path))?;
        std::fs::rename(&partial, path).map_err(|e| Error::io(path, e))?;
        let writer = WriterThread::start(writer, path)?;
        Ok(Self { writer, sequence: 0, path: path.to_path_buf(), last_flush_ns: 0, first_chunk_closed: false, last_time_ns: 0, enabled: true, tap: None, opened: std::time::Instant::now(), metadata, so_far: None })
    }

    /// Wall-clock seconds since the record was opened.
    pub fn wall_s(&self) -> f64 {
        self.opened.elapsed().as_secs_f64()
    }

    /// Sends every message written to `tap` too (slow listeners miss messages; the
    /// record never waits for them).
    pub fn set_tap(&mut self, tap: Tap) {
        self.tap = Some(tap);
    }

    /// Keeps what `rig eval` reads of every message written from now on, for
    /// `metrics_so_far` (a run whose steps expect metrics; the others pay nothing).
    pub fn keep_metrics(&mut self) {
        self.so_far.get_or_insert_with(|| crate::eval::SoFar::new(self.metadata.clone()));
    }

    /// The metrics `rig eval` would compute of the record as written so far (None
    /// unless `keep_metrics` was called).
    pub fn metrics_so_far(&self) -> Option<crate::eval::Metrics> {
        self.so_far.as_ref().map(crate::eval::SoFar::metrics)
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
        self.writer.metadata(name, metadata)
    }

    /// The latest log time written so far (0 before any message).
    pub fn last_time_ns(&self) -> u64 {
        self.last_time_ns
    }

    pub fn attach(&mut self, name: &str, media_type: &str, data: &[u8]) -> Result<()> {
        self.writer.attachment(name, media_type, data)
    }

    /// Writes one message at `time_ns` of simulated time; `message` is the topic's
    /// payload type (another type is refused, so a topic's messages all fit its schema).
    pub fn write<P: Payload>(&mut self, topic: Topic, time_ns: u64, message: &P) -> Result<()> {
        if P::SCHEMA != topic.schema_name() {
            return Err(Error::Record { path: self.path.clone(), message: format!("a {} message written to {} (whose schema is {})", P::SCHEMA, topic.name(), topic.schema_name()) });
        }
        // Disabled, only the run's end is kept (so that the run can still be judged).
        if !self.enabled && topic != Topic::RunEnd {
            return Ok(());
        }
        self.last_time_ns = self.last_time_ns.max(time_ns);
        // Serialised into the vector the recorder thread takes: no copy of it.
        let mut data = Vec::with_capacity(256);
        serde_json::to_writer(&mut data, message).map_err(|e| Error::Record { path: self.path.clone(), message: e.to_string() })?;
        if let Some(so_far) = self.so_far.as_mut().filter(|_| crate::eval::SoFar::keeps(topic)) {
            so_far.take(topic, time_ns, &data).map_err(|message| Error::Record { path: self.path.clone(), message })?;
        }
        if let Some(tap) = &self.tap {
            if tap.receiver_count() > 0 && topic != Topic::Mavlink {
                let _ = tap.send(Tapped { topic, time_ns, json: data.as_slice().into() });
            }
        }
        self.sequence += 1;
        // The first chunk holds what is written before the flight's first step (at
        // t = 0: the agent's start, its connection, the camera's calibration); it is
        // closed as soon as time moves on, so a record killed in its first simulated
        // second still has them.
        let flush_before = time_ns > 0 && !self.first_chunk_closed;
        self.first_chunk_closed |= flush_before;
        let flush_after = time_ns >= self.last_flush_ns + 1_000_000_000;
        if flush_after {
            self.last_flush_ns = time_ns;
        }
        self.writer.message(topic, self.sequence, time_ns, data, flush_before, flush_after)
    }

    /// Writes the summary and indexes and closes the file (waiting for the recorder
    /// thread to write everything before them).
    pub fn finish(mut self) -> Result<PathBuf> {
        self.writer.finish()?;
        Ok(self.path.clone())
    }
}

/// One MAVLink message on `/mavlink`: who sent it to whom, its fields and raw frame.
pub fn record_mavlink(rec: &mut Recorder, t_ns: u64, source: topics::Party, destination: topics::Party, decoded: &crate::link::codec::Decoded, raw: &[u8]) -> Result<()> {
    rec.write(Topic::Mavlink, t_ns, &topics::MavlinkMessage::of(source, destination, decoded, raw))
}

/// As `record_mavlink`, with what the link's faults did to the message.
pub fn record_mavlink_fate(rec: &mut Recorder, t_ns: u64, source: topics::Party, destination: topics::Party, decoded: &crate::link::codec::Decoded, raw: &[u8], fate: Option<topics::LinkFate>) -> Result<()> {
    let message = topics::MavlinkMessage { fault: fate, ..topics::MavlinkMessage::of(source, destination, decoded, raw) };
    rec.write(Topic::Mavlink, t_ns, &message)
}
