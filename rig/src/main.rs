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
    /// Fly the agent against the built-in vehicle in lockstep, with rendered frames, and
    /// print what happened as JSON (the scenario runner's engine, without a scenario).
    Fly(FlyArgs),
    /// Print the JSON Schema of a file format (the copies in schemas/ are checked current).
    Schema {
        /// Which format.
        #[arg(value_parser = ["world", "pad", "camera"])]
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
}

use rig::camera::cli::RenderArgs;

#[derive(Args)]
struct FlyArgs {
    /// World file (TOML): seed, [vehicle], [wind], [platform].
    #[arg(long)]
    world: Option<PathBuf>,
    #[arg(long)]
    pad: PathBuf,
    #[arg(long)]
    camera: PathBuf,
    /// The agent's executable.
    #[arg(long)]
    agent: PathBuf,
    /// The agent's configuration file.
    #[arg(long)]
    agent_config: Option<PathBuf>,
    /// Simulated seconds at most.
    #[arg(long, default_value_t = 60.0)]
    duration: f64,
    #[arg(long, value_enum, default_value_t = rig::camera::render::LightingPreset::Sunny)]
    lighting: rig::camera::render::LightingPreset,
    #[arg(long, default_value_t = 0.0)]
    noise: f64,
    /// Folder for the agent's log.
    #[arg(long, default_value = "logs/fly")]
    out_dir: PathBuf,
}

#[derive(Args)]
struct BenchArgs {
    /// Simulated seconds of flight per figure.
    #[arg(long, default_value_t = 60.0)]
    seconds: f64,
}

