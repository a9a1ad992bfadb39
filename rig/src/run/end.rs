//! Every way a run ends, in one type (`EndCause`, the record's `/run/end` cause, the
//! HIL link's ends and the rig's own failure among them), and the flight's report
//! that `/run/end` is written from.

use serde::Serialize;

use crate::error::Result;
use crate::hil::stream::HilEnd;
use crate::landing::{LandingRule, LandingSample, LandingTouchdown};
use crate::record::topics::{FlightProfile, LinkCounts, RunEnd};
use crate::record::{Recorder, Topic};
use crate::world::contact::{Surface, Touchdown};
use crate::world::World;

use super::log::Log;

/// How a flight ended.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum EndCause {
    /// The scenario's duration was reached.
    DurationReached,
    /// The platform drove its whole path (scenarios with `stop_with_platform`).
    PlatformStopped,
    /// The agent exited with status 0 (its mission is done).
    AgentFinished,
    /// The agent exited with another status.
    AgentFailed,
    /// The agent was killed by a signal, or never connected.
    AgentCrashed,
    /// The agent stopped answering frames.
    AgentHung,
    /// The vehicle never armed.
    NeverArmed,
    /// Ctrl-C or SIGTERM.
    Interrupted,
    /// PX4 closed the simulator link (it exited, or the serial port vanished).
    Px4Disconnected,
    /// PX4 stopped answering the simulator.
    Px4Unresponsive,
    /// PX4 never connected to the simulator port (or exited before it did).
    Px4NeverConnected,
    /// The Pixhawk is not in HITL mode.
    NotInHitlMode,
    /// The link to the flight controller failed.
    LinkError,
    /// The attached vehicle's telemetry stopped.
    VehicleLost,
    /// The rig itself failed (the record says how in `/events`).
    RigError,
    /// The agent's side of the frame stream broke its protocol (a bad magic, a bad
    /// answer); the agent is stopped.
    FrameStreamError,
}

impl EndCause {
    pub fn is_failure(self) -> bool {
        !matches!(self, EndCause::DurationReached | EndCause::PlatformStopped | EndCause::AgentFinished)
    }
}

#[derive(Debug, Clone, Serialize)]
pub struct FlightReport {
    pub sim_time_s: f64,
    /// The same end in whole nanoseconds, for the record's log times (f64 seconds
    /// turned back into nanoseconds can round below an earlier message).
    #[serde(skip)]
    pub end_time_ns: u64,
    pub cause: EndCause,
    pub detail: String,
    pub agent_exit_code: Option<i32>,
    pub frames_sent: u64,
    pub frames_dropped: u64,
    pub frames_detected: u64,
    pub lockstep_timeouts: u64,
    pub touchdowns: Vec<Touchdown>,
    pub landed_on_pad: bool,
    /// The rule `landed_on_pad` was judged by (the backend's).
    pub landing_rule: LandingRule,
    pub touchdown_error_m: Option<f64>,
    pub crash: Option<String>,
    pub final_armed: bool,
    /// Wall-clock seconds of the flight proper, from the agent's connection to the end
    /// (for the speed figure; not part of any metric).
    pub flight_wall_s: f64,
    /// Which vehicle side flew (`builtin`, `px4-sitl`, `pixhawk`, `attach`).
    pub backend: &'static str,
    /// The simulator link's figures (px4-sitl, pixhawk).
    pub link: Option<serde_json::Value>,
    /// Where the flight's wall-clock time went (not part of any metric).
    pub profile: FlightProfile,
    /// What the router carried on each direction of each leg, and what faults did.
    pub links: Vec<LinkCounts>,
}

/// How a flight ends: its cause, the words for it and the agent's exit status.
pub type Ending = (EndCause, String, Option<i32>);

