//! Scenario runs: one scenario flown, recorded to one MCAP file and judged from it;
//! suites of them, several at once.

//!
//! A run's parts: `router` (every MAVLink leg), `backend/` (the vehicle sides, one
//! trait), `barrier` (lockstep, without I/O), `end` (every way a run ends) and
//! `flight` (the loop that sequences them), given a `setup`.

pub mod backend;
pub mod barrier;
pub mod end;
pub mod faults;
pub mod flight;
pub(crate) mod log;
pub mod prepare;
pub mod router;
pub mod setup;
pub mod steps;

pub use prepare::PreparedRun;

use std::collections::BTreeMap;
use std::ffi::OsString;
use std::net::SocketAddr;
use std::path::{Path, PathBuf};

use tokio_util::sync::CancellationToken;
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
        let text = std::fs::read_to_string(path).map_err(|e| Error::input(path, e))?;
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
            if found.is_empty() {
                return Err(Error::invalid(p, "(the folder)", "scenario files (*.toml) in it or in its subfolders, but it has none"));
            }
            found.sort();
            out.extend(found);
        } else {
            out.push(p.clone());
        }
    }
    Ok(out)
}

/// Checks that the runs' folder can be one: it is a folder, or it does not exist yet
/// and its nearest existing parent is one (nothing is created here).
pub fn check_logs_dir(dir: &Path, flag: &str) -> Result<()> {
    let mut at = dir;
    loop {
        if at.as_os_str().is_empty() || at.is_dir() {
            return Ok(());
        }
        if at.exists() {
            let expected = if at == dir { "a folder for the run files, not a file".to_string() } else { format!("a folder for the run files, but {} is a file", at.display()) };
            return Err(Error::invalid(dir, flag, expected));
        }
        match at.parent() {
            Some(parent) => at = parent,
            None => return Ok(()),
        }
    }
}

/// Checks that a file the rig is to write (a JUnit report, a saved result) can be one,
/// before anything runs: not a folder, and its folder exists or can be made (the nearest
/// existing parent is a folder). Nothing is created here.
pub fn check_output_file(path: &Path, flag: &str) -> Result<()> {
    if path.is_dir() {
        return Err(Error::invalid(path, flag, "a file to write, but it is a folder"));
    }
    let mut at = path.parent();
    while let Some(dir) = at {
        if dir.as_os_str().is_empty() || dir.is_dir() {
            return Ok(());
        }
        if dir.exists() {
            return Err(Error::invalid(path, flag, format!("a file to write, but {} is a file, not a folder", dir.display())));
        }
        at = dir.parent();
    }
    Ok(())
}

fn walk(dir: &Path, out: &mut Vec<PathBuf>) -> Result<()> {
    for entry in std::fs::read_dir(dir).map_err(|e| Error::input(dir, e))? {
        let path = entry.map_err(|e| Error::input(dir, e))?.path();
        if path.is_dir() {
            walk(&path, out)?;
        } else if path.extension().is_some_and(|e| e == "toml") {
            out.push(path);
        }
    }
    Ok(())
}

/// Longest slug of a scenario name in a file name: with the time, the seed and the
/// extension the name stays well within the 255 bytes a file name may have.
const SLUG_MAX: usize = 120;

/// The scenario's name as a file name: ASCII letters, digits, `-` and `_`; a longer
/// name is cut and ends with a hash of the whole, so two long names stay distinct.
fn slug(name: &str) -> String {
    let slug: String = name.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' || c == '_' { c } else { '-' }).collect();
    if slug.len() <= SLUG_MAX {
        return slug;
    }
    let hash = crate::sweep::fnv1a(&[name.as_bytes()]);
    format!("{}-{}", &slug[..SLUG_MAX - 17], &hash)
}

/// The MCAP path of a run: scenario, start time (UTC) and seed.
pub fn run_file(logs_dir: &Path, scenario: &Scenario, started: std::time::SystemTime) -> PathBuf {
    let time = humantime::format_rfc3339_seconds(started).to_string().replace(':', "");
    logs_dir.join(format!("{}-{}-seed{}.mcap", slug(&scenario.name), time, scenario.seed))
}

/// Flies one scenario, records it and evaluates the record.
pub async fn run_scenario(file: &PreparedRun, options: &RunOptions, cancel: CancellationToken) -> Result<Evaluation> {
    run_scenario_with(file, options, cancel, true).await
}

