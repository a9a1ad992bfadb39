//! `rig`: the landing rig's command line.
//!
//! Exit status: 0 success, 1 a run or check failed, 2 bad input or usage.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::process::ExitCode;

use anyhow::Context;
use clap::{Args, Parser, Subcommand};
use tokio_util::sync::CancellationToken;

use rig::config::SimConfig;
use rig::link::udp::{self, ServeOptions, UdpLinkConfig};
use rig::vehicle::telemetry::LinkProfile;
use rig::vehicle::BuiltinVehicle;
use rig::world::wind::SteadyWind;

#[derive(Parser)]
#[command(name = "rig", version, about = "Hardware-in-the-loop test rig for vision landing on moving platforms")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run the built-in vehicle in real time (or --speed N) and serve MAVLink as PX4 SITL does.
    Vehicle(VehicleArgs),
    /// Print the rig's performance figures, one `name: value unit` per line.
    Bench(BenchArgs),
    /// Render the downward camera's view of the pad: one frame from a level camera above
    /// it, or a flight's frames into a folder.
    Render(RenderArgs),
    /// Run scenarios (files or folders): fly, record one MCAP each, judge, report.
    Run(RunArgs),
    /// Metrics and verdicts from run files alone.
    Eval(EvalArgs),
    /// Write a report folder for a run: index.html, plots (PNG and SVG), metrics,
    /// verdict and camera frames, from its MCAP alone.
    Review(ReviewArgs),
    /// Serve the dashboard of the runs under a logs folder (and start runs from it).
    Serve(ServeArgs),
    /// Be PX4's simulator: serve the HIL stream (HIL_SENSOR, HIL_GPS,
    /// HIL_STATE_QUATERNION) over TCP for PX4 SITL or a serial port for a Pixhawk in
    /// HITL, fly the world on its actuator controls, record everything.
    Hil(HilArgs),
    /// A stand-in for PX4 SITL that flies, for tests: the built-in flight stack as a
    /// client of the simulator API (`rig hil`), on its ground truth, serving its
    /// MAVLink API over UDP as `rig vehicle` does.
    HilClient(HilClientArgs),
    /// Run the bench suite (fixtures/bench/, built in) against a Pixhawk in HITL mode
    /// on a serial port: no scenario file needed.
    BenchTest(BenchTestArgs),
    /// Run a grid of scenario variants (a sweep file), several seeds a cell, and
    /// tabulate each metric's mean and spread; or merge shards' results.
    Sweep(SweepArgs),
    /// Print the JSON Schema of a file format (the copies in schemas/ are checked current).
    Schema {
        /// Which format: a file (world, pad, camera, scenario, sweep), or a record's topic
        /// by its name (/truth/state) or its schema's (rig.TruthState).
        name: String,
    },
}

#[derive(Args)]
struct VehicleArgs {
    /// World file (TOML): seed, [vehicle], [wind], [platform].
    #[arg(long)]
    world: Option<PathBuf>,
    /// Simulated seconds per wall-clock second.
    #[arg(long, default_value_t = 1.0)]
    speed: f64,
    /// Stop after this many simulated seconds (default: run until Ctrl-C).
    #[arg(long)]
    duration: Option<f64>,
    /// Local address of the offboard API link (PX4 binds 14580).
    #[arg(long, default_value = "127.0.0.1:14580")]
    api_bind: SocketAddr,
    /// Where the API link sends before anyone talks to it (PX4: 14540); "none" for nowhere.
    #[arg(long, default_value = "127.0.0.1:14540")]
    api_peer: String,
    /// Local address of the GCS link (PX4 binds 18570).
    #[arg(long, default_value = "127.0.0.1:18570")]
    gcs_bind: SocketAddr,
    /// Where the GCS link sends (PX4: 14550); "none" for nowhere.
    #[arg(long, default_value = "127.0.0.1:14550")]
    gcs_peer: String,
    /// Steady wind speed, m/s (overrides the world file).
    #[arg(long)]
    wind_speed: Option<f64>,
    /// Where the steady wind comes from, degrees clockwise from north.
    #[arg(long, default_value_t = 0.0)]
    wind_from: f64,
    /// Seed of everything random (overrides the world file).
    #[arg(long)]
    seed: Option<u64>,
    /// Print the vehicle's parameters and their defaults, and exit.
    #[arg(long)]
    list_params: bool,
    /// Its MAVLink system id (MAV_SYS_ID; overrides the world file).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=250))]
    system_id: Option<u8>,
}

use rig::camera::cli::RenderArgs;

#[derive(Args)]
struct RunArgs {
    /// Scenario files or folders of them.
    #[arg(required = true)]
    scenarios: Vec<PathBuf>,
    /// Where the run files go.
    #[arg(long, default_value = "logs")]
    logs: PathBuf,
    /// Runs at once.
    #[arg(long, default_value_t = 1)]
    jobs: usize,
    /// Only scenarios whose name or a tag contains this.
    #[arg(long)]
    filter: Option<String>,
    /// Write a JUnit XML report here.
    #[arg(long)]
    junit: Option<PathBuf>,
    /// Print the evaluations as JSON instead of a table.
    #[arg(long)]
    json: bool,
    /// Pace the world by the wall clock (still in lockstep).
    #[arg(long)]
    realtime: bool,
    /// Serve the vehicle's GCS link to this address too (e.g. QGroundControl at 127.0.0.1:14550).
    #[arg(long)]
    gcs: Option<SocketAddr>,
    /// The agent to fly when a scenario names none (default: `agent` beside `rig`).
    #[arg(long)]
    agent: Option<PathBuf>,
    /// Also write each run's report folder beside its record (as `rig review`).
    #[arg(long)]
    review: bool,
}

