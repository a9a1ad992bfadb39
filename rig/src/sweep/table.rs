//! A sweep's results (`sweep.json`), the merge of shards, and the table of every
//! cell's metrics over seeds: Markdown, CSV and JSON. No I/O beyond the caller's.

use serde::{Deserialize, Serialize};
use serde_json::Value as Json;

use crate::eval::Metrics;

/// A published figure: a value, or "could not track" (the paper's "-").
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Figure {
    Value(f64),
    Lost,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ReferenceColumn {
    pub label: String,
    pub metric: String,
    pub source: String,
    /// One per cell; none where the source has no figure.
    pub values: Vec<Option<Figure>>,
}

/// One run's outcome, as the table needs it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RunResult {
    pub cell: usize,
    pub seed: u64,
    /// The run's MCAP, relative to the results' folder.
    pub file: String,
    pub passed: bool,
    pub failures: Vec<String>,
    /// Every metric by name (flags as 0 or 1; absent where not measured).
    pub metrics: std::collections::BTreeMap<String, f64>,
    pub lost_for_good: bool,
    /// The run ended as meant and its record is whole (no rig error, no interruption).
    pub complete: bool,
    pub cause: Option<String>,
}

impl RunResult {
    pub fn new(cell: usize, seed: u64, file: String, m: &Metrics, passed: bool, failures: Vec<String>) -> Self {
        let metrics = crate::scenario::METRICS.iter().filter_map(|(name, _)| m.value(name).map(|v| (name.to_string(), v))).collect();
        let complete = m.completed && !matches!(m.cause.as_deref(), Some("interrupted" | "rig_error") | None);
        Self { cell, seed, file, passed, failures, metrics, lost_for_good: m.lost_for_good, complete, cause: m.cause.clone() }
    }
}

/// What `rig sweep` writes to `sweep.json`: the grid, and the runs of this shard.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Results {
    pub sweep: String,
    pub digest: String,
    /// This part's shard (k, n); none for a whole sweep or a merge.
    pub shard: Option<(usize, usize)>,
    pub labels: Vec<String>,
    pub paths: Vec<String>,
    pub cells: Vec<Vec<Json>>,
    pub seeds: Vec<u64>,
    pub metrics: Vec<String>,
    pub reference: Option<ReferenceColumn>,
    pub runs: Vec<RunResult>,
}

impl Results {
    /// The runs the grid has and these results lack.
    pub fn missing(&self) -> usize {
        self.cells.len() * self.seeds.len() - self.runs.len()
    }
}

/// Joins shards of one sweep, each with the folder its MCAP paths are relative to;
/// the merged paths are that folder joined to the part's own.
pub fn merge(parts: Vec<(std::path::PathBuf, Results)>) -> Result<Results, String> {
    let Some((_, first)) = parts.first() else { return Err("no results to merge".into()) };
    let mut merged = Results { shard: None, runs: Vec::new(), ..first.clone() };
    for (dir, part) in &parts {
        if part.digest != first.digest || part.cells != first.cells || part.seeds != first.seeds {
            return Err(format!("{}: results of another sweep (or of the same sweep file changed) than {}", dir.display(), parts[0].0.display()));
        }
        for r in &part.runs {
            if merged.runs.iter().any(|m| m.cell == r.cell && m.seed == r.seed) {
                return Err(format!("{}: cell {} seed {} is in two of the parts given", dir.display(), r.cell, r.seed));
            }
            merged.runs.push(RunResult { file: dir.join(&r.file).display().to_string(), ..r.clone() });
        }
    }
    merged.runs.sort_by_key(|r| (r.cell, merged.seeds.iter().position(|s| *s == r.seed)));
    Ok(merged)
}

/// A metric over a cell's seeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Summary {
    pub mean: f64,
    /// Sample standard deviation (0 for one run).
    pub sd: f64,
    pub min: f64,
    pub max: f64,
    /// Runs that measured it.
    pub n: usize,
}

