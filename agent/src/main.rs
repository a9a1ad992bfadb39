//! `agent`: the onboard precision-landing agent.
//!
//!     agent --mavlink ADDR --camera URI --pad FILE --camera-model FILE [--config FILE]
//!
//! ADDR is a rust-mavlink address (`udpin:0.0.0.0:14540` as on the drone, or
//! `udpout:HOST:PORT`); URI is the rig's frame stream (`tcp://HOST:PORT`,
//! `unix:///PATH`), a V4L2 device (`v4l2:///dev/video0`), a GStreamer pipeline
//! (`gst:...`), a network stream OpenCV opens (`rtsp://...`) or a video file; any other
//! URI is bad input (exit 2). OpenCV's cameras are opened by `agent-camera`, the helper
//! installed beside this binary (src/bin/agent-camera.rs), so that this one links
//! neither OpenCV's videoio nor its imgcodecs. Exit status: `EXIT_STATUS` (from
//! `agent::runtime`).

use std::io::IsTerminal;
use std::path::PathBuf;
use std::process::ExitCode;

use agent::config::AgentConfig;
use agent::config::DetectorConfig;
use agent::detect::TagDetector;
use agent::pose::BundleEstimator;
use clap::{Args, Parser, Subcommand};
use tokio_util::sync::CancellationToken;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

/// The agent's exit statuses (`agent::runtime` and `agent::mission::SafeEndReason`).
const EXIT_STATUS: &str = "Exit status:
  0  landed and disarmed (or a follow mission that ran to the end of the stream)
  1  an internal failure
  2  bad input or usage
  3  the pad was lost, or never found (safe end)
  4  the vehicle is gone: no telemetry (safe end)
  5  the camera is gone or broken (safe end)
  6  the frame stream ended before landing";

/// Colour only for a person at a terminal, and never with NO_COLOR set (no-color.org):
/// the rig and CI read the agent's stderr through pipes.
fn use_colour() -> bool {
    std::io::stderr().is_terminal() && std::env::var_os("NO_COLOR").is_none_or(|v| v.is_empty())
}

#[derive(Parser)]
#[command(name = "agent", version, about = "The precision-landing agent under test", args_conflicts_with_subcommands = true, after_help = EXIT_STATUS)]
struct Cli {
    #[command(subcommand)]
    command: Option<Command>,
    #[command(flatten)]
    run: RunArgs,
}

#[derive(Args)]
struct RunArgs {
    /// MAVLink address of the vehicle.
    #[arg(long)]
    mavlink: Option<String>,
    /// Camera URI: tcp://HOST:PORT or unix:///PATH (the rig's frame stream), v4l2:///dev/videoN, gst:PIPELINE, rtsp://... or a video file.
    #[arg(long)]
    camera: Option<String>,
    /// Pad layout (TOML).
    #[arg(long)]
    pad: Option<PathBuf>,
    /// Camera model (TOML).
    #[arg(long)]
    camera_model: Option<PathBuf>,
    /// Agent configuration (TOML); the paper's defaults without one.
    #[arg(long)]
    config: Option<PathBuf>,
    /// The vehicle's MAVLink system id (default: the first autopilot whose HEARTBEAT
    /// comes, as MAVSDK does; PX4 SITL instance N is system N + 1).
    #[arg(long, value_parser = clap::value_parser!(u8).range(1..=254))]
    vehicle_system: Option<u8>,
}

#[derive(Subcommand)]
enum Command {
    /// Detect the pad's tags in PNG files and print each bundle's pose as JSON (colour
    /// is made grey as OpenCV's `imread` makes it).
    Detect {
        #[arg(long)]
        pad: PathBuf,
        #[arg(long)]
        camera_model: PathBuf,
        /// Quad decimation of the detector.
        #[arg(long, default_value_t = 1.0)]
        decimate: f32,
        images: Vec<PathBuf>,
    },
    /// Print the JSON Schema of the agent's configuration file.
    Schema,
    /// Print the agent's performance figures, `name: value unit` per line: frame in to
    /// setpoint out, with the whole frame searched and with the region of interest,
    /// over the rendered frames in fixtures/frames drifting to and fro (one run, the two
    /// alternating), and the ratio of the two.
    Bench {
        /// Passes over the sequence (32 frames of each of the 4 fixture frames).
        #[arg(long, default_value_t = 5, value_parser = clap::value_parser!(u32).range(1..))]
        rounds: u32,
    },
}

fn main() -> ExitCode {
    tracing_subscriber::fmt()
        .with_env_filter(tracing_subscriber::EnvFilter::try_from_default_env().unwrap_or_else(|_| "info".into()))
        .with_writer(std::io::stderr)
        .with_ansi(use_colour())
        .init();
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    let result = match cli.command {
        Some(Command::Detect { pad, camera_model, decimate, images }) => detect(&pad, &camera_model, decimate, &images).map(|()| 0),
        Some(Command::Schema) => {
            println!("{}", serde_json::to_string_pretty(&agent::config::schema()).unwrap_or_default());
            Ok(0)
        }
        Some(Command::Bench { rounds }) => bench(rounds).map(|()| 0),
        None => fly(cli.run),
    };
    match result {
        Ok(code) => ExitCode::from(code),
        Err(e) => {
            eprintln!("agent: error: {}", vision_contract::error::one_line(e.as_ref()));
            ExitCode::from(2)
        }
    }
}


