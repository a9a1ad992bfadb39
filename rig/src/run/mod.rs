//! Scenario runs: one scenario flown, recorded to one MCAP file and judged from it;
//! suites of them, several at once.

pub mod attach;
pub mod hil_side;
pub mod lockstep;
pub mod side;

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use tokio_util::sync::CancellationToken;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::PixelFormat;

use crate::camera::render::RenderSettings;
use crate::error::{Error, Result};
use crate::eval::{evaluate, Evaluation};
use crate::record::{topics, Recorder, Topic};
use crate::scenario::{Backend, Scenario};

#[derive(Debug, Clone)]
pub struct RunOptions {
    pub logs_dir: PathBuf,
    pub realtime: bool,
    pub gcs: Option<SocketAddr>,
    /// Used when a scenario names no agent command.
    pub default_agent: PathBuf,
    /// A live view of the runs (`rig serve`).
    pub tap: Option<crate::record::Tap>,
}

/// A scenario file, read and checked.
#[derive(Debug, Clone)]
pub struct ScenarioFile {
    pub path: PathBuf,
    pub text: String,
    pub scenario: Scenario,
}

impl ScenarioFile {
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let scenario = Scenario::parse(&text, path)?;
        Ok(Self { path: path.to_path_buf(), text, scenario })
    }
}

/// The scenario files named: files as they are, folders for every `.toml` in them
/// (sorted, recursively).
pub fn collect(paths: &[PathBuf]) -> Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if p.is_dir() {
            let mut found = Vec::new();
            walk(p, &mut found)?;
            found.sort();
            out.extend(found);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
        let path = entry.map_err(|e| Error::io(dir, e))?.path();
        if path.is_dir() {
            walk(&path, out)?;
        } else if path.extension().is_some_and(|e| e == "toml") {
            out.push(path);
        }
    }
    Ok(())
}

fn slug(name: &str) -> String {
    name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '-' }).collect()
}

/// The MCAP path of a run: scenario, start time (UTC) and seed.
pub fn run_file(logs_dir: &Path, scenario: &Scenario, started: std::time::SystemTime) -> PathBuf {
    let time = humantime::format_rfc3339_seconds(started).to_string().replace(':', "");
    logs_dir.join(format!("{}-{}-seed{}.mcap", slug(&scenario.name), time, scenario.seed))
}

/// Flies one scenario, records it and evaluates the record.
pub async fn run_scenario(file: &ScenarioFile, options: &RunOptions, cancel: CancellationToken) -> Result<Evaluation> {
    run_scenario_with(file, options, cancel, true).await
}

/// As `run_scenario`; with `record` false only the end of the run is written (the
/// benchmark of what recording costs).
pub async fn run_scenario_with(file: &ScenarioFile, options: &RunOptions, cancel: CancellationToken, record: bool) -> Result<Evaluation> {
    let path = run_file(&options.logs_dir, &file.scenario, std::time::SystemTime::now());
    run_scenario_to(file, options, &path, cancel, record).await
}