impl Summary {
    fn of(values: &[f64]) -> Option<Self> {
        let n = values.len();
        if n == 0 {
            return None;
        }
        let mean = values.iter().sum::<f64>() / n as f64;
        let sd = if n > 1 { (values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / (n - 1) as f64).sqrt() } else { 0.0 };
        let min = values.iter().copied().fold(f64::INFINITY, f64::min);
        let max = values.iter().copied().fold(f64::NEG_INFINITY, f64::max);
        Some(Self { mean, sd, min, max, n })
    }
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Row {
    pub cell: usize,
    pub values: Vec<Json>,
    pub runs: usize,
    pub passed: usize,
    pub lost_for_good: usize,
    pub metrics: Vec<Option<Summary>>,
    pub reference: Option<Figure>,
    pub files: Vec<String>,
}

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Table {
    pub sweep: String,
    pub labels: Vec<String>,
    pub metrics: Vec<String>,
    pub reference: Option<(String, String, String)>,
    pub rows: Vec<Row>,
    pub missing_runs: usize,
}

pub fn table(results: &Results) -> Table {
    let rows = results
        .cells
        .iter()
        .enumerate()
        .map(|(cell, values)| {
            let runs: Vec<&RunResult> = results.runs.iter().filter(|r| r.cell == cell).collect();
            let metrics = results
                .metrics
                .iter()
                .map(|m| Summary::of(&runs.iter().filter_map(|r| r.metrics.get(m).copied()).collect::<Vec<_>>()))
                .collect();
            Row {
                cell,
                values: values.clone(),
                runs: runs.len(),
                passed: runs.iter().filter(|r| r.passed).count(),
                lost_for_good: runs.iter().filter(|r| r.lost_for_good).count(),
                metrics,
                reference: results.reference.as_ref().and_then(|r| r.values.get(cell).copied().flatten()),
                files: runs.iter().map(|r| r.file.clone()).collect(),
            }
        })
        .collect();
    Table {
        sweep: results.sweep.clone(),
        labels: results.labels.clone(),
        metrics: results.metrics.clone(),
        reference: results.reference.as_ref().map(|r| (r.label.clone(), r.metric.clone(), r.source.clone())),
        rows,
        missing_runs: results.missing(),
    }
}

fn figure_text(f: Option<Figure>) -> String {
    match f {
        Some(Figure::Value(v)) => format!("{v:.3}"),
        Some(Figure::Lost) => "lost".into(),
        None => String::new(),
    }
}

impl Table {
    pub fn markdown(&self) -> String {
        let mut head: Vec<String> = self.labels.clone();
        head.extend(self.metrics.iter().cloned());
        if let Some((label, metric, _)) = &self.reference {
            head.push(format!("{label}: {metric}"));
        }
        head.extend(["lost for good".into(), "passed".into()]);
        let mut out = format!("| {} |\n|{}|\n", head.join(" | "), head.iter().map(|_| "---").collect::<Vec<_>>().join("|"));
        for r in &self.rows {
            let mut cols: Vec<String> = r.values.iter().map(super::value_text).collect();
            for s in &r.metrics {
                cols.push(match s {
                    Some(s) if s.n == r.runs => format!("{:.3} ± {:.3}", s.mean, s.sd),
                    Some(s) => format!("{:.3} ± {:.3} (n={})", s.mean, s.sd, s.n),
                    None => "-".into(),
                });
            }
            if self.reference.is_some() {
                cols.push(figure_text(r.reference));
            }
            let lost = if r.lost_for_good > 0 { format!("**{}/{}**", r.lost_for_good, r.runs) } else { format!("0/{}", r.runs) };
            cols.extend([lost, format!("{}/{}", r.passed, r.runs)]);
            out += &format!("| {} |\n", cols.join(" | "));
        }
        if let Some((label, _, source)) = &self.reference {
            if !source.is_empty() {
                out += &format!("\n{label}: {source}\n");
            }
        }
        if self.missing_runs > 0 {
            out += &format!("\n{} runs of the grid are not in these results (other shards?)\n", self.missing_runs);
        }
        out
    }

