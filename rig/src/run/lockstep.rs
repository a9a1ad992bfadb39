//! One flight of the agent process against a vehicle side (`side::VehicleSide`: the
//! built-in vehicle, PX4 SITL or a Pixhawk on the rig's world, or a vehicle attached
//! to), in lockstep: the world advances only once the agent has answered the current
//! frame and the MAVLink messages its answer names have arrived, so a flight against
//! the built-in vehicle is deterministic for a seed and as fast as the machine allows
//! (or paced by the wall clock with `realtime`).
//!
//! Wires: MAVLink over UDP on 127.0.0.1 (the agent connects with `udpout:`, as a
//! companion computer to PX4's API port; an optional GCS gets the vehicle's GCS link),
//! frames over the frame stream (TCP). Everything that crosses a wire, the true state
//! and the agent's output go to the recorder.

use std::collections::VecDeque;
use std::ffi::OsString;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use base64::Engine as _;
use nalgebra::{Isometry3, UnitQuaternion, Vector3};
use serde::Serialize;
use tokio::net::UdpSocket;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::{End, EndReason, FrameHeader};
use vision_contract::stream_io::{FrameServer, Offer};
use vision_contract::vehicle::VehiclePick;
use mavlink::dialects::common::MavMessage;

use crate::camera::capture::CameraTimeline;
use crate::camera::render::{PadPose, RenderSettings};
use crate::camera::worker::{CameraWorker, FrameJob, RenderedFrame};
use crate::config::SimConfig;
use crate::error::{Error, Result};
use crate::landing::{LandingRule, LandingSample, LandingTouchdown};
use crate::link::codec::Decoded;
use crate::process_group::ProcessGroup;
use crate::record::topics::{self, CameraCalibration, CameraFrame, CompressedImage, Contact, FlightProfile, FrameTransform, FrameTransforms, Party, Pose, PoseInFrame, Quaternion, RunEnd, Time, TruthState, Vector3 as Vec3, Wind};
use crate::record::{Recorder, Topic};
use crate::world::contact::{Surface, Touchdown};
use crate::world::World;

use super::side::VehicleSide;

/// The agent's MAVLink identity (MAV_COMP_ID_ONBOARD_COMPUTER of system 1).
const AGENT_SYSTEM: u32 = 1;
const AGENT_COMPONENT: u8 = 191;
/// How long the world waits for an answer, or for the messages it names, before the
/// agent counts as hung.
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(5);
/// An agent being ended gets this long after SIGTERM before its group is killed.
const AGENT_STOP_GRACE: Duration = Duration::from_secs(2);
/// How long the agent's pipes may stay open after its group ended (a helper that left
/// the group) before its console is no longer read.
const CONSOLE_DRAIN_TIMEOUT: Duration = Duration::from_secs(5);
/// How often the truth, the wind and the camera's calibration go into the record.
const TRUTH_EVERY_US: u64 = 20_000;
const WIND_EVERY_US: u64 = 100_000;
const CALIBRATION_EVERY_US: u64 = 1_000_000;
pub(crate) const API_LINK: usize = 0;
pub(crate) const GCS_LINK: usize = 1;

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
}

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
}

fn addr_err(e: std::io::Error) -> Error {
    Error::Address { address: "127.0.0.1:0".into(), message: e.to_string() }
}

/// The recorder's side of the flight: every write goes through here.
pub(crate) struct Log<'a> {
    pub(crate) rec: &'a mut Recorder,
}