#[derive(Args)]
struct BenchTestArgs {
    /// The board's serial device (e.g. /dev/ttyACM0).
    #[arg(long)]
    serial: PathBuf,
    #[arg(long, default_value_t = 921_600)]
    baud: u32,
    /// Where the run files (and the suite's scenario files) go.
    #[arg(long, default_value = "logs")]
    logs: PathBuf,
    /// Only scenarios whose name or a tag contains this.
    #[arg(long)]
    filter: Option<String>,
    /// Write a JUnit XML report here (a testcase per step).
    #[arg(long)]
    junit: Option<PathBuf>,
    /// Print the evaluations as JSON instead of a table.
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct EvalArgs {
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Judge by this scenario instead of the one each file carries.
    #[arg(long)]
    scenario: Option<PathBuf>,
    #[arg(long)]
    junit: Option<PathBuf>,
    #[arg(long)]
    json: bool,
}

#[derive(Args)]
struct HilArgs {
    /// World file (TOML): seed, [vehicle] (home), [wind], [platform].
    #[arg(long)]
    world: Option<PathBuf>,
    /// Where PX4 SITL connects (4560 + instance); port 0 picks a free one.
    #[arg(long, default_value = "127.0.0.1:4560", conflicts_with = "serial")]
    listen: SocketAddr,
    /// A serial port to a Pixhawk in HITL mode instead (paced by the wall clock).
    #[arg(long)]
    serial: Option<PathBuf>,
    #[arg(long, default_value_t = 921_600)]
    baud: u32,
    /// Simulated seconds to fly.
    #[arg(long, default_value_t = 30.0)]
    duration: f64,
    /// The run's record (default: logs/hil-<UTC time>.mcap); an existing file is refused, not overwritten.
    #[arg(long)]
    out: Option<PathBuf>,
    /// Seconds to wait for PX4 to connect.
    #[arg(long, default_value_t = 30.0)]
    connect_timeout: f64,
    /// Seconds of PX4's silence that end the run.
    #[arg(long, default_value_t = 5.0)]
    reply_timeout: f64,
    /// Pace a TCP run by the wall clock too (serial runs always are).
    #[arg(long)]
    realtime: bool,
    /// Fly a serial board that does not say it is in HITL mode (for stand-ins).
    #[arg(long)]
    no_hitl_check: bool,
    /// Start PX4 SITL: this `px4` binary (default: PX4_SITL_BIN), model none_iris,
    /// connecting to 127.0.0.1:4560 + instance; stopped at the end.
    #[arg(long, conflicts_with = "serial")]
    px4: Option<PathBuf>,
    /// Start PX4 SITL from PX4_SITL_BIN.
    #[arg(long, conflicts_with_all = ["serial", "px4"])]
    px4_from_env: bool,
    /// PX4's instance: its simulator port is 4560 + instance, so several run at once
    /// (0 to 249: PX4 makes it MAVLink system instance + 1).
    #[arg(long, default_value_t = 0, value_parser = clap::value_parser!(u16).range(0..=i64::from(rig::hil::px4::MAX_INSTANCE)))]
    instance: u16,
}

#[derive(Args)]
struct HilClientArgs {
    /// The simulator to connect to, as PX4 does (retrying until it listens).
    #[arg(long, default_value = "127.0.0.1:4560")]
    sim: SocketAddr,
    /// World file for the vehicle's parameters and home.
    #[arg(long)]
    world: Option<PathBuf>,
    /// Local address of the MAVLink API link (PX4 binds 14580).
    #[arg(long, default_value = "127.0.0.1:14580")]
    api_bind: SocketAddr,
    /// Where the API link sends before anyone talks to it; "none" for nowhere.
    #[arg(long, default_value = "none")]
    api_peer: String,
    /// Seconds to keep trying to connect.
    #[arg(long, default_value_t = 10.0)]
    connect_timeout: f64,
    /// Take PX4 SITL's ports for this instance, as `px4 -i INSTANCE` would: connect to
    /// 4560 + INSTANCE, bind 14580 + INSTANCE, send to 14540 + INSTANCE.
    #[arg(long, conflicts_with_all = ["sim", "api_bind", "api_peer"], value_parser = clap::value_parser!(u16).range(0..=i64::from(rig::hil::px4::MAX_INSTANCE)))]
    instance: Option<u16>,
    /// Be a Pixhawk in HITL instead: the simulator API and the MAVLink API on this
    /// serial port.
    #[arg(long, conflicts_with_all = ["sim", "api_bind", "api_peer"])]
    serial: Option<PathBuf>,
    #[arg(long, default_value_t = 921_600)]
    baud: u32,
    /// Say HITL mode in the first HEARTBEAT (MAV_MODE_FLAG_HIL_ENABLED), as a board with
    /// SYS_HITL = 1 does.
    #[arg(long)]
    hitl: bool,
    /// Run the flight stack's clock this many seconds ahead of the simulator's, as a
    /// Pixhawk powered on before the run does (PX4 in HITL keeps its own clock).
    #[arg(long, default_value_t = 0.0)]
    clock_ahead_s: f64,
    /// Its MAVLink system id (MAV_SYS_ID; default: the world file's, or instance + 1
    /// with --instance, as PX4 SITL sets it).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=250))]
    system_id: Option<u8>,
    /// Stop at this many seconds of simulated time, closing the link without a word,
    /// as a flight stack that dies mid-flight (the same moment in every run).
    #[arg(long)]
    stop_after_sim_s: Option<f64>,
}

#[derive(Args)]
struct ServeArgs {
    /// The logs folder whose runs are listed (and where started runs go).
    #[arg(long, default_value = "logs")]
    logs: PathBuf,
    /// Where to listen; 127.0.0.1 keeps it on this machine.
    #[arg(long, default_value = "127.0.0.1:8080")]
    addr: SocketAddr,
    /// The token that starting or stopping a run needs (default: RIG_SERVE_TOKEN, or
    /// a random one, printed at start-up).
    #[arg(long)]
    token: Option<String>,
    /// The scenarios a browser may start.
    #[arg(long, default_value = "fixtures/scenarios")]
    scenarios: PathBuf,
    /// The agent to fly when a scenario names none (default: `agent` beside `rig`).
    #[arg(long)]
    agent: Option<PathBuf>,
}

#[derive(Args)]
struct ReviewArgs {
    /// The run's MCAP file.
    file: PathBuf,
    /// The report folder (default: beside the file, NAME-review/).
    #[arg(long)]
    out: Option<PathBuf>,
}

#[derive(Args)]
struct SweepArgs {
    /// The sweep file (TOML, `rig schema sweep`).
    #[arg(required_unless_present = "merge", conflicts_with = "merge")]
    file: Option<PathBuf>,
    /// Runs at once.
    #[arg(long, default_value_t = 2)]
    jobs: usize,
    /// Run only part K of N of the grid (every Nth run), e.g. 1/2 and 2/2 on two machines.
    #[arg(long)]
    shard: Option<String>,
    /// Where the runs, the cells' files, sweep.json and the tables go (default:
    /// logs/sweeps/<name>-<UTC time>[-shard-K-of-N]).
    #[arg(long)]
    out: Option<PathBuf>,
    /// Join the results (sweep.json) of these folders, the shards of one sweep.
    #[arg(long, num_args = 1..)]
    merge: Vec<PathBuf>,
    /// Print the table as JSON instead of Markdown.
    #[arg(long)]
    json: bool,
    /// The agent to fly when the base scenario names none (default: `agent` beside `rig`).
    #[arg(long)]
    agent: Option<PathBuf>,
}

#[derive(Args)]
struct BenchArgs {
    /// Simulated seconds of flight per figure.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
    /// Only the figures whose names contain one of these (comma-separated); the slow
    /// ones (`paper_table_1_jobs2_s`, minutes) run only when named.
    #[arg(long, value_delimiter = ',')]
    only: Vec<String>,
    /// Also write the figures as JSON to this file (for a later `--against`).
    #[arg(long)]
    save: Option<PathBuf>,
    /// Print each figure's ratio to the same figure in this saved result.
    #[arg(long)]
    against: Option<PathBuf>,
}

/// Why a command failed, which its exit status says: 2 for bad input or usage (a file,
/// a field, a flag), 1 for a failure at run time (I/O, a port in use, a peer gone).
enum Failure {
    BadInput(anyhow::Error),
    Runtime(anyhow::Error),
}
use Failure::{BadInput, Runtime};

impl Failure {
    /// The one place errors are sorted: the libraries' errors say whether they are the
    /// user's input; anything else (I/O, the OS) is a runtime failure.
    fn of(e: anyhow::Error) -> Self {
        let bad_input = if let Some(e) = e.downcast_ref::<rig::Error>() {
            e.is_bad_input()
        } else if let Some(e) = e.downcast_ref::<vision_contract::Error>() {
            matches!(e, vision_contract::Error::Toml { .. } | vision_contract::Error::Invalid { .. } | vision_contract::Error::Io { .. })
        } else {
            false
        };
        if bad_input {
            BadInput(e)
        } else {
            Runtime(e)
        }
    }
}

impl From<rig::Error> for Failure {
    fn from(e: rig::Error) -> Self {
        Self::of(e.into())
    }
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    // The vehicle's own account is the point of `rig vehicle`; elsewhere the record
    // holds it, and the terminal gets warnings only (RUST_LOG overrides).
    let default_level = if matches!(cli.command, Command::Vehicle(_)) { "info" } else { "warn" };
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| default_level.into()))
        .with_writer(std::io::stderr)
        .init();
    let result = match cli.command {
        Command::Vehicle(args) => run_vehicle(args),
        Command::Bench(args) => run_bench(args),
        Command::Run(args) => run_scenarios(args),
        Command::Eval(args) => run_eval(args),
        Command::Sweep(args) => run_sweep(args),
        Command::BenchTest(args) => run_bench_test(args),
        Command::Review(args) => run_review(args),
        Command::Serve(args) => run_serve(args),
        Command::Hil(args) => run_hil(args),
        Command::HilClient(args) => run_hil_client(args),
        Command::Render(args) => rig::camera::cli::run(&args).map(|()| ExitCode::SUCCESS).map_err(Failure::from),
        Command::Schema { name } => {
            use rig::record::topics::{schemas, Topic};
            let schema = match name.as_str() {
                "world" => Some(rig::config::world_schema()),
                "pad" => Some(vision_contract::pad::schema()),
                "camera" => Some(vision_contract::camera::schema()),
                "scenario" => Some(rig::scenario::schema()),
                "sweep" => Some(rig::sweep::schema()),
                other => Topic::from_name(other).map(|t| t.schema()).or_else(|| schemas().into_iter().find(|(n, _)| *n == other).map(|(_, s)| s)),
            };
            match schema {
                Some(schema) => {
                    println!("{}", serde_json::to_string_pretty(&schema).unwrap_or_default());
                    Ok(ExitCode::SUCCESS)
                }
                None => {
                    let topics: Vec<&str> = Topic::ALL.iter().map(|t| t.name()).collect();
                    let names: Vec<&str> = schemas().into_iter().map(|(n, _)| n).collect();
                    Err(BadInput(anyhow::anyhow!("schema {name:?}: expected world, pad, camera, scenario or sweep, a topic ({}) or a topic's schema ({})", topics.join(", "), names.join(", "))))
                }
            }
        }
    };
    match result {
        Ok(code) => code,
        Err(BadInput(e)) => {
            eprintln!("rig: error: {}", vision_contract::error::one_line(e.as_ref()));
            ExitCode::from(2)
        }
        Err(Runtime(e)) => {
            eprintln!("rig: error: {}", vision_contract::error::one_line(e.as_ref()));
            ExitCode::from(1)
        }
    }
}