    pub fn csv(&self) -> String {
        let mut head: Vec<String> = self.labels.clone();
        for m in &self.metrics {
            head.extend([format!("{m}_mean"), format!("{m}_sd"), format!("{m}_min"), format!("{m}_max"), format!("{m}_n")]);
        }
        if let Some((label, metric, _)) = &self.reference {
            head.push(format!("{label}_{metric}"));
        }
        head.extend(["lost_for_good".into(), "passed".into(), "runs".into()]);
        let quote = |s: String| if s.contains([',', '"', '\n']) { format!("\"{}\"", s.replace('"', "\"\"")) } else { s };
        let mut out = head.into_iter().map(quote).collect::<Vec<_>>().join(",") + "\n";
        for r in &self.rows {
            let mut cols: Vec<String> = r.values.iter().map(super::value_text).collect();
            for s in &r.metrics {
                match s {
                    Some(s) => cols.extend([s.mean, s.sd, s.min, s.max].map(|v| format!("{v:.6}")).into_iter().chain([s.n.to_string()])),
                    None => cols.extend(["", "", "", "", "0"].map(String::from)),
                }
            }
            if self.reference.is_some() {
                cols.push(figure_text(r.reference));
            }
            cols.extend([r.lost_for_good.to_string(), r.passed.to_string(), r.runs.to_string()]);
            out += &(cols.into_iter().map(quote).collect::<Vec<_>>().join(",") + "\n");
        }
        out
    }

    pub fn json(&self) -> String {
        serde_json::to_string_pretty(self).unwrap_or_default()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn run(cell: usize, seed: u64, eff: f64, lost: bool) -> RunResult {
        RunResult {
            cell,
            seed,
            file: format!("runs/c{cell:02}-seed{seed}.mcap"),
            passed: !lost,
            failures: vec![],
            metrics: [("tracking_efficiency".to_string(), eff)].into_iter().collect(),
            lost_for_good: lost,
            complete: true,
            cause: Some("platform_stopped".into()),
        }
    }

    fn results(runs: Vec<RunResult>, shard: Option<(usize, usize)>) -> Results {
        Results {
            sweep: "t".into(),
            digest: "d".into(),
            shard,
            labels: vec!["kp".into()],
            paths: vec!["agent.config.pid.kp".into()],
            cells: vec![vec![Json::from(0.5)], vec![Json::from(0.65)]],
            seeds: vec![1, 2],
            metrics: vec!["tracking_efficiency".into()],
            reference: Some(ReferenceColumn { label: "paper".into(), metric: "tracking_efficiency".into(), source: "".into(), values: vec![Some(Figure::Value(0.9)), Some(Figure::Lost)] }),
            runs,
        }
    }

    #[test]
    fn summarises_over_seeds_and_marks_losses() {
        let t = table(&results(vec![run(0, 1, 0.8, false), run(0, 2, 0.6, false), run(1, 1, 0.2, true), run(1, 2, 0.4, false)], None));
        let s = t.rows[0].metrics[0].unwrap();
        assert!((s.mean - 0.7).abs() < 1e-12 && (s.sd - 0.1414213562).abs() < 1e-9, "{s:?}");
        assert_eq!(t.rows[1].lost_for_good, 1);
        let md = t.markdown();
        assert!(md.contains("| 0.5 | 0.700 ± 0.141 | 0.900 | 0/2 | 2/2 |"), "{md}");
        assert!(md.contains("| 0.65 | 0.300 ± 0.141 | lost | **1/2** | 1/2 |"), "{md}");
        assert!(t.csv().starts_with("kp,tracking_efficiency_mean,"));
    }

    #[test]
    fn merged_shards_give_the_whole() {
        let all = vec![run(0, 1, 0.8, false), run(0, 2, 0.6, false), run(1, 1, 0.2, true), run(1, 2, 0.4, false)];
        let whole = table(&results(all.clone(), None));
        let a = results(all.iter().step_by(2).cloned().collect(), Some((1, 2)));
        let b = results(all.iter().skip(1).step_by(2).cloned().collect(), Some((2, 2)));
        assert_eq!(table(&a).missing_runs, 2);
        let merged = merge(vec![("".into(), b), ("".into(), a.clone())]).unwrap();
        assert_eq!(table(&merged).markdown(), whole.markdown());
        assert!(merge(vec![("x".into(), a.clone()), ("y".into(), a)]).unwrap_err().contains("in two of the parts"));
    }
}
