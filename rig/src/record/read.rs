//! The one reader of run records, safe on any bytes: every reader of the rig (eval,
//! review, serve, the benchmark) goes through it, never through the mcap crate's
//! readers (a single flipped bit in a chunk header made those allocate petabytes and
//! abort the process).
//!
//! It walks the MCAP records itself (opcode u8 + length u64, little-endian, after the
//! 8-byte magic), checks every length against the bytes that are there, decompresses
//! chunks itself into a buffer of the size their header claims once that size has
//! passed the limits below, and checks every CRC the file carries. Every string, map
//! and byte field is a slice of bytes already checked to be there, so nothing it
//! allocates is larger than the file, or than a chunk's checked uncompressed size.
//!
//! What it finds, in the order of the file: messages (topic, log time, bytes),
//! metadata records, attachments, and how the file ends:
//! - complete: data end, summary, footer and end magic, every CRC right;
//! - cut short: the file stops inside a record or before its footer, as a killed rig
//!   leaves it (its open chunk still has the stand-in length the writer gives it until it closes); all
//!   that came before is kept;
//! - damaged at byte N: something is there and wrong (a length running past the end
//!   of a file that has its end magic, an unknown record or compression, a chunk over
//!   the limits, a failed decompression, a CRC that does not match). Reading stops
//!   there and what came before is kept.
//!
//! A length that runs past the end of a file *without* its end magic is taken for a
//! file cut short: the two cannot be told apart without the footer.

use std::collections::{BTreeMap, HashMap};
use std::fmt;
use std::io::Read as _;
use std::panic::AssertUnwindSafe;
use std::path::Path;
use std::sync::Arc;

use crate::error::{Error, Result};

/// The magic at both ends of an MCAP file.
pub const MAGIC: &[u8; 8] = b"\x89MCAP0\r\n";

/// The largest uncompressed chunk accepted. The rig closes chunks at 4 MiB (or every
/// simulated second); 256 MiB leaves room for any other writer's chunks and is still
/// an allocation every machine that runs the rig can make.
pub const MAX_CHUNK_BYTES: u64 = 256 << 20;
/// The largest compression ratio accepted for a chunk (uncompressed / compressed).
/// The rig's JSON compresses 5-30x with zstd; 1024x is far beyond any real record,
/// and ties what a chunk may make to what the file holds.
pub const MAX_CHUNK_RATIO: u64 = 1024;
/// A chunk may always claim this much, whatever its compressed size (tiny chunks).
pub const MIN_CHUNK_ALLOWANCE: u64 = 64 << 10;

/// The largest uncompressed size accepted for a chunk of `compressed` bytes.
pub fn chunk_limit(compressed: u64) -> u64 {
    compressed.saturating_mul(MAX_CHUNK_RATIO).max(MIN_CHUNK_ALLOWANCE).min(MAX_CHUNK_BYTES)
}

mod op {
    pub const HEADER: u8 = 0x01;
    pub const FOOTER: u8 = 0x02;
    pub const SCHEMA: u8 = 0x03;
    pub const CHANNEL: u8 = 0x04;
    pub const MESSAGE: u8 = 0x05;
    pub const CHUNK: u8 = 0x06;
    pub const MESSAGE_INDEX: u8 = 0x07;
    pub const CHUNK_INDEX: u8 = 0x08;
    pub const ATTACHMENT: u8 = 0x09;
    pub const ATTACHMENT_INDEX: u8 = 0x0A;
    pub const STATISTICS: u8 = 0x0B;
    pub const METADATA: u8 = 0x0C;
    pub const METADATA_INDEX: u8 = 0x0D;
    pub const SUMMARY_OFFSET: u8 = 0x0E;
    pub const DATA_END: u8 = 0x0F;
}

/// Opcode and length before every record's body.
const RECORD_HEAD: u64 = 9;

/// One recorded message.
#[derive(Debug, Clone, PartialEq)]
pub struct Message {
    pub topic: Arc<str>,
    pub log_time: u64,
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Attachment {
    pub name: String,
    pub media_type: String,
    pub log_time: u64,
    pub data: Vec<u8>,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Metadata {
    pub name: String,
    pub entries: BTreeMap<String, String>,
}

/// How a file ends.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Status {
    Complete,
    /// The file stops at byte `offset` inside a record or before its footer.
    CutShort { offset: u64 },
    /// The record at byte `offset` is there and wrong.
    Damaged { offset: u64, what: String },
}

impl fmt::Display for Status {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Status::Complete => write!(f, "complete"),
            Status::CutShort { offset } => write!(f, "cut short at byte {offset} (no footer)"),
            Status::Damaged { offset, what } => write!(f, "damaged at byte {offset}: {what}"),
        }
    }
}