/// The program `--agent` names, or the `agent` beside `rig`: a missing one (or a
/// folder) is refused before any run starts, not found out by each run in turn.
fn agent_program(flag: Option<&PathBuf>) -> Result<PathBuf, Failure> {
    match flag {
        Some(path) if path.is_dir() => Err(BadInput(anyhow::anyhow!("--agent {}: expected the agent program, but it is a folder", path.display()))),
        Some(path) if !path.is_file() => Err(BadInput(anyhow::anyhow!("--agent {}: expected the agent program, but there is no such file", path.display()))),
        Some(path) => Ok(path.clone()),
        None => Ok(default_agent()),
    }
}

fn parse_peer(text: &str, flag: &str) -> Result<Option<SocketAddr>, Failure> {
    if text == "none" {
        return Ok(None);
    }
    text.parse()
        .map(Some)
        .map_err(|e| BadInput(anyhow::anyhow!("--{flag} {text}: expected HOST:PORT or \"none\" ({e})")))
}

fn run_vehicle(args: VehicleArgs) -> Result<ExitCode, Failure> {
    if args.list_params {
        for e in rig::vehicle::params::ParamStore::default().entries() {
            println!("{} {:?}", e.name, e.value);
        }
        return Ok(ExitCode::SUCCESS);
    }
    let mut config = match &args.world {
        Some(path) => SimConfig::load(path).map_err(|e| Failure::of(e.into()))?,
        None => SimConfig::default(),
    };
    if let Some(speed) = args.wind_speed {
        if !(speed.is_finite() && (0.0..=60.0).contains(&speed)) {
            return Err(BadInput(anyhow::anyhow!("--wind-speed {speed}: expected 0 to 60 m/s")));
        }
        if !(args.wind_from.is_finite() && args.wind_from.abs() <= 360.0) {
            return Err(BadInput(anyhow::anyhow!("--wind-from {}: expected a bearing within +-360 degrees", args.wind_from)));
        }
        config.wind.steady = Some(SteadyWind { speed_mps: speed, from_deg: args.wind_from });
    }
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    if let Some(system) = args.system_id {
        config.vehicle.params.insert("MAV_SYS_ID".into(), f64::from(system));
    }
    if !(args.speed.is_finite() && args.speed > 0.0) {
        return Err(BadInput(anyhow::anyhow!("--speed {}: expected a positive factor", args.speed)));
    }
    // Without --duration it runs until Ctrl-C; a given one that is not a positive
    // number stopped it at once with exit 0.
    if let Some(duration) = args.duration.filter(|d| !(d.is_finite() && *d > 0.0)) {
        return Err(BadInput(anyhow::anyhow!("--duration {duration}: expected a positive number of simulated seconds")));
    }
    let links = vec![
        UdpLinkConfig { name: "api".into(), bind: args.api_bind, peer: parse_peer(&args.api_peer, "api-peer")?, profile: LinkProfile::Onboard },
        UdpLinkConfig { name: "gcs".into(), bind: args.gcs_bind, peer: parse_peer(&args.gcs_peer, "gcs-peer")?, profile: LinkProfile::Normal },
    ];
    let profiles: Vec<LinkProfile> = links.iter().map(|l| l.profile).collect();
    let vehicle = BuiltinVehicle::new(&config, &profiles).map_err(|e| Failure::of(e.into()))?;
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| Failure::of(e.into()))?;
    runtime.block_on(async move {
        let sockets = udp::bind_links(&links).await.map_err(|e| Failure::of(e.into()))?;
        for ((_, local), link) in sockets.iter().zip(&links) {
            // Machine-readable: tests and scripts read the bound ports from here.
            println!("link {} {} -> {}", link.name, local, link.peer.map_or("none".into(), |p| p.to_string()));
        }
        let cancel = CancellationToken::new();
        spawn_signal_handler(cancel.clone());
        let options = ServeOptions { speed: args.speed, duration_s: args.duration };
        let summary = udp::serve(vehicle, &links, sockets, &options, cancel)
            .await
            .context("serving the vehicle")
            .map_err(Failure::of)?;
        println!(
            "stopped at {:.3} s simulated: {} frames in ({} unparsed), {} datagrams out",
            summary.sim_time_s, summary.frames_received, summary.frames_unparsed, summary.datagrams_sent
        );
        Ok(ExitCode::SUCCESS)
    })
}

