//! The rig's input files: scenarios, worlds, pads, cameras and sweeps, loaded as the
//! rig loads them (from a file, with the files they name beside it). Inputs are the
//! fixtures, mutated as TOML trees (values of other types, limits, non-finite numbers,
//! keys removed, added, moved) and now and then as text (syntax errors, cuts).

use std::path::{Path, PathBuf};

use rand::Rng;
use rand_chacha::ChaCha8Rng;
use toml::Value;

use super::{interesting_f64, interesting_u64, mutate_bytes, scratch_dir, Target};

/// The fixtures' folders a case's file may name.
const FIXTURE_DIRS: &[&str] = &["scenarios", "worlds", "pads", "cameras", "agents", "wind", "sweeps", "px4"];

pub struct FileTarget {
    kind: &'static str,
    /// A copy of the fixtures; cases are written beside their seed file there.
    scratch: tempfile::TempDir,
    /// (folder under scratch, seed text)
    seeds: Vec<(PathBuf, String)>,
    keys: Vec<String>,
}

fn copy_dir(from: &Path, to: &Path) -> std::io::Result<()> {
    std::fs::create_dir_all(to)?;
    for entry in std::fs::read_dir(from)? {
        let entry = entry?;
        let target = to.join(entry.file_name());
        if entry.file_type()?.is_dir() {
            copy_dir(&entry.path(), &target)?;
        } else {
            std::fs::copy(entry.path(), target)?;
        }
    }
    Ok(())
}

pub fn fixtures_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures")
}

fn collect_keys(v: &Value, out: &mut Vec<String>) {
    match v {
        Value::Table(t) => {
            for (k, v) in t {
                out.push(k.clone());
                collect_keys(v, out);
            }
        }
        Value::Array(a) => a.iter().for_each(|v| collect_keys(v, out)),
        _ => {}
    }
}

impl FileTarget {
    pub fn new(kind: &str) -> anyhow::Result<Self> {
        let kind: &'static str = match kind {
            "scenario" => "scenario",
            "world" => "world",
            "pad" => "pad",
            "camera" => "camera",
            "sweep" => "sweep",
            other => anyhow::bail!("no file target {other}"),
        };
        let scratch = scratch_dir()?;
        let fixtures = fixtures_dir();
        for dir in FIXTURE_DIRS {
            if fixtures.join(dir).is_dir() {
                copy_dir(&fixtures.join(dir), &scratch.path().join(dir))?;
            }
        }
        let seed_dirs: &[&str] = match kind {
            "scenario" => &["scenarios", "scenarios/paper", "px4"],
            "world" => &["worlds"],
            "pad" => &["pads"],
            "camera" => &["cameras"],
            _ => &["sweeps"],
        };
        let mut seeds = Vec::new();
        for dir in seed_dirs {
            let mut files: Vec<PathBuf> = std::fs::read_dir(scratch.path().join(dir))?.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.extension().is_some_and(|x| x == "toml")).collect();
            files.sort();
            for f in files {
                seeds.push((f.parent().expect("a file in a folder").to_path_buf(), std::fs::read_to_string(&f)?));
            }
        }
        anyhow::ensure!(!seeds.is_empty(), "no {kind} fixtures under {}", fixtures.display());
        let mut keys = Vec::new();
        for (_, text) in &seeds {
            if let Ok(v) = text.parse::<toml::Table>() {
                collect_keys(&Value::Table(v), &mut keys);
            }
        }
        keys.sort();
        keys.dedup();
        Ok(Self { kind, scratch, seeds, keys })
    }
}

fn random_string(rng: &mut ChaCha8Rng) -> String {
    match rng.random_range(0..9) {
        0 => String::new(),
        1 => " ".into(),
        2 => "../nope/missing.toml".into(),
        3 => "/".into(),
        4 => "x".repeat(rng.random_range(200..700)),
        5 => "< 0.15".into(),
        6 => ["==", "!=", "<=", ">=", "<", ">"][rng.random_range(0..6)].to_string() + &format!(" {}", interesting_f64(rng)),
        7 => "\u{0}\u{7f}é\u{202e}".into(),
        _ => ["sunny", "overcast", "dusk", "builtin", "px4-sitl", "pixhawk", "attach", "tag36h11", "tag16h5", "straight", "circle", "udpin:127.0.0.1:0"][rng.random_range(0..12)].into(),
    }
}

fn random_value(rng: &mut ChaCha8Rng, depth: u32) -> Value {
    match rng.random_range(0..if depth > 2 { 4 } else { 6 }) {
        0 => Value::Float(interesting_f64(rng)),
        1 => Value::Integer([0, 1, -1, i64::MAX, i64::MIN, 10_000, 100_000, interesting_u64(rng) as i64][rng.random_range(0..8)]),
        2 => Value::String(random_string(rng)),
        3 => Value::Boolean(rng.random()),
        4 => Value::Array((0..rng.random_range(0..4)).map(|_| random_value(rng, depth + 1)).collect()),
        _ => {
            let mut t = toml::Table::new();
            for _ in 0..rng.random_range(0..3) {
                t.insert(random_string(rng), random_value(rng, depth + 1));
            }
            Value::Table(t)
        }
    }
}