/// Everything readable in a record, and how it ends.
#[derive(Debug, Clone, PartialEq)]
pub struct Contents {
    pub messages: Vec<Message>,
    pub metadata: Vec<Metadata>,
    pub attachments: Vec<Attachment>,
    /// The latest log time of every message read, kept or not.
    pub last_log_time: u64,
    pub status: Status,
}

impl Contents {
    /// The entries of the first metadata record named `name`.
    pub fn metadata(&self, name: &str) -> Option<&BTreeMap<String, String>> {
        self.metadata.iter().find(|m| m.name == name).map(|m| &m.entries)
    }

    /// The data of the first attachment named `name`.
    pub fn attachment(&self, name: &str) -> Option<&[u8]> {
        self.attachments.iter().find(|a| a.name == name).map(|a| a.data.as_slice())
    }

    /// The contents of a record that is not damaged (complete or cut short); a damaged
    /// one is an error naming the file, where and what.
    pub fn undamaged(self, path: &Path) -> Result<Self> {
        match &self.status {
            Status::Damaged { .. } => Err(Error::Record { path: path.to_path_buf(), message: self.status.to_string() }),
            _ => Ok(self),
        }
    }
}

/// Reads a record file (every topic).
pub fn read_file(path: &Path) -> Result<Contents> {
    read_file_where(path, |_| true)
}

/// Reads a record file, keeping the messages of the topics `keep` accepts.
pub fn read_file_where(path: &Path, keep: impl Fn(&str) -> bool) -> Result<Contents> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    Ok(read_bytes_where(&bytes, keep))
}

/// Reads a record from its bytes; never panics, whatever the bytes.
pub fn read_bytes(bytes: &[u8]) -> Contents {
    read_bytes_where(bytes, |_| true)
}

/// As `read_bytes`, keeping the messages of the topics `keep` accepts.
pub fn read_bytes_where(bytes: &[u8], keep: impl Fn(&str) -> bool) -> Contents {
    let mut walker = Walker { bytes, keep: &keep, finished: false, at: 0, chunked: false, channels: HashMap::new(), messages: Vec::new(), metadata: Vec::new(), attachments: Vec::new(), last_log_time: 0 };
    // The decompressors are C libraries behind safe wrappers; a panic anywhere is one
    // more kind of damage, not the end of the process.
    let status = match std::panic::catch_unwind(AssertUnwindSafe(|| walker.walk())) {
        Ok(status) => status,
        Err(_) => Status::Damaged { offset: walker.at, what: "the reader failed on this record (a panic, caught)".into() },
    };
    Contents { messages: walker.messages, metadata: walker.metadata, attachments: walker.attachments, last_log_time: walker.last_log_time, status }
}

struct Walker<'a, 'k> {
    bytes: &'a [u8],
    keep: &'k dyn Fn(&str) -> bool,
    /// The file ends in the magic: it was finished, so nothing may be missing.
    finished: bool,
    /// The offset of the record being read.
    at: u64,
    /// A chunk was seen: the file's messages are in chunks.
    chunked: bool,
    channels: HashMap<u16, Arc<str>>,
    messages: Vec<Message>,
    metadata: Vec<Metadata>,
    attachments: Vec<Attachment>,
    last_log_time: u64,
}

/// One framed record: its opcode and its body.
struct Framed<'a> {
    op: u8,
    body: &'a [u8],
}

/// Where the walk over a run of records stopped, when it did not reach the end.
enum Frame<'a> {
    Record(Framed<'a>),
    /// Fewer bytes than the record needs: a file cut short (or damage, if finished).
    Short(String),
    End,
}

fn frame(bytes: &[u8], at: usize) -> Frame<'_> {
    let left = bytes.len() - at;
    if left == 0 {
        return Frame::End;
    }
    if (left as u64) < RECORD_HEAD {
        return Frame::Short(format!("a record's opcode and length cut off ({left} of 9 bytes)"));
    }
    let op = bytes[at];
    let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap_or_default());
    if op == op::CHUNK && len == u64::MAX {
        return Frame::Short("the chunk being written when the writer stopped (its length not yet written)".into());
    }
    let room = left as u64 - RECORD_HEAD;
    if len > room {
        return Frame::Short(format!("record (opcode 0x{op:02x}) claims {len} bytes, {room} are left"));
    }
    let start = at + RECORD_HEAD as usize;
    Frame::Record(Framed { op, body: &bytes[start..start + len as usize] })
}

