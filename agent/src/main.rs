//! `agent`: the onboard precision-landing agent.
//!
//! Exit status: 0 success, 1 failure, 2 bad input or usage.

use std::path::PathBuf;
use std::process::ExitCode;

use agent::detect::{DetectorSettings, TagDetector};
use agent::pose::BundleEstimator;
use anyhow::Context;
use clap::{Parser, Subcommand};
use opencv::prelude::*;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

#[derive(Parser)]
#[command(name = "agent", version, about = "The precision-landing agent under test")]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Detect the pad's tags in image files and print each bundle's pose as JSON.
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
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    match cli.command {
        Command::Detect { pad, camera_model, decimate, images } => match detect(&pad, &camera_model, decimate, &images) {
            Ok(()) => ExitCode::SUCCESS,
            Err(e) => {
                eprintln!("agent: error: {e:#}");
                ExitCode::from(2)
            }
        },
    }
}

fn detect(pad: &PathBuf, camera_model: &PathBuf, decimate: f32, images: &[PathBuf]) -> anyhow::Result<()> {
    anyhow::ensure!(!images.is_empty(), "no image given");
    anyhow::ensure!(decimate.is_finite() && (1.0..=8.0).contains(&decimate), "--decimate {decimate}: expected 1 to 8");
    let layout = PadLayout::load(pad)?;
    let camera = CameraModel::load(camera_model)?;
    let mut detector = TagDetector::new(DetectorSettings { decimation: decimate, ..Default::default() })?;
    let estimator = BundleEstimator::new(&layout, &camera)?;
    let mut results = Vec::new();
    for path in images {
        let image = opencv::imgcodecs::imread(path, opencv::imgcodecs::IMREAD_GRAYSCALE)
            .with_context(|| format!("{}: cannot read", path.display()))?;
        anyhow::ensure!(!image.empty(), "{}: not an image OpenCV can read", path.display());
        anyhow::ensure!(
            image.cols() as u32 == camera.width && image.rows() as u32 == camera.height,
            "{}: {}x{} pixels, but the camera model {} is {}x{}",
            path.display(), image.cols(), image.rows(), camera_model.display(), camera.width, camera.height
        );
        let detections = detector.detect(image.data_bytes()?, image.cols() as usize, image.rows() as usize, image.cols() as usize)?;
        let bundles = estimator.estimate(&detections)?;
        let best = BundleEstimator::best(&bundles).map(|b| b.bundle.clone());
        results.push(serde_json::json!({ "image": path, "detections": detections, "bundles": bundles, "best": best }));
    }
    println!("{}", serde_json::to_string_pretty(&results)?);
    Ok(())
}
