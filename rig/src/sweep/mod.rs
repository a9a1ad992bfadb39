//! Sweeps (`rig sweep`): a base scenario, the settings to vary (any scenario setting,
//! or one inside the agent's configuration, the camera model or the pad layout, by its
//! path), the seeds of every cell; each cell's runs recorded to one MCAP each, and a
//! table of each metric's mean and spread over the seeds.
//!
//! A sweep is planned and checked whole before anything runs: every path against the
//! JSON Schema of the file it lives in, every cell's scenario parsed. Shards take every
//! Nth run, so their results merge into the table of the whole.

pub mod settings;
pub mod table;

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use serde_json::Value as Json;

use crate::error::{Error, Result};
use crate::run::ScenarioFile;
use crate::scenario::{Scenario, METRICS};
use settings::Step;

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SweepSpec {
    pub name: String,
    #[serde(default)]
    pub description: String,
    /// The base scenario, relative to the sweep file.
    pub base: PathBuf,
    /// Seeds of every cell: a count N (seeds 1 to N) or a list.
    pub seeds: Seeds,
    /// The metrics to tabulate, named as in scenario criteria.
    pub metrics: Vec<String>,
    /// The settings to vary; every combination of their values is a cell.
    #[serde(default)]
    pub vary: Vec<Parameter>,
    /// Settings changed the same way in every cell, by path (as in `vary`).
    #[serde(default)]
    pub set: std::collections::BTreeMap<String, Json>,
    /// Published figures to print beside the rig's (e.g. the paper's table).
    pub reference: Option<Reference>,
}

#[derive(Debug, Clone, PartialEq, Serialize, schemars::JsonSchema)]
#[serde(untagged)]
pub enum Seeds {
    Count(u64),
    List(Vec<u64>),
}