impl Walker<'_, '_> {
    fn damaged(&self, what: impl Into<String>) -> Status {
        Status::Damaged { offset: self.at, what: what.into() }
    }

    /// A record cut off: the end of a file cut short, or damage in a finished one.
    fn short(&self, why: String) -> Status {
        if self.finished {
            self.damaged(format!("{why}, in a file that has its end magic"))
        } else {
            Status::CutShort { offset: self.at }
        }
    }

    fn walk(&mut self) -> Status {
        let bytes = self.bytes;
        if bytes.len() < MAGIC.len() || &bytes[..MAGIC.len()] != MAGIC {
            return self.damaged("not an MCAP file (no magic at its start)");
        }
        self.finished = bytes.len() >= 2 * MAGIC.len() && bytes.ends_with(MAGIC);
        let mut at = MAGIC.len();
        loop {
            self.at = at as u64;
            let record = match frame(bytes, at) {
                Frame::Record(r) => r,
                Frame::Short(why) => return self.short(why),
                Frame::End => return self.short("the file ends before its data end record".into()),
            };
            let next = at + RECORD_HEAD as usize + record.body.len();
            if at == MAGIC.len() && record.op != op::HEADER {
                return self.damaged(format!("the first record is opcode 0x{:02x}, expected the header (0x01)", record.op));
            }
            let read = match record.op {
                op::HEADER if at == MAGIC.len() => header(record.body),
                op::SCHEMA => schema(record.body),
                op::CHANNEL => self.channel(record.body),
                // A writer chunks all its messages or none; a message outside a chunk
                // after one is most likely a message index whose opcode lost a bit.
                op::MESSAGE if self.chunked => Err("a message outside a chunk in a file whose messages are in chunks".into()),
                op::MESSAGE => self.message(record.body),
                op::CHUNK => {
                    self.chunked = true;
                    self.chunk(record.body)
                }
                op::MESSAGE_INDEX => message_index(record.body),
                op::ATTACHMENT => self.attachment(record.body),
                op::METADATA => self.metadata_record(record.body),
                op::DATA_END => {
                    if let Err(what) = data_end(record.body, &bytes[..at]) {
                        return self.damaged(what);
                    }
                    return self.summary(next);
                }
                other => Err(format!("record opcode 0x{other:02x} does not belong in the data section")),
            };
            if let Err(what) = read {
                return self.damaged(what);
            }
            at = next;
        }
    }

    /// The summary section after the data end: records framed and known, the footer,
    /// its CRC, and the end magic.
    fn summary(&mut self, start: usize) -> Status {
        let bytes = self.bytes;
        let mut at = start;
        loop {
            self.at = at as u64;
            let record = match frame(bytes, at) {
                Frame::Record(r) => r,
                Frame::Short(why) => return self.short(why),
                Frame::End => return self.short("the file ends before its footer".into()),
            };
            let next = at + RECORD_HEAD as usize + record.body.len();
            match record.op {
                op::SCHEMA | op::CHANNEL | op::CHUNK_INDEX | op::ATTACHMENT_INDEX | op::METADATA_INDEX | op::STATISTICS | op::SUMMARY_OFFSET => {}
                op::FOOTER => {
                    if let Err(what) = footer(record.body, &bytes[start..next - 4], start) {
                        return self.damaged(what);
                    }
                    let rest = &bytes[next..];
                    self.at = next as u64;
                    return if rest == MAGIC {
                        Status::Complete
                    } else if rest.len() < MAGIC.len() && MAGIC.starts_with(rest) {
                        Status::CutShort { offset: next as u64 }
                    } else {
                        self.damaged(format!("{} bytes after the footer, expected the 8-byte end magic", rest.len()))
                    };
                }
                other => return self.damaged(format!("record opcode 0x{other:02x} does not belong in the summary section")),
            }
            at = next;
        }
    }

