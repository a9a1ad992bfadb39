//! Frame in to setpoint out: detection, bundle pose, estimation and the mission, on
//! the rendered frames in fixtures/frames, one core, with the whole frame searched and
//! with the region of interest.

use std::path::{Path, PathBuf};

use agent::config::AgentConfig;
use agent::estimate::VehicleSample;
use agent::mission::{FrameInput, Mission, VehicleStatus};
use agent::pipeline::FramePipeline;
use criterion::{criterion_group, criterion_main, Criterion};
use nalgebra::{UnitQuaternion, Vector2, Vector3};
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

fn bench(c: &mut Criterion) {
    let _ = opencv::core::set_num_threads(1);
    let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures");
    let layout = PadLayout::load(&root.join("pads/paper-pad.toml")).unwrap();
    let camera = CameraModel::load(&root.join("cameras/logitech-640x480.toml")).unwrap();
    let config = AgentConfig::default();
    for (h, roi) in ["4m", "2m", "1m", "0.5m"].into_iter().flat_map(|h| [(h, false), (h, true)]) {
        let path: PathBuf = root.join(format!("frames/paper-pad-{h}.png"));
        let frame = agent::bench::load_frames(&[path.as_path()]).unwrap().remove(0);
        // The same frame again and again: with the region of interest on, every frame
        // after the first is searched in the window around the last one's tags.
        let detector = agent::config::DetectorConfig { roi, ..config.detector };
        let mut pipeline = FramePipeline::new(&layout, &camera, &detector).unwrap();
        let mut mission = Mission::new(&config);
        let mut t = 0u64;
        let name = if roi { format!("frame_to_setpoint_{h}_roi") } else { format!("frame_to_setpoint_{h}_full_frame") };
        c.bench_function(&name, |b| {
            b.iter(|| {
                t += 33_333;
                let vehicle = VehicleSample { time_us: t, ned_from_body: UnitQuaternion::identity(), pos_in_ned: Vector3::new(0.0, 0.0, -2.0), vel_in_ned: Vector3::zeros(), telemetry_age_us: 0, local_from_agent_xy: Vector2::zeros() };
                let status = VehicleStatus { last_heartbeat_us: Some(t), armed: true, offboard: true, on_ground: false, xy_speed_limit_mps: None };
                let pad = pipeline.process(&frame, 640, 480, Some(&vehicle)).unwrap();
                mission.update(&FrameInput::in_time(t, status, Some(vehicle), pad))
            })
        });
    }
}

criterion_group!(benches, bench);
criterion_main!(benches);