/// As `run_scenario_with`, into the MCAP file given.
pub async fn run_scenario_to(file: &ScenarioFile, options: &RunOptions, path: &Path, cancel: CancellationToken, record: bool) -> Result<Evaluation> {
    let s = &file.scenario;
    let layout = PadLayout::load(&s.camera.pad)?;
    let camera = CameraModel::load(&s.camera.model)?;
    let agent_command: Vec<OsString> = if s.agent.command.is_empty() {
        vec![options.default_agent.clone().into_os_string()]
    } else {
        s.agent.command.iter().map(OsString::from).collect()
    };
    let started = std::time::SystemTime::now();
    if let Some(dir) = path.parent() {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let mut metadata = BTreeMap::new();
    metadata.insert("scenario".to_string(), s.name.clone());
    metadata.insert("scenario_file".to_string(), file.path.display().to_string());
    metadata.insert("seed".to_string(), s.seed.to_string());
    metadata.insert("backend".to_string(), s.backend.name().to_string());
    metadata.insert("start_time_utc".to_string(), humantime::format_rfc3339_seconds(started).to_string());
    metadata.insert("rig_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    metadata.insert("agent_command".to_string(), agent_command.iter().map(|a| a.to_string_lossy()).collect::<Vec<_>>().join(" "));
    metadata.insert("lockstep".to_string(), (!options.realtime).to_string());
    let mut rec = Recorder::create(path, metadata)?;
    if let Some(tap) = &options.tap {
        rec.set_tap(tap.clone());
    }
    rec.attach("scenario.toml", "application/toml", file.text.as_bytes())?;
    for (name, p) in [("pad.toml", Some(&s.camera.pad)), ("camera.toml", Some(&s.camera.model)), ("agent.toml", s.agent.config.as_ref())] {
        if let Some(p) = p {
            let data = std::fs::read(p).map_err(|e| Error::io(p, e))?;
            rec.attach(name, "application/toml", &data)?;
        }
    }
    if !record {
        rec.disable();
    }
    let setup = lockstep::FlightSetup {
        sim: s.sim(),
        layout,
        layout_path: s.camera.pad.clone(),
        camera,
        camera_path: s.camera.model.clone(),
        render: RenderSettings { format: PixelFormat::Mono8, lighting: s.lighting(), noise_sigma: s.camera.noise, seed: s.seed },
        agent_command,
        agent_config: s.agent.config.clone(),
        duration_s: s.duration_s,
        stop_with_platform: s.stop_with_platform,
        image_every: s.record.image_every,
        gcs: options.gcs,
        realtime: options.realtime,
        pipelined: s.agent.reaction == crate::scenario::Reaction::NextFrame,
    };
    let flown = match &s.backend {
        Backend::Builtin => match side::BuiltinSide::new(&setup.sim, setup.gcs.is_some()) {
            Ok(mut side) => lockstep::fly(&setup, &mut side, &mut rec, cancel).await,
            Err(e) => Err(e),
        },
        Backend::Px4Sitl { px4, instance, connect_timeout_s, reply_timeout_s } => {
            // Checked when the scenario was read: one of the two is there.
            let bin = px4.clone().or_else(|| std::env::var_os("PX4_SITL_BIN").map(PathBuf::from)).unwrap_or_default();
            hil_side::fly_px4_sitl(&setup, &bin, *instance, *connect_timeout_s, *reply_timeout_s, path, &mut rec, cancel).await
        }
        Backend::Pixhawk { serial, baud, hitl_check, reply_timeout_s } => hil_side::fly_pixhawk(&setup, serial, *baud, *hitl_check, *reply_timeout_s, &mut rec, cancel).await,
        Backend::Attach { address, telemetry_timeout_s } => attach::fly_attach(&setup, address, *telemetry_timeout_s, &mut rec, cancel).await,
    };
    if let Ok(report) = &flown {
        tracing::info!("{}: {:.1} s simulated in {:.2} s of flight", s.name, report.sim_time_s, report.flight_wall_s);
    }
    if let Err(e) = flown {
        // The rig failed, not the agent: say so in the record and keep it readable.
        let message = e.to_string();
        // After everything written so far: a record's log times never go back.
        let t_ns = rec.last_time_ns();
        let _ = rec.write(Topic::Events, t_ns, &topics::Log::line(t_ns, 5, "rig", format!("rig error: {message}")));
        let _ = rec.write(Topic::RunEnd, t_ns, &topics::RunEnd::rig_error(t_ns, &message));
    }
    let path = rec.finish()?;
    evaluate(&path, Some(s))
}

/// Flies a scenario and returns its simulated and flight wall-clock seconds, recorded
/// or not (the benchmark).
pub async fn flight_speed(file: &ScenarioFile, options: &RunOptions, record: bool) -> Result<(f64, f64)> {
    let evaluation = run_scenario_with(file, options, CancellationToken::new(), record).await?;
    let bytes = std::fs::read(&evaluation.file).map_err(|e| Error::io(&evaluation.file, e))?;
    let wall = mcap::MessageStream::new(&bytes)
        .map_err(|e| Error::Record { path: evaluation.file.clone(), message: e.to_string() })?
        .filter_map(|m| m.ok())
        .filter(|m| m.channel.topic == Topic::RunEnd.name())
        .find_map(|m| topics::decode::<topics::RunEnd>(Topic::RunEnd.name(), &m.data).ok()?.flight_wall_s)
        .unwrap_or(f64::NAN);
    Ok((evaluation.metrics.duration_s, wall))
}

/// Runs scenarios, up to `jobs` at once, with a progress bar; each into the MCAP
/// file given or one named by `run_file`. A run the rig could not even record still
/// comes back, failed. The evaluations are in the order of `runs`.
pub async fn run_many(runs: Vec<(ScenarioFile, Option<PathBuf>)>, options: &RunOptions, jobs: usize, cancel: CancellationToken) -> Vec<Evaluation> {
    let progress = indicatif::ProgressBar::new(runs.len() as u64);
    progress.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed_precise} eta {eta} {msg}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    let semaphore = std::sync::Arc::new(tokio::sync::Semaphore::new(jobs.max(1)));
    let mut tasks = tokio::task::JoinSet::new();
    for (index, (file, path)) in runs.into_iter().enumerate() {
        let (options, cancel, semaphore, progress) = (options.clone(), cancel.clone(), semaphore.clone(), progress.clone());
        tasks.spawn(async move {
            let _permit = semaphore.acquire_owned().await;
            progress.set_message(file.scenario.name.clone());
            let path = path.unwrap_or_else(|| run_file(&options.logs_dir, &file.scenario, std::time::SystemTime::now()));
            let result = run_scenario_to(&file, &options, &path, cancel, true).await;
            progress.inc(1);
            let evaluation = result.unwrap_or_else(|e| Evaluation {
                file: path,
                scenario: file.scenario.name.clone(),
                metrics: crate::eval::Metrics::default(),
                verdict: crate::eval::Verdict { passed: false, failures: vec![format!("rig error: {e}")] },
            });
            (index, evaluation)
        });
    }
    let mut results = Vec::new();
    while let Some(joined) = tasks.join_next().await {
        if let Ok(r) = joined {
            results.push(r);
        }
    }
    progress.finish_and_clear();
    results.sort_by_key(|(i, _)| *i);
    results.into_iter().map(|(_, e)| e).collect()
}