/// As `run_scenario`; with `record` false only the end of the run is written (the
/// benchmark of what recording costs).
pub async fn run_scenario_with(file: &PreparedRun, options: &RunOptions, cancel: CancellationToken, record: bool) -> Result<Evaluation> {
    let path = run_file(&options.logs_dir, &file.file.scenario, std::time::SystemTime::now());
    run_scenario_to(file, options, &path, cancel, record).await
}

/// As `run_scenario_to`, on a thread of its own with a single-threaded runtime (what
/// `run_many` and the benchmarks fly). The lockstep hands every step between the
/// flight loop and the sockets it waits on; on one thread the task that waits is the
/// one the socket wakes, where a shared runtime's workers pass it between them (the
/// rig's CPU on real PX4: 56-57 -> 50-53 ms per simulated second). A panic in it
/// comes back as the task's.
pub async fn run_scenario_on_own_thread(run: PreparedRun, options: RunOptions, path: PathBuf, cancel: CancellationToken, record: bool) -> Result<Evaluation> {
    let record_path = path.clone();
    let flown = tokio::task::spawn_blocking(move || {
        let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| Error::io(&path, e))?;
        runtime.block_on(run_scenario_to(&run, &options, &path, cancel, record))
    });
    match flown.await {
        Ok(result) => result,
        Err(e) if e.is_panic() => std::panic::resume_unwind(e.into_panic()),
        Err(e) => Err(Error::io(&record_path, std::io::Error::other(format!("the run's thread did not finish: {e}")))),
    }
}

/// As `run_scenario_with`, into the MCAP file given.
pub async fn run_scenario_to(run: &PreparedRun, options: &RunOptions, path: &Path, cancel: CancellationToken, record: bool) -> Result<Evaluation> {
    let file = &run.file;
    let s = &file.scenario;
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
    let agent_words = if s.flies_agent() { agent_command.iter().map(|a| a.to_string_lossy()).collect::<Vec<_>>().join(" ") } else { "none (steps alone)".to_string() };
    metadata.insert("agent_command".to_string(), agent_words);
    metadata.insert("lockstep".to_string(), (!options.realtime).to_string());
    // Everything the record needs to say what it was goes in before the flight, and
    // the file appears only with all of it (Recorder::create_with).
    let mut attachments: Vec<(&str, &str, &[u8])> = vec![("scenario.toml", "application/toml", file.text.as_bytes())];
    attachments.extend(run.attachments.iter().map(|a| (a.name, "application/toml", a.data.as_slice())));
    let mut rec = Recorder::create_with(path, metadata, &attachments)?;
    if let Some(tap) = &options.tap {
        rec.set_tap(tap.clone());
    }
    if !record {
        rec.disable();
    }
    // A step that expects a metric reads the record so far, from its first message.
    if s.steps.iter().any(|step| !step.expect.metric.is_empty()) {
        rec.keep_metrics();
    }
    let (faults, step_faults) = steps::fault_plan(&s.faults, &s.steps);
    let setup = setup::FlightSetup {
        sim: s.sim(),
        wind_series: run.wind_series.clone(),
        layout: run.layout.clone(),
        layout_path: s.camera.pad.clone(),
        camera: run.camera.clone(),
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
        faults,
        seed: s.seed,
        steps: s.steps.clone(),
        step_faults,
        with_agent: s.flies_agent(),
    };
    let flown = fly_backend(&setup, &s.backend, path, &mut rec, cancel).await;
    if let Ok(report) = &flown {
        tracing::info!("{}: {:.1} s simulated in {:.2} s of flight", s.name, report.sim_time_s, report.flight_wall_s);
    }
    if let Err(e) = flown {
        // The rig failed, not the agent: say so in the record and keep it readable.
        let message = e.to_string();
        // After everything written so far: a record's log times never go back.
        let t_ns = rec.last_time_ns();
        let _ = rec.write(Topic::Events, t_ns, &topics::Log::line(t_ns, 5, "rig", format!("rig error: {message}")));
        let end = topics::RunEnd { wall_s: Some(rec.wall_s()), ..topics::RunEnd::rig_error(t_ns, &message) };
        let _ = rec.write(Topic::RunEnd, t_ns, &end);
    }
    let path = rec.finish()?;
    evaluate(&path, Some(s))
}

