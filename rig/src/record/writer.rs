//! The MCAP file's writing on a thread of its own (`recorder`): messages are put in
//! their chunk, chunks compressed (zstd) and written there, off the flight's critical
//! path. The flight hands it what to write through a bounded queue in the order it
//! writes, in batches (a wake-up of the thread per message cost more than the
//! compression it moves); a full queue makes the flight wait, so nothing is ever
//! dropped, and the file is the one the same calls would write inline, byte for byte.
//! A write that closes a chunk waits until the thread has the chunk on disk, so what a
//! kill leaves after it returns is what it left when the flight wrote the file itself:
//! every chunk closed so far.

use std::collections::{BTreeMap, HashMap};
use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};
use std::sync::mpsc;
use std::thread::JoinHandle;

use super::Topic;
use crate::error::{Error, Result};

/// Writes handed over at once; a write that closes a chunk goes at once.
const BATCH: usize = 256;
/// How many batches may wait for the thread: a few simulated seconds of a flight
/// (about a thousand messages a second), a few MB at most.
const QUEUE: usize = 32;

/// One thing to write, in the order the flight wrote it.
enum Write {
    /// A message; with `flush_before`, the chunk so far is closed first, with
    /// `flush_after` after it (see `Recorder::write`).
    Message { topic: Topic, sequence: u32, time_ns: u64, data: Vec<u8>, flush_before: bool, flush_after: bool },
    Metadata { name: String, metadata: BTreeMap<String, String> },
    Attachment { name: String, media_type: String, data: Vec<u8> },
}

pub(super) type McapWriter = mcap::Writer<BufWriter<File>>;

pub(super) fn mcap_err(path: &Path) -> impl Fn(mcap::McapError) -> Error + '_ {
    move |e| Error::Record { path: path.to_path_buf(), message: e.to_string() }
}

/// The flight's end of the recorder thread.
pub(super) struct WriterThread {
    /// Batches, each with whether the flight waits until it is on disk.
    queue: Option<mpsc::SyncSender<(Vec<Write>, bool)>>,
    /// The thread's word that a batch waited for is on disk.
    on_disk: mpsc::Receiver<()>,
    batch: Vec<Write>,
    thread: Option<JoinHandle<Result<()>>>,
    path: PathBuf,
}

impl WriterThread {
    /// Starts the thread that owns `writer` from now on.
    pub(super) fn start(writer: McapWriter, path: &Path) -> Result<Self> {
        let (queue, writes) = mpsc::sync_channel(QUEUE);
        let (written, on_disk) = mpsc::sync_channel(1);
        let owned = path.to_path_buf();
        let thread = std::thread::Builder::new().name("recorder".into()).spawn(move || write_all(writer, &owned, writes, written)).map_err(|e| Error::io(path, e))?;
        Ok(Self { queue: Some(queue), on_disk, batch: Vec::with_capacity(BATCH), thread: Some(thread), path: path.to_path_buf() })
    }

    pub(super) fn message(&mut self, topic: Topic, sequence: u32, time_ns: u64, data: Vec<u8>, flush_before: bool, flush_after: bool) -> Result<()> {
        self.send(Write::Message { topic, sequence, time_ns, data, flush_before, flush_after }, flush_before || flush_after)
    }

    pub(super) fn metadata(&mut self, name: &str, metadata: BTreeMap<String, String>) -> Result<()> {
        self.send(Write::Metadata { name: name.into(), metadata }, false)
    }

    pub(super) fn attachment(&mut self, name: &str, media_type: &str, data: &[u8]) -> Result<()> {
        self.send(Write::Attachment { name: name.into(), media_type: media_type.into(), data: data.to_vec() }, false)
    }

    /// Adds a write to the batch, and hands the batch to the thread when it is full, or
    /// at once and waiting until it is on disk with `now`; waits while the queue is
    /// full. A thread that has stopped stopped on an error: that error, once; after it,
    /// that the record failed.
    fn send(&mut self, write: Write, now: bool) -> Result<()> {
        if self.queue.is_none() {
            return Err(self.stopped());
        }
        self.batch.push(write);
        if now || self.batch.len() >= BATCH { self.hand_over(now) } else { Ok(()) }
    }

    fn hand_over(&mut self, wait: bool) -> Result<()> {
        let Some(queue) = &self.queue else { return Err(self.stopped()) };
        if self.batch.is_empty() {
            return Ok(());
        }
        let handed = queue.send((std::mem::replace(&mut self.batch, Vec::with_capacity(BATCH)), wait)).is_ok();
        if handed && (!wait || self.on_disk.recv().is_ok()) {
            return Ok(());
        }
        self.queue = None;
        self.join()
    }

    /// Hands over the last batch, closes the queue and waits for the thread to write
    /// what is left, the summary and the indexes: the file is complete when this
    /// returns Ok.
    pub(super) fn finish(&mut self) -> Result<()> {
        self.hand_over(false)?;
        self.queue = None;
        self.join()
    }

