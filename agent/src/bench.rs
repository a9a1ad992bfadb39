//! The agent's own benchmark: frame in to setpoint out, on one core.

use std::path::Path;
use std::time::Instant;

use nalgebra::{UnitQuaternion, Vector3};
use opencv::prelude::*;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

use crate::config::AgentConfig;
use crate::estimate::VehicleSample;
use crate::mission::{Action, FrameInput, Mission, VehicleStatus};
use crate::pipeline::FramePipeline;
use crate::{Error, Result};

/// Loads mono8 frames from image files.
pub fn load_frames(paths: &[&Path]) -> Result<Vec<Vec<u8>>> {
    paths
        .iter()
        .map(|p| {
            let m = opencv::imgcodecs::imread(p, opencv::imgcodecs::IMREAD_GRAYSCALE)?;
            if m.empty() {
                return Err(Error::Config(format!("{}: not an image", p.display())));
            }
            Ok(m.data_bytes()?.to_vec())
        })
        .collect()
}

/// Per-frame latency, in milliseconds, of detection, pose, estimation and the mission
/// update, over `rounds` passes of `frames`. Returns (median, p99).
pub fn frame_to_setpoint(layout: &PadLayout, camera: &CameraModel, frames: &[Vec<u8>], rounds: usize) -> Result<(f64, f64)> {
    let config = AgentConfig::default();
    let mut pipeline = FramePipeline::new(layout, camera, &config.detector)?;
    let mut mission = Mission::new(&config);
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut times = Vec::with_capacity(frames.len() * rounds);
    let mut t_us = 0u64;
    let mut setpoints = 0usize;
    for _ in 0..rounds {
        for frame in frames {
            t_us += 33_333;
            let vehicle = VehicleSample { time_us: t_us, ned_from_body: UnitQuaternion::identity(), pos_in_ned: Vector3::new(0.0, 0.0, -2.0), vel_in_ned: Vector3::zeros() };
            let status = VehicleStatus { last_heartbeat_us: Some(t_us), armed: true, offboard: true, on_ground: false };
            let started = Instant::now();
            let pad = pipeline.process(frame, w, h, Some(&vehicle))?;
            let actions = mission.update(&FrameInput { time_us: t_us, status, vehicle: Some(vehicle), pad });
            times.push(started.elapsed().as_secs_f64() * 1e3);
            setpoints += actions.iter().filter(|a| matches!(a, Action::VelocityBody { .. })).count();
        }
    }
    std::hint::black_box(setpoints);
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let p99 = times[((times.len() as f64 * 0.99) as usize).min(times.len() - 1)];
    Ok((median, p99))
}