impl Log<'_> {
    pub(crate) fn event(&mut self, t_ns: u64, level: u8, message: &str) -> Result<()> {
        tracing::info!(target: "run", "{message}");
        self.rec.write(Topic::Events, t_ns, &topics::Log::line(t_ns, level, "rig", message))
    }

    pub(crate) fn mavlink(&mut self, t_ns: u64, source: Party, destination: Party, decoded: &Decoded, raw: &[u8]) -> Result<()> {
        crate::record::record_mavlink(self.rec, t_ns, source, destination, decoded, raw)
    }

    /// Records the world's truth now; the state recorded.
    fn truth(&mut self, t_ns: u64, side: &impl VehicleSide, camera: &CameraModel) -> Result<TruthState> {
        let world = side.world();
        let s = &world.vehicle.state;
        let p = &world.platform.state;
        let q = s.ned_from_body;
        let pad_q = UnitQuaternion::from_euler_angles(0.0, 0.0, p.heading);
        let pose = |pos: &Vector3<f64>, q: &UnitQuaternion<f64>| PoseInFrame { timestamp: Time::from_ns(t_ns), frame_id: "ned".into(), pose: Pose { position: Vec3::of(pos), orientation: Quaternion::of(q) } };
        self.rec.write(Topic::TruthDrone, t_ns, &pose(&s.pos_in_ned, &q))?;
        self.rec.write(Topic::TruthPlatform, t_ns, &pose(&p.pad_centre_in_ned, &pad_q))?;
        let cam = camera.body_from_camera();
        let tf = |parent: &str, child: &str, pos: &Vector3<f64>, q: &UnitQuaternion<f64>| FrameTransform {
            timestamp: Time::from_ns(t_ns),
            parent_frame_id: parent.into(),
            child_frame_id: child.into(),
            translation: Vec3::of(pos),
            rotation: Quaternion::of(q),
        };
        // ENU map -> NED: swap x and y, flip z (a half turn about the NE diagonal).
        let enu_from_ned = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(0.0, std::f64::consts::FRAC_1_SQRT_2, std::f64::consts::FRAC_1_SQRT_2, 0.0));
        self.rec.write(
            Topic::Tf,
            t_ns,
            &FrameTransforms {
                transforms: vec![
                    tf("map", "ned", &Vector3::zeros(), &enu_from_ned),
                    tf("ned", "drone", &s.pos_in_ned, &q),
                    tf("drone", "camera", &cam.translation.vector, &cam.rotation),
                    tf("ned", "platform", &p.pad_centre_in_ned, &pad_q),
                ],
            },
        )?;
        let state = TruthState::of(world, t_ns, side.armed(), &side.mode_name());
        self.rec.write(Topic::TruthState, t_ns, &state)?;
        Ok(state)
    }

    fn calibration(&mut self, t_ns: u64, camera: &CameraModel) -> Result<()> {
        let k = camera.k();
        self.rec.write(
            Topic::CameraCalibration,
            t_ns,
            &CameraCalibration {
                timestamp: Time::from_ns(t_ns),
                frame_id: "camera".into(),
                width: camera.width,
                height: camera.height,
                distortion_model: "plumb_bob".into(),
                d: camera.distortion_coefficients().to_vec(),
                k: [k[(0, 0)], 0.0, k[(0, 2)], 0.0, k[(1, 1)], k[(1, 2)], 0.0, 0.0, 1.0],
                r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                p: [k[(0, 0)], 0.0, k[(0, 2)], 0.0, 0.0, k[(1, 1)], k[(1, 2)], 0.0, 0.0, 0.0, 1.0, 0.0],
            },
        )
    }
}

fn log_level(line: &str) -> u8 {
    if line.contains("ERROR") || line.contains("panicked") {
        4
    } else if line.contains("WARN") {
        3
    } else if line.contains("DEBUG") || line.contains("TRACE") {
        1
    } else {
        2
    }
}

fn seq_reached(seen: Option<u8>, wanted: u8) -> bool {
    seen.is_some_and(|s| (s.wrapping_sub(wanted) as i8) >= 0)
}

/// The agent's MAVLink link (and a GCS's): what the vehicle side sends goes out in
/// datagrams of up to 1400 bytes; the sequence of the vehicle's last message to the
/// agent is the next frame's barrier.
pub(crate) struct Wires {
    api: UdpSocket,
    gcs: Option<(UdpSocket, SocketAddr)>,
    agent_peer: Option<SocketAddr>,
    last_from_agent: Option<u8>,
    last_sent: Option<u8>,
    /// The vehicle's autopilot, whose sequence numbers the frames' barriers name.
    vehicle: VehiclePick,
    /// The agent's last reported stage (its `stage` NAMED_VALUE_FLOAT).
    agent_stage: Option<f64>,
    datagrams: [Vec<u8>; 2],
    buf: Vec<u8>,
}

impl Wires {
    pub(crate) fn has_gcs(&self) -> bool {
        self.gcs.is_some()
    }

    /// Whether a message from `header` is the vehicle's autopilot's (known from its
    /// first HEARTBEAT through `send`).
    pub(crate) fn is_vehicle(&self, header: &mavlink::MavHeader) -> bool {
        self.vehicle.is_vehicle(header.system_id, header.component_id)
    }

