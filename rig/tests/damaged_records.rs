//! Damaged records: a real MCAP written by the rig's Recorder, copies of it damaged
//! (bit flips at every record header and across the file, zeroed 4 kB blocks, cuts at
//! every kilobyte, random flips from a seeded generator), read back by the one reader
//! and evaluated. The reader must return (never panic or abort), say what it found,
//! keep only what came before the damage, and eval must refuse a damaged record.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::{Rng, SeedableRng};
use rig::record::read::{read_bytes, Contents, Status, MAGIC};
use rig::record::topics::{CameraFrame, EndCause, Log, RunEnd, TruthState};
use rig::record::{Recorder, Topic};

const SECONDS: u64 = 6;

fn scenario_text() -> String {
    std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/scenarios/default.toml")).unwrap()
}

/// Writes `SECONDS` simulated seconds of a run (truth at 50 Hz, frames at 30 Hz, a
/// few events, the run's end) with its metadata and attachments, as a run does.
/// `keep_open`: the bytes on disk while the recorder is still writing (what a killed
/// rig leaves), taken after `open_after_s` seconds.
fn write_record(path: &Path, open_after_s: Option<u64>) -> Vec<u8> {
    let mut metadata = BTreeMap::new();
    metadata.insert("scenario".to_string(), "default-landing".to_string());
    metadata.insert("seed".to_string(), "1".to_string());
    let scenario = scenario_text();
    let attachments: [(&str, &str, &[u8]); 2] = [("scenario.toml", "application/toml", scenario.as_bytes()), ("pad.toml", "application/toml", b"size_m = 1.0\n")];
    let mut rec = Recorder::create_with(path, metadata, &attachments).unwrap();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
    for ms in (0..SECONDS * 1000).step_by(10) {
        if open_after_s.is_some_and(|s| ms >= s * 1000) {
            return std::fs::read(path).unwrap();
        }
        let t = ms as f64 / 1000.0;
        let ns = ms * 1_000_000;
        if ms % 20 == 0 {
            let noise: f64 = rng.random_range(-0.01..0.01);
            let state = TruthState {
                time_s: t,
                drone_pos_ned: [t * 0.1 + noise, 0.0, -2.0],
                drone_vel_ned: [0.1, 0.0, 0.0],
                drone_quat_wxyz: [1.0, 0.0, 0.0, 0.0],
                platform_pos_ned: [t * 0.1, 0.0, 0.0],
                platform_vel_ned: [0.1, 0.0, 0.0],
                platform_heading: 0.0,
                feet_in_contact: 0,
                feet_on_pad: 0,
                armed: t > 1.0,
                mode: "OFFBOARD".into(),
            };
            rec.write(Topic::TruthState, ns, &state).unwrap();
        }
        if ms % 30 == 0 {
            let frame = CameraFrame { sequence: ms / 30, capture_time_s: t, delivered_time_s: t + 0.03, tags_in_view: vec![0, 1], answered: true, detected: rng.random_bool(0.9), dropped: false, blur_px: [0.5, 0.5], fault: None };
            rec.write(Topic::CameraFrames, ns, &frame).unwrap();
        }
        if ms % 1000 == 0 {
            rec.write(Topic::Events, ns, &Log::line(ns, 2, "rig", format!("second {}", ms / 1000))).unwrap();
        }
    }
    let end_ns = SECONDS * 1_000_000_000;
    let end = RunEnd { cause: EndCause::DurationReached, ..RunEnd::rig_error(end_ns, "") };
    rec.write(Topic::RunEnd, end_ns, &end).unwrap();
    if open_after_s.is_some() {
        return std::fs::read(path).unwrap();
    }
    rec.finish().unwrap();
    std::fs::read(path).unwrap()
}

struct Fixture {
    _dir: tempfile::TempDir,
    dir: PathBuf,
    good: Vec<u8>,
    contents: Contents,
}

fn fixture() -> Fixture {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("good.mcap");
    let good = write_record(&path, None);
    let contents = read_bytes(&good);
    Fixture { dir: dir.path().to_path_buf(), _dir: dir, good, contents }
}

/// (opcode, offset, length) of every top-level record, walked independently here.
fn records(bytes: &[u8]) -> Vec<(u8, usize, usize)> {
    let mut out = Vec::new();
    let mut at = MAGIC.len();
    while at + 9 <= bytes.len() {
        let len = u64::from_le_bytes(bytes[at + 1..at + 9].try_into().unwrap()) as usize;
        out.push((bytes[at], at, len));
        at += 9 + len;
    }
    out
}