    fn channel(&mut self, body: &[u8]) -> Result<(), String> {
        let mut f = Fields::new(body, "channel");
        let id = f.u16("id")?;
        let _schema_id = f.u16("schema_id")?;
        let topic = f.string("topic")?;
        f.string("message_encoding")?;
        f.map("metadata")?;
        f.end()?;
        self.channels.insert(id, Arc::from(topic));
        Ok(())
    }

    fn message(&mut self, body: &[u8]) -> Result<(), String> {
        let mut f = Fields::new(body, "message");
        let channel_id = f.u16("channel_id")?;
        f.u32("sequence")?;
        let log_time = f.u64("log_time")?;
        f.u64("publish_time")?;
        let data = f.rest();
        let topic = self.channels.get(&channel_id).ok_or_else(|| format!("message: channel {channel_id}, which no channel record before it declares"))?;
        self.last_log_time = self.last_log_time.max(log_time);
        if (self.keep)(topic) {
            self.messages.push(Message { topic: topic.clone(), log_time, data: data.to_vec() });
        }
        Ok(())
    }

    fn attachment(&mut self, body: &[u8]) -> Result<(), String> {
        let mut f = Fields::new(body, "attachment");
        let log_time = f.u64("log_time")?;
        f.u64("create_time")?;
        let name = f.string("name")?;
        let media_type = f.string("media_type")?;
        let data = f.bytes_u64("data")?;
        let covered = f.at;
        let crc = f.u32("crc")?;
        f.end()?;
        if crc != 0 && crc32fast::hash(&body[..covered]) != crc {
            return Err(format!("attachment {name:?}: its CRC does not match its bytes"));
        }
        self.attachments.push(Attachment { name: name.into(), media_type: media_type.into(), log_time, data: data.to_vec() });
        Ok(())
    }

    fn metadata_record(&mut self, body: &[u8]) -> Result<(), String> {
        let mut f = Fields::new(body, "metadata");
        let name = f.string("name")?;
        let entries = f.map("metadata")?;
        f.end()?;
        self.metadata.push(Metadata { name: name.into(), entries });
        Ok(())
    }

    fn chunk(&mut self, body: &[u8]) -> Result<(), String> {
        let mut f = Fields::new(body, "chunk");
        f.u64("message_start_time")?;
        f.u64("message_end_time")?;
        let uncompressed_size = f.u64("uncompressed_size")?;
        let uncompressed_crc = f.u32("uncompressed_crc")?;
        let compression = f.string("compression")?;
        let data = f.bytes_u64("records")?;
        f.end()?;
        let compressed = data.len() as u64;
        let limit = chunk_limit(compressed);
        if uncompressed_size > limit {
            return Err(format!("chunk claims {uncompressed_size} bytes uncompressed from {compressed} compressed (the limit for that is {limit}: at most {MAX_CHUNK_RATIO}x and {MAX_CHUNK_BYTES} bytes)"));
        }
        // Checked against the limit above, so this is at most MAX_CHUNK_BYTES.
        let size = uncompressed_size as usize;
        let records = match compression {
            "" if compressed == uncompressed_size => data.to_vec(),
            "" => return Err(format!("uncompressed chunk of {compressed} bytes claims {uncompressed_size}")),
            "zstd" => zstd::bulk::decompress(data, size).map_err(|e| format!("chunk: zstd: {e}"))?,
            "lz4" => lz4_decompress(data, size)?,
            other => return Err(format!("chunk: unknown compression {other:?}, expected \"zstd\", \"lz4\" or none")),
        };
        if records.len() != size {
            return Err(format!("chunk decompressed to {} bytes, its header says {uncompressed_size}", records.len()));
        }
        if uncompressed_crc != 0 && crc32fast::hash(&records) != uncompressed_crc {
            return Err("chunk: the CRC of its decompressed records does not match".into());
        }
        let mut at = 0;
        while at < records.len() {
            let record = match frame(&records, at) {
                Frame::Record(r) => r,
                // Inside a whole chunk nothing may be missing.
                Frame::Short(why) => return Err(format!("chunk, at byte {at} of its records: {why}")),
                Frame::End => break,
            };
            let read = match record.op {
                op::SCHEMA => schema(record.body),
                op::CHANNEL => self.channel(record.body),
                op::MESSAGE => self.message(record.body),
                other => Err(format!("record opcode 0x{other:02x} does not belong in a chunk")),
            };
            read.map_err(|what| format!("chunk, at byte {at} of its records: {what}"))?;
            at += RECORD_HEAD as usize + record.body.len();
        }
        Ok(())
    }
}