    /// Whether the vehicle's autopilot has been heard (or was known beforehand).
    pub(crate) fn vehicle_known(&self) -> bool {
        self.vehicle.picked().is_some()
    }

    /// One MAVLink frame from the vehicle side for the agent (`API_LINK`) or the GCS,
    /// recorded as sent by `source`.
    pub(crate) fn send(&mut self, link: usize, t_ns: u64, source: Party, decoded: &Decoded, raw: &[u8], log: &mut Log) -> Result<()> {
        let destination = if link == API_LINK { Party::Agent } else { Party::Gcs };
        log.mavlink(t_ns, source, destination, decoded, raw)?;
        let h = decoded.header();
        if let Decoded::Message(_, MavMessage::HEARTBEAT(hb)) = decoded {
            if self.vehicle.heartbeat(h.system_id as u8, h.component_id, hb.autopilot as u8) {
                log.event(t_ns, 2, &format!("the vehicle is MAVLink system {} component {} ({:?})", h.system_id, h.component_id, hb.autopilot))?;
            }
        }
        if link == API_LINK && self.is_vehicle(h) {
            self.last_sent = Some(h.sequence);
        }
        if self.datagrams[link].len() + raw.len() > 1400 {
            self.flush_link(link);
        }
        self.datagrams[link].extend_from_slice(raw);
        Ok(())
    }

    fn flush_link(&mut self, link: usize) {
        let d = &mut self.datagrams[link];
        if d.is_empty() {
            return;
        }
        match link {
            API_LINK => {
                if let Some(peer) = self.agent_peer {
                    let _ = self.api.try_send_to(d, peer);
                }
            }
            _ => {
                if let Some((s, addr)) = &self.gcs {
                    let _ = s.try_send_to(d, *addr);
                }
            }
        }
        d.clear();
    }

    /// Sends what is queued.
    pub(crate) fn flush(&mut self) {
        self.flush_link(API_LINK);
        self.flush_link(GCS_LINK);
    }

    /// Feeds a datagram from the agent (API socket) or the GCS to the vehicle side.
    fn deliver(&mut self, side: &mut impl VehicleSide, log: &mut Log, n: usize, from_gcs: bool) -> Result<()> {
        let t_ns = side.time_us() * 1000;
        let (source, destination) = (if from_gcs { Party::Gcs } else { Party::Agent }, side.speaker());
        let mut records = Vec::new();
        let last = side.receive(from_gcs, &self.buf[..n], &mut |d, raw| records.push((d.clone(), raw.to_vec())));
        for (d, raw) in &records {
            log.mavlink(t_ns, source, destination, d, raw)?;
            if let (false, Decoded::Message(_, MavMessage::NAMED_VALUE_FLOAT(v))) = (from_gcs, d) {
                if v.name.to_str().is_ok_and(|n| n.trim_end_matches('\0') == vision_contract::telemetry::STAGE_VALUE) {
                    self.agent_stage = Some(f64::from(v.value));
                }
            }
        }
        if !from_gcs {
            if let Some(h) = last {
                if h.system_id == AGENT_SYSTEM && h.component_id == AGENT_COMPONENT {
                    self.last_from_agent = Some(h.sequence);
                }
            }
        }
        Ok(())
    }

    /// What a ground station sent since the last step. The agent's messages are taken
    /// only at frame barriers (`Waiter`), so that they land at the same simulated time
    /// in every run.
    fn poll_gcs(&mut self, side: &mut impl VehicleSide, log: &mut Log) -> Result<()> {
        while let Some(Ok((n, _))) = self.gcs.as_ref().map(|(s, _)| s.try_recv_from(&mut self.buf)) {
            self.deliver(side, log, n, true)?;
        }
        Ok(())
    }

    /// Everything left at the end of the flight.
    fn drain(&mut self, side: &mut impl VehicleSide, log: &mut Log) -> Result<()> {
        while let Ok((n, from)) = self.api.try_recv_from(&mut self.buf) {
            self.agent_peer = Some(from);
            self.deliver(side, log, n, false)?;
        }
        self.poll_gcs(side, log)
    }
}

