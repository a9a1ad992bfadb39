//! The index of the runs under a logs folder: one entry per MCAP file (scenario,
//! verdict, date, key metrics), evaluated once and kept by size and modification
//! time (in memory and in `LOGS/.rig-index.json`), so a listing only walks the folder.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};
use std::time::UNIX_EPOCH;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};

pub const INDEX_FILE: &str = ".rig-index.json";

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    /// Relative to the logs folder, with `/` between folders.
    pub path: String,
    pub size: u64,
    pub modified_ns: u64,
    pub scenario: String,
    /// pass, fail, cut_short, running, damaged (the reason in `failures`) or
    /// unreadable (no scenario to judge it by, or the file cannot be read).
    pub verdict: String,
    pub cause: Option<String>,
    pub started_utc: Option<String>,
    pub seed: Option<u64>,
    pub backend: Option<String>,
    pub landed_on_pad: bool,
    pub touchdown_error_m: Option<f64>,
    pub tracking_efficiency: Option<f64>,
    pub time_to_land_s: Option<f64>,
    pub duration_s: f64,
    pub failures: Vec<String>,
    /// The faults the run had, as `kind on target` (from its `/faults`).
    #[serde(default)]
    pub faults: Vec<String>,
}

#[derive(Debug, Default)]
pub struct RunIndex {
    root: PathBuf,
    entries: BTreeMap<String, Entry>,
    dirty: bool,
}

fn stat(path: &Path) -> Option<(u64, u64)> {
    let m = std::fs::metadata(path).ok()?;
    let modified = m.modified().ok()?.duration_since(UNIX_EPOCH).ok()?.as_nanos() as u64;
    Some((m.len(), modified))
}

/// Every `.mcap` under `dir`, relative, skipping hidden folders (the reviews' cache).
fn walk(root: &Path, dir: &Path, out: &mut Vec<String>) {
    let Ok(read) = std::fs::read_dir(dir) else { return };
    for entry in read.flatten() {
        let name = entry.file_name();
        let name = name.to_string_lossy();
        if name.starts_with('.') {
            continue;
        }
        let Ok(kind) = entry.file_type() else { continue };
        let path = entry.path();
        if kind.is_dir() {
            walk(root, &path, out);
        } else if kind.is_file() && name.ends_with(".mcap") {
            if let Ok(rel) = path.strip_prefix(root) {
                out.push(rel.components().map(|c| c.as_os_str().to_string_lossy()).collect::<Vec<_>>().join("/"));
            }
        }
    }
}

/// Evaluates one record into an entry.
impl Entry {
    /// A file known by name, size and time only.
    fn bare(path: &str, size: u64, modified_ns: u64, verdict: &str) -> Self {
        Self {
            path: path.to_string(),
            size,
            modified_ns,
            scenario: String::new(),
            verdict: verdict.into(),
            cause: None,
            started_utc: None,
            seed: None,
            backend: None,
            landed_on_pad: false,
            touchdown_error_m: None,
            tracking_efficiency: None,
            time_to_land_s: None,
            duration_s: 0.0,
            failures: Vec::new(),
            faults: Vec::new(),
        }
    }
}