/// LZ4 frames into exactly `size` bytes (`size` already checked against the limits).
fn lz4_decompress(data: &[u8], size: usize) -> Result<Vec<u8>, String> {
    let mut decoder = lz4::Decoder::new(data).map_err(|e| format!("chunk: lz4: {e}"))?;
    let mut out = Vec::with_capacity(size);
    (&mut decoder).take(size as u64).read_to_end(&mut out).map_err(|e| format!("chunk: lz4: {e}"))?;
    let mut extra = [0u8; 1];
    if decoder.read(&mut extra).map_err(|e| format!("chunk: lz4: {e}"))? != 0 {
        return Err(format!("chunk: lz4 data decompresses to more than the {size} bytes its header says"));
    }
    Ok(out)
}

/// A message index (after each chunk): only its shape is checked, which keeps a chunk
/// whose opcode lost a bit from passing for one and being skipped.
fn message_index(body: &[u8]) -> Result<(), String> {
    let mut f = Fields::new(body, "message index");
    f.u16("channel_id")?;
    let entries = f.bytes_u32("records")?;
    f.end()?;
    if entries.len() % 16 != 0 {
        return Err(format!("message index: {} bytes of (time, offset) entries, not a multiple of 16", entries.len()));
    }
    Ok(())
}

fn header(body: &[u8]) -> Result<(), String> {
    let mut f = Fields::new(body, "header");
    f.string("profile")?;
    f.string("library")?;
    f.end()
}

fn schema(body: &[u8]) -> Result<(), String> {
    let mut f = Fields::new(body, "schema");
    f.u16("id")?;
    f.string("name")?;
    f.string("encoding")?;
    f.bytes_u32("data")?;
    f.end()
}

/// The data end record: its CRC of every byte before it.
fn data_end(body: &[u8], data_section: &[u8]) -> Result<(), String> {
    let mut f = Fields::new(body, "data end");
    let crc = f.u32("data_section_crc")?;
    f.end()?;
    if crc != 0 && crc32fast::hash(data_section) != crc {
        return Err("data end: the CRC of the data section does not match (a byte before it changed)".into());
    }
    Ok(())
}

/// The footer: where the summary starts, and the summary's CRC (of every byte from
/// the data end up to the CRC field itself, `covered`).
fn footer(body: &[u8], covered: &[u8], summary_at: usize) -> Result<(), String> {
    let mut f = Fields::new(body, "footer");
    let summary_start = f.u64("summary_start")?;
    f.u64("summary_offset_start")?;
    let crc = f.u32("summary_crc")?;
    f.end()?;
    if summary_start != 0 && summary_start != summary_at as u64 {
        return Err(format!("footer: summary_start is {summary_start}, the summary starts at byte {summary_at}"));
    }
    if crc != 0 && crc32fast::hash(covered) != crc {
        return Err("footer: the CRC of the summary does not match".into());
    }
    Ok(())
}

/// The fields of one record's body, each checked to be there before it is read.
struct Fields<'a> {
    body: &'a [u8],
    at: usize,
    record: &'static str,
}

impl<'a> Fields<'a> {
    fn new(body: &'a [u8], record: &'static str) -> Self {
        Self { body, at: 0, record }
    }