    fn join(&mut self) -> Result<()> {
        match self.thread.take() {
            Some(thread) => thread.join().unwrap_or_else(|_| Err(Error::Record { path: self.path.clone(), message: "the recorder thread panicked".into() })),
            None => Err(self.stopped()),
        }
    }

    fn stopped(&self) -> Error {
        Error::Record { path: self.path.clone(), message: "the record stopped after an earlier error".into() }
    }
}

impl Drop for WriterThread {
    /// A recorder dropped unfinished (an error or a panic on the way) still leaves a
    /// complete file, as the MCAP writer's own drop does.
    fn drop(&mut self) {
        if self.thread.is_some() {
            let _ = self.finish();
        }
    }
}

/// The thread: every write in order, then the file finished (also when the flight's
/// end of the queue was dropped). The first error stops it.
fn write_all(mut writer: McapWriter, path: &Path, batches: mpsc::Receiver<(Vec<Write>, bool)>, on_disk: mpsc::SyncSender<()>) -> Result<()> {
    let err = mcap_err(path);
    let mut channels: HashMap<Topic, u16> = HashMap::new();
    for (batch, waited_for) in batches {
        for write in batch {
            write_one(&mut writer, path, &mut channels, write)?;
        }
        // The batch ended with a chunk's close, which flushed it to the file.
        if waited_for {
            let _ = on_disk.send(());
        }
    }
    writer.finish().map(drop).map_err(&err)
}

/// One write, a channel added for its topic the first time.
fn write_one(writer: &mut McapWriter, path: &Path, channels: &mut HashMap<Topic, u16>, write: Write) -> Result<()> {
    let err = mcap_err(path);
    match write {
        Write::Message { topic, sequence, time_ns, data, flush_before, flush_after } => {
            let channel_id = match channels.get(&topic) {
                Some(&id) => id,
                None => {
                    let schema_json = serde_json::to_vec(&topic.schema()).map_err(|e| Error::Record { path: path.to_path_buf(), message: e.to_string() })?;
                    let schema = writer.add_schema(topic.schema_name(), "jsonschema", &schema_json).map_err(&err)?;
                    let id = writer.add_channel(schema, topic.name(), "json", &BTreeMap::new()).map_err(&err)?;
                    channels.insert(topic, id);
                    id
                }
            };
            if flush_before {
                writer.flush().map_err(&err)?;
            }
            let header = mcap::records::MessageHeader { channel_id, sequence, log_time: time_ns, publish_time: time_ns };
            writer.write_to_known_channel(&header, &data).map_err(&err)?;
            if flush_after {
                writer.flush().map_err(&err)?;
            }
        }
        Write::Metadata { name, metadata } => writer.write_metadata(&mcap::records::Metadata { name, metadata }).map_err(&err)?,
        Write::Attachment { name, media_type, data } => {
            writer.attach(&mcap::Attachment { log_time: 0, create_time: 0, name, media_type, data: data.into() }).map_err(&err)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use std::collections::BTreeMap;

    use crate::record::read::{read_file, Status};
    use crate::record::topics::Log;
    use crate::record::{Recorder, Topic};

    /// More messages than the queue holds at once (the flight waits for the thread, it
    /// never drops one), with metadata and an attachment between them; every message
    /// back in the order written, finished and dropped unfinished alike.
    #[test]
    fn everything_written_is_in_the_file_in_order_however_full_the_queue() {
        let n = (super::QUEUE * super::BATCH * 3) as u64;
        for finish in [true, false] {
            let dir = tempfile::tempdir().unwrap();
            let path = dir.path().join("r.mcap");
            let mut rec = Recorder::create(&path, BTreeMap::from([("scenario".into(), "unit".into())])).unwrap();
            for i in 0..n {
                // Ten messages each millisecond of simulated time: a chunk closes every 10,000.
                let t = i / 10 * 1_000_000;
                rec.write(Topic::Events, t, &Log::line(t, 2, "rig", format!("line {i}"))).unwrap();
                if i == n / 2 {
                    rec.write_metadata("middle", BTreeMap::from([("at".into(), i.to_string())])).unwrap();
                    rec.attach("middle.txt", "text/plain", b"half way").unwrap();
                }
            }
            if finish {
                assert_eq!(rec.finish().unwrap(), path);
            } else {
                drop(rec);
            }
            let contents = read_file(&path).unwrap();
            assert_eq!(contents.status, Status::Complete, "finish {finish}");
            assert_eq!(contents.messages.len() as u64, n, "finish {finish}");
            for (i, m) in contents.messages.iter().enumerate() {
                let line: Log = serde_json::from_slice(&m.data).unwrap();
                assert_eq!(line.message, format!("line {i}"), "finish {finish}");
            }
            assert_eq!(contents.metadata("middle").and_then(|m| m.get("at")).cloned(), Some((n / 2).to_string()));
            assert_eq!(contents.attachment("middle.txt"), Some(&b"half way"[..]));
        }
    }
}