/// Flies the agent until it exits, hangs, the duration is over or `cancel` fires,
/// recording everything, the run's end last; the MCAP is finished by the caller.
pub(crate) async fn fly(setup: &FlightSetup, side: &mut impl VehicleSide, rec: &mut Recorder, cancel: CancellationToken) -> Result<FlightReport> {
    let mut report = fly_recorded(setup, side, rec, cancel).await?;
    let t_ns = report.end_time_ns;
    let mut log = Log { rec };
    let summary = side.finish(t_ns, &mut log).await?;
    if let Some(note) = summary.note {
        report.detail = format!("{} ({note})", report.detail);
    }
    report.link = summary.link;
    report.profile.vehicle_cpu_s = summary.vehicle_cpu_s;
    record_run_end(log.rec, &report)?;
    Ok(report)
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
    };
    log.rec.write(Topic::RunEnd, t_ns, &end)
}

async fn fly_recorded(setup: &FlightSetup, side: &mut impl VehicleSide, rec: &mut Recorder, cancel: CancellationToken) -> Result<FlightReport> {
    let mut log = Log { rec };
    let api = UdpSocket::bind("127.0.0.1:0").await.map_err(addr_err)?;
    let mavlink_port = api.local_addr().map_err(addr_err)?.port();
    let gcs = match setup.gcs {
        Some(addr) => Some((UdpSocket::bind("127.0.0.1:0").await.map_err(addr_err)?, addr)),
        None => None,
    };
    let vehicle = VehiclePick::new(side.vehicle_system());
    let mut wires = Wires { api, gcs, agent_peer: None, last_from_agent: None, last_sent: None, vehicle, agent_stage: None, datagrams: [Vec::with_capacity(2048), Vec::with_capacity(2048)], buf: vec![0u8; 65_536] };
    let server = FrameServer::bind(&"tcp://127.0.0.1:0".parse().map_err(Error::Render)?).await?;
    // The renderer is built on its thread while the agent starts.
    let mut camera = CameraWorker::start(&setup.camera, &setup.layout, setup.render)?;

    let (program, args) = setup.agent_command.split_first().ok_or_else(|| Error::Render("no agent command".into()))?;
    let mut command = tokio::process::Command::new(program);
    command
        .args(args)
        .arg("--mavlink")
        .arg(format!("udpout:127.0.0.1:{mavlink_port}"))
        .arg("--camera")
        .arg(server.endpoint.to_string())
        .arg("--pad")
        .arg(&setup.layout_path)
        .arg("--camera-model")
        .arg(&setup.camera_path)
        .env("NO_COLOR", "1")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        // Its own process group: ending the agent ends the helpers it started too.
        .process_group(0)
        .kill_on_drop(true);
    if let Some(config) = &setup.agent_config {
        command.arg("--config").arg(config);
    }
    log.event(0, 2, &format!("starting the agent: {}", setup.agent_command.iter().map(|a| a.to_string_lossy()).collect::<Vec<_>>().join(" ")))?;
    let mut child = match command.spawn() {
        Ok(c) => c,
        Err(e) => {
            let detail = format!("the agent could not start: {}: {e}", program.to_string_lossy());
            log.event(0, 4, &detail)?;
            return Ok(report(side, &[], EndCause::AgentCrashed, detail, None, 0, 0, 0, 0));
        }
    };
    let group = ProcessGroup::of(&child);
    let (lines_tx, mut lines) = mpsc::unbounded_channel::<String>();
    let console = crate::console::forward_lines(&mut child, lines_tx);
    let record_lines = |log: &mut Log, lines: &mut mpsc::UnboundedReceiver<String>, t_ns: u64| -> Result<()> {
        while let Ok(line) = lines.try_recv() {
            let line = crate::console::strip_ansi(&line);
            log.rec.write(Topic::AgentLog, t_ns, &topics::Log::line(t_ns, log_level(&line), "agent", line))?;
        }
        Ok(())
    };

    let mut frames = tokio::select! {
        r = tokio::time::timeout(Duration::from_secs(10), server.accept()) => match r {
            Ok(Ok(link)) => link,
            Ok(Err(e)) => return Err(e.into()),
            Err(_) => {
                group.stop(&mut child, AGENT_STOP_GRACE).await;
                console.drained(CONSOLE_DRAIN_TIMEOUT).await;
                record_lines(&mut log, &mut lines, 0)?;
                let detail = "the agent never connected to the frame stream within 10 s".to_string();
                log.event(0, 4, &detail)?;
                return Ok(report(side, &[], EndCause::AgentHung, detail, None, 0, 0, 0, 0));
            }
        },
        status = child.wait() => {
            group.stop(&mut child, AGENT_STOP_GRACE).await;
            console.drained(CONSOLE_DRAIN_TIMEOUT).await;
            record_lines(&mut log, &mut lines, 0)?;
            let code = status.ok().and_then(|s| s.code());
            let detail = format!("the agent exited before connecting (status {code:?})");
            log.event(0, 4, &detail)?;
            let cause = if code.is_some() { EndCause::AgentFailed } else { EndCause::AgentCrashed };
            return Ok(report(side, &[], cause, detail, code, 0, 0, 0, 0));
        }
    };
    log.event(0, 2, "the agent connected to the frame stream")?;
    log.calibration(0, &setup.camera)?;

    camera.ready().await?;
    let mut timeline = CameraTimeline::new(&setup.camera);
    let latency_us = (setup.camera.latency_s * 1e6).round() as u64;
    // When each exposure handed to the camera thread is delivered.
    let mut deliveries: VecDeque<u64> = VecDeque::new();
    let (mut sent, mut detected_count, mut timeouts) = (0u64, 0u64, 0u64);
    let mut sequence = 0u64;
    let end_us = (setup.duration_s * 1e6) as u64;
    let mut ended: Option<(EndCause, String, Option<i32>)> = None;
    let mut armed_ever = false;
    let mut touchdowns_logged = 0;
    let mut crash_logged = false;
    let started = Instant::now();
    let rig_cpu_at_start = crate::process_group::own_cpu_s();
    let mut profile = FlightProfile::default();
    let mut gone_at_end = false;
    let mut pending: Option<(FrameHeader, CameraFrame)> = None;
    // What the landing rule reads of every truth sample recorded (eval reads the same).
    let mut landing_samples: Vec<LandingSample> = Vec::new();

    let mut platform_stopped = false;
    'flight: while side.time_us() < end_us {
        if setup.stop_with_platform && side.world().platform.arrived() {
            platform_stopped = true;
            break;
        }
        if cancel.is_cancelled() {
            ended = Some((EndCause::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into(), None));
            break;
        }
        wires.poll_gcs(side, &mut log)?;
        let before_us = side.time_us();
        let stepped = timed(&mut profile.vehicle_s, side.step(&mut wires, &mut log, &cancel)).await?;
        if let Some((cause, detail)) = stepped {
            log.event(side.time_us() * 1000, 4, &detail)?;
            ended = Some((cause, detail, None));
            break;
        }
        wires.flush();
        let now_us = side.time_us();
        let t_ns = now_us * 1000;
        let crossed = |every_us: u64| now_us / every_us != before_us / every_us;
        armed_ever |= side.armed();
        start_platform_on_event(setup, side, &wires, &mut log, t_ns)?;
        if crossed(TRUTH_EVERY_US) {
            landing_samples.push(LandingSample::from(&log.truth(t_ns, side, &setup.camera)?));
            record_lines(&mut log, &mut lines, t_ns)?;
        }
        if crossed(WIND_EVERY_US) {
            let w = side.world().air_vel_in_ned;
            log.rec.write(Topic::Wind, t_ns, &Wind { time_s: t_ns as f64 * 1e-9, air_vel_ned: w.into() })?;
        }
        if crossed(CALIBRATION_EVERY_US) {
            log.calibration(t_ns, &setup.camera)?;
            // Read while it runs: an agent that exits by itself takes its figure along.
            profile.agent_cpu_s = group.leader_cpu_s().or(profile.agent_cpu_s);
        }
        let contact = &side.world().contact;
        while touchdowns_logged < contact.touchdowns.len() {
            let td = contact.touchdowns[touchdowns_logged];
            touchdowns_logged += 1;
            log.rec.write(Topic::TruthContact, t_ns, &Contact::touchdown(&td))?;
            log.event(t_ns, 2, &format!("touchdown on the {:?} at {:.2} s, {:.2} m/s", td.surface, td.time_s, td.impact_speed_mps))?;
        }
        if let (Some((t, cause)), false) = (contact.crash, crash_logged) {
            crash_logged = true;
            log.rec.write(Topic::TruthContact, t_ns, &Contact::Crash { time_s: t, cause: cause.into() })?;
            log.event(t_ns, 4, &format!("crash: {cause:?} at {t:.2} s"))?;
        }

        let s = &side.world().vehicle.state;
        let p = &side.world().platform.state;
        timeline.record(now_us, &Isometry3::from_parts(s.pos_in_ned.into(), s.ned_from_body), PadPose { centre_in_ned: p.pad_centre_in_ned, heading: p.heading });
        if let Some(exposure) = timeline.due(now_us) {
            // Rendered on the camera thread while the vehicle steps on to its delivery.
            let at = exposure.mid_us + latency_us;
            let with_jpeg = setup.image_every > 0 && exposure.index % setup.image_every as u64 == 0;
            camera.submit(FrameJob { exposure, with_jpeg })?;
            deliveries.push_back(at);
        }
        while deliveries.front().is_some_and(|at| *at <= now_us) {
            deliveries.pop_front();
            let RenderedFrame { exposure, pixels, tags_in_view: in_view, blur_px: blur, jpeg } = timed(&mut profile.camera_wait_s, camera.take()).await?;
            let header = FrameHeader {
                sequence,
                capture_time_us: exposure.mid_us.saturating_add_signed(side.clock_offset_us()),
                mavlink_barrier: if wires.agent_peer.is_some() { wires.last_sent } else { None },
                pixel_format: setup.render.format,
                width: setup.camera.width,
                height: setup.camera.height,
                stride: setup.camera.width * setup.render.format.channels(),
                dropped_frames: 0,
            };
            if let Some(jpeg) = jpeg {
                let data = base64::engine::general_purpose::STANDARD.encode(jpeg);
                log.rec.write(Topic::CameraImage, t_ns, &CompressedImage { timestamp: Time::from_ns(exposure.mid_us * 1000), frame_id: "camera".into(), data, format: "jpeg".into() })?;
            }
            sequence += 1;
            let mut record = CameraFrame {
                sequence: header.sequence,
                capture_time_s: exposure.mid_us as f64 * 1e-6,
                delivered_time_s: t_ns as f64 * 1e-9,
                tags_in_view: in_view,
                answered: false,
                detected: false,
                dropped: false,
                blur_px: [blur.x, blur.y],
            };
            // Pipelined: the previous frame's reaction lands now, before this frame goes.
            if let Some((previous, previous_record)) = pending.take() {
                let mut waiter = Waiter { frames: &mut frames, wires: &mut wires, side: &mut *side, log: &mut log, child: &mut child, group, cancel: &cancel };
                let outcome = timed(&mut profile.agent_wait_s, waiter.answer(&previous, previous_record, t_ns, &mut detected_count)).await?;
                if let Some(end) = outcome {
                    if end.0 == EndCause::AgentHung {
                        timeouts += 1;
                    }
                    ended = end.1;
                    break 'flight;
                }
            }
            let offered = frames.offer(&header, &pixels)?;
            if offered != Offer::Queued {
                if frames.is_gone() {
                    // The agent has closed its side: this frame never existed for it.
                    gone_at_end = true;
                    break 'flight;
                }
                record.dropped = true;
                log.rec.write(Topic::CameraFrames, t_ns, &record)?;
                continue;
            }
            sent += 1;
            if setup.pipelined {
                pending = Some((header, record));
                continue;
            }
            let mut waiter = Waiter { frames: &mut frames, wires: &mut wires, side: &mut *side, log: &mut log, child: &mut child, group, cancel: &cancel };
            let outcome = timed(&mut profile.agent_wait_s, waiter.answer(&header, record, t_ns, &mut detected_count)).await?;
            if let Some(end) = outcome {
                if end.0 == EndCause::AgentHung {
                    timeouts += 1;
                }
                ended = end.1;
                break 'flight;
            }
        }
        if setup.realtime {
            let ahead = Duration::from_micros(side.time_us()).saturating_sub(started.elapsed());
            if ahead > Duration::from_millis(2) {
                tokio::time::sleep(ahead).await;
                profile.paced_s += ahead.as_secs_f64();
            }
        }
    }
    // The last frame's answer, when the flight ended with one outstanding.
    if let (Some((previous, record)), None) = (pending.take(), &ended) {
        let t_ns = side.time_us() * 1000;
        if !frames.is_gone() {
            let mut waiter = Waiter { frames: &mut frames, wires: &mut wires, side: &mut *side, log: &mut log, child: &mut child, group, cancel: &cancel };
            if let Some(end) = waiter.answer(&previous, record, t_ns, &mut detected_count).await? {
                if end.0 == EndCause::AgentHung {
                    timeouts += 1;
                }
                ended = end.1;
            }
        }
    }
    wires.drain(side, &mut log)?;
    let t_ns = side.time_us() * 1000;
    let dropped = frames.dropped() - gone_at_end as u64;
    frames.end(&End { reason: EndReason::Finished, message: "the run is over".into() }).await;
    let (cause, detail, code) = match ended {
        Some(e) => e,
        None => {
            // The duration is over (or the agent closed its stream): let it exit.
            match tokio::time::timeout(Duration::from_secs(5), child.wait()).await {
                Ok(Ok(status)) if platform_stopped => (EndCause::PlatformStopped, "the platform drove its whole path".into(), status.code()),
                Ok(Ok(status)) if side.time_us() < end_us => agent_exit(status.code()),
                Ok(Ok(status)) => (EndCause::DurationReached, format!("the duration of {} s was reached", setup.duration_s), status.code()),
                _ if platform_stopped => {
                    group.stop(&mut child, AGENT_STOP_GRACE).await;
                    (EndCause::PlatformStopped, "the platform drove its whole path; the agent was stopped".into(), None)
                }
                _ => {
                    group.stop(&mut child, AGENT_STOP_GRACE).await;
                    (EndCause::DurationReached, format!("the duration of {} s was reached; the agent was stopped", setup.duration_s), None)
                }
            }
        }
    };
    // A flight that ended by itself without ever arming says so; one cut short by the
    // agent, the vehicle side or a signal keeps its own cause.
    let ended_by_itself = matches!(cause, EndCause::DurationReached | EndCause::PlatformStopped | EndCause::AgentFinished | EndCause::AgentFailed);
    let (cause, detail) = if !armed_ever && ended_by_itself {
        (EndCause::NeverArmed, format!("the vehicle never armed ({detail})"))
    } else {
        (cause, detail)
    };
    let flight_wall_s = started.elapsed().as_secs_f64();
    profile.loop_s = (flight_wall_s - profile.vehicle_s - profile.agent_wait_s - profile.camera_wait_s - profile.paced_s).max(0.0);
    profile.rig_cpu_s = crate::process_group::own_cpu_s().zip(rig_cpu_at_start).map(|(end, start)| end - start);
    profile.agent_cpu_s = group.leader_cpu_s().or(profile.agent_cpu_s);
    // The agent's whole group is ended (a hung or crashed agent's helpers too, and an
    // agent still running after the run's own end), and its console read to the end.
    group.stop(&mut child, AGENT_STOP_GRACE).await;
    console.drained(CONSOLE_DRAIN_TIMEOUT).await;
    record_lines(&mut log, &mut lines, t_ns)?;
    let mut report = report(side, &landing_samples, cause, detail, code, sent, dropped, detected_count, timeouts);
    report.flight_wall_s = flight_wall_s;
    report.profile = profile;
    Ok(report)
}