/// Makes the scenario's backend ready and flies it (a backend that could not start
/// has recorded its end already).
async fn fly_backend(setup: &setup::FlightSetup, backend: &Backend, path: &Path, rec: &mut Recorder, cancel: CancellationToken) -> Result<end::FlightReport> {
    use backend::Start;
    match backend {
        Backend::Builtin => {
            let mut side = backend::builtin::BuiltinSide::new(&setup.sim, setup.wind_series.clone(), setup.gcs.is_some() || !setup.steps.is_empty())?;
            flight::fly(setup, &mut side, rec, cancel).await
        }
        Backend::Px4Sitl { instance, connect_timeout_s, reply_timeout_s, .. } => {
            // Checked when the scenario was read: one of the two is there.
            let (bin, _) = backend.px4_binary().unwrap_or_default();
            match backend::px4_sitl::start(setup, &bin, *instance, *connect_timeout_s, *reply_timeout_s, path, rec, &cancel).await? {
                Start::Ready(mut side) => flight::fly(setup, &mut side, rec, cancel).await,
                Start::Ended(report) => Ok(report),
            }
        }
        Backend::Pixhawk { serial, baud, hitl_check, reply_timeout_s } => match backend::pixhawk::start(setup, serial, *baud, *hitl_check, *reply_timeout_s, rec)? {
            Start::Ready(mut side) => flight::fly(setup, &mut side, rec, cancel).await,
            Start::Ended(report) => Ok(report),
        },
        Backend::Attach { address, telemetry_timeout_s } => {
            let mut side = backend::attach::start(setup, address, *telemetry_timeout_s, rec).await?;
            flight::fly(setup, &mut side, rec, cancel).await
        }
    }
}

/// Flies a scenario and returns its simulated and flight wall-clock seconds, recorded
/// or not (the benchmark).
pub async fn flight_speed(file: &PreparedRun, options: &RunOptions, record: bool) -> Result<(f64, f64)> {
    let (duration_s, end) = flight_end(file, options, record).await?;
    Ok((duration_s, end.flight_wall_s.unwrap_or(f64::NAN)))
}

/// Runs a scenario and reads back its simulated duration and its `/run/end` (the
/// flight's wall time and profile, for benchmarks).
pub async fn flight_end(file: &PreparedRun, options: &RunOptions, record: bool) -> Result<(f64, topics::RunEnd)> {
    let path = run_file(&options.logs_dir, &file.file.scenario, std::time::SystemTime::now());
    let evaluation = run_scenario_on_own_thread(file.clone(), options.clone(), path, CancellationToken::new(), record).await?;
    let contents = crate::record::read::read_file_where(&evaluation.file, |topic| topic == Topic::RunEnd.name())?.undamaged(&evaluation.file)?;
    let end = contents
        .messages
        .iter()
        .find_map(|m| topics::decode::<topics::RunEnd>(Topic::RunEnd.name(), &m.data).ok())
        .ok_or_else(|| Error::Record { path: evaluation.file.clone(), message: "no /run/end".into() })?;
    if end.cause.is_failure() {
        return Err(Error::Record { path: evaluation.file.clone(), message: format!("the benchmark's flight failed: {}", end.detail) });
    }
    Ok((evaluation.metrics.duration_s, end))
}

