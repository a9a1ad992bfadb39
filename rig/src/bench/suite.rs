//! `rig bench` as a suite: the figures in groups measured together, a filter by name,
//! the figures saved as JSON, and each compared with a saved earlier result.

use std::path::{Path, PathBuf};
use std::time::Instant;

use serde::{Deserialize, Serialize};
use tokio_util::sync::CancellationToken;

use super::Figure;
use crate::{Error, Result};

/// What `rig bench` needs from outside: where the fixtures and the programs are.
pub struct BenchContext {
    pub fixtures: PathBuf,
    pub agent: PathBuf,
    /// This `rig` (the px4-sitl stand-in and the sweep run it as a child).
    pub rig: PathBuf,
    /// Scratch space, removed at the end.
    pub logs: PathBuf,
    /// Simulated seconds of flight for the figures that fly a fixed time.
    pub seconds: f64,
}

/// One printed line: a figure, or one that could not be taken here and why.
#[derive(Debug, Clone)]
pub enum Line {
    Figure(Figure),
    Skipped { name: &'static str, why: String },
}

impl Line {
    pub fn name(&self) -> &str {
        match self {
            Line::Figure(f) => f.name,
            Line::Skipped { name, .. } => name,
        }
    }
}

impl std::fmt::Display for Line {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Line::Figure(figure) => write!(f, "{figure}"),
            Line::Skipped { name, why } => write!(f, "{name}: skipped ({why})"),
        }
    }
}

type Measure = fn(&BenchContext, &tokio::runtime::Runtime) -> Result<Vec<Line>>;

/// Figures measured together (one flight gives several), by the names they print.
struct Group {
    names: &'static [&'static str],
    /// Takes minutes: runs only when `--only` names it.
    slow: bool,
    measure: Measure,
}

const GROUPS: &[Group] = &[
    Group { names: &["builtin_vehicle_realtime_factor"], slow: false, measure: builtin },
    Group { names: &["render_640x480_mono8_ms"], slow: false, measure: render },
    Group { names: &["frame_stream_640x480_mono8_fps"], slow: false, measure: stream },
    Group { names: &["hil_loop_250hz_realtime_factor"], slow: false, measure: hil },
    Group { names: &["px4_sitl_standin_flight_realtime_factor"], slow: false, measure: px4_standin },
    Group { names: &["px4_sitl_real_flight_realtime_factor"], slow: false, measure: px4_real },
    Group { names: &["review_60s_run_s", "dashboard_list_1000_runs_ms", "dashboard_index_one_60s_run_s"], slow: false, measure: review_and_dashboard },
    Group {
        names: &["default_scenario_flight_realtime_factor", "default_scenario_run_realtime_factor", "default_scenario_flight_realtime_factor_unrecorded", "recording_cost"],
        slow: false,
        measure: default_scenario,
    },
    Group { names: &AGENT_FIGURES, slow: false, measure: agent },
    Group { names: &["paper_table_1_jobs2_s"], slow: true, measure: paper_table_1 },
];

/// Every figure name a group prints first (the ones `--only` can name).
pub fn figure_names() -> impl Iterator<Item = &'static str> {
    GROUPS.iter().flat_map(|g| g.names.iter().copied())
}

/// Measures the groups `only` selects (a group is selected when one of its names
/// contains one of the patterns; none: every group but the slow ones), handing each
/// line to `out` as soon as it is measured.
pub fn run(context: &BenchContext, only: &[String], mut out: impl FnMut(&Line)) -> Result<Vec<Line>> {
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| Error::io(&context.logs, e))?;
    let selected = |g: &Group| {
        if only.is_empty() {
            !g.slow
        } else {
            g.names.iter().any(|name| only.iter().any(|p| name.contains(p.as_str())))
        }
    };
    let mut lines = Vec::new();
    for group in GROUPS.iter().filter(|g| selected(g)) {
        for line in (group.measure)(context, &runtime)? {
            out(&line);
            lines.push(line);
        }
    }
    let _ = std::fs::remove_dir_all(&context.logs);
    Ok(lines)
}