/// Awaits `work`, adding the wall-clock seconds it took to `total` (the flight's profile).
async fn timed<T>(total: &mut f64, work: impl std::future::Future<Output = T>) -> T {
    let started = Instant::now();
    let out = work.await;
    *total += started.elapsed().as_secs_f64();
    out
}

/// Starts the platform when the scenario's start event has come (`platform.start`),
/// and says when in the record.
fn start_platform_on_event(setup: &FlightSetup, side: &mut impl VehicleSide, wires: &Wires, log: &mut Log, t_ns: u64) -> Result<()> {
    use crate::world::platform::StartEvent;
    let Some(start) = &setup.sim.platform.start else { return Ok(()) };
    if side.world().platform.departs_at_s().is_some() {
        return Ok(());
    }
    let (came, what) = match start.on {
        StartEvent::Armed => (side.armed(), "the vehicle armed".to_string()),
        StartEvent::Airborne => (side.world().last_contact.feet_in_contact == 0, "the vehicle left the ground".to_string()),
        StartEvent::AgentStage => {
            let stage = start.stage.as_deref().unwrap_or("");
            (wires.agent_stage.is_some_and(|code| vision_contract::telemetry::stage_name(code) == stage), format!("the agent reached {stage}"))
        }
    };
    if let (true, Some(at)) = (came, came.then(|| side.world_mut().platform.start_event()).flatten()) {
        log.event(t_ns, 2, &format!("platform start: {what} at {:.3} s; the rover drives off at {at:.3} s", t_ns as f64 * 1e-9))?;
    }
    Ok(())
}

