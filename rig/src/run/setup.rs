//! What a flight is given: the world, the camera, the agent and how to pace them
//! (read from the scenario by `run::run_scenario_to`).

use std::ffi::OsString;
use std::net::SocketAddr;

use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

use crate::camera::render::RenderSettings;
use crate::config::SimConfig;

pub struct FlightSetup {
    pub sim: SimConfig,
    /// The world's `[wind] csv`, read and checked when the run was prepared.
    pub wind_series: Vec<crate::world::wind::WindSample>,
    pub layout: PadLayout,
    pub layout_path: std::path::PathBuf,
    pub camera: CameraModel,
    pub camera_path: std::path::PathBuf,
    pub render: RenderSettings,
    /// The agent's program and the arguments before the rig's own.
    pub agent_command: Vec<OsString>,
    pub agent_config: Option<std::path::PathBuf>,
    pub duration_s: f64,
    /// End the run when the platform has driven its whole path (the paper's follow
    /// test); `duration_s` stays the upper bound.
    pub stop_with_platform: bool,
    /// Every Nth camera frame goes into the record as an image (0: none).
    pub image_every: u32,
    /// A ground station to serve the vehicle's GCS link to.
    pub gcs: Option<SocketAddr>,
    /// Pace the world by the wall clock (still in lockstep).
    pub realtime: bool,
    /// The agent's reaction to a frame lands when the next frame goes out (a
    /// processing latency of one frame period), so the rig renders the next frame
    /// while the agent works; off, the world waits for every answer at once.
    pub pipelined: bool,
    /// The scenario's faults, and the seed they draw from.
    pub faults: Vec<super::faults::FaultSpec>,
    pub seed: u64,
    /// The scenario's steps, run by the rig as a ground station.
    pub steps: Vec<super::steps::StepSpec>,
    /// For each step, the index among `faults` of the fault it starts (`faults` holds
    /// the scenario's `[[faults]]`, then the steps' inline faults: `steps::fault_plan`).
    pub step_faults: Vec<Option<usize>>,
    /// Whether an agent flies (a scenario of steps alone has none).
    pub with_agent: bool,
}