/// A saved result (`--save`), read back by `--against`.
#[derive(Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Saved {
    /// When it was measured (RFC 3339) and on which machine, for the reader.
    pub measured_at: String,
    pub host: String,
    pub figures: Vec<SavedFigure>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SavedFigure {
    pub name: String,
    pub value: f64,
    pub unit: String,
}

impl Saved {
    pub fn of(lines: &[Line]) -> Self {
        let figures = lines
            .iter()
            .filter_map(|l| match l {
                Line::Figure(f) => Some(SavedFigure { name: f.name.into(), value: f.value, unit: f.unit.into() }),
                Line::Skipped { .. } => None,
            })
            .collect();
        let host = std::fs::read_to_string("/etc/hostname").map(|h| h.trim().to_string()).unwrap_or_default();
        Saved { measured_at: humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string(), host, figures }
    }

    /// Reads a saved result; a file that is not one is bad input naming the file.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::input(path, e))?;
        serde_json::from_str(&text).map_err(|e| Error::invalid(path, "(the file)", format!("a result `rig bench --save` wrote: {e}")))
    }

    pub fn write(&self, path: &Path) -> Result<()> {
        let text = serde_json::to_string_pretty(self).expect("figures serialise");
        std::fs::write(path, text + "\n").map_err(|e| Error::io(path, e))
    }

    /// `line` with its ratio to the same figure here, when there is one in the same unit.
    pub fn compare(&self, line: &Line) -> String {
        let Line::Figure(figure) = line else { return line.to_string() };
        match self.figures.iter().find(|s| s.name == figure.name && s.unit == figure.unit) {
            Some(before) if before.value != 0.0 => format!("{figure} (against {:.3}: {:.3}x)", before.value, figure.value / before.value),
            Some(_) => format!("{figure} (against 0)"),
            None => format!("{figure} (not in the saved result)"),
        }
    }
}

fn builtin(context: &BenchContext, _: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    Ok(vec![Line::Figure(super::builtin_vehicle_speed(context.seconds)?)])
}

fn render(context: &BenchContext, _: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    let (camera, layout) = fixture_camera(context)?;
    Ok(vec![Line::Figure(super::render_time(&camera, &layout, 1000)?)])
}

fn fixture_camera(context: &BenchContext) -> Result<(vision_contract::camera::CameraModel, vision_contract::pad::PadLayout)> {
    let camera_path = context.fixtures.join("cameras/logitech-640x480.toml");
    let pad_path = context.fixtures.join("pads/paper-pad.toml");
    Ok((vision_contract::camera::CameraModel::load(&camera_path)?, vision_contract::pad::PadLayout::load(&pad_path)?))
}

fn stream(_: &BenchContext, runtime: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    let fps = runtime.block_on(super::stream_frames(2000))?;
    Ok(vec![Line::Figure(Figure { name: "frame_stream_640x480_mono8_fps", value: fps, unit: "frames/s" })])
}

fn hil(context: &BenchContext, runtime: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    let factor = runtime.block_on(super::hil_loop_speed(context.seconds, &context.logs))?;
    Ok(vec![Line::Figure(Figure { name: "hil_loop_250hz_realtime_factor", value: factor, unit: "x" })])
}

fn px4_standin(context: &BenchContext, runtime: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    let scenario = context.fixtures.join("px4/moving-pad-wind.toml");
    let factor = runtime.block_on(super::px4_sitl_standin_speed(&scenario, &context.rig, &context.agent, &context.logs.join("px4-sitl")))?;
    Ok(vec![Line::Figure(Figure { name: "px4_sitl_standin_flight_realtime_factor", value: factor, unit: "x" })])
}

