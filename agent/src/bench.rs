//! The agent's own benchmark: frame in to setpoint out, on one core, with the whole
//! frame searched and with the region-of-interest detector, measured in one run.

use std::path::Path;
use std::time::Instant;

use nalgebra::{UnitQuaternion, Vector3};
use serde::Serialize;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

use crate::config::AgentConfig;
use crate::detect::SearchCounts;
use crate::estimate::VehicleSample;
use crate::mission::{Action, FrameInput, Mission, VehicleStatus};
use crate::pipeline::FramePipeline;
use crate::Result;

/// Frames of the drifting sequence made of each still frame (about a second at 30 fps).
pub const DRIFT_FRAMES: usize = 32;

/// Loads mono8 frames from PNG files.
pub fn load_frames(paths: &[&Path]) -> Result<Vec<Vec<u8>>> {
    paths.iter().map(|p| crate::image_file::read_png_mono8(p).map(|image| image.pixels)).collect()
}

/// A mono8 frame moved by whole pixels (`dx` right, `dy` down); the pixels that come in
/// at the edges repeat the edge.
pub fn shifted(frame: &[u8], width: usize, height: usize, dx: isize, dy: isize) -> Vec<u8> {
    let clamp = |v: isize, n: usize| v.clamp(0, n as isize - 1) as usize;
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        let row = clamp(y as isize - dy, height) * width;
        out.extend((0..width).map(|x| frame[row + clamp(x as isize - dx, width)]));
    }
    out
}

/// Each still frame as `DRIFT_FRAMES` frames drifting to and fro by up to 24 px across
/// and 16 px down and back (3 and 2 px a frame: the pad's motion in the image while the
/// vehicle follows it), one still frame after the other: a sequence the region of
/// interest applies to, with a miss wherever one still frame gives way to the next.
pub fn drifting_sequence(frames: &[Vec<u8>], width: usize, height: usize) -> Vec<Vec<u8>> {
    let half = DRIFT_FRAMES as isize / 2;
    frames
        .iter()
        .flat_map(|frame| {
            (0..DRIFT_FRAMES as isize).map(move |k| {
                let phase = if k < half { k } else { DRIFT_FRAMES as isize - k } - half / 2;
                shifted(frame, width, height, 3 * phase, 2 * phase)
            })
        })
        .collect()
}

/// Per-frame latency of one way of searching, milliseconds.
#[derive(Debug, Clone, Copy, Serialize)]
pub struct Latency {
    pub median_ms: f64,
    pub p90_ms: f64,
    pub p99_ms: f64,
    pub mean_ms: f64,
}

impl Latency {
    fn of(times_ms: &[f64]) -> Self {
        let mut sorted = times_ms.to_vec();
        sorted.sort_by(f64::total_cmp);
        let at = |q: f64| sorted[((sorted.len() as f64 * q) as usize).min(sorted.len() - 1)];
        Self { median_ms: at(0.5), p90_ms: at(0.9), p99_ms: at(0.99), mean_ms: sorted.iter().sum::<f64>() / sorted.len() as f64 }
    }
}

/// Frame in to setpoint out with the whole frame searched and with the region of
/// interest: over the whole sequence, and per block of `block_len` frames (one still
/// frame's drift); and how the region of interest searched its frames. Ratios of the
/// two are measured in one run, so they hold on a busy machine better than either.
#[derive(Debug, Clone, Serialize)]
pub struct Comparison {
    pub frames: usize,
    pub full_frame: Latency,
    pub roi: Latency,
    /// (whole frame, region of interest) per block of the sequence.
    pub blocks: Vec<(Latency, Latency)>,
    pub roi_counts: SearchCounts,
}

impl Comparison {
    /// The region of interest's median over the whole frame's.
    pub fn median_ratio(&self) -> f64 {
        self.roi.median_ms / self.full_frame.median_ms
    }

    /// The region of interest's CPU time over the whole frame's, over the sequence.
    pub fn mean_ratio(&self) -> f64 {
        self.roi.mean_ms / self.full_frame.mean_ms
    }
}

/// One searching agent: its pipeline, its mission and its times.
struct Lane {
    pipeline: FramePipeline,
    mission: Mission,
    times_ms: Vec<f64>,
    setpoints: usize,
}

/// Detection, pose, estimation and the mission update per frame of `frames`, over
/// `rounds` passes, for the default agent with the region of interest off and on. The
/// two alternate pass by pass, so both see the same load.
pub fn frame_to_setpoint(layout: &PadLayout, camera: &CameraModel, frames: &[Vec<u8>], block_len: usize, rounds: usize) -> Result<Comparison> {
    let config = AgentConfig::default();
    let mut lanes = Vec::new();
    for roi in [false, true] {
        let detector = crate::config::DetectorConfig { roi, ..config.detector };
        lanes.push(Lane { pipeline: FramePipeline::new(layout, camera, &detector)?, mission: Mission::new(&config), times_ms: Vec::with_capacity(frames.len() * rounds), setpoints: 0 });
    }
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut t_us = 0u64;
    for _ in 0..rounds.max(1) {
        for lane in &mut lanes {
            for frame in frames {
                t_us += 33_333;
                let vehicle = VehicleSample { time_us: t_us, ned_from_body: UnitQuaternion::identity(), pos_in_ned: Vector3::new(0.0, 0.0, -2.0), vel_in_ned: Vector3::zeros(), telemetry_age_us: 0, local_from_agent_xy: nalgebra::Vector2::zeros() };
                let status = VehicleStatus { last_heartbeat_us: Some(t_us), armed: true, offboard: true, on_ground: false, xy_speed_limit_mps: None };
                let started = Instant::now();
                let pad = lane.pipeline.process(frame, w, h, Some(&vehicle))?;
                let actions = lane.mission.update(&FrameInput::in_time(t_us, status, Some(vehicle), pad));
                lane.times_ms.push(started.elapsed().as_secs_f64() * 1e3);
                lane.setpoints += actions.iter().filter(|a| matches!(a, Action::VelocityBody { .. })).count();
            }
        }
    }
    std::hint::black_box(lanes.iter().map(|l| l.setpoints).sum::<usize>());
    let roi_counts = lanes[1].pipeline.search_counts();
    let (full, roi) = (&lanes[0].times_ms, &lanes[1].times_ms);
    // Frame k of every pass belongs to block k / block_len.
    let block_len = block_len.clamp(1, frames.len().max(1));
    let block_of = |times: &[f64], b: usize| -> Vec<f64> { times.iter().enumerate().filter(|(i, _)| (i % frames.len()) / block_len == b).map(|(_, t)| *t).collect() };
    let blocks = (0..frames.len().div_ceil(block_len)).map(|b| (Latency::of(&block_of(full, b)), Latency::of(&block_of(roi, b)))).collect();
    Ok(Comparison { frames: full.len(), full_frame: Latency::of(full), roi: Latency::of(roi), blocks, roi_counts })
}