/// Waits, in lockstep, for a frame's answer and every MAVLink message it names, while
/// delivering what the agent sends; records the frame.
struct Waiter<'a, 'b, V> {
    frames: &'a mut vision_contract::stream_io::FrameLink,
    wires: &'a mut Wires,
    side: &'a mut V,
    log: &'a mut Log<'b>,
    child: &'a mut tokio::process::Child,
    group: ProcessGroup,
    cancel: &'a CancellationToken,
}

type Ending = (EndCause, Option<(EndCause, String, Option<i32>)>);

impl<V: VehicleSide> Waiter<'_, '_, V> {
    /// None when the answer came; otherwise how the flight ends (the inner None: the
    /// agent closed its stream, the ordinary end of a finished agent).
    async fn answer(&mut self, header: &FrameHeader, mut record: CameraFrame, t_ns: u64, detected: &mut u64) -> Result<Option<Ending>> {
        let deadline = tokio::time::Instant::now() + ANSWER_TIMEOUT;
        let mut wanted: Option<Option<u8>> = None;
        let mut last = false;
        let outcome = loop {
            if let Some(w) = wanted {
                if w.is_none_or(|w| seq_reached(self.wires.last_from_agent, w)) {
                    // The agent's last answer ends the flight here, the same in every run.
                    break last.then_some((EndCause::AgentFinished, None));
                }
            }
            tokio::select! {
                answer = self.frames.next_answer(), if wanted.is_none() => match answer {
                    Some(Ok(a)) if a.sequence == header.sequence => {
                        record.answered = true;
                        record.detected = a.detected;
                        if a.detected {
                            *detected += 1;
                        }
                        last = a.last;
                        wanted = Some(a.last_mavlink_sequence);
                    }
                    Some(Ok(_)) => {}
                    Some(Err(e)) => {
                        let detail = format!("frame stream: {e}");
                        self.log.event(t_ns, 4, &detail)?;
                        break Some((EndCause::FrameStreamError, Some((EndCause::FrameStreamError, detail, None))));
                    }
                    // The agent closed its stream without a last answer: this frame
                    // never reached it.
                    None => return Ok(Some((EndCause::AgentFinished, None))),
                },
                r = self.wires.api.recv_from(&mut self.wires.buf) => if let Ok((n, from)) = r {
                    self.wires.agent_peer = Some(from);
                    self.wires.deliver(self.side, self.log, n, false)?;
                },
                _ = tokio::time::sleep_until(deadline) => {
                    let detail = format!("the agent did not answer frame {} within {:?}", header.sequence, ANSWER_TIMEOUT);
                    self.log.event(t_ns, 4, &detail)?;
                    self.group.stop(self.child, AGENT_STOP_GRACE).await;
                    break Some((EndCause::AgentHung, Some((EndCause::AgentHung, detail, None))));
                }
                _ = self.cancel.cancelled() => {
                    break Some((EndCause::Interrupted, Some((EndCause::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into(), None))));
                }
            }
        };
        self.log.rec.write(Topic::CameraFrames, t_ns, &record)?;
        Ok(outcome)
    }
}

fn agent_exit(code: Option<i32>) -> (EndCause, String, Option<i32>) {
    match code {
        Some(0) => (EndCause::AgentFinished, "the agent finished (exit status 0)".into(), Some(0)),
        Some(c) => (EndCause::AgentFailed, format!("the agent exited with status {c}"), Some(c)),
        None => (EndCause::AgentCrashed, "the agent was killed by a signal".into(), None),
    }
}

#[allow(clippy::too_many_arguments)]
fn report(side: &impl VehicleSide, samples: &[LandingSample], cause: EndCause, detail: String, agent_exit_code: Option<i32>, sent: u64, dropped: u64, detected: u64, timeouts: u64) -> FlightReport {
    let world = side.world();
    let mut report = FlightReport::from_world(world, samples, side.time_us(), cause, detail, side.name());
    report.agent_exit_code = agent_exit_code;
    report.frames_sent = sent;
    report.frames_dropped = dropped;
    report.frames_detected = detected;
    report.lockstep_timeouts = timeouts;
    report.final_armed = side.armed();
    report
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
        }
    }
}