fn default_agent() -> PathBuf {
    std::env::current_exe().ok().and_then(|p| p.parent().map(|d| d.join("agent"))).unwrap_or_else(|| PathBuf::from("agent"))
}

fn report_evaluations(evaluations: &[rig::eval::Evaluation], json: bool, junit: Option<&PathBuf>) -> Result<ExitCode, Failure> {
    if json {
        println!("{}", serde_json::to_string_pretty(evaluations).unwrap_or_default());
    } else {
        print!("{}", rig::eval::table(evaluations));
        let passed = evaluations.iter().filter(|e| e.verdict.passed).count();
        println!("{passed} passed, {} failed", evaluations.len() - passed);
    }
    if let Some(path) = junit {
        let xml = rig::junit::report(evaluations, std::time::SystemTime::now()).map_err(|e| Runtime(e.into()))?;
        // Whole or not at all: a CI step never reads a half-written report.
        let partial = path.with_extension("xml.partial");
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|e| Runtime(anyhow::anyhow!("{}: {e}", dir.display())))?;
        }
        std::fs::write(&partial, xml).and_then(|()| std::fs::rename(&partial, path)).map_err(|e| Runtime(anyhow::anyhow!("{}: {e}", path.display())))?;
    }
    Ok(if evaluations.iter().all(|e| e.verdict.passed) { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

fn run_scenarios(args: RunArgs) -> Result<ExitCode, Failure> {
    if args.jobs == 0 {
        return Err(BadInput(anyhow::anyhow!("--jobs 0: expected at least 1")));
    }
    let paths = rig::run::collect(&args.scenarios)?;
    // Every file, and every file each names, is read and checked before anything starts.
    let mut runs = Vec::new();
    for p in &paths {
        runs.push(rig::run::PreparedRun::load(p)?);
    }
    if let Some(f) = &args.filter {
        runs.retain(|r| r.file.scenario.name.contains(f.as_str()) || r.file.scenario.tags.iter().any(|t| t.contains(f.as_str())));
    }
    if runs.is_empty() {
        return Err(BadInput(anyhow::anyhow!("no scenario to run{}", args.filter.as_ref().map_or(String::new(), |f| format!(" matches --filter {f}")))));
    }
    rig::run::check_logs_dir(&args.logs, "--logs")?;
    if let Some(junit) = &args.junit {
        rig::run::check_output_file(junit, "--junit")?;
    }
    let options = rig::run::RunOptions { logs_dir: args.logs.clone(), realtime: args.realtime, gcs: args.gcs, default_agent: agent_program(args.agent.as_ref())?, tap: None };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| Runtime(e.into()))?;
    let outcomes = runtime.block_on(async {
        let cancel = CancellationToken::new();
        spawn_signal_handler(cancel.clone());
        rig::run::run_many(runs.into_iter().map(|r| ((), r, None)).collect(), &options, args.jobs, cancel).await
    });
    let not_run = outcomes.iter().filter(|(_, o)| o.is_none()).count();
    let evaluations: Vec<rig::eval::Evaluation> = outcomes.into_iter().filter_map(|(_, o)| o).collect();
    if args.review {
        for e in evaluations.iter().filter(|e| e.file.extension().is_some_and(|x| x == "mcap") && e.file.is_file()) {
            // A report that cannot be made does not change the verdict; say so.
            match rig::review::review(&e.file, None, None) {
                Ok(report) => eprintln!("rig: report {}", report.index.display()),
                Err(err) => eprintln!("rig: no report for {}: {err}", e.file.display()),
            }
        }
    }
    let code = report_evaluations(&evaluations, args.json, args.junit.as_ref())?;
    if not_run > 0 {
        // Stopped by a signal: the queue's runs never started and have no record.
        if !args.json {
            println!("{not_run} not run (interrupted)");
        }
        eprintln!("rig: interrupted: {not_run} of {} runs not run", evaluations.len() + not_run);
        return Ok(ExitCode::from(1));
    }
    Ok(code)
}

fn run_bench_test(args: BenchTestArgs) -> Result<ExitCode, Failure> {
    if args.baud == 0 {
        return Err(BadInput(anyhow::anyhow!("--baud 0: expected a baud rate such as 921600")));
    }
    if !args.serial.exists() {
        return Err(BadInput(anyhow::anyhow!("--serial {}: no such device", args.serial.display())));
    }
    rig::run::check_logs_dir(&args.logs, "--logs")?;
    if let Some(junit) = &args.junit {
        rig::run::check_output_file(junit, "--junit")?;
    }
    let mut runs = rig::run::steps::suite::pixhawk_suite(&args.serial, args.baud, true, &args.logs.join("bench-suite"))?;
    if let Some(f) = &args.filter {
        runs.retain(|r| r.file.scenario.name.contains(f.as_str()) || r.file.scenario.tags.iter().any(|t| t.contains(f.as_str())));
    }
    if runs.is_empty() {
        return Err(BadInput(anyhow::anyhow!("no bench scenario matches --filter {}", args.filter.unwrap_or_default())));
    }
    let options = rig::run::RunOptions { logs_dir: args.logs.clone(), realtime: true, gcs: None, default_agent: default_agent(), tap: None };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| Runtime(e.into()))?;
    let outcomes = runtime.block_on(async {
        let cancel = CancellationToken::new();
        spawn_signal_handler(cancel.clone());
        // One board: one scenario at a time.
        rig::run::run_many(runs.into_iter().map(|r| ((), r, None)).collect(), &options, 1, cancel).await
    });
    let not_run = outcomes.iter().filter(|(_, o)| o.is_none()).count();
    let evaluations: Vec<rig::eval::Evaluation> = outcomes.into_iter().filter_map(|(_, o)| o).collect();
    let code = report_evaluations(&evaluations, args.json, args.junit.as_ref())?;
    if not_run > 0 {
        eprintln!("rig: interrupted: {not_run} of {} bench scenarios not run", evaluations.len() + not_run);
        return Ok(ExitCode::from(1));
    }
    Ok(code)
}

