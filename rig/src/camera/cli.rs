//! `rig render`: what the camera sees, for a person or a test to look at.

use std::path::PathBuf;

use clap::Args;
use nalgebra::{Isometry3, UnitQuaternion, Vector2, Vector3};
use serde_json::json;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::PixelFormat;

use super::render::{LightingPreset, PadPose, RenderSettings, Renderer};
use crate::error::{Error, Result};

#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum FormatArg {
    Mono8,
    Bgr8,
}

#[derive(Args, Debug)]
pub struct RenderArgs {
    /// Pad layout (TOML).
    #[arg(long, required_unless_present = "scenario")]
    pub pad: Option<PathBuf>,
    /// Camera model (TOML).
    #[arg(long, required_unless_present = "scenario")]
    pub camera: Option<PathBuf>,
    /// Instead of --world, --pad and --camera: a scenario's world, pad, camera,
    /// lighting, noise and seed (the frames of its flight go to --frames-dir).
    #[arg(long, requires = "frames_dir", conflicts_with_all = ["world", "pad", "camera"])]
    pub scenario: Option<PathBuf>,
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
    #[arg(long, required_unless_present = "frames_dir")]
    pub out: Option<PathBuf>,
    /// Instead of one frame: fly the built-in vehicle in this world (it takes off to
    /// --height above the ground and holds while the platform drives its path) and write
    /// every camera frame of --duration seconds into --frames-dir.
    #[arg(long, requires = "frames_dir")]
    pub world: Option<PathBuf>,
    #[arg(long, conflicts_with = "out")]
    pub frames_dir: Option<PathBuf>,
    #[arg(long, default_value_t = 10.0)]
    pub duration: f64,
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

pub fn run(args: &RenderArgs) -> Result<()> {
    if let Some(dir) = &args.frames_dir {
        return render_flight(args, dir);
    }
    let out = args.out.as_ref().expect("clap requires --out without --frames-dir");
    let layout = PadLayout::load(args.pad.as_ref().expect("clap requires --pad here"))?;
    let camera = CameraModel::load(args.camera.as_ref().expect("clap requires --camera here"))?;
    // The flags are the user's input: refused with exit 2 (rig::Error::Flag) before
    // anything is rendered or written.
    for (name, v) in [("--height", args.height), ("--x", args.x), ("--y", args.y), ("--yaw", args.yaw), ("--noise", args.noise), ("--deck-height", args.deck_height)] {
        if !v.is_finite() {
            return Err(Error::flag(name, v, "a finite number"));
        }
    }
    if !(args.height > 0.01 && args.height < 200.0) {
        return Err(Error::flag("--height", args.height, "0.01 to 200 m"));
    }
    if !(0.0..=100.0).contains(&args.noise) {
        return Err(Error::flag("--noise", args.noise, "0 to 100 grey levels"));
    }
    if let Some((x, y)) = args.blur.filter(|(x, y)| !(x.is_finite() && y.is_finite() && x.abs() <= 1000.0 && y.abs() <= 1000.0)) {
        return Err(Error::flag("--blur", format!("{x},{y}"), "DX,DY: finite pixels, each within +-1000"));
    }
    if !out.extension().is_some_and(|e| e.eq_ignore_ascii_case("png")) {
        return Err(Error::flag("--out", out.display(), "a PNG file name (NAME.png)"));
    }
    crate::run::check_output_file(out, "--out")?;
    if let Some(dir) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    }
    let mut renderer = Renderer::new(&camera, &layout, settings_of(args))?;
    let pad = PadPose { centre_in_ned: Vector3::new(0.0, 0.0, -args.deck_height), heading: 0.0 };
    // A level camera: the mount's orientation without its offset, at the given point.
    let ned_from_camera = Isometry3::from_parts(
        Vector3::new(args.x, args.y, -args.deck_height - args.height).into(),
        UnitQuaternion::from_euler_angles(0.0, 0.0, args.yaw.to_radians()) * camera.body_from_camera().rotation,
    );
    let blur = args.blur.map_or(Vector2::zeros(), |(x, y)| Vector2::new(x, y));
    let frame = renderer.render(&ned_from_camera, &pad, blur)?;
    write_png(out, frame)?;
    if args.json {
        let tags = renderer.tags_in_view(&layout, &ned_from_camera, &pad);
        let k = camera.k();
        let q = ned_from_camera.rotation;
        let quaternion_wxyz = [q.w, q.i, q.j, q.k];
        let out = json!({
            "image": out,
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
        println!("{}", serde_json::to_string_pretty(&out).expect("a JSON value prints"));
    }
    Ok(())
}

fn write_png(path: &std::path::Path, frame: &opencv::core::Mat) -> Result<()> {
    let written = opencv::imgcodecs::imwrite(path, frame, &opencv::core::Vector::new());
    match written {
        Ok(true) => Ok(()),
        Ok(false) => Err(Error::Render(format!("{}: OpenCV could not write this file (use .png)", path.display()))),
        Err(e) => Err(Error::Render(format!("writing {}: {e}", path.display()))),
    }
}

fn settings_of(args: &RenderArgs) -> RenderSettings {
    RenderSettings {
        format: match args.format {
            FormatArg::Mono8 => PixelFormat::Mono8,
            FormatArg::Bgr8 => PixelFormat::Bgr8,
        },
        lighting: args.lighting.lighting(),
        noise_sigma: args.noise,
        seed: args.seed,
    }
}

/// Flies the built-in vehicle over the world and writes each camera frame, with a
/// `frames.jsonl` of capture times and the tags in view.
fn render_flight(args: &RenderArgs, dir: &std::path::Path) -> Result<()> {
    use crate::config::SimConfig;
    use crate::vehicle::telemetry::LinkProfile;
    use crate::vehicle::{script, BuiltinVehicle};
    use std::io::Write;

    if !(args.duration.is_finite() && args.duration > 0.0 && args.duration <= 600.0) {
        return Err(Error::flag("--duration", args.duration, "above 0, at most 600 s"));
    }
    if !(args.height.is_finite() && (0.5..=100.0).contains(&args.height)) {
        return Err(Error::flag("--height", args.height, "0.5 to 100 m for a flight"));
    }
    if dir.exists() && !dir.is_dir() {
        return Err(Error::flag("--frames-dir", dir.display(), "a folder for the frames, but it is a file"));
    }
    let (layout, camera, config, settings) = match &args.scenario {
        Some(path) => {
            let s = crate::scenario::Scenario::load(path)?;
            let settings = RenderSettings { format: settings_of(args).format, lighting: s.lighting(), noise_sigma: s.camera.noise, seed: s.seed };
            (PadLayout::load(&s.camera.pad)?, CameraModel::load(&s.camera.model)?, s.sim(), settings)
        }
        None => {
            let config = match &args.world {
                Some(path) => SimConfig::load(path)?,
                None => SimConfig::default(),
            };
            let pad = args.pad.as_ref().expect("clap requires --pad without --scenario");
            let camera = args.camera.as_ref().expect("clap requires --camera without --scenario");
            (PadLayout::load(pad)?, CameraModel::load(camera)?, config, settings_of(args))
        }
    };
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let mut vehicle = BuiltinVehicle::new(&config, &[LinkProfile::Onboard])?;
    let mut renderer = Renderer::new(&camera, &layout, settings)?;
    let mut timeline = super::capture::CameraTimeline::new(&camera);
    let index_path = dir.join("frames.jsonl");
    let mut index = std::io::BufWriter::new(std::fs::File::create(&index_path).map_err(|e| Error::io(&index_path, e))?);
    let end_us = (args.duration * 1e6) as u64;
    let mut commanded = false;
    while vehicle.time_us() < end_us {
        if !commanded && vehicle.autopilot.is_ready() {
            script::arm_and_take_off(&mut vehicle.autopilot, args.height as f32);
            commanded = true;
        }
        vehicle.step();
        vehicle.drain_outbox().for_each(drop);
        let s = &vehicle.world.vehicle.state;
        let ned_from_body = Isometry3::from_parts(s.pos_in_ned.into(), s.ned_from_body);
        let p = &vehicle.world.platform.state;
        timeline.record(vehicle.time_us(), &ned_from_body, PadPose { centre_in_ned: p.pad_centre_in_ned, heading: p.heading });
        if let Some(exposure) = timeline.due(vehicle.time_us()) {
            let (reference_at_start, reference_at_end) = super::capture::blur_reference(&exposure);
            let blur = renderer.motion_blur_px(&exposure.ned_from_camera_start, &exposure.ned_from_camera_end, &reference_at_start, &reference_at_end);
            let frame = renderer.render(&exposure.ned_from_camera_mid, &exposure.pad_mid, blur)?;
            let name = format!("frame-{:06}.png", exposure.index);
            write_png(&dir.join(&name), frame)?;
            let in_view: Vec<u32> = renderer
                .tags_in_view(&layout, &exposure.ned_from_camera_mid, &exposure.pad_mid)
                .into_iter()
                .filter(|t| t.in_view)
                .map(|t| t.id)
                .collect();
            let line = json!({ "index": exposure.index, "capture_time_us": exposure.mid_us, "file": name, "blur_px": [blur.x, blur.y], "tags_in_view": in_view });
            writeln!(index, "{line}").map_err(|e| Error::io(&index_path, e))?;
        }
    }
    index.flush().map_err(|e| Error::io(&index_path, e))?;
    Ok(())
}