/// What came before the damage is kept, and nothing else: the messages read are the
/// first ones of the good record.
fn assert_prefix(f: &Fixture, damaged: &Contents, what: &str) {
    let n = damaged.messages.len();
    assert!(n <= f.contents.messages.len(), "{what}: {n} messages, more than the good record's");
    assert!(damaged.messages[..] == f.contents.messages[..n], "{what}: messages that are not the good record's first {n}");
}

fn assert_damaged(f: &Fixture, bytes: &[u8], what: &str) -> Contents {
    let c = read_bytes(bytes);
    assert!(matches!(c.status, Status::Damaged { .. }), "{what}: read as {:?}", c.status);
    assert_prefix(f, &c, what);
    c
}

#[test]
fn the_good_record_reads_whole_and_evaluates() {
    let f = fixture();
    assert_eq!(f.contents.status, Status::Complete);
    assert!(records(&f.good).iter().filter(|r| r.0 == 0x06).count() >= SECONDS as usize, "one chunk per simulated second");
    assert_eq!(f.contents.metadata("run").unwrap()["scenario"], "default-landing");
    assert_eq!(f.contents.attachment("scenario.toml").unwrap(), scenario_text().as_bytes());
    let e = rig::eval::evaluate(&f.dir.join("good.mcap"), None).unwrap();
    assert!(e.metrics.completed);
    assert_eq!(e.metrics.cause.as_deref(), Some("duration_reached"));
}

#[test]
fn a_bit_flipped_anywhere_is_damage() {
    let f = fixture();
    // Every bit of every record's opcode, length and first fields (a chunk's times,
    // sizes, CRC and compression), and of the end: footer and magic.
    let mut every_bit: Vec<usize> = Vec::new();
    for (op, at, len) in records(&f.good) {
        let head = if op == 0x06 { 9 + 8 + 8 + 8 + 4 + 4 + 4 + 8 } else { 9 + len.min(24) };
        every_bit.extend(at..(at + head).min(f.good.len()));
    }
    every_bit.extend(0..8);
    every_bit.extend(f.good.len() - 40..f.good.len());
    every_bit.sort_unstable();
    every_bit.dedup();
    for &at in &every_bit {
        for bit in 0..8 {
            let mut bytes = f.good.clone();
            bytes[at] ^= 1 << bit;
            assert_damaged(&f, &bytes, &format!("bit {bit} of byte {at} flipped"));
        }
    }
    // And one bit of every other byte of the file.
    for at in 0..f.good.len() {
        let mut bytes = f.good.clone();
        bytes[at] ^= 1 << (at % 8);
        assert_damaged(&f, &bytes, &format!("bit {} of byte {at} flipped", at % 8));
    }
}

#[test]
fn the_issue_s_huge_uncompressed_size_is_damage_at_that_chunk() {
    let f = fixture();
    let chunks: Vec<_> = records(&f.good).into_iter().filter(|r| r.0 == 0x06).collect();
    let (_, at, _) = chunks[chunks.len() / 2];
    let mut bytes = f.good.clone();
    // uncompressed_size, after the opcode, the length and the two times.
    bytes[at + 9 + 16 + 6] = 0x5a;
    let c = assert_damaged(&f, &bytes, "a chunk claiming 25 PB");
    match &c.status {
        Status::Damaged { offset, what } => {
            assert_eq!(*offset, at as u64);
            assert!(what.contains("uncompressed"), "{what}");
        }
        other => panic!("{other:?}"),
    }
    // What came before the chunk is there: every earlier chunk's messages, the scenario.
    assert!(!c.messages.is_empty());
    assert!(c.attachment("scenario.toml").is_some());
}

#[test]
fn a_zeroed_4k_block_anywhere_is_damage() {
    let f = fixture();
    for start in (0..f.good.len().saturating_sub(4096)).step_by(1500).chain([f.good.len() - 4096]) {
        let mut bytes = f.good.clone();
        bytes[start..start + 4096].fill(0);
        assert_damaged(&f, &bytes, &format!("4 kB zeroed at {start}"));
    }
}

#[test]
fn fifty_random_flips_are_damage_for_every_seed() {
    let f = fixture();
    for seed in 0..300u64 {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
        let mut bytes = f.good.clone();
        for _ in 0..50 {
            let at = rng.random_range(0..bytes.len());
            bytes[at] ^= 1 << rng.random_range(0..8);
        }
        assert_damaged(&f, &bytes, &format!("50 flips, seed {seed}"));
    }
}