/// By hand rather than untagged: `seeds = -1` gets "expected a count of seeds or a list
/// of them", not serde's "data did not match any variant".
impl<'de> Deserialize<'de> for Seeds {
    fn deserialize<D: serde::Deserializer<'de>>(deserializer: D) -> Result<Self, D::Error> {
        struct SeedsVisitor;
        impl<'de> serde::de::Visitor<'de> for SeedsVisitor {
            type Value = Seeds;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("a count of seeds (1, 2, ...) or a list of seeds [1, 7, ...], each 0 or more")
            }
            fn visit_u64<E: serde::de::Error>(self, v: u64) -> Result<Seeds, E> {
                Ok(Seeds::Count(v))
            }
            fn visit_i64<E: serde::de::Error>(self, v: i64) -> Result<Seeds, E> {
                u64::try_from(v).map(Seeds::Count).map_err(|_| E::invalid_value(serde::de::Unexpected::Signed(v), &self))
            }
            fn visit_seq<A: serde::de::SeqAccess<'de>>(self, seq: A) -> Result<Seeds, A::Error> {
                Vec::<u64>::deserialize(serde::de::value::SeqAccessDeserializer::new(seq)).map(Seeds::List)
            }
        }
        deserializer.deserialize_any(SeedsVisitor)
    }
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Parameter {
    /// A scenario setting (`platform.path[0].speed_mps`), or one inside a file the
    /// scenario names: `agent.config.pid.kp`, `camera.model.fx`, `camera.pad.size_m`.
    pub path: String,
    /// The values, in order.
    #[serde(default)]
    pub values: Vec<Json>,
    /// Or a range of numbers, both ends included.
    pub range: Option<Range>,
    /// The column's name in the table (default: the path's last name).
    pub label: Option<String>,
    /// More settings that take the same value (e.g. `camera.model.fy` with `fx`).
    #[serde(default)]
    pub also: Vec<String>,
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Range {
    pub from: f64,
    pub to: f64,
    pub step: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Reference {
    /// The column's name, e.g. "paper".
    pub label: String,
    /// The metric the figures are of.
    pub metric: String,
    /// Where the figures come from.
    #[serde(default)]
    pub source: String,
    /// One row per cell: the varied values in `vary`'s order, then the figure, or
    /// "lost" where the source could not track at all.
    pub rows: Vec<Vec<Json>>,
}

pub fn schema() -> Json {
    serde_json::to_value(schemars::schema_for!(SweepSpec)).unwrap_or_default()
}

/// The files a scenario names, which a path may reach into.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Target {
    Scenario,
    Agent,
    Camera,
    Pad,
}

impl Target {
    /// The scenario setting that names the file, and the derived file's name.
    fn reference(self) -> Option<([&'static str; 2], &'static str)> {
        match self {
            Target::Scenario => None,
            Target::Agent => Some((["agent", "config"], "agent.toml")),
            Target::Camera => Some((["camera", "model"], "camera.toml")),
            Target::Pad => Some((["camera", "pad"], "pad.toml")),
        }
    }

    fn schema(self) -> Json {
        match self {
            Target::Scenario => crate::scenario::schema(),
            Target::Agent => serde_json::from_str(include_str!("../../../schemas/agent.schema.json")).unwrap_or_default(),
            Target::Camera => vision_contract::camera::schema(),
            Target::Pad => vision_contract::pad::schema(),
        }
    }
}

/// A varied setting, checked.
#[derive(Debug, Clone)]
pub struct Setting {
    pub path: String,
    pub label: String,
    /// Where the value goes: the file, and the path inside it (the path, then `also`).
    pub places: Vec<(Target, Vec<Step>)>,
    pub values: Vec<Json>,
}

/// A sweep file, read and checked; its grid of cells.
#[derive(Debug, Clone)]
pub struct Sweep {
    pub path: PathBuf,
    pub spec: SweepSpec,
    pub base: ScenarioFile,
    pub settings: Vec<Setting>,
    /// The `set` table: the same in every cell.
    pub fixed: Vec<Setting>,
    pub seeds: Vec<u64>,
    /// Every combination of the settings' values (the last setting varies fastest).
    pub cells: Vec<Vec<Json>>,
    /// Identifies the sweep across shards: a hash of the sweep file and the files it
    /// builds on.
    pub digest: String,
}

/// One run of a sweep: a cell and a seed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct RunId {
    pub cell: usize,
    pub seed: u64,
}

/// FNV-1a: stable across builds and machines (std's hasher is not promised to be).
pub(crate) fn fnv1a(parts: &[&[u8]]) -> String {
    let mut h: u64 = 0xcbf2_9ce4_8422_2325;
    for part in parts {
        for b in part.iter().chain(&[0xff]) {
            h ^= u64::from(*b);
            h = h.wrapping_mul(0x0000_0100_0000_01b3);
        }
    }
    format!("{h:016x}")
}

/// The line where a text first appears (for errors).
fn line_with(text: &str, needle: &str) -> Option<usize> {
    text.lines().position(|l| l.contains(needle)).map(|i| i + 1)
}

fn range_values(r: &Range) -> Option<Vec<Json>> {
    if !(r.from.is_finite() && r.to.is_finite() && r.step.is_finite() && r.step > 0.0 && r.to >= r.from) {
        return None;
    }
    let n = ((r.to - r.from) / r.step + 1e-9).floor() as usize;
    if n > 10_000 {
        return None;
    }
    // Rounded to 12 digits so that 0.1 steps print as 0.3, not 0.30000000000000004.
    Some((0..=n).map(|i| Json::from(((r.from + i as f64 * r.step) * 1e12).round() / 1e12)).collect())
}

/// A value as text for tables and names.
pub fn value_text(v: &Json) -> String {
    match v {
        Json::String(s) => s.clone(),
        other => other.to_string(),
    }
}

fn json_to_toml(v: &Json) -> Option<toml::Value> {
    toml::Value::try_from(v).ok()
}

impl Sweep {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::input(path, e))?;
        let spec: SweepSpec = toml::from_str(&text).map_err(|e| Error::Toml { file: path.to_path_buf(), message: e.to_string() })?;
        let at = |field: String, needle: &str| match line_with(&text, needle) {
            Some(line) => format!("{field} (line {line})"),
            None => field,
        };
        let bad = |field: String, needle: &str, expected: String| Error::invalid(path, at(field, needle), expected);
        if spec.name.trim().is_empty() {
            return Err(bad("name".into(), "name", "a name".into()));
        }
        let base_path = path.parent().unwrap_or(Path::new(".")).join(&spec.base);
        let base = ScenarioFile::load(&base_path).map_err(|e| match e {
            Error::Input { source, .. } => bad("base".into(), "base", format!("a scenario file ({}: {source})", base_path.display())),
            other => other,
        })?;
        let seeds: Vec<u64> = match &spec.seeds {
            // Checked before it is counted out: `seeds = 1e18` must not fill memory.
            Seeds::Count(n) if *n > 1000 => return Err(bad("seeds".into(), "seeds", "1 to 1000 seeds: a count or a list".into())),
            Seeds::Count(n) => (1..=*n).collect(),
            Seeds::List(list) => list.clone(),
        };
        if seeds.is_empty() || seeds.len() > 1000 {
            return Err(bad("seeds".into(), "seeds", "1 to 1000 seeds: a count or a list".into()));
        }
        let mut unique = seeds.clone();
        unique.sort_unstable();
        unique.dedup();
        if unique.len() != seeds.len() {
            return Err(bad("seeds".into(), "seeds", "seeds without repeats".into()));
        }
        if spec.metrics.is_empty() {
            return Err(bad("metrics".into(), "metrics", "at least one metric to tabulate".into()));
        }
        let known: Vec<&str> = METRICS.iter().map(|(m, _)| *m).collect();
        for m in &spec.metrics {
            if !known.contains(&m.as_str()) {
                return Err(bad("metrics".into(), m, format!("metrics named as in criteria: one of {}", known.join(", "))));
            }
        }
        let mut settings = Vec::new();
        for (i, p) in spec.vary.iter().enumerate() {
            let needle = format!("\"{}\"", p.path);
            let values = match (&p.range, p.values.is_empty()) {
                (Some(r), true) => range_values(r).ok_or_else(|| bad(format!("vary[{i}].range"), &needle, "from <= to and a step above 0, at most 10,000 values".into()))?,
                (None, false) => p.values.clone(),
                _ => return Err(bad(format!("vary[{i}]"), &needle, "either values = [...] or range = { from, to, step }".into())),
            };
            let mut places = Vec::new();
            let all = std::iter::once((format!("vary[{i}].path"), &p.path)).chain(p.also.iter().enumerate().map(|(j, a)| (format!("vary[{i}].also[{j}]"), a)));
            for (field, path_text) in all {
                places.push(Self::place(path, &text, &base, &field, path_text, &values)?);
            }
            let steps = settings::parse(&p.path).unwrap_or_default();
            let label = p.label.clone().unwrap_or_else(|| match steps.iter().rev().find_map(|s| if let Step::Key(k) = s { Some(k.clone()) } else { None }) {
                Some(k) => k,
                None => p.path.clone(),
            });
            settings.push(Setting { path: p.path.clone(), label, places, values });
        }
        let mut fixed = Vec::new();
        for (key, value) in &spec.set {
            let place = Self::place(path, &text, &base, &format!("set.\"{key}\""), key, std::slice::from_ref(value))?;
            fixed.push(Setting { path: key.clone(), label: key.clone(), places: vec![place], values: vec![value.clone()] });
        }
        // Counted before the grid is built: three ranges of 10,000 values would not fit.
        let cell_count = settings.iter().fold(1usize, |n, s| n.saturating_mul(s.values.len()));
        if cell_count.saturating_mul(seeds.len()) > 100_000 {
            return Err(bad("vary".into(), "vary", format!("at most 100,000 runs ({} cells x {} seeds)", cell_count, seeds.len())));
        }
        let mut cells: Vec<Vec<Json>> = vec![Vec::new()];
        for s in &settings {
            cells = cells.into_iter().flat_map(|c| s.values.iter().map(move |v| [c.clone(), vec![v.clone()]].concat())).collect();
        }
        if let Some(r) = &spec.reference {
            if !known.contains(&r.metric.as_str()) {
                return Err(bad("reference.metric".into(), &r.metric, format!("one of {}", known.join(", "))));
            }
            for (i, row) in r.rows.iter().enumerate() {
                let ok_figure = row.last().is_some_and(|v| v.is_number() || v.as_str() == Some("lost"));
                if row.len() != settings.len() + 1 || !ok_figure {
                    return Err(bad(format!("reference.rows[{i}]"), "rows", format!("{} values (one per varied setting) and a figure, a number or \"lost\"", settings.len())));
                }
            }
        }
        let mut parts: Vec<Vec<u8>> = vec![text.clone().into_bytes(), base.text.clone().into_bytes()];
        for target in [Target::Agent, Target::Camera, Target::Pad] {
            if let Some(p) = Self::referenced(&base.scenario, target) {
                parts.push(std::fs::read(&p).map_err(|e| Error::input(&p, e))?);
            }
        }
        let digest = fnv1a(&parts.iter().map(Vec::as_slice).collect::<Vec<_>>());
        Ok(Self { path: path.to_path_buf(), spec, base, settings, fixed, seeds, cells, digest })
    }

    /// Checks one setting's path against its file's schema and the base's lists, for
    /// every value it will take; returns the file and the path inside it.
    fn place(file: &Path, text: &str, base: &ScenarioFile, field: &str, path_text: &str, values: &[Json]) -> Result<(Target, Vec<Step>)> {
        let needle = format!("\"{path_text}\"");
        let bad = |expected: String| {
            let field = match line_with(text, &needle) {
                Some(line) => format!("{field} (line {line})"),
                None => field.to_string(),
            };
            Error::invalid(file, field, expected)
        };
        let steps = settings::parse(path_text).map_err(|e| bad(format!("a setting's path: {e}")))?;
        if steps == [Step::Key("seed".into())] {
            return Err(bad("a setting other than `seed` (seeds are the sweep's `seeds`)".into()));
        }
        let (target, inner) = Self::target(&steps);
        let schema = target.schema();
        for v in values {
            if json_to_toml(v).is_none() {
                return Err(bad(format!("values TOML can hold, not {v}")));
            }
            settings::check(&schema, &inner, v).map_err(|e| {
                let file = match target.reference() {
                    Some((key, _)) => format!("the file `{}` names", key.join(".")),
                    None => "the scenario".into(),
                };
                bad(format!("a setting of {file}: {e}"))
            })?;
        }
        // The path must fit the base's own lists too (how many segments a path has).
        let mut doc = Self::base_document(base, target)?;
        if let Some(v) = values.first().and_then(json_to_toml) {
            settings::set(&mut doc, &inner, v).map_err(|e| bad(format!("a setting the base can take: {e}")))?;
        }
        Ok((target, inner))
    }

    /// Which file a path reaches into, and the path inside it.
    fn target(steps: &[Step]) -> (Target, Vec<Step>) {
        for target in [Target::Agent, Target::Camera, Target::Pad] {
            if let Some(([a, b], _)) = target.reference() {
                if steps.len() > 2 && steps[0] == Step::Key(a.into()) && steps[1] == Step::Key(b.into()) {
                    return (target, steps[2..].to_vec());
                }
            }
        }
        (Target::Scenario, steps.to_vec())
    }

    /// The document a target's settings go into: the base scenario's text, or the
    /// file it names (an empty one where it names no agent configuration).
    fn base_document(base: &ScenarioFile, target: Target) -> Result<toml::Table> {
        let (text, file) = match Self::referenced(&base.scenario, target) {
            Some(p) => (std::fs::read_to_string(&p).map_err(|e| Error::input(&p, e))?, p),
            None if target == Target::Scenario => (base.text.clone(), base.path.clone()),
            None => (String::new(), base.path.clone()),
        };
        toml::from_str(&text).map_err(|e| Error::Toml { file, message: e.to_string() })
    }

    fn referenced(s: &Scenario, target: Target) -> Option<PathBuf> {
        match target {
            Target::Scenario => None,
            Target::Agent => s.agent.config.clone(),
            Target::Camera => Some(s.camera.model.clone()),
            Target::Pad => Some(s.camera.pad.clone()),
        }
    }

    /// Every run in order: cell by cell, seed by seed.
    pub fn runs(&self) -> Vec<RunId> {
        (0..self.cells.len()).flat_map(|cell| self.seeds.iter().map(move |&seed| RunId { cell, seed })).collect()
    }

    /// The runs of shard `k` of `n` (1-based): every nth run, so shards are even.
    pub fn shard(&self, k: usize, n: usize) -> Vec<RunId> {
        self.runs().into_iter().enumerate().filter(|(i, _)| i % n == k - 1).map(|(_, r)| r).collect()
    }

    pub fn cell_name(&self, cell: usize) -> String {
        format!("c{cell:02}")
    }

    /// "kp=0.5 kd=0.05"
    pub fn cell_label(&self, cell: usize) -> String {
        self.settings.iter().zip(&self.cells[cell]).map(|(s, v)| format!("{}={}", s.label, value_text(v))).collect::<Vec<_>>().join(" ")
    }

    /// Writes a cell's files (its scenario for every seed, and the agent, camera or pad
    /// files it changes) under `dir/cells/cNN/` and returns the checked scenarios.
    pub fn materialize(&self, cell: usize, dir: &Path) -> Result<Vec<ScenarioFile>> {
        let cell_dir = dir.join("cells").join(self.cell_name(cell));
        std::fs::create_dir_all(&cell_dir).map_err(|e| Error::io(&cell_dir, e))?;
        let bad = |message: String| Error::invalid(&self.path, format!("vary (cell {}: {})", self.cell_name(cell), self.cell_label(cell)), message);
        let mut doc = Self::base_document(&self.base, Target::Scenario)?;
        let s = &self.base.scenario;
        // The cell's files live elsewhere: every path the base names becomes absolute.
        let absolute = |p: &Path| toml::Value::String(std::path::absolute(p).unwrap_or_else(|_| p.to_path_buf()).display().to_string());
        let mut fixed: Vec<(Vec<Step>, toml::Value)> = vec![
            (settings::parse("camera.model").unwrap_or_default(), absolute(&s.camera.model)),
            (settings::parse("camera.pad").unwrap_or_default(), absolute(&s.camera.pad)),
        ];
        if let Some(c) = &s.agent.config {
            fixed.push((settings::parse("agent.config").unwrap_or_default(), absolute(c)));
        }
        if let Some(c) = &s.wind.csv {
            fixed.push((settings::parse("wind.csv").unwrap_or_default(), absolute(c)));
        }
        for (steps, v) in fixed {
            settings::set(&mut doc, &steps, v).map_err(bad)?;
        }
        for target in [Target::Scenario, Target::Agent, Target::Camera, Target::Pad] {
            let fixed = self.fixed.iter().map(|st| (st, &st.values[0]));
            let mine: Vec<(&Vec<Step>, &Json)> = fixed
                .chain(self.settings.iter().zip(&self.cells[cell]))
                .flat_map(|(st, v)| st.places.iter().filter(|(t, _)| *t == target).map(move |(_, steps)| (steps, v)))
                .collect();
            if mine.is_empty() {
                continue;
            }
            let Some((key, file_name)) = target.reference() else {
                for (steps, v) in mine {
                    settings::set(&mut doc, steps, json_to_toml(v).unwrap_or(toml::Value::Boolean(false))).map_err(bad)?;
                }
                continue;
            };
            let mut file_doc = Self::base_document(&self.base, target)?;
            for (steps, v) in mine {
                settings::set(&mut file_doc, steps, json_to_toml(v).unwrap_or(toml::Value::Boolean(false))).map_err(bad)?;
            }
            let derived = cell_dir.join(file_name);
            let text = format!("# Made by rig sweep ({}, cell {}: {}).\n{}", self.spec.name, self.cell_name(cell), self.cell_label(cell), toml::to_string(&file_doc).unwrap_or_default());
            std::fs::write(&derived, text).map_err(|e| Error::io(&derived, e))?;
            settings::set(&mut doc, &[Step::Key(key[0].into()), Step::Key(key[1].into())], absolute(&derived)).map_err(bad)?;
        }
        doc.insert("name".into(), toml::Value::String(format!("{}-{}", self.spec.name, self.cell_name(cell))));
        doc.insert("description".into(), toml::Value::String(format!("{} cell {}: {}", self.spec.name, self.cell_name(cell), self.cell_label(cell))));
        let mut tags: Vec<toml::Value> = s.tags.iter().map(|t| toml::Value::String(t.clone())).collect();
        tags.push(toml::Value::String("sweep".into()));
        doc.insert("tags".into(), toml::Value::Array(tags));
        let mut files = Vec::new();
        for &seed in &self.seeds {
            doc.insert("seed".into(), toml::Value::Integer(seed as i64));
            let path = cell_dir.join(format!("seed-{seed}.toml"));
            let text = format!("# Made by rig sweep from {} ({}, cell {}: {}).\n{}", self.base.path.display(), self.spec.name, self.cell_name(cell), self.cell_label(cell), toml::to_string(&doc).unwrap_or_default());
            std::fs::write(&path, &text).map_err(|e| Error::io(&path, e))?;
            let scenario = Scenario::parse(&text, &path).map_err(|e| bad(format!("a valid scenario, but: {e}")))?;
            vision_contract::camera::CameraModel::load(&scenario.camera.model).map_err(|e| bad(format!("a valid camera model, but: {e}")))?;
            vision_contract::pad::PadLayout::load(&scenario.camera.pad).map_err(|e| bad(format!("a valid pad layout, but: {e}")))?;
            files.push(ScenarioFile { path, text, scenario });
        }
        Ok(files)
    }

    /// The reference figure of every cell, matched by the varied values.
    pub fn reference_column(&self) -> Option<table::ReferenceColumn> {
        let r = self.spec.reference.as_ref()?;
        let same = |a: &Json, b: &Json| match (a.as_f64(), b.as_f64()) {
            (Some(x), Some(y)) => (x - y).abs() < 1e-9,
            _ => a == b,
        };
        let values = self
            .cells
            .iter()
            .map(|cell| {
                r.rows.iter().find(|row| row.len() == cell.len() + 1 && row.iter().zip(cell).all(|(a, b)| same(a, b))).and_then(|row| row.last()).map(|v| match v.as_f64() {
                    Some(x) => table::Figure::Value(x),
                    None => table::Figure::Lost,
                })
            })
            .collect();
        Some(table::ReferenceColumn { label: r.label.clone(), metric: r.metric.clone(), source: r.source.clone(), values })
    }
}