/// The end of an agent that exited by itself, by its exit status.
pub fn agent_exit(code: Option<i32>) -> Ending {
    match code {
        Some(0) => (EndCause::AgentFinished, "the agent finished (exit status 0)".into(), Some(0)),
        Some(c) => (EndCause::AgentFailed, format!("the agent exited with status {c}"), Some(c)),
        None => (EndCause::AgentCrashed, "the agent was killed by a signal".into(), None),
    }
}

/// The HIL link's ends are run ends (the `rig hil` command reports its own kind).
impl From<HilEnd> for EndCause {
    fn from(end: HilEnd) -> Self {
        match end {
            HilEnd::DurationReached => EndCause::DurationReached,
            HilEnd::Px4Disconnected => EndCause::Px4Disconnected,
            HilEnd::Px4Unresponsive => EndCause::Px4Unresponsive,
            HilEnd::Px4NeverConnected => EndCause::Px4NeverConnected,
            HilEnd::NotInHitlMode => EndCause::NotInHitlMode,
            HilEnd::LinkError => EndCause::LinkError,
            HilEnd::Interrupted => EndCause::Interrupted,
        }
    }
}

/// The run's end, the record's last messages.
pub fn record_run_end(rec: &mut Recorder, report: &FlightReport) -> Result<()> {
    // Never before what is already written (a vehicle side may record past the
    // report's time while it finishes).
    let t_ns = report.end_time_ns.max(rec.last_time_ns());
    let mut log = Log { rec };
    log.event(t_ns, if report.cause.is_failure() { 4 } else { 2 }, &format!("the run ended: {}", report.detail))?;
    let end = RunEnd {
        time_s: report.sim_time_s,
        cause: report.cause,
        detail: report.detail.clone(),
        agent_exit_code: report.agent_exit_code,
        frames_sent: report.frames_sent,
        frames_dropped: report.frames_dropped,
        lockstep_timeouts: report.lockstep_timeouts,
        flight_wall_s: Some(report.flight_wall_s),
        wall_s: Some(log.rec.wall_s()),
        backend: Some(report.backend.to_string()),
        landing_rule: Some(report.landing_rule),
        hil: report.link.clone(),
        flight_profile: (report.flight_wall_s > 0.0).then(|| report.profile.clone()),
        links: report.links.clone(),
    };
    log.rec.write(Topic::RunEnd, t_ns, &end)
}

impl FlightReport {
    /// A report of the world as it is, before any frame (a flight that never began
    /// has one too), judged by the backend's landing rule on the truth `samples`
    /// recorded (the ones `rig eval` reads back).
    pub fn from_world(world: &World, samples: &[LandingSample], time_us: u64, cause: EndCause, detail: String, backend: &'static str) -> Self {
        let touchdowns = world.contact.touchdowns.clone();
        let on_pad = touchdowns.iter().rfind(|t| t.surface == Surface::Pad);
        let landing_rule = LandingRule::of_backend(backend);
        let landing: Vec<LandingTouchdown> = touchdowns.iter().map(|t| LandingTouchdown { time_s: t.time_s, on_pad: t.surface == Surface::Pad }).collect();
        FlightReport {
            sim_time_s: time_us as f64 * 1e-6,
            end_time_ns: time_us * 1000,
            cause,
            detail,
            agent_exit_code: None,
            frames_sent: 0,
            frames_dropped: 0,
            frames_detected: 0,
            lockstep_timeouts: 0,
            landed_on_pad: crate::landing::landed_on_pad(landing_rule, &landing, samples, world.contact.crash.is_some()),
            landing_rule,
            touchdown_error_m: on_pad.and_then(|t| t.offset_in_pad_m).map(|[x, y]| (x * x + y * y).sqrt()),
            crash: world.contact.crash.map(|(t, c)| format!("{c:?} at {t:.2} s")),
            final_armed: false,
            touchdowns,
            flight_wall_s: 0.0,
            backend,
            link: None,
            profile: FlightProfile::default(),
            links: Vec::new(),
        }
    }
}