/// Runs scenarios, up to `jobs` at once, with a progress bar; each into the MCAP
/// file given or one named by `run_file`. Every run comes back under its key, in the
/// order of `runs`: `Some` with its evaluation (a run the rig could not record, or
/// whose task panicked, is a failed one), or `None` for a run not started because
/// `cancel` (a signal) came first: it has no record.
pub async fn run_many<K>(runs: Vec<(K, PreparedRun, Option<PathBuf>)>, options: &RunOptions, jobs: usize, cancel: CancellationToken) -> Vec<(K, Option<Evaluation>)> {
    let progress = indicatif::ProgressBar::new(runs.len() as u64);
    progress.set_style(indicatif::ProgressStyle::with_template("{bar:30} {pos}/{len} {elapsed_precise} eta {eta} {msg}").unwrap_or_else(|_| indicatif::ProgressStyle::default_bar()));
    let semaphore = std::sync::Arc::new(tokio::sync::Semaphore::new(jobs.max(1)));
    let mut tasks = tokio::task::JoinSet::new();
    let mut slots = Vec::new();
    for (key, run, path) in runs {
        // What a panicked task's slot says: kept here, outside the task.
        let failed = (path.clone().unwrap_or_else(|| run_file(&options.logs_dir, &run.file.scenario, std::time::SystemTime::now())), run.file.scenario.name.clone());
        let (options, cancel, semaphore, progress) = (options.clone(), cancel.clone(), semaphore.clone(), progress.clone());
        let handle = tasks.spawn(async move {
            let _permit = semaphore.acquire_owned().await;
            if cancel.is_cancelled() {
                return None;
            }
            progress.set_message(run.file.scenario.name.clone());
            // The file is named by the run's start, not the queue's.
            let path = path.unwrap_or_else(|| run_file(&options.logs_dir, &run.file.scenario, std::time::SystemTime::now()));
            let name = run.file.scenario.name.clone();
            let result = run_scenario_on_own_thread(run, options, path.clone(), cancel, true).await;
            progress.inc(1);
            Some(result.unwrap_or_else(|e| failed_evaluation(&path, &name, format!("rig error: {e}"))))
        });
        slots.push((key, handle.id(), failed));
    }
    let mut joined = join_by_id(&mut tasks).await;
    progress.finish_and_clear();
    slots
        .into_iter()
        .map(|(key, id, (path, name))| {
            let outcome = match joined.remove(&id) {
                Some(Ok(outcome)) => outcome,
                Some(Err(panic)) => Some(failed_evaluation(&path, &name, format!("rig error: the run's task failed: {panic}"))),
                None => Some(failed_evaluation(&path, &name, "rig error: the run's task was lost".to_string())),
            };
            (key, outcome)
        })
        .collect()
}

/// Awaits every task of `tasks` and keeps each result, a panic included, under its
/// task's id: a task that failed never shifts another's result.
async fn join_by_id<T: 'static>(tasks: &mut tokio::task::JoinSet<T>) -> std::collections::HashMap<tokio::task::Id, std::result::Result<T, tokio::task::JoinError>> {
    let mut out = std::collections::HashMap::new();
    while let Some(joined) = tasks.join_next_with_id().await {
        match joined {
            Ok((id, value)) => out.insert(id, Ok(value)),
            Err(e) => out.insert(e.id(), Err(e)),
        };
    }
    out
}

/// The evaluation of a run the rig could not fly or record.
fn failed_evaluation(path: &Path, scenario: &str, failure: String) -> Evaluation {
    Evaluation {
        file: path.to_path_buf(),
        scenario: scenario.to_string(),
        metrics: crate::eval::Metrics::default(),
        verdict: crate::eval::Verdict { passed: false, failures: vec![failure] },
        run: crate::eval::RunFacts::default(),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn long_names_are_cut_and_stay_distinct() {
        let a = "a".repeat(540);
        let b = format!("{}b", "a".repeat(539));
        let started = std::time::SystemTime::UNIX_EPOCH;
        let s = |name: &str| Scenario::parse_unresolved(&format!("name = \"{name}\"\nduration_s = 1\nseed = 18446744073709551615\n[camera]\nmodel = \"c\"\npad = \"p\"\n"), Path::new("s.toml")).unwrap();
        let (fa, fb) = (run_file(Path::new("logs"), &s(&a), started), run_file(Path::new("logs"), &s(&b), started));
        for f in [&fa, &fb] {
            assert!(f.file_name().unwrap().len() <= 255, "{}", f.display());
        }
        assert_ne!(fa, fb);
        assert_eq!(slug("still-pad"), "still-pad");
    }

    #[tokio::test]
    async fn a_panicked_task_keeps_its_own_slot() {
        let mut tasks = tokio::task::JoinSet::new();
        let ids: Vec<tokio::task::Id> = (0..4u32)
            .map(|i| {
                tasks
                    .spawn(async move {
                        tokio::task::yield_now().await;
                        if i == 1 {
                            panic!("run {i} broke");
                        }
                        i * 10
                    })
                    .id()
            })
            .collect();
        let mut joined = join_by_id(&mut tasks).await;
        let slots: Vec<Option<u32>> = ids.iter().map(|id| joined.remove(id).and_then(|r| r.ok())).collect();
        assert_eq!(slots, vec![Some(0), None, Some(20), Some(30)]);
    }
}
