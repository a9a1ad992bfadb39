//! `rig render`: what the camera sees, for a person or a test to look at.

use std::path::PathBuf;

use anyhow::Context;
use clap::Args;
use nalgebra::{Isometry3, UnitQuaternion, Vector2, Vector3};
use serde_json::json;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::PixelFormat;

use super::render::{LightingPreset, PadPose, RenderSettings, Renderer};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FormatArg {
    Mono8,
    Bgr8,
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Pad layout (TOML).
    #[arg(long)]
    pub pad: PathBuf,
    /// Camera model (TOML).
    #[arg(long)]
    pub camera: PathBuf,
    /// Height of the camera above the pad's surface, metres.
    #[arg(long, default_value_t = 2.0)]
    pub height: f64,
    /// Camera position over the pad, metres along the pad's x (forward) and y (right).
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub x: f64,
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub y: f64,
    /// Heading of the camera's image-up relative to the pad's x, degrees.
    #[arg(long, default_value_t = 0.0, allow_hyphen_values = true)]
    pub yaw: f64,
    /// Height of the pad above the ground.
    #[arg(long, default_value_t = 0.3)]
    pub deck_height: f64,
    #[arg(long, value_enum, default_value_t = FormatArg::Mono8)]
    pub format: FormatArg,
    #[arg(long, value_enum, default_value_t = LightingPreset::Sunny)]
    pub lighting: LightingPreset,
    /// Sensor noise, grey levels (standard deviation).
    #[arg(long, default_value_t = 0.0)]
    pub noise: f64,
    /// Motion blur over the exposure, pixels: DX,DY.
    #[arg(long, value_parser = parse_pair, allow_hyphen_values = true)]
    pub blur: Option<(f64, f64)>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Where to write the frame (PNG).
    #[arg(long)]
    pub out: PathBuf,
    /// Print the camera matrix, distortion and true pixel corners of every tag as JSON.
    #[arg(long)]
    pub json: bool,
}

fn parse_pair(s: &str) -> Result<(f64, f64), String> {
    let (a, b) = s.split_once(',').ok_or_else(|| format!("{s}: expected DX,DY"))?;
    let a: f64 = a.trim().parse().map_err(|e| format!("{s}: {e}"))?;
    let b: f64 = b.trim().parse().map_err(|e| format!("{s}: {e}"))?;
    Ok((a, b))
}

pub fn run(args: &RenderArgs) -> anyhow::Result<()> {
    let layout = PadLayout::load(&args.pad)?;
    let camera = CameraModel::load(&args.camera)?;
    for (name, v) in [("--height", args.height), ("--x", args.x), ("--y", args.y), ("--yaw", args.yaw), ("--noise", args.noise), ("--deck-height", args.deck_height)] {
        anyhow::ensure!(v.is_finite(), "{name} {v}: expected a finite number");
    }
    anyhow::ensure!(args.height > 0.01 && args.height < 200.0, "--height {}: expected 0.01 to 200 m", args.height);
    anyhow::ensure!((0.0..=100.0).contains(&args.noise), "--noise {}: expected 0 to 100 grey levels", args.noise);
    let settings = RenderSettings {
        format: match args.format {
            FormatArg::Mono8 => PixelFormat::Mono8,
            FormatArg::Bgr8 => PixelFormat::Bgr8,
        },
        lighting: args.lighting.lighting(),
        noise_sigma: args.noise,
        seed: args.seed,
    };
    let mut renderer = Renderer::new(&camera, &layout, settings)?;
    let pad = PadPose { centre_in_ned: Vector3::new(0.0, 0.0, -args.deck_height), heading: 0.0 };
    // A level camera: the mount's orientation without its offset, at the given point.
    let ned_from_camera = Isometry3::from_parts(
        Vector3::new(args.x, args.y, -args.deck_height - args.height).into(),
        UnitQuaternion::from_euler_angles(0.0, 0.0, args.yaw.to_radians()) * camera.body_from_camera().rotation,
    );
    let blur = args.blur.map_or(Vector2::zeros(), |(x, y)| Vector2::new(x, y));
    let frame = renderer.render(&ned_from_camera, &pad, blur)?;
    let ok = opencv::imgcodecs::imwrite(&args.out, frame, &opencv::core::Vector::new())
        .with_context(|| format!("writing {}", args.out.display()))?;
    anyhow::ensure!(ok, "{}: OpenCV could not write this file (use .png)", args.out.display());
    if args.json {
        let tags = renderer.tags_in_view(&layout, &ned_from_camera, &pad);
        let k = camera.k();
        let q = ned_from_camera.rotation;
        let quaternion_wxyz = [q.w, q.i, q.j, q.k];
        let out = json!({
            "image": args.out,
            "width": camera.width,
            "height": camera.height,
            "pixel_convention": "opencv: pixel centres at integer coordinates",
            "camera_matrix": [[k[(0, 0)], k[(0, 1)], k[(0, 2)]], [k[(1, 0)], k[(1, 1)], k[(1, 2)]], [k[(2, 0)], k[(2, 1)], k[(2, 2)]]],
            "distortion": camera.distortion_coefficients(),
            "camera_in_pad": { "x_m": args.x, "y_m": args.y, "height_m": args.height, "yaw_deg": args.yaw },
            "pad_from_camera": {
                "translation_m": [args.x, args.y, -args.height],
                "quaternion_wxyz": quaternion_wxyz,
            },
            "tags": tags,
        });
        println!("{}", serde_json::to_string_pretty(&out)?);
    }
    Ok(())
}