fn write_tables(dir: &std::path::Path, results: &rig::sweep::table::Results) -> Result<rig::sweep::table::Table, Failure> {
    let table = rig::sweep::table::table(results);
    let write = |name: &str, text: String| {
        let path = dir.join(name);
        std::fs::write(&path, text).map_err(|e| Runtime(anyhow::anyhow!("{}: {e}", path.display())))
    };
    std::fs::create_dir_all(dir).map_err(|e| Runtime(anyhow::anyhow!("{}: {e}", dir.display())))?;
    write("sweep.json", serde_json::to_string_pretty(results).unwrap_or_default())?;
    write("table.md", table.markdown())?;
    write("table.csv", table.csv())?;
    write("table.json", table.json())?;
    Ok(table)
}

fn run_sweep(args: SweepArgs) -> Result<ExitCode, Failure> {
    use rig::sweep::table::{merge, Results, RunResult};
    if !args.merge.is_empty() {
        let mut parts = Vec::new();
        for dir in &args.merge {
            let path = dir.join("sweep.json");
            let text = std::fs::read_to_string(&path).map_err(|e| BadInput(anyhow::anyhow!("{}: {e} (expected the folder of a `rig sweep` run)", path.display())))?;
            let results: Results = serde_json::from_str(&text).map_err(|e| BadInput(anyhow::anyhow!("{}: not a sweep's results: {e}", path.display())))?;
            parts.push((dir.clone(), results));
        }
        let merged = merge(parts).map_err(|e| BadInput(anyhow::anyhow!(e)))?;
        let table = match &args.out {
            // The merged runs' paths are their parts' folders joined to their own.
            Some(out) => write_tables(out, &merged)?,
            None => rig::sweep::table::table(&merged),
        };
        print!("{}", if args.json { table.json() + "\n" } else { table.markdown() });
        let complete = merged.missing() == 0 && merged.runs.iter().all(|r| r.complete);
        if merged.missing() > 0 {
            eprintln!("rig: {} runs of the grid are missing from the parts given", merged.missing());
        }
        return Ok(if complete { ExitCode::SUCCESS } else { ExitCode::from(1) });
    }
    let Some(file) = &args.file else { return Err(BadInput(anyhow::anyhow!("a sweep file, or --merge DIR..."))) };
    let sweep = rig::sweep::Sweep::load(file).map_err(|e| Failure::of(e.into()))?;
    let shard = match &args.shard {
        Some(text) => Some(rig::sweep::parse_shard(text).ok_or_else(|| BadInput(anyhow::anyhow!("--shard {text}: expected K/N with 1 <= K <= N, e.g. 1/2")))?),
        None => None,
    };
    if args.jobs == 0 {
        return Err(BadInput(anyhow::anyhow!("--jobs 0: expected at least 1")));
    }
    let out = args.out.clone().unwrap_or_else(|| {
        let time = humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string().replace(':', "");
        let shard = shard.map_or(String::new(), |(k, n)| format!("-shard-{k}-of-{n}"));
        PathBuf::from("logs/sweeps").join(format!("{}-{time}{shard}", sweep.spec.name))
    });
    // Every cell is made and checked, with every file it names, before anything runs;
    // a bad one leaves no folder the sweep made.
    rig::run::check_logs_dir(&out, "--out")?;
    let agent = agent_program(args.agent.as_ref())?;
    let made_out = !out.exists();
    // Into a folder that exists already, a bad cell leaves no `cells/` it made there.
    let made_cells = !out.join("cells").exists();
    let prepared: Result<Vec<Vec<rig::run::PreparedRun>>, rig::Error> = (0..sweep.cells.len())
        .map(|cell| sweep.materialize(cell, &out)?.into_iter().map(rig::run::PreparedRun::prepare).collect())
        .collect();
    let cell_files = match prepared {
        Ok(c) => c,
        Err(e) => {
            if made_out {
                let _ = std::fs::remove_dir_all(&out);
            } else if made_cells {
                let _ = std::fs::remove_dir_all(out.join("cells"));
            }
            return Err(e.into());
        }
    };
    let ids = match shard {
        Some((k, n)) => sweep.shard(k, n),
        None => sweep.runs(),
    };
    let runs: Vec<_> = ids
        .iter()
        .map(|id| {
            let index = sweep.seeds.iter().position(|s| *s == id.seed).unwrap_or(0);
            let mcap = out.join("runs").join(format!("{}-seed{}.mcap", sweep.cell_name(id.cell), id.seed));
            (*id, cell_files[id.cell][index].clone(), Some(mcap))
        })
        .collect();
    eprintln!("rig: sweep {}: {} cells x {} seeds; {} runs here, {} at once; into {}", sweep.spec.name, sweep.cells.len(), sweep.seeds.len(), runs.len(), args.jobs, out.display());
    let options = rig::run::RunOptions { logs_dir: out.join("runs"), realtime: false, gcs: None, default_agent: agent, tap: None };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| Failure::of(e.into()))?;
    let started = std::time::Instant::now();
    let outcomes = runtime.block_on(async {
        let cancel = CancellationToken::new();
        spawn_signal_handler(cancel.clone());
        rig::run::run_many(runs, &options, args.jobs, cancel).await
    });
    let not_run = outcomes.iter().filter(|(_, o)| o.is_none()).count();
    let results = Results {
        sweep: sweep.spec.name.clone(),
        digest: sweep.digest.clone(),
        shard,
        labels: sweep.settings.iter().map(|s| s.label.clone()).collect(),
        paths: sweep.settings.iter().map(|s| s.path.clone()).collect(),
        cells: sweep.cells.clone(),
        seeds: sweep.seeds.clone(),
        metrics: sweep.spec.metrics.clone(),
        reference: sweep.reference_column(),
        // Each result under its own run id; runs a signal kept from starting are left out.
        runs: outcomes
            .iter()
            .filter_map(|(id, e)| e.as_ref().map(|e| (id, e)))
            .map(|(id, e)| {
                let file = e.file.strip_prefix(&out).unwrap_or(&e.file).display().to_string();
                RunResult::new(id.cell, id.seed, file, &e.metrics, e.verdict.passed, e.verdict.failures.clone())
            })
            .collect(),
    };
    let table = write_tables(&out, &results)?;
    print!("{}", if args.json { table.json() + "\n" } else { table.markdown() });
    eprintln!("rig: {} runs in {:.1} s; tables in {}", results.runs.len(), started.elapsed().as_secs_f64(), out.display());
    let incomplete: Vec<&RunResult> = results.runs.iter().filter(|r| !r.complete).collect();
    for r in &incomplete {
        eprintln!("rig: {}: {}", r.file, r.failures.join("; "));
    }
    if not_run > 0 {
        eprintln!("rig: interrupted: {not_run} of {} runs not run", ids.len());
    }
    Ok(if incomplete.is_empty() && not_run == 0 { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

fn run_serve(args: ServeArgs) -> Result<ExitCode, Failure> {
    use rand::Rng;
    let token = args.token.clone().or_else(|| std::env::var("RIG_SERVE_TOKEN").ok()).unwrap_or_else(|| {
        let mut rng = rand::rng();
        (0..32).map(|_| format!("{:x}", rng.random_range(0..16u8))).collect()
    });
    if token.len() < 8 {
        return Err(BadInput(anyhow::anyhow!("--token: expected at least 8 characters")));
    }
    if !args.scenarios.is_dir() {
        return Err(BadInput(anyhow::anyhow!("--scenarios {}: expected a folder of scenario files", args.scenarios.display())));
    }
    rig::run::check_logs_dir(&args.logs, "--logs")?;
    let agent = agent_program(args.agent.as_ref())?;
    let config = rig::serve::ServeConfig { logs: args.logs, addr: args.addr, token: token.clone(), scenarios: args.scenarios, agent };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| Failure::of(e.into()))?;
    runtime.block_on(async {
        let cancel = CancellationToken::new();
        spawn_signal_handler(cancel.clone());
        println!("token {token}");
        rig::serve::serve(config, cancel).await.map_err(|e| Failure::of(e.into()))
    })?;
    Ok(ExitCode::SUCCESS)
}

fn run_hil(args: HilArgs) -> Result<ExitCode, Failure> {
    use rig::hil::stream::{HilEnd, HilOptions, HilReport};
    let config = match &args.world {
        Some(path) => SimConfig::load(path).map_err(|e| Failure::of(e.into()))?,
        None => SimConfig::default(),
    };
    for (flag, v) in [("duration", args.duration), ("connect-timeout", args.connect_timeout), ("reply-timeout", args.reply_timeout)] {
        if !(v.is_finite() && v > 0.0) {
            return Err(BadInput(anyhow::anyhow!("--{flag} {v}: expected a positive number of seconds")));
        }
    }
    // The PX4 to start is the user's input: a missing one is refused before the record
    // is made, not found out after the connect timeout.
    let px4_bin = match (&args.px4, args.px4_from_env) {
        (Some(p), _) => Some(p.clone()),
        (None, true) => Some(std::env::var_os("PX4_SITL_BIN").map(PathBuf::from).ok_or_else(|| BadInput(anyhow::anyhow!("--px4-from-env: expected PX4_SITL_BIN to name the px4 binary, but it is not set")))?),
        (None, false) => None,
    };
    if let Some(bin) = px4_bin.as_ref().filter(|b| !b.is_file()) {
        let flag = if args.px4.is_some() { "--px4" } else { "PX4_SITL_BIN" };
        let found = if bin.is_dir() { "it is a folder" } else { "there is no such file" };
        return Err(BadInput(anyhow::anyhow!("{flag} {}: expected the px4 binary (build/px4_sitl_default/bin/px4), but {found}", bin.display())));
    }
    let mut sim = rig::hil::HilSimulator::new(&config, &rig::sensors::SensorConfig::default()).map_err(|e| Failure::of(e.into()))?;
    let out = args.out.clone().unwrap_or_else(|| {
        let time = humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string().replace(':', "");
        PathBuf::from("logs").join(format!("hil-{time}.mcap"))
    });
    // An earlier record is never overwritten.
    if out.is_dir() {
        return Err(BadInput(anyhow::anyhow!("--out {}: expected the record's file name, but it is a folder", out.display())));
    }
    if out.exists() {
        return Err(BadInput(anyhow::anyhow!("--out {}: expected a new file, but it exists (an earlier record is not overwritten)", out.display())));
    }
    let mut metadata = std::collections::BTreeMap::new();
    metadata.insert("scenario".to_string(), "hil".to_string());
    metadata.insert("backend".to_string(), if args.serial.is_some() { "pixhawk" } else { "px4-sitl" }.to_string());
    metadata.insert("seed".to_string(), config.seed.to_string());
    metadata.insert("start_time_utc".to_string(), humantime::format_rfc3339_seconds(std::time::SystemTime::now()).to_string());
    metadata.insert("rig_version".to_string(), env!("CARGO_PKG_VERSION").to_string());
    let mut rec = rig::record::Recorder::create(&out, metadata).map_err(|e| Failure::of(e.into()))?;
    let paced = args.serial.is_some() || args.realtime;
    let options = HilOptions {
        duration_s: args.duration,
        paced,
        reply_timeout: std::time::Duration::from_secs_f64(args.reply_timeout),
        link_bits_per_s: if args.serial.is_some() { u64::from(args.baud) } else { 0 },
        require_hitl: args.serial.is_some() && !args.no_hitl_check,
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| Failure::of(e.into()))?;
    let report: anyhow::Result<HilReport> = runtime.block_on(async {
        let cancel = CancellationToken::new();
        spawn_signal_handler(cancel.clone());
        let never = |detail: String| HilReport { end: HilEnd::Px4NeverConnected, detail, sim_time_s: 0.0, wall_s: args.connect_timeout, stats: Default::default(), bytes_out: 0, bytes_in: 0, overruns: 0, max_overrun_us: 0, link_load: None };
        if let Some(path) = &args.serial {
            use tokio_serial::SerialPortBuilderExt;
            let port = tokio_serial::new(path.to_string_lossy(), args.baud).open_native_async().with_context(|| format!("{}: cannot open the serial port", path.display()))?;
            println!("serial {} {}", path.display(), args.baud);
            return Ok(rig::hil::stream::run(&mut sim, port, &options, &mut rec, cancel).await?);
        }
        let listen = match &px4_bin {
            Some(_) => SocketAddr::from(([127, 0, 0, 1], 4560 + args.instance)),
            None => args.listen,
        };
        let listener = tokio::net::TcpListener::bind(listen).await.with_context(|| format!("the simulator port {listen}"))?;
        println!("listening {}", listener.local_addr()?);
        let (console_tx, mut console) = tokio::sync::mpsc::unbounded_channel::<String>();
        let timeout = std::time::Duration::from_secs_f64(args.connect_timeout);
        let (mut px4, stream) = match &px4_bin {
            Some(bin) => match rig::hil::px4::start_connected(bin, args.instance, &rig::hil::px4::working_dir(&out), &[], &listener, timeout, console_tx, &cancel).await {
                rig::hil::px4::Started::Connected { process, stream } => (Some(process), stream),
                rig::hil::px4::Started::Failed { detail, .. } => {
                    while let Ok(line) = console.try_recv() {
                        rig::hil::stream::record_console(&mut rec, 0, &line)?;
                    }
                    return Ok(never(detail));
                }
            },
            None => {
                let accepted = tokio::select! {
                    a = listener.accept() => Some(a?),
                    _ = tokio::time::sleep(timeout) => None,
                    _ = cancel.cancelled() => None,
                };
                match accepted {
                    Some((stream, _)) => {
                        stream.set_nodelay(true)?;
                        (None, stream)
                    }
                    None => return Ok(never(format!("PX4 did not connect to {listen} within {} s", args.connect_timeout))),
                }
            }
        };
        tracing::info!("PX4 connected from {}", stream.peer_addr().map_or("?".into(), |a| a.to_string()));
        let mut report = rig::hil::stream::run_with_console(&mut sim, stream, &options, &mut rec, Some(&mut console), cancel).await?;
        if let Some(p) = px4.as_mut() {
            // PX4 gone by itself says how; otherwise it is stopped now, the run over.
            // The link is closed now, by PX4 or by the rig: PX4 is given time to exit
            // by itself (the close can reach the rig before PX4's exit does) and to say
            // its last words, before it is stopped.
            let grace = if report.end == HilEnd::Px4Disconnected { rig::hil::px4::EXIT_AFTER_CLOSE_GRACE } else { rig::hil::px4::EXIT_AFTER_RIG_CLOSE_GRACE };
            if let Some(status) = p.exit_status_within(grace).await {
                report.detail = format!("{} (PX4 {status})", report.detail);
            }
            p.stop().await;
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            // PX4's last words never before what is written (f64 seconds times 1e9
            // rounded 1 ns below the last /mavlink message of an interrupted run).
            let t_ns = (((report.sim_time_s * 1e6).round() as u64) * 1000).max(rec.last_time_ns());
            while let Ok(line) = console.try_recv() {
                rig::hil::stream::record_console(&mut rec, t_ns, &line)?;
            }
        }
        Ok(report)
    });
    let report = match report {
        Ok(r) => r,
        Err(e) => {
            let _ = rec.finish();
            return Err(Failure::of(e));
        }
    };
    rig::hil::stream::record_end(&mut rec, &report).map_err(|e| Failure::of(e.into()))?;
    let path = rec.finish().map_err(|e| Failure::of(e.into()))?;
    let s = &report.stats;
    println!(
        "ended {}: {} ({:.2} s simulated in {:.2} s; {} HIL_SENSOR, {} HIL_GPS, {} HIL_STATE_QUATERNION sent; {} HIL_ACTUATOR_CONTROLS received, {} out of step; {} overruns{}) {}",
        serde_json::to_value(report.end).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default(),
        report.detail,
        report.sim_time_s,
        report.wall_s,
        s.sensors_sent,
        s.gps_sent,
        s.states_sent,
        s.actuators_received,
        s.actuators_out_of_step,
        report.overruns,
        report.link_load.map_or(String::new(), |l| format!(", serial link load {:.1}%", l * 100.0)),
        path.display()
    );
    Ok(if report.end == HilEnd::DurationReached { ExitCode::SUCCESS } else { ExitCode::from(1) })
}

fn run_hil_client(args: HilClientArgs) -> Result<ExitCode, Failure> {
    let mut config = match &args.world {
        Some(path) => SimConfig::load(path).map_err(|e| Failure::of(e.into()))?,
        None => SimConfig::default(),
    };
    // PX4 SITL's rcS sets MAV_SYS_ID to instance + 1 over any saved value.
    if let Some(system) = args.system_id.map(u16::from).or(args.instance.map(|i| i + 1)) {
        config.vehicle.params.insert("MAV_SYS_ID".into(), f64::from(system));
    }
    let params = config.vehicle.param_store().map_err(|e| Failure::of(e.into()))?;
    let autopilot = rig::vehicle::autopilot::Autopilot::new(&rig::world::multicopter::Airframe::iris(), params, config.vehicle.home, &[LinkProfile::Onboard]);
    let mut client = rig::hil::client::HilClient::new(autopilot, config.vehicle.home);
    if !(args.clock_ahead_s.is_finite() && args.clock_ahead_s >= 0.0) {
        return Err(BadInput(anyhow::anyhow!("--clock-ahead-s {}: expected seconds, 0 or more", args.clock_ahead_s)));
    }
    client.clock_offset_us = (args.clock_ahead_s * 1e6) as u64;
    if let Some(stop) = args.stop_after_sim_s {
        if !(stop.is_finite() && stop > 0.0) {
            return Err(BadInput(anyhow::anyhow!("--stop-after-sim-s {stop}: expected seconds above 0")));
        }
        client.stop_after_us = Some((stop * 1e6) as u64);
    }
    let mut args = args;
    let mut first_peer = parse_peer(&args.api_peer, "api-peer")?;
    if let Some(i) = args.instance {
        use rig::hil::px4::{localhost, OFFBOARD_LOCAL_PORT, OFFBOARD_PEER_PORT, SIMULATOR_PORT};
        (args.sim, args.api_bind, first_peer) = (localhost(SIMULATOR_PORT + i), localhost(OFFBOARD_LOCAL_PORT + i), Some(localhost(OFFBOARD_PEER_PORT + i)));
    }
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| Failure::of(e.into()))?;
    runtime.block_on(async move {
        let cancel = CancellationToken::new();
        spawn_signal_handler(cancel.clone());
        if let Some(path) = &args.serial {
            // A Pixhawk in HITL: the simulator API and the flight stack's MAVLink on one link.
            use tokio_serial::SerialPortBuilderExt;
            let port = tokio_serial::new(path.to_string_lossy(), args.baud).open_native_async().with_context(|| format!("--serial {}: cannot open the serial port", path.display())).map_err(BadInput)?;
            println!("connected {}", path.display());
            rig::hil::client::run(&mut client, port, None, args.hitl, cancel).await.map_err(|e| Failure::of(e.into()))?;
            println!("stopped");
            return Ok(ExitCode::SUCCESS);
        }
        let api = tokio::net::UdpSocket::bind(args.api_bind).await.with_context(|| format!("--api-bind {}", args.api_bind)).map_err(Runtime)?;
        println!("link api {} -> {}", api.local_addr().map_err(|e| Failure::of(e.into()))?, first_peer.map_or("none".into(), |p| p.to_string()));
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs_f64(args.connect_timeout);
        let sim = loop {
            match tokio::net::TcpStream::connect(args.sim).await {
                Ok(s) => break s,
                Err(e) if std::time::Instant::now() > deadline => return Err(Runtime(anyhow::anyhow!("--sim {}: no simulator there within {} s ({e})", args.sim, args.connect_timeout))),
                Err(_) => tokio::time::sleep(std::time::Duration::from_millis(1)).await,
            }
        };
        sim.set_nodelay(true).map_err(|e| Failure::of(e.into()))?;
        println!("connected {}", args.sim);
        rig::hil::client::run(&mut client, sim, Some((api, first_peer)), args.hitl, cancel).await.map_err(|e| Failure::of(e.into()))?;
        if client.stopped {
            println!("stopped at {} s of simulated time, as --stop-after-sim-s said", args.stop_after_sim_s.unwrap_or_default());
        } else {
            println!("stopped");
        }
        Ok(ExitCode::SUCCESS)
    })
}