/// Input errors exit with status 2; everything else with 1.
struct BadInput(anyhow::Error);

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .init();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    let result = match cli.command {
        Command::Vehicle(args) => run_vehicle(args),
        Command::Bench(args) => run_bench(args).map_err(BadInput),
        Command::Fly(args) => run_fly(args),
        Command::Render(args) => rig::camera::cli::run(&args).map(|()| ExitCode::SUCCESS).map_err(BadInput),
        Command::Schema { name } => {
            let schema = match name.as_str() {
                "pad" => vision_contract::pad::schema(),
                "camera" => vision_contract::camera::schema(),
                _ => rig::config::world_schema(),
            };
            println!("{}", serde_json::to_string_pretty(&schema).unwrap_or_default());
            Ok(ExitCode::SUCCESS)
        }
    };
    match result {
        Ok(code) => code,
        Err(BadInput(e)) => {
            eprintln!("rig: error: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn parse_peer(text: &str, flag: &str) -> Result<Option<SocketAddr>, BadInput> {
    if text == "none" {
        return Ok(None);
    }
    text.parse()
        .map(Some)
        .map_err(|e| BadInput(anyhow::anyhow!("--{flag} {text}: expected HOST:PORT or \"none\" ({e})")))
}

fn run_vehicle(args: VehicleArgs) -> Result<ExitCode, BadInput> {
    if args.list_params {
        for e in rig::vehicle::params::ParamStore::default().entries() {
            println!("{} {:?}", e.name, e.value);
        }
        return Ok(ExitCode::SUCCESS);
    }
    let mut config = match &args.world {
        Some(path) => SimConfig::load(path).map_err(|e| BadInput(e.into()))?,
        None => SimConfig::default(),
    };
    if let Some(speed) = args.wind_speed {
        if !(speed.is_finite() && (0.0..=60.0).contains(&speed)) {
            return Err(BadInput(anyhow::anyhow!("--wind-speed {speed}: expected 0 to 60 m/s")));
        }
        config.wind.steady = Some(SteadyWind { speed_mps: speed, from_deg: args.wind_from });
    }
    if let Some(seed) = args.seed {
        config.seed = seed;
    }
    if !(args.speed.is_finite() && args.speed > 0.0) {
        return Err(BadInput(anyhow::anyhow!("--speed {}: expected a positive factor", args.speed)));
    }
    let links = vec![
        UdpLinkConfig { name: "api".into(), bind: args.api_bind, peer: parse_peer(&args.api_peer, "api-peer")?, profile: LinkProfile::Onboard },
        UdpLinkConfig { name: "gcs".into(), bind: args.gcs_bind, peer: parse_peer(&args.gcs_peer, "gcs-peer")?, profile: LinkProfile::Normal },
    ];
    let profiles: Vec<LinkProfile> = links.iter().map(|l| l.profile).collect();
    let vehicle = BuiltinVehicle::new(&config, &profiles).map_err(|e| BadInput(e.into()))?;
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build().map_err(|e| BadInput(e.into()))?;
    runtime.block_on(async move {
        let sockets = udp::bind_links(&links).await.map_err(|e| BadInput(e.into()))?;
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
            .map_err(BadInput)?;
        println!(
            "stopped at {:.3} s simulated: {} frames in ({} unparsed), {} datagrams out",
            summary.sim_time_s, summary.frames_received, summary.frames_unparsed, summary.datagrams_sent
        );
        Ok(ExitCode::SUCCESS)
    })
}

fn run_fly(args: FlyArgs) -> Result<ExitCode, BadInput> {
    let bad = |e: anyhow::Error| BadInput(e);
    let sim = match &args.world {
        Some(path) => SimConfig::load(path).map_err(|e| bad(e.into()))?,
        None => SimConfig::default(),
    };
    let layout = vision_contract::pad::PadLayout::load(&args.pad).map_err(|e| bad(e.into()))?;
    let camera = vision_contract::camera::CameraModel::load(&args.camera).map_err(|e| bad(e.into()))?;
    if !(args.duration.is_finite() && args.duration > 0.0 && args.duration <= 3600.0) {
        return Err(bad(anyhow::anyhow!("--duration {}: expected 0 to 3600 s", args.duration)));
    }
    let setup = rig::run::lockstep::FlightSetup {
        render: rig::camera::render::RenderSettings {
            format: vision_contract::stream::PixelFormat::Mono8,
            lighting: args.lighting.lighting(),
            noise_sigma: args.noise,
            seed: sim.seed,
        },
        sim,
        layout,
        layout_path: args.pad.clone(),
        camera,
        camera_path: args.camera.clone(),
        agent_program: args.agent.clone(),
        agent_config: args.agent_config.clone(),
        duration_s: args.duration,
        work_dir: args.out_dir.clone(),
    };
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build().map_err(|e| bad(e.into()))?;
    let report = runtime.block_on(async {
        let cancel = CancellationToken::new();
        spawn_signal_handler(cancel.clone());
        rig::run::lockstep::fly(&setup, cancel).await
    });
    match report {
        Ok(report) => {
            println!("{}", serde_json::to_string_pretty(&report).unwrap_or_default());
            Ok(if report.agent_exit_code == Some(0) { ExitCode::SUCCESS } else { ExitCode::from(1) })
        }
        Err(e) => {
            eprintln!("rig: error: {e}");
            Ok(ExitCode::from(1))
        }
    }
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

fn run_bench(args: BenchArgs) -> anyhow::Result<ExitCode> {
    println!("{}", rig::bench::builtin_vehicle_speed(args.seconds)?);
    let root = fixtures_dir();
    let camera = vision_contract::camera::CameraModel::load(&root.join("cameras/logitech-640x480.toml"))?;
    let layout = vision_contract::pad::PadLayout::load(&root.join("pads/paper-pad.toml"))?;
    println!("{}", rig::bench::render_time(&camera, &layout, 1000)?);
    let runtime = tokio::runtime::Builder::new_multi_thread().worker_threads(2).enable_all().build()?;
    let fps = runtime.block_on(rig::bench::stream_frames(2000))?;
    println!("{}", rig::bench::Figure { name: "frame_stream_640x480_mono8_fps", value: fps, unit: "frames/s" });
    Ok(ExitCode::SUCCESS)
}

/// The repository's fixtures: next to the binary's workspace, or RIG_FIXTURES.
fn fixtures_dir() -> PathBuf {
    if let Some(dir) = std::env::var_os("RIG_FIXTURES") {
        return PathBuf::from(dir);
    }
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures")
}