pub fn entry_of(root: &Path, rel: &str, size: u64, modified_ns: u64) -> Entry {
    let path = root.join(rel);
    // What the record says of itself (the metadata comes first, so a damaged record
    // still names its run), and whether it is damaged.
    let contents = crate::record::read::read_file_where(&path, |topic| topic == crate::record::Topic::Faults.name());
    let metadata = contents.as_ref().ok().and_then(|c| c.metadata("run").cloned()).unwrap_or_default();
    let mut entry = Entry {
        scenario: metadata.get("scenario").cloned().unwrap_or_default(),
        started_utc: metadata.get("start_time_utc").cloned(),
        seed: metadata.get("seed").and_then(|s| s.parse().ok()),
        backend: metadata.get("backend").cloned(),
        ..Entry::bare(rel, size, modified_ns, "unreadable")
    };
    match &contents {
        Ok(c) if matches!(c.status, crate::record::read::Status::Damaged { .. }) => {
            entry.verdict = "damaged".into();
            entry.failures = vec![format!("the record is {}", c.status)];
            return entry;
        }
        Ok(c) => {
            for m in &c.messages {
                if let Ok(e) = crate::record::topics::decode::<crate::record::topics::FaultEvent>(&m.topic, &m.data) {
                    let what = format!("{} on {}", e.kind, e.target);
                    if e.event == crate::record::topics::FaultPhase::Start && !entry.faults.contains(&what) {
                        entry.faults.push(what);
                    }
                }
            }
        }
        Err(e) => {
            entry.failures = vec![e.to_string()];
            return entry;
        }
    }
    match crate::eval::evaluate(&path, None) {
        Ok(e) => {
            let m = &e.metrics;
            entry.scenario = e.scenario.clone();
            entry.verdict = if !m.completed { "cut_short" } else if e.verdict.passed { "pass" } else { "fail" }.into();
            entry.cause = m.cause.clone();
            entry.landed_on_pad = m.landed_on_pad;
            entry.touchdown_error_m = m.touchdown_error_m;
            entry.tracking_efficiency = m.tracking_efficiency;
            entry.time_to_land_s = m.time_to_land_s;
            entry.duration_s = m.duration_s;
            entry.failures = e.verdict.failures.clone();
        }
        Err(e) => entry.failures = vec![e.to_string()],
    }
    entry
}

impl RunIndex {
    /// The index of `root`, with what `.rig-index.json` remembers.
    pub fn open(root: &Path) -> Self {
        let entries = std::fs::read(root.join(INDEX_FILE)).ok().and_then(|b| serde_json::from_slice::<Vec<Entry>>(&b).ok()).unwrap_or_default();
        Self { root: root.to_path_buf(), entries: entries.into_iter().map(|e| (e.path.clone(), e)).collect(), dirty: false }
    }

    /// Brings the index up to date with the folder: new and changed files are
    /// evaluated, gone ones dropped; files in `running` are listed as running.
    pub fn refresh(&mut self, running: &HashSet<String>) -> Vec<Entry> {
        let mut found = Vec::new();
        walk(&self.root, &self.root, &mut found);
        let present: HashSet<&String> = found.iter().collect();
        let before = self.entries.len();
        self.entries.retain(|k, _| present.contains(k));
        self.dirty |= self.entries.len() != before;
        let mut out = Vec::with_capacity(found.len());
        for rel in &found {
            let Some((size, modified)) = stat(&self.root.join(rel)) else { continue };
            if running.contains(rel) {
                let mut e = self.entries.get(rel).cloned().unwrap_or_else(|| Entry::bare(rel, size, modified, "running"));
                e.verdict = "running".into();
                out.push(e);
                continue;
            }
            let current = self.entries.get(rel).is_some_and(|e| e.size == size && e.modified_ns == modified);
            if !current {
                self.entries.insert(rel.clone(), entry_of(&self.root, rel, size, modified));
                self.dirty = true;
            }
            if let Some(e) = self.entries.get(rel) {
                out.push(e.clone());
            }
        }
        out
    }

    /// Writes `.rig-index.json` when something changed.
    pub fn save(&mut self) -> Result<()> {
        if !self.dirty {
            return Ok(());
        }
        let path = self.root.join(INDEX_FILE);
        let list: Vec<&Entry> = self.entries.values().collect();
        let tmp = path.with_extension("json.tmp");
        std::fs::write(&tmp, serde_json::to_vec(&list).unwrap_or_default()).map_err(|e| Error::io(&tmp, e))?;
        std::fs::rename(&tmp, &path).map_err(|e| Error::io(&path, e))?;
        self.dirty = false;
        Ok(())
    }
}