fn px4_real(context: &BenchContext, runtime: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    let scenario = context.fixtures.join("px4/moving-pad-wind.toml");
    Ok(match runtime.block_on(super::px4_sitl_real_figures(&scenario, &context.agent, &context.logs.join("px4-sitl-real")))? {
        Some(figures) => figures.into_iter().map(Line::Figure).collect(),
        None => vec![Line::Skipped { name: "px4_sitl_real_flight_realtime_factor", why: "PX4_SITL_BIN is not set: no PX4 SITL build to fly".into() }],
    })
}

fn review_and_dashboard(context: &BenchContext, runtime: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    // A 60 s run (the follow test held to 60 s), reviewed; then the dashboard over 1,000 of it.
    let mut long = crate::run::ScenarioFile::load(&context.fixtures.join("scenarios/paper/follow-0.50.toml"))?;
    long.scenario.duration_s = 60.0;
    long.scenario.stop_with_platform = false;
    let options = crate::run::RunOptions { logs_dir: context.logs.clone(), realtime: false, gcs: None, default_agent: context.agent.clone(), tap: None };
    let long = crate::run::PreparedRun::prepare(long)?;
    let evaluation = runtime.block_on(crate::run::run_scenario(&long, &options, CancellationToken::new()))?;
    let review_s = super::review_time(&evaluation.file, &context.logs.join("review"), 3)?;
    let (list_ms, index_s) = runtime.block_on(super::dashboard_list(&evaluation.file, &context.logs, 1000))?;
    Ok(vec![
        Line::Figure(Figure { name: "review_60s_run_s", value: review_s, unit: "s" }),
        Line::Figure(Figure { name: "dashboard_list_1000_runs_ms", value: list_ms, unit: "ms" }),
        Line::Figure(Figure { name: "dashboard_index_one_60s_run_s", value: index_s, unit: "s" }),
    ])
}

fn default_scenario(context: &BenchContext, runtime: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    let scenario = context.fixtures.join("scenarios/default.toml");
    let (recorded, whole) = runtime.block_on(super::scenario_speed(&scenario, &context.agent, &context.logs, true))?;
    let (bare, _) = runtime.block_on(super::scenario_speed(&scenario, &context.agent, &context.logs, false))?;
    Ok(vec![
        Line::Figure(Figure { name: "default_scenario_flight_realtime_factor", value: recorded, unit: "x" }),
        Line::Figure(Figure { name: "default_scenario_run_realtime_factor", value: whole, unit: "x" }),
        Line::Figure(Figure { name: "default_scenario_flight_realtime_factor_unrecorded", value: bare, unit: "x" }),
        Line::Figure(Figure { name: "recording_cost", value: (1.0 - recorded / bare) * 100.0, unit: "%" }),
    ])
}

/// The agent's figures `rig bench` prints: its start-up's CPU, then, from `agent bench`
/// (frame in to setpoint out over the fixture frames), the ones named after it here.
const AGENT_FIGURES: [&str; 5] = [
    "agent_startup_cpu_ms",
    "agent_frame_to_setpoint_roi_median_ms",
    "agent_frame_to_setpoint_full_frame_median_ms",
    "agent_roi_over_full_frame_median_ratio",
    "agent_roi_over_full_frame_mean_ratio",
];
/// How often the agent is started for its start-up figure.
const AGENT_STARTS: u32 = 10;

