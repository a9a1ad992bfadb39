//! The fuzz targets: each generates an input from a case's generator (structure-aware,
//! so the code behind the first check is reached) and runs the project's code on it.
//! An input is plain bytes, so any input can be kept as a file and run again.

use rand::Rng;
use rand_chacha::ChaCha8Rng;

pub mod files;
pub mod frame_stream;
pub mod hil;
pub mod mavlink_frames;
pub mod mcap_records;
pub mod vehicle;

pub trait Target {
    /// One case's input, from its own generator.
    fn generate(&mut self, rng: &mut ChaCha8Rng) -> Vec<u8>;
    /// Runs the project's code on `input`; a panic is a finding.
    fn run(&mut self, input: &[u8]);
}

/// Every target, in the order `all` runs them, with what each covers.
pub const TARGETS: &[(&str, &str)] = &[
    ("vehicle", "MAVLink datagrams into the built-in vehicle (link::codec, vehicle::autopilot), stepped in between"),
    ("hil", "MAVLink byte stream into the simulator API (link::codec::StreamDecoder, hil::HilSimulator), stepped in lockstep"),
    ("frame-stream", "the frame stream decoder, both directions (rig to agent frames, agent to rig answers), pushed in pieces"),
    ("scenario", "scenario files (rig::scenario::Scenario::load)"),
    ("world", "world files (rig::config::SimConfig::load)"),
    ("pad", "pad layouts (vision_contract::pad::PadLayout::load)"),
    ("camera", "camera models (vision_contract::camera::CameraModel::load)"),
    ("sweep", "sweep files (rig::sweep::Sweep::load, and a cell's files)"),
    ("mcap", "records (MCAP) through the readers of eval, review and serve"),
];

pub fn make(name: &str) -> anyhow::Result<Box<dyn Target>> {
    Ok(match name {
        "vehicle" => Box::new(vehicle::VehicleTarget::new()?),
        "hil" => Box::new(hil::HilTarget::new()?),
        "frame-stream" => Box::new(frame_stream::FrameStreamTarget),
        "scenario" | "world" | "pad" | "camera" | "sweep" => Box::new(files::FileTarget::new(name)?),
        "mcap" => Box::new(mcap_records::McapTarget::new()?),
        SELFTEST => Box::new(SelfTest),
        other => anyhow::bail!("unknown target {other:?}: expected one of {}", TARGETS.iter().map(|(n, _)| *n).collect::<Vec<_>>().join(", ")),
    })
}

/// The fuzzer's own check (not in `all`): one byte, 0 panics, 1 aborts, 2 asks for
/// more memory than a worker may have; anything else passes.
pub const SELFTEST: &str = "selftest";

pub struct SelfTest;

impl Target for SelfTest {
    fn generate(&mut self, rng: &mut ChaCha8Rng) -> Vec<u8> {
        vec![rng.random_range(0..200)]
    }

    fn run(&mut self, input: &[u8]) {
        match input.first() {
            Some(0) => panic!("selftest: a panic"),
            Some(1) => {
                // With a scratch folder, as the real targets have, that no destructor removes.
                let scratch = scratch_dir().expect("a scratch folder");
                std::hint::black_box(&scratch);
                std::process::abort()
            }
            Some(2) => {
                let v: Vec<u8> = Vec::with_capacity(1 << 44);
                std::hint::black_box(v);
            }
            _ => {}
        }
    }
}

/// Inputs made of operations, each `[kind][length u16 LE][bytes]`. Reading is lenient
/// (a cut operation takes what is left), so any bytes are an input.
pub fn push_op(out: &mut Vec<u8>, kind: u8, bytes: &[u8]) {
    let len = bytes.len().min(u16::MAX as usize);
    out.push(kind);
    out.extend_from_slice(&(len as u16).to_le_bytes());
    out.extend_from_slice(&bytes[..len]);
}

pub fn ops(mut input: &[u8]) -> impl Iterator<Item = (u8, &[u8])> {
    std::iter::from_fn(move || {
        let (&kind, rest) = input.split_first()?;
        let len = match rest {
            [a, b, ..] => u16::from_le_bytes([*a, *b]) as usize,
            _ => rest.len(),
        };
        let rest = rest.get(2..).unwrap_or(&[]);
        let len = len.min(rest.len());
        let (bytes, tail) = rest.split_at(len);
        input = tail;
        Some((kind, bytes))
    })
}

/// Numbers that break code: zeros, signs, limits, non-finite values.
pub fn interesting_f32(rng: &mut ChaCha8Rng) -> f32 {
    match rng.random_range(0..14) {
        0 => 0.0,
        1 => -0.0,
        2 => 1.0,
        3 => -1.0,
        4 => f32::NAN,
        5 => f32::INFINITY,
        6 => f32::NEG_INFINITY,
        7 => f32::MAX,
        8 => f32::MIN,
        9 => f32::MIN_POSITIVE,
        10 => rng.random_range(-10.0..10.0),
        11 => rng.random_range(-1e6..1e6),
        12 => rng.random_range(0..300) as f32,
        _ => f32::from_bits(rng.random()),
    }
}