    fn take(&mut self, n: u64, field: &str) -> Result<&'a [u8], String> {
        let left = (self.body.len() - self.at) as u64;
        if n > left {
            return Err(format!("{}: field {field}: needs {n} bytes, the record has {left} left", self.record));
        }
        let out = &self.body[self.at..self.at + n as usize];
        self.at += n as usize;
        Ok(out)
    }

    fn array<const N: usize>(&mut self, field: &str) -> Result<[u8; N], String> {
        let slice = self.take(N as u64, field)?;
        let mut out = [0u8; N];
        out.copy_from_slice(slice);
        Ok(out)
    }

    fn u16(&mut self, field: &str) -> Result<u16, String> {
        self.array(field).map(u16::from_le_bytes)
    }

    fn u32(&mut self, field: &str) -> Result<u32, String> {
        self.array(field).map(u32::from_le_bytes)
    }

    fn u64(&mut self, field: &str) -> Result<u64, String> {
        self.array(field).map(u64::from_le_bytes)
    }

    fn bytes_u32(&mut self, field: &str) -> Result<&'a [u8], String> {
        let n = self.u32(field)?;
        self.take(u64::from(n), field)
    }

    fn bytes_u64(&mut self, field: &str) -> Result<&'a [u8], String> {
        let n = self.u64(field)?;
        self.take(n, field)
    }

    fn string(&mut self, field: &str) -> Result<&'a str, String> {
        let bytes = self.bytes_u32(field)?;
        std::str::from_utf8(bytes).map_err(|_| format!("{}: field {field}: not UTF-8", self.record))
    }

    /// A map<string, string>: its byte length, then key and value pairs.
    fn map(&mut self, field: &str) -> Result<BTreeMap<String, String>, String> {
        let bytes = self.bytes_u32(field)?;
        let mut inner = Fields { body: bytes, at: 0, record: self.record };
        let mut out = BTreeMap::new();
        while inner.at < bytes.len() {
            let key = inner.string(field)?;
            let value = inner.string(field)?;
            out.insert(key.to_string(), value.to_string());
        }
        Ok(out)
    }

    fn rest(&mut self) -> &'a [u8] {
        let out = &self.body[self.at..];
        self.at = self.body.len();
        out
    }

    fn end(&self) -> Result<(), String> {
        let extra = self.body.len() - self.at;
        if extra == 0 {
            Ok(())
        } else {
            Err(format!("{}: {extra} bytes after its last field", self.record))
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn record(path: &Path, finish: bool) -> Vec<u8> {
        let mut metadata = BTreeMap::new();
        metadata.insert("scenario".to_string(), "unit".to_string());
        let mut rec = crate::record::Recorder::create(path, metadata).unwrap();
        rec.attach("scenario.toml", "application/toml", b"name = \"unit\"\n").unwrap();
        for i in 0..3000u64 {
            rec.write(crate::record::Topic::Events, i * 1_000_000, &crate::record::topics::Log::line(i * 1_000_000, 2, "rig", format!("line {i}, some text that repeats"))).unwrap();
        }
        if finish {
            rec.finish().unwrap();
        } else {
            drop(rec);
        }
        std::fs::read(path).unwrap()
    }

    /// (opcode, offset) of every top-level record.
    fn offsets(bytes: &[u8]) -> Vec<(u8, usize)> {
        let mut out = Vec::new();
        let mut at = MAGIC.len();
        while let Frame::Record(r) = frame(bytes, at) {
            out.push((r.op, at));
            at += RECORD_HEAD as usize + r.body.len();
        }
        out
    }

    #[test]
    fn a_finished_record_reads_complete() {
        let dir = tempfile::tempdir().unwrap();
        let bytes = record(&dir.path().join("a.mcap"), true);
        let c = read_bytes(&bytes);
        assert_eq!(c.status, Status::Complete);
        assert_eq!(c.messages.len(), 3000);
        assert_eq!(c.metadata("run").and_then(|m| m.get("scenario")).map(String::as_str), Some("unit"));
        assert_eq!(c.attachment("scenario.toml"), Some(&b"name = \"unit\"\n"[..]));
        assert!(c.messages.windows(2).all(|w| w[0].log_time <= w[1].log_time));
    }

    #[test]
    fn a_chunk_claiming_a_huge_size_is_damage_not_an_allocation() {
        let dir = tempfile::tempdir().unwrap();
        let mut bytes = record(&dir.path().join("a.mcap"), true);
        // The first chunk's uncompressed_size: after its opcode, length and two times.
        let chunk = offsets(&bytes).into_iter().find(|&(op, _)| op == op::CHUNK).unwrap().1;
        let size_at = chunk + 9 + 16;
        bytes[size_at + 6] ^= 0x5a;
        let c = read_bytes(&bytes);
        match c.status {
            Status::Damaged { offset, what } => {
                assert_eq!(offset, chunk as u64);
                assert!(what.contains("uncompressed"), "{what}");
            }
            other => panic!("{other:?}"),
        }
        assert_eq!(c.attachments.len(), 1);
    }

    #[test]
    fn nothing_at_all_and_other_files_are_damage() {
        assert!(matches!(read_bytes(b"").status, Status::Damaged { offset: 0, .. }));
        assert!(matches!(read_bytes(b"name = \"x\"\n").status, Status::Damaged { offset: 0, .. }));
        assert_eq!(read_bytes(MAGIC).status, Status::CutShort { offset: 8 });
    }
}