fn run_review(args: ReviewArgs) -> Result<ExitCode, Failure> {
    if let Some(out) = args.out.as_ref().filter(|o| o.exists() && !o.is_dir()) {
        return Err(BadInput(anyhow::anyhow!("--out {}: expected a folder for the report, but it is a file", out.display())));
    }
    let report = rig::review::review(&args.file, args.out.as_deref(), None).map_err(|e| record_input(&args.file, e))?;
    let e = &report.evaluation;
    let verdict = if report.cut_short { "CUT SHORT" } else if e.verdict.passed { "PASS" } else { "FAIL" };
    println!("{} {verdict}: {}", e.scenario, report.index.display());
    Ok(ExitCode::SUCCESS)
}

/// A record named on the command line that cannot be read is the user's input (2);
/// a report that cannot be written is a runtime failure (1).
fn record_input(file: &std::path::Path, e: rig::Error) -> Failure {
    match &e {
        rig::Error::Record { path, .. } | rig::Error::Io { path, .. } if path == file => BadInput(e.into()),
        _ => Failure::of(e.into()),
    }
}

fn run_eval(args: EvalArgs) -> Result<ExitCode, Failure> {
    let scenario = match &args.scenario {
        Some(p) => Some(rig::scenario::Scenario::load(p).map_err(|e| Failure::of(e.into()))?),
        None => None,
    };
    if let Some(junit) = &args.junit {
        rig::run::check_output_file(junit, "--junit")?;
    }
    // Each file on its own: a damaged or unreadable one is named on stderr and the
    // others are still judged; any bad file makes the status 2.
    let mut evaluations = Vec::new();
    let (mut bad, mut runtime_failures) = (0, 0);
    for f in &args.files {
        match rig::eval::evaluate(f, scenario.as_ref()) {
            Ok(e) => evaluations.push(e),
            // A record that cannot be read is named and the others still judged.
            Err(e) => match record_input(f, e) {
                BadInput(e) => {
                    eprintln!("rig: error: {}", vision_contract::error::one_line(e.as_ref()));
                    bad += 1;
                }
                Runtime(e) => {
                    eprintln!("rig: error: {}", vision_contract::error::one_line(e.as_ref()));
                    runtime_failures += 1;
                }
            },
        }
    }
    let judged = report_evaluations(&evaluations, args.json, args.junit.as_ref())?;
    if bad + runtime_failures > 0 {
        eprintln!("rig: {} of {} files could not be evaluated", bad + runtime_failures, args.files.len());
        return Ok(ExitCode::from(if bad > 0 { 2 } else { 1 }));
    }
    Ok(judged)
}