pub fn interesting_f64(rng: &mut ChaCha8Rng) -> f64 {
    match rng.random_range(0..16) {
        0 => 0.0,
        1 => -0.0,
        2 => 1.0,
        3 => -1.0,
        4 => f64::NAN,
        5 => f64::INFINITY,
        6 => f64::NEG_INFINITY,
        7 => f64::MAX,
        8 => f64::MIN,
        9 => f64::MIN_POSITIVE,
        10 => 1e9,
        11 => -1e9,
        12 => rng.random_range(-10.0..10.0),
        13 => rng.random_range(-1e4..1e4),
        14 => 1e300,
        _ => f64::from_bits(rng.random()),
    }
}

pub fn interesting_u64(rng: &mut ChaCha8Rng) -> u64 {
    match rng.random_range(0..10) {
        0 => 0,
        1 => 1,
        2 => u64::MAX,
        3 => u64::MAX / 2,
        4 => u32::MAX as u64,
        5 => u32::MAX as u64 + 1,
        6 => 1 << rng.random_range(0..64),
        7 => rng.random_range(0..100),
        8 => rng.random_range(0..100_000),
        _ => rng.random(),
    }
}

/// Byte-level damage: flips, overwrites, insertions, deletions, cuts, zeroed runs.
pub fn mutate_bytes(rng: &mut ChaCha8Rng, bytes: &mut Vec<u8>, rounds: usize) {
    for _ in 0..rounds {
        if bytes.is_empty() {
            bytes.push(rng.random());
            continue;
        }
        let at = rng.random_range(0..bytes.len());
        match rng.random_range(0..9) {
            0 => bytes[at] ^= 1 << rng.random_range(0..8),
            1 => bytes[at] = rng.random(),
            2 => bytes[at] = *[0u8, 0xFF, 0x7F, 0x80, 1].get(rng.random_range(0..5)).unwrap_or(&0),
            3 => {
                let n = rng.random_range(1..16);
                for _ in 0..n {
                    bytes.insert(at, rng.random());
                }
            }
            4 => {
                let end = (at + rng.random_range(1..32)).min(bytes.len());
                bytes.drain(at..end);
            }
            5 => bytes.truncate(at),
            6 => {
                let end = (at + rng.random_range(1..4096)).min(bytes.len());
                bytes[at..end].fill(0);
            }
            7 => {
                // A copy of another stretch (repeated records, repeated keys).
                let from = rng.random_range(0..bytes.len());
                let end = (from + rng.random_range(1..64)).min(bytes.len());
                let piece = bytes[from..end].to_vec();
                let at = at.min(bytes.len());
                bytes.splice(at..at, piece);
            }
            _ => {
                // A little-endian integer field set to a limit.
                let width = [2usize, 4, 8][rng.random_range(0..3)];
                let value = interesting_u64(rng).to_le_bytes();
                let end = (at + width).min(bytes.len());
                let n = end - at;
                bytes[at..end].copy_from_slice(&value[..n]);
            }
        }
    }
}

/// The folder the supervising parent made for this worker (and removes after it exits,
/// whatever way: an aborted worker runs no destructor).
pub const SCRATCH_ENV: &str = "RIG_FUZZ_SCRATCH";

/// A place for a target's files: inside the folder of `RIG_FUZZ_SCRATCH` when set, else
/// in memory where the system has one.
pub fn scratch_dir() -> std::io::Result<tempfile::TempDir> {
    if let Some(parent) = std::env::var_os(SCRATCH_ENV) {
        return tempfile::Builder::new().prefix("rig-fuzz-").tempdir_in(parent);
    }
    let shm = std::path::Path::new("/dev/shm");
    if shm.is_dir() {
        if let Ok(dir) = tempfile::Builder::new().prefix("rig-fuzz-").tempdir_in(shm) {
            return Ok(dir);
        }
    }
    tempfile::Builder::new().prefix("rig-fuzz-").tempdir()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ops_read_back_what_was_pushed_and_any_bytes_read() {
        let mut input = Vec::new();
        push_op(&mut input, 1, b"abc");
        push_op(&mut input, 2, b"");
        let read: Vec<(u8, Vec<u8>)> = ops(&input).map(|(k, b)| (k, b.to_vec())).collect();
        assert_eq!(read, vec![(1, b"abc".to_vec()), (2, Vec::new())]);
        assert_eq!(ops(&[7, 200]).count(), 1);
        assert_eq!(ops(&[7, 5, 0, 1]).next(), Some((7, &[1u8][..])));
    }
}