#[test]
fn a_record_cut_at_any_kilobyte_is_cut_short_with_what_came_before() {
    let f = fixture();
    let mut read_before = 0;
    for len in (0..f.good.len()).step_by(1024).chain([f.good.len() - 1, f.good.len() - 8]) {
        let c = read_bytes(&f.good[..len]);
        if len < MAGIC.len() {
            assert!(matches!(c.status, Status::Damaged { offset: 0, .. }), "cut at {len}: {:?}", c.status);
            continue;
        }
        assert!(matches!(c.status, Status::CutShort { .. }), "cut at {len}: {:?}", c.status);
        assert_prefix(&f, &c, &format!("cut at {len}"));
        assert!(c.messages.len() >= read_before, "cut at {len}: fewer messages than a shorter cut");
        read_before = c.messages.len();
    }
    assert_eq!(read_before, f.contents.messages.len(), "a cut in the summary keeps every message");
}

#[test]
fn eval_refuses_damaged_records_and_judges_cut_short_ones() {
    let f = fixture();
    let chunks: Vec<_> = records(&f.good).into_iter().filter(|r| r.0 == 0x06).collect();
    let (_, at, len) = chunks[1];
    let mut damaged = f.good.clone();
    damaged[at + 9 + len / 2] ^= 0x10;
    let path = f.dir.join("damaged.mcap");
    std::fs::write(&path, &damaged).unwrap();
    let err = rig::eval::evaluate(&path, None).unwrap_err().to_string();
    assert!(err.contains("damaged.mcap") && err.contains(&format!("damaged at byte {at}")), "{err}");
    assert!(rig::review::data::read(&path).is_err());

    let cut = f.dir.join("cut.mcap");
    std::fs::write(&cut, &f.good[..chunks[3].1 + 100]).unwrap();
    let e = rig::eval::evaluate(&cut, None).unwrap();
    assert!(!e.metrics.completed && !e.verdict.passed);
    assert!(e.verdict.failures.iter().any(|m| m.contains("cut short")), "{:?}", e.verdict.failures);
}

#[test]
fn a_record_still_being_written_is_cut_short_and_says_what_it_is() {
    let dir = tempfile::tempdir().unwrap();
    // The moment the file appears: metadata and attachments, nothing else yet.
    let first = write_record(&dir.path().join("first.mcap"), Some(0));
    let c = read_bytes(&first);
    assert_eq!(c.status, Status::CutShort { offset: first.len() as u64 });
    assert_eq!(c.metadata("run").unwrap()["scenario"], "default-landing");
    assert_eq!(c.attachment("scenario.toml").unwrap(), scenario_text().as_bytes());
    assert!(c.messages.is_empty());
    // Mid-run: the chunks closed so far, then the open chunk whose length is not yet written.
    let open = write_record(&dir.path().join("open.mcap"), Some(3));
    let c = read_bytes(&open);
    assert!(matches!(c.status, Status::CutShort { .. }), "{:?}", c.status);
    let last_s = c.messages.last().unwrap().log_time / 1_000_000_000;
    assert!((1..3).contains(&last_s), "messages up to the last closed chunk, read to {last_s} s");
    assert!(std::fs::read_dir(dir.path()).unwrap().flatten().all(|e| !e.file_name().to_string_lossy().ends_with(".partial")));
}

#[test]
fn the_first_chunk_closes_as_soon_as_the_flight_moves_on() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("first.mcap");
    let mut rec = Recorder::create_with(&path, BTreeMap::new(), &[("scenario.toml", "application/toml", b"name = \"x\"\n")]).unwrap();
    for message in ["starting the agent", "the agent connected to the frame stream"] {
        rec.write(Topic::Events, 0, &Log::line(0, 2, "rig", message)).unwrap();
    }
    // Still in the open chunk: what a kill now leaves has the attachment only.
    let c = read_bytes(&std::fs::read(&path).unwrap());
    assert!(c.messages.is_empty() && c.attachment("scenario.toml").is_some(), "{c:?}");
    rec.write(Topic::Events, 4_000_000, &Log::line(4_000_000, 2, "rig", "the flight's first step")).unwrap();
    let c = read_bytes(&std::fs::read(&path).unwrap());
    assert!(matches!(c.status, Status::CutShort { .. }), "{:?}", c.status);
    let topics: Vec<&str> = c.messages.iter().map(|m| &*m.topic).collect();
    assert_eq!(topics, ["/events", "/events"]);
    rec.finish().unwrap();
}