/// The agent beside this rig: its start-up's CPU (`agent --help`, the children's CPU as
/// the kernel counts it, so a busy machine does not inflate it) and `agent bench`'s
/// figures, run as a child.
fn agent(context: &BenchContext, _: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    let failed = |what: &str, detail: String| Error::io(&context.agent, std::io::Error::other(format!("`agent {what}`: {detail}")));
    let before = crate::process_group::waited_children_cpu_s();
    for _ in 0..AGENT_STARTS {
        let status = std::process::Command::new(&context.agent).arg("--help").stdout(std::process::Stdio::null()).status().map_err(|e| Error::io(&context.agent, e))?;
        if !status.success() {
            return Err(failed("--help", format!("ended with {status}")));
        }
    }
    let after = crate::process_group::waited_children_cpu_s();
    let mut lines = vec![match before.zip(after) {
        Some((before, after)) => Line::Figure(Figure { name: AGENT_FIGURES[0], value: (after - before) * 1e3 / f64::from(AGENT_STARTS), unit: "ms" }),
        None => Line::Skipped { name: AGENT_FIGURES[0], why: "/proc/self/stat cannot be read here".into() },
    }];
    let output = std::process::Command::new(&context.agent).args(["bench", "--rounds", "3"]).output().map_err(|e| Error::io(&context.agent, e))?;
    if !output.status.success() {
        let stderr = String::from_utf8_lossy(&output.stderr);
        return Err(failed("bench", format!("ended with {}: {}", output.status, stderr.trim())));
    }
    let printed = String::from_utf8_lossy(&output.stdout);
    for name in &AGENT_FIGURES[1..] {
        let theirs = name.trim_start_matches("agent_");
        let figure = agent_figure(&printed, theirs).ok_or_else(|| failed("bench", format!("printed no `{theirs}: VALUE UNIT` line")))?;
        lines.push(Line::Figure(Figure { name, value: figure.0, unit: figure.1 }));
    }
    Ok(lines)
}

/// The value and unit of `agent bench`'s line `name: VALUE UNIT`; a ratio, which it
/// prints without a unit, is in "x" here, as `--against` prints ratios.
fn agent_figure(printed: &str, name: &str) -> Option<(f64, &'static str)> {
    let rest = printed.lines().find_map(|l| l.strip_prefix(name)?.strip_prefix(": "))?;
    let mut words = rest.split_whitespace();
    let value: f64 = words.next()?.parse().ok()?;
    match (words.next(), words.next()) {
        (Some("ms"), None) => Some((value, "ms")),
        (None, None) => Some((value, "x")),
        _ => None,
    }
}

/// The paper's Table 1 (90 recorded and evaluated runs) as `rig sweep --jobs 2`, timed
/// from the outside.
fn paper_table_1(context: &BenchContext, _: &tokio::runtime::Runtime) -> Result<Vec<Line>> {
    let sweep = context.fixtures.join("sweeps/paper-table-1.toml");
    let out = context.logs.join("paper-table-1");
    let started = Instant::now();
    let status = std::process::Command::new(&context.rig)
        .arg("sweep")
        .arg(&sweep)
        .args(["--jobs", "2", "--agent"])
        .arg(&context.agent)
        .arg("--out")
        .arg(&out)
        .stdout(std::process::Stdio::null())
        .status()
        .map_err(|e| Error::io(&context.rig, e))?;
    let seconds = started.elapsed().as_secs_f64();
    // The sweep exits 1 when a cell fails its criteria, which is a result, not an error.
    if !matches!(status.code(), Some(0 | 1)) {
        return Err(Error::io(&sweep, std::io::Error::other(format!("`rig sweep` ended with {status}"))));
    }
    Ok(vec![Line::Figure(Figure { name: "paper_table_1_jobs2_s", value: seconds, unit: "s" })])
}

#[cfg(test)]
mod tests {
    use super::agent_figure;

    #[test]
    fn an_agent_figure_is_read_from_its_own_line_only() {
        let printed = "frame_to_setpoint_roi_median_ms: 1.21 ms\nframe_to_setpoint_roi_median_ms_extra: 9 ms\nroi_over_full_frame_median_ratio: 0.587\nframe_to_setpoint_4m_median_ms: 2.47 ms full frame, 0.66 ms roi, ratio 0.266\n";
        assert_eq!(agent_figure(printed, "frame_to_setpoint_roi_median_ms"), Some((1.21, "ms")));
        assert_eq!(agent_figure(printed, "roi_over_full_frame_median_ratio"), Some((0.587, "x")));
        // A line with more than a value and a unit is not a figure; a name not printed is none.
        assert_eq!(agent_figure(printed, "frame_to_setpoint_4m_median_ms"), None);
        assert_eq!(agent_figure(printed, "frame_to_setpoint_full_frame_median_ms"), None);
    }
}