/// Parses `K/N` (1 <= K <= N).
pub fn parse_shard(text: &str) -> Option<(usize, usize)> {
    let (k, n) = text.split_once('/')?;
    let (k, n): (usize, usize) = (k.trim().parse().ok()?, n.trim().parse().ok()?);
    (k >= 1 && k <= n).then_some((k, n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ranges_include_both_ends_and_print_clean() {
        let v = range_values(&Range { from: 0.5, to: 1.0, step: 0.25 }).unwrap();
        assert_eq!(v, vec![Json::from(0.5), Json::from(0.75), Json::from(1.0)]);
        let v = range_values(&Range { from: 0.1, to: 0.3, step: 0.1 }).unwrap();
        assert_eq!(v.len(), 3);
        assert_eq!(value_text(&v[2]), "0.3");
        assert!(range_values(&Range { from: 1.0, to: 0.0, step: 0.1 }).is_none());
    }

    #[test]
    fn shards_split_every_nth_run() {
        assert_eq!(parse_shard("2/3"), Some((2, 3)));
        assert_eq!(parse_shard("0/3"), None);
        assert_eq!(parse_shard("4/3"), None);
        assert_eq!(fnv1a(&[b"a"]), fnv1a(&[b"a"]));
        assert_ne!(fnv1a(&[b"a", b"b"]), fnv1a(&[b"ab"]));
    }
}