fn fly(args: RunArgs) -> anyhow::Result<u8> {
    let missing = |flag: &str| anyhow::anyhow!("{flag} is required (see agent --help)");
    let vehicle_system = args.vehicle_system;
    let mavlink = args.mavlink.ok_or_else(|| missing("--mavlink"))?;
    let camera = args.camera.ok_or_else(|| missing("--camera"))?;
    let layout = PadLayout::load(&args.pad.ok_or_else(|| missing("--pad"))?)?;
    let camera_model = CameraModel::load(&args.camera_model.ok_or_else(|| missing("--camera-model"))?)?;
    let config = match &args.config {
        Some(path) => AgentConfig::load(path)?,
        None => AgentConfig::default(),
    };
    // One thread: the frame, the MAVLink messages before its barrier and the answer are
    // one sequence, and handing them between worker threads cost more CPU than the work.
    let runtime = tokio::runtime::Builder::new_current_thread().enable_all().build()?;
    let code = runtime.block_on(async move {
        let cancel = CancellationToken::new();
        let signal = cancel.clone();
        // Cancels the run on SIGINT or SIGTERM; told to end (the same token) when the run
        // ends on its own, and awaited either way.
        let signals = tokio::spawn(async move {
            let mut term = tokio::signal::unix::signal(tokio::signal::unix::SignalKind::terminate()).ok();
            tokio::select! {
                _ = signal.cancelled() => {}
                _ = tokio::signal::ctrl_c() => {}
                _ = async { match term.as_mut() { Some(t) => { t.recv().await; } None => std::future::pending().await } } => {}
            }
            signal.cancel();
        });
        let code = agent::runtime::run(agent::runtime::Options { mavlink, camera, layout, camera_model, config, vehicle_system }, cancel.clone()).await;
        cancel.cancel();
        let _ = signals.await;
        code
    });
    match code {
        Ok(code) => Ok(code),
        Err(agent::Error::Config(message)) => Err(anyhow::anyhow!(message)),
        Err(e) => {
            eprintln!("agent: error: {e}");
            Ok(1)
        }
    }
}

fn detect(pad: &PathBuf, camera_model: &PathBuf, decimate: f32, images: &[PathBuf]) -> anyhow::Result<()> {
    anyhow::ensure!(!images.is_empty(), "no image given");
    anyhow::ensure!(decimate.is_finite() && (1.0..=8.0).contains(&decimate), "--decimate {decimate}: expected 1 to 8");
    let layout = PadLayout::load(pad)?;
    let camera = CameraModel::load(camera_model)?;
    let mut detector = TagDetector::new(DetectorConfig { decimation: decimate, ..Default::default() })?;
    let estimator = BundleEstimator::new(&layout, &camera)?;
    let mut results = Vec::new();
    for path in images {
        let image = agent::image_file::read_png_mono8(path)?;
        anyhow::ensure!(
            image.width as u32 == camera.width && image.height as u32 == camera.height,
            "{}: {}x{} pixels, but the camera model {} is {}x{}",
            path.display(), image.width, image.height, camera_model.display(), camera.width, camera.height
        );
        let detections = detector.detect(&image.pixels, image.width, image.height, image.width)?;
        let bundles = estimator.estimate(&detections)?;
        let best = BundleEstimator::best(&bundles).map(|b| b.bundle.clone());
        results.push(serde_json::json!({ "image": path, "detections": detections, "bundles": bundles, "best": best }));
    }
    println!("{}", serde_json::to_string_pretty(&results)?);
    Ok(())
}

fn bench(rounds: u32) -> anyhow::Result<()> {
    let root = std::env::var_os("RIG_FIXTURES").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures"));
    let layout = PadLayout::load(&root.join("pads/paper-pad.toml"))?;
    let camera = CameraModel::load(&root.join("cameras/logitech-640x480.toml"))?;
    let heights = ["4m", "2m", "1m", "0.5m"];
    let paths: Vec<PathBuf> = heights.iter().map(|h| root.join(format!("frames/paper-pad-{h}.png"))).collect();
    let refs: Vec<&std::path::Path> = paths.iter().map(|p| p.as_path()).collect();
    let frames = agent::bench::load_frames(&refs)?;
    let sequence = agent::bench::drifting_sequence(&frames, camera.width as usize, camera.height as usize);
    let _ = opencv::core::set_num_threads(1);
    let c = agent::bench::frame_to_setpoint(&layout, &camera, &sequence, agent::bench::DRIFT_FRAMES, rounds as usize)?;
    println!("frame_to_setpoint_frames: {} frames each way", c.frames);
    for (name, l) in [("full_frame", &c.full_frame), ("roi", &c.roi)] {
        println!("frame_to_setpoint_{name}_median_ms: {:.2} ms", l.median_ms);
        println!("frame_to_setpoint_{name}_p90_ms: {:.2} ms", l.p90_ms);
        println!("frame_to_setpoint_{name}_p99_ms: {:.2} ms", l.p99_ms);
        println!("frame_to_setpoint_{name}_mean_ms: {:.2} ms", l.mean_ms);
    }
    println!("roi_over_full_frame_median_ratio: {:.3}", c.median_ratio());
    println!("roi_over_full_frame_mean_ratio: {:.3}", c.mean_ratio());
    for (height, (full, roi)) in heights.iter().zip(&c.blocks) {
        println!("frame_to_setpoint_{height}_median_ms: {:.2} ms full frame, {:.2} ms roi, ratio {:.3}", full.median_ms, roi.median_ms, roi.median_ms / full.median_ms);
    }
    let n = c.roi_counts;
    println!("roi_frames_in_window: {} of {} (misses, window then whole frame: {}; whole frame only: {})", n.window, c.frames, n.window_then_frame, n.frame);
    Ok(())
}