/// Ctrl-C and SIGTERM both cancel the one token every task watches.
fn spawn_signal_handler(cancel: CancellationToken) {
    tokio::spawn(async move {
        let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
        tokio::select! {
            _ = tokio::signal::ctrl_c() => {}
            _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending().await } } => {}
        }
        cancel.cancel();
    });
}

fn run_bench(args: BenchArgs) -> Result<ExitCode, Failure> {
    use rig::bench::suite::{BenchContext, Saved};
    if let Some(pattern) = args.only.iter().find(|p| !rig::bench::suite::figure_names().any(|n| n.contains(p.as_str()))) {
        let names: Vec<_> = rig::bench::suite::figure_names().collect();
        return Err(BadInput(anyhow::anyhow!("--only {pattern}: no figure's name contains it; expected part of one of {}", names.join(", "))));
    }
    if let Some(pattern) = args.only.iter().find(|p| p.trim().is_empty()) {
        return Err(BadInput(anyhow::anyhow!("--only {pattern:?}: expected part of a figure's name, not an empty one (which every name contains)")));
    }
    if !(args.seconds.is_finite() && args.seconds > 0.0) {
        return Err(BadInput(anyhow::anyhow!("--seconds {}: expected a positive number of simulated seconds", args.seconds)));
    }
    if let Some(save) = &args.save {
        rig::run::check_output_file(save, "--save")?;
    }
    // A bad --against file is refused before anything is measured.
    let against = args.against.as_deref().map(Saved::load).transpose().map_err(|e| Failure::of(e.into()))?;
    let context = BenchContext {
        fixtures: fixtures_dir(),
        agent: default_agent(),
        rig: std::env::current_exe().map_err(|e| Failure::of(e.into()))?,
        logs: std::env::temp_dir().join(format!("rig-bench-{}", std::process::id())),
        seconds: args.seconds,
    };
    let lines = rig::bench::suite::run(&context, &args.only, |line| match &against {
        Some(saved) => println!("{}", saved.compare(line)),
        None => println!("{line}"),
    })
    .map_err(|e| Failure::of(e.into()))?;
    if let Some(path) = &args.save {
        Saved::of(&lines).write(path).map_err(|e| Failure::of(e.into()))?;
    }
    Ok(ExitCode::SUCCESS)
}

/// The repository's fixtures: next to the binary's workspace, or RIG_FIXTURES.
fn fixtures_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("RIG_FIXTURES") {
        return PathBuf::from(dir);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures")
}