/// Changes one place in the tree.
fn mutate_tree(rng: &mut ChaCha8Rng, node: &mut Value, keys: &[String]) {
    // Walk down to a random node, more often stopping at leaves.
    if rng.random_bool(0.75) {
        match node {
            Value::Table(t) if !t.is_empty() => {
                let i = rng.random_range(0..t.len());
                if let Some((_, child)) = t.iter_mut().nth(i) {
                    return mutate_tree(rng, child, keys);
                }
            }
            Value::Array(a) if !a.is_empty() => {
                let i = rng.random_range(0..a.len());
                return mutate_tree(rng, &mut a[i], keys);
            }
            _ => {}
        }
    }
    match node {
        Value::Table(t) => match rng.random_range(0..4) {
            0 if !t.is_empty() => {
                let i = rng.random_range(0..t.len());
                let key = t.keys().nth(i).cloned().unwrap_or_default();
                t.remove(&key);
            }
            1 if !keys.is_empty() => {
                t.insert(keys[rng.random_range(0..keys.len())].clone(), random_value(rng, 1));
            }
            2 if !t.is_empty() && !keys.is_empty() => {
                // A key moved under another's name: right value, wrong place.
                let i = rng.random_range(0..t.len());
                let key = t.keys().nth(i).cloned().unwrap_or_default();
                if let Some(value) = t.remove(&key) {
                    t.insert(keys[rng.random_range(0..keys.len())].clone(), value);
                }
            }
            _ => {
                t.insert(random_string(rng), random_value(rng, 1));
            }
        },
        Value::Array(a) => match rng.random_range(0..4) {
            0 => a.clear(),
            1 if !a.is_empty() => {
                let i = rng.random_range(0..a.len());
                let copy = a[i].clone();
                let n = if rng.random_bool(0.2) { rng.random_range(10..200) } else { 1 };
                for _ in 0..n {
                    a.push(copy.clone());
                }
            }
            2 if !a.is_empty() => {
                a.remove(rng.random_range(0..a.len()));
            }
            _ => a.push(random_value(rng, 1)),
        },
        Value::Float(f) => {
            *f = match rng.random_range(0..4) {
                0 => *f * [-1.0, 0.0, 1e-9, 1e9, 1.0001, 0.5][rng.random_range(0..6)],
                1 => *f + [-1.0, 1.0, 1e-12][rng.random_range(0..3)],
                _ => interesting_f64(rng),
            };
            if rng.random_bool(0.1) {
                *node = random_value(rng, 1);
            }
        }
        Value::Integer(i) => {
            *i = match rng.random_range(0..4) {
                0 => i.wrapping_neg(),
                1 => i.wrapping_add([-1, 1, 1000][rng.random_range(0..3)]),
                2 => i.wrapping_mul(1000),
                _ => [0, -1, i64::MAX, i64::MIN, 1 << 32][rng.random_range(0..5)],
            };
            if rng.random_bool(0.1) {
                *node = random_value(rng, 1);
            }
        }
        other => *other = random_value(rng, 1),
    }
}

impl Target for FileTarget {
    fn generate(&mut self, rng: &mut ChaCha8Rng) -> Vec<u8> {
        let which = rng.random_range(0..self.seeds.len());
        let text = &self.seeds[which].1;
        let mut out = match (rng.random_bool(0.9), text.parse::<toml::Table>()) {
            (true, Ok(table)) => {
                let mut v = Value::Table(table);
                for _ in 0..rng.random_range(1..4) {
                    mutate_tree(rng, &mut v, &self.keys);
                }
                toml::to_string(&v).unwrap_or_else(|_| text.clone()).into_bytes()
            }
            _ => text.clone().into_bytes(),
        };
        if rng.random_bool(0.15) {
            let rounds = rng.random_range(1..4);
            mutate_bytes(rng, &mut out, rounds);
        }
        // The seed's index first: the case is written into its seed's folder.
        let mut input = vec![which as u8];
        input.extend_from_slice(&out);
        input
    }

    fn run(&mut self, input: &[u8]) {
        let Some((&which, bytes)) = input.split_first() else { return };
        let dir = &self.seeds[which as usize % self.seeds.len()].0;
        let path = dir.join(".fuzz-case.toml");
        std::fs::write(&path, bytes).expect("the scratch folder takes a file");
        let error = match self.kind {
            "scenario" => rig::scenario::Scenario::load(&path).err().map(|e| e.to_string()),
            "world" => rig::config::SimConfig::load(&path).err().map(|e| e.to_string()),
            "pad" => vision_contract::pad::PadLayout::load(&path).err().map(|e| e.to_string()),
            "camera" => vision_contract::camera::CameraModel::load(&path).err().map(|e| e.to_string()),
            _ => match rig::sweep::Sweep::load(&path) {
                Ok(sweep) => {
                    let _ = sweep.runs();
                    let _ = sweep.reference_column();
                    // A cell's files, for sweeps small enough to write (one case in
                    // eight, chosen by the input so that a case runs the same again).
                    let (cells, seeds) = (sweep.cells.len(), sweep.seeds.len());
                    if cells > 0 && seeds <= 8 && bytes.len() % 8 == 0 {
                        let out = self.scratch.path().join("sweep-out");
                        let cell = (which as usize) % cells;
                        let _ = sweep.cell_label(cell);
                        let _ = sweep.materialize(cell, &out);
                        let _ = std::fs::remove_dir_all(&out);
                    }
                    None
                }
                Err(e) => Some(e.to_string()),
            },
        };
        if let Some(message) = error {
            // The team's rule: an error names the file it is about.
            assert!(message.contains(".fuzz-case.toml") || message.contains(&*dir.to_string_lossy()) || message.contains("fixtures") || message.contains("rig-fuzz-"), "an error that names no file: {message}");
        }
    }
}
