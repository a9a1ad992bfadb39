//! The agent's I/O: a camera source and a MAVLink link around the I/O-free mission.
//! Its clock is the frames' capture times; the wall clock only watches for a camera
//! that has gone silent.
//!
//! Exit status: 0 landed (or a follow mission that ran to the end of the stream),
//! 1 an internal failure, 2 bad input, 3 the pad lost or never found, 4 the vehicle
//! gone, 5 the camera gone or broken, 6 the stream ended before landing.

#![allow(deprecated)] // MAV_FRAME_BODY_NED is PX4's frame for the paper's setpoints.

use std::sync::Arc;
use std::time::Duration;

use mavlink::dialects::common::*;
use mavlink::{AsyncMavConnection, MavHeader};
use nalgebra::Vector3;
use tokio::sync::mpsc;
use tokio_util::sync::CancellationToken;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::{Answer, EndReason, Message, PixelFormat};
use vision_contract::stream_io::{Endpoint, FrameClient};
use vision_contract::vehicle::VehiclePick;

use crate::config::{AgentConfig, MissionKind};
use crate::estimate::{Sighting, VehicleTrack};
use crate::mission::{Action, FrameInput, Mission, Outcome, Severity, VehicleStatus};
use crate::pipeline::{FramePipeline, FreezeWatch, Look};
use crate::{Error, Result};

pub const SYSTEM_ID: u8 = 1;
/// MAV_COMP_ID_ONBOARD_COMPUTER.
pub const COMPONENT_ID: u8 = 191;
/// How long a frame waits for the MAVLink message its barrier names.
const BARRIER_TIMEOUT: Duration = Duration::from_secs(2);
/// An image unchanged this long (capture time) is a frozen camera; shorter repeats are
/// a scene that did not change.
const FREEZE_AFTER_US: u64 = 200_000;
/// Consecutive unusable frames before the camera counts as broken.
const MAX_BAD_FRAMES: u32 = 30;

pub struct Options {
    pub mavlink: String,
    pub camera: String,
    pub layout: PadLayout,
    pub camera_model: CameraModel,
    pub config: AgentConfig,
    /// The vehicle's system (None: the first autopilot heard, as MAVSDK does).
    pub vehicle_system: Option<u8>,
}

/// One image, whatever the source.
struct Image {
    sequence: u64,
    capture_time_us: u64,
    barrier: Option<u8>,
    mono: Option<(Vec<u8>, usize, usize)>,
    answer: bool,
}

enum Source {
    Stream(FrameClient),
    /// The OpenCV camera, in the helper process beside the agent.
    Camera(CameraHelper),
}

/// `agent-camera` (src/bin/agent-camera.rs): it opens an OpenCV camera and writes its
/// frames to its standard output in the frame stream, so that the agent itself links
/// neither OpenCV's videoio nor what that brings (GStreamer, FFmpeg: most of the
/// agent's start-up, the README's "Performance").
struct CameraHelper {
    child: tokio::process::Child,
    frames: FrameClient,
}

/// The camera helper's file name, looked for beside the agent's own executable.
pub const CAMERA_HELPER: &str = "agent-camera";

enum Next {
    Frame(Image),
    End { finished: bool, message: String },
    Broken(String),
}

impl Source {
    async fn open(uri: &str) -> Result<Self> {
        if is_frame_stream(uri) {
            let endpoint: Endpoint = uri.parse().map_err(|e| Error::Config(format!("--camera {e}")))?;
            return Ok(Source::Stream(FrameClient::connect(&endpoint).await?));
        }
        let path = std::env::current_exe().map_err(|e| Error::CameraHelper { path: CAMERA_HELPER.into(), source: e })?.with_file_name(CAMERA_HELPER);
        let mut child = tokio::process::Command::new(&path)
            .arg(uri)
            .stdin(std::process::Stdio::null())
            .stdout(std::process::Stdio::piped())
            // Its OpenCV's and its own messages go where the agent's go.
            .stderr(std::process::Stdio::inherit())
            // `close` kills and awaits it on every way out; this covers a panic.
            .kill_on_drop(true)
            .spawn()
            .map_err(|e| Error::CameraHelper { path: path.clone(), source: e })?;
        let stdout = child.stdout.take().expect("the helper's standard output is piped");
        Ok(Source::Camera(CameraHelper { child, frames: FrameClient::over(stdout, tokio::io::sink()) }))
    }

    async fn next(&mut self) -> Next {
        match self {
            Source::Stream(client) => match client.next().await {
                Ok(Message::Frame(f)) => Next::Frame(image_of(f, true)),
                Ok(Message::End(e)) => Next::End { finished: e.reason == EndReason::Finished, message: e.message },
                Ok(Message::Answer(_)) => Next::Broken("the rig sent an answer".into()),
                Err(e) => Next::Broken(e.to_string()),
            },
            // The helper's frames are not answered: nothing waits for them.
            Source::Camera(camera) => match camera.frames.next().await {
                Ok(Message::Frame(f)) => Next::Frame(image_of(f, false)),
                Ok(Message::End(e)) if e.reason == EndReason::Finished => Next::End { finished: true, message: e.message },
                // It could not open the camera, or could not convert a frame.
                Ok(Message::End(e)) => Next::Broken(e.message),
                Ok(Message::Answer(_)) => Next::Broken("the camera helper sent an answer".into()),
                // Its output ended without END, or inside a message: the helper is gone,
                // and so is the camera.
                Err(e) => {
                    let status = camera.stop().await;
                    let why = match e {
                        vision_contract::Error::Transport(io) if io.kind() == std::io::ErrorKind::UnexpectedEof => "its output closed".to_string(),
                        other => other.to_string(),
                    };
                    Next::Broken(format!("the camera helper {CAMERA_HELPER} ended ({status}) without ending its stream: {why}"))
                }
            },
        }
    }

    async fn answer(&mut self, answer: &Answer) -> Result<()> {
        match self {
            Source::Stream(client) => client.answer(answer).await.map_err(Error::from),
            Source::Camera(_) => Ok(()),
        }
    }

    /// Ends the camera helper, if any, and waits for it.
    async fn close(&mut self) {
        if let Source::Camera(camera) = self {
            camera.stop().await;
        }
    }
}

impl CameraHelper {
    /// Kills the helper (if it still runs) and waits for it: its exit status, said.
    async fn stop(&mut self) -> String {
        let _ = self.child.start_kill();
        match self.child.wait().await {
            Ok(status) => status.to_string(),
            Err(e) => format!("its exit status unknown: {e}"),
        }
    }
}

/// A frame of the frame stream as the agent's image.
fn image_of(f: vision_contract::stream::Frame, answer: bool) -> Image {
    let h = &f.header;
    let (width, height, stride) = (h.width as usize, h.height as usize, h.stride as usize);
    let mono = match h.pixel_format {
        PixelFormat::None => None,
        PixelFormat::Mono8 => Some((pack(f.pixels, width, height, stride, 1), width, height)),
        PixelFormat::Bgr8 => Some((bgr_to_mono(&f.pixels, width, height, stride), width, height)),
    };
    Image { sequence: h.sequence, capture_time_us: h.capture_time_us, barrier: h.mavlink_barrier, mono, answer }
}

/// The image without its rows' padding; rows without padding (the rig's frames) are
/// handed on as they came, without a copy.
fn pack(mut pixels: Vec<u8>, width: usize, height: usize, stride: usize, channels: usize) -> Vec<u8> {
    let row = width * channels;
    if stride == row {
        pixels.truncate(row * height);
        return pixels;
    }
    let mut out = Vec::with_capacity(row * height);
    for y in 0..height {
        out.extend_from_slice(&pixels[y * stride..y * stride + row]);
    }
    out
}

fn bgr_to_mono(pixels: &[u8], width: usize, height: usize, stride: usize) -> Vec<u8> {
    let mut out = Vec::with_capacity(width * height);
    for y in 0..height {
        for px in pixels[y * stride..y * stride + width * 3].chunks_exact(3) {
            // ITU-R BT.601 luma, as OpenCV's BGR2GRAY.
            out.push(((px[0] as u32 * 1868 + px[1] as u32 * 9617 + px[2] as u32 * 4899 + 8192) >> 14) as u8);
        }
    }
    out
}

/// The rig's frame stream; any other camera URI is OpenCV's (the camera helper's).
fn is_frame_stream(uri: &str) -> bool {
    uri.starts_with("tcp://") || uri.starts_with("unix://")
}

/// Network streams OpenCV opens itself (through FFmpeg or GStreamer).
const STREAM_SCHEMES: [&str; 6] = ["rtsp", "rtsps", "rtmp", "http", "https", "udp"];

/// A camera URI the agent cannot mean is bad input, said before anything starts: a
/// scheme nobody knows, a V4L2 address that names no device, a video file that is not
/// there. A device or stream that is named rightly but will not open is the camera
/// gone (exit 5), found when it is opened.
fn check_capture_uri(uri: &str) -> std::result::Result<(), String> {
    const EXPECTED: &str = "expected tcp://HOST:PORT, unix:///PATH, v4l2:///dev/videoN, gst:PIPELINE, rtsp:// (or another stream OpenCV opens) or a video file";
    if let Some(device) = uri.strip_prefix("v4l2://") {
        return match device.strip_prefix("/dev/video").map(str::parse::<u32>) {
            Some(Ok(_)) => Ok(()),
            _ => Err("expected v4l2:///dev/videoN (N a device number)".into()),
        };
    }
    if let Some(pipeline) = uri.strip_prefix("gst:") {
        return if pipeline.trim().is_empty() { Err("expected gst: followed by a GStreamer pipeline".into()) } else { Ok(()) };
    }
    if let Some((scheme, _)) = uri.split_once("://") {
        return if STREAM_SCHEMES.contains(&scheme.to_ascii_lowercase().as_str()) { Ok(()) } else { Err(format!("unknown scheme {scheme}://; {EXPECTED}")) };
    }
    if uri.is_empty() {
        return Err(EXPECTED.into());
    }
    // `frame%04d.png` is OpenCV's image sequence: the pattern is no file itself.
    if uri.contains('%') {
        return Ok(());
    }
    match std::fs::metadata(uri) {
        Ok(m) if m.is_file() => Ok(()),
        Ok(_) => Err(format!("a folder, not a video file; {EXPECTED}")),
        Err(e) => Err(format!("{e}; {EXPECTED}")),
    }
}

/// The MAVLink side: the connection, the sequence numbers it uses, what came in.
struct Link {
    conn: Arc<mavlink::AsyncConnection<MavMessage>>,
    sent: u64,
    incoming: mpsc::Receiver<(MavHeader, MavMessage)>,
    /// Sequence of the last message from the vehicle's autopilot.
    last_vehicle_sequence: Option<u8>,
    /// Which autopilot is the vehicle.
    vehicle: VehiclePick,
}

impl Link {
    async fn send(&mut self, message: &MavMessage) -> Result<()> {
        let header = MavHeader { system_id: SYSTEM_ID as u32, component_id: COMPONENT_ID, sequence: 0 };
        self.conn.send(&header, message).await.map_err(|e| Error::Config(format!("MAVLink send: {e}")))?;
        self.sent += 1;
        Ok(())
    }

    /// One incoming message: the vehicle's sequence number noted (the barrier), the
    /// vehicle's state updated.
    fn take(&mut self, vehicle: &mut VehicleState, header: &MavHeader, message: &MavMessage, now_us: u64) {
        if let MavMessage::HEARTBEAT(h) = message {
            if self.vehicle.heartbeat(header.system_id as u8, header.component_id, h.autopilot as u8) {
                tracing::info!("agent: flying system {} (component {})", header.system_id, header.component_id);
            }
        }
        let is_vehicle = self.vehicle.is_vehicle(header.system_id, header.component_id);
        // The rig's barriers name its vehicle's messages; until the agent has found its
        // own, any message counts (one never heard must not stall every frame).
        if is_vehicle || self.vehicle.picked().is_none() {
            self.last_vehicle_sequence = Some(header.sequence);
        }
        if is_vehicle {
            vehicle.absorb(message, now_us);
        }
    }

    /// Where commands and setpoints go: the vehicle's autopilot (component 1 until a
    /// heartbeat names it).
    fn target(&self) -> (u8, u8) {
        self.vehicle.picked().unwrap_or((self.vehicle.target_system(), 1))
    }

    /// The sequence number of the last message sent (the connection numbers them
    /// from 0 in order).
    fn last_sequence(&self) -> Option<u8> {
        (self.sent > 0).then(|| ((self.sent - 1) % 256) as u8)
    }
}

/// Whether `seen` has reached `barrier` (8-bit sequence numbers, compared in a window).
fn reached(seen: Option<u8>, barrier: u8) -> bool {
    seen.is_some_and(|s| (s.wrapping_sub(barrier) as i8) >= 0)
}

struct VehicleState {
    track: VehicleTrack,
    status: VehicleStatus,
}

impl VehicleState {
    /// A message from the vehicle's autopilot.
    fn absorb(&mut self, message: &MavMessage, now_us: u64) {
        match message {
            MavMessage::HEARTBEAT(h) => {
                self.status.last_heartbeat_us = Some(now_us);
                self.status.armed = h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.status.offboard = (h.custom_mode >> 16) & 0xFF == 6;
            }
            MavMessage::ATTITUDE(a) => self.track.push_attitude(a.time_boot_ms as u64 * 1000, a.roll as f64, a.pitch as f64, a.yaw as f64),
            MavMessage::LOCAL_POSITION_NED(p) => self.track.push_position(
                p.time_boot_ms as u64 * 1000,
                Vector3::new(p.x as f64, p.y as f64, p.z as f64),
                Vector3::new(p.vx as f64, p.vy as f64, p.vz as f64),
            ),
            MavMessage::PARAM_VALUE(p) if p.param_id.to_str().is_ok_and(|n| n.trim_end_matches('\0') == XY_SPEED_PARAM) => {
                if p.param_value.is_finite() && p.param_value > 0.0 {
                    self.status.xy_speed_limit_mps = Some(p.param_value as f64);
                }
            }
            MavMessage::EXTENDED_SYS_STATE(s) => self.status.on_ground = s.landed_state == MavLandedState::MAV_LANDED_STATE_ON_GROUND,
            MavMessage::COMMAND_ACK(a) => tracing::debug!("COMMAND_ACK {:?}: {:?}", a.command, a.result),
            MavMessage::STATUSTEXT(t) => tracing::info!(target: "vehicle", "{}", t.text.to_str().unwrap_or("").trim_end_matches('\0')),
            _ => {}
        }
    }
}

/// The vehicle's horizontal speed limit, which the guidance keeps under.
const XY_SPEED_PARAM: &str = "MPC_XY_VEL_MAX";
/// Asked for this many times, once a second, before the agent goes on without it.
const PARAM_REQUESTS: u32 = 5;

fn param_request(name: &str, target: (u8, u8)) -> MavMessage {
    MavMessage::PARAM_REQUEST_READ(PARAM_REQUEST_READ_DATA { param_index: -1, target_system: target.0, target_component: target.1, param_id: name.into() })
}

fn command(command: MavCmd, p: [f32; 7], target: (u8, u8)) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        param1: p[0],
        param2: p[1],
        param3: p[2],
        param4: p[3],
        param5: p[4],
        param6: p[5],
        param7: p[6],
        command,
        target_system: target.0,
        target_component: target.1,
        confirmation: 0,
    })
}

/// The MAVLink message of an action, for the vehicle at `target` (system, component).
fn to_mavlink(action: &Action, time_us: u64, target: (u8, u8)) -> Option<MavMessage> {
    let time_boot_ms = (time_us / 1000) as u32;
    Some(match action {
        Action::VelocityBody { forward, right, down, yaw_rate, accel } => {
            let mut sp = SET_POSITION_TARGET_LOCAL_NED_DATA::DEFAULT;
            sp.time_boot_ms = time_boot_ms;
            sp.coordinate_frame = MavFrame::MAV_FRAME_BODY_NED;
            match accel {
                // Velocity and yaw rate; position, acceleration and yaw ignored.
                None => sp.type_mask = PositionTargetTypemask::from_bits_truncate(0x05C7),
                // With the acceleration as feed-forward: all three axes, as PX4 drops a
                // BODY_NED acceleration with any axis ignored; none vertical.
                Some(a) => {
                    sp.type_mask = PositionTargetTypemask::from_bits_truncate(0x0407);
                    sp.afx = a.x as f32;
                    sp.afy = a.y as f32;
                    sp.afz = 0.0;
                }
            }
            sp.vx = *forward as f32;
            sp.vy = *right as f32;
            sp.vz = *down as f32;
            sp.yaw_rate = *yaw_rate as f32;
            (sp.target_system, sp.target_component) = target;
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp)
        }
        Action::Arm => command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0], target),
        Action::Disarm => command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0; 7], target),
        // 21196: PX4's magic number that forces it.
        Action::ForceDisarm => command(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [0.0, vision_contract::vehicle::PX4_FORCE_MAGIC, 0.0, 0.0, 0.0, 0.0, 0.0], target),
        Action::SetOffboard => command(MavCmd::MAV_CMD_DO_SET_MODE, [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0], target),
        Action::Land => command(MavCmd::MAV_CMD_NAV_LAND, [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN], target),
        Action::LandingTarget { pos_in_ned, angle_x, angle_y, distance } => {
            let mut t = LANDING_TARGET_DATA::DEFAULT;
            t.time_usec = time_us;
            t.target_num = 0;
            t.frame = MavFrame::MAV_FRAME_LOCAL_NED;
            t.angle_x = *angle_x as f32;
            t.angle_y = *angle_y as f32;
            t.distance = *distance as f32;
            t.x = pos_in_ned.x as f32;
            t.y = pos_in_ned.y as f32;
            t.z = pos_in_ned.z as f32;
            t.q = [1.0, 0.0, 0.0, 0.0];
            t.mavtype = LandingTargetType::LANDING_TARGET_TYPE_VISION_FIDUCIAL;
            t.position_valid = MavBool::MAV_BOOL_TRUE;
            MavMessage::LANDING_TARGET(t)
        }
        Action::Value(name, value) => MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA { time_boot_ms, value: *value as f32, name: (*name).into() }),
        Action::Status(severity, text) => {
            let mut s = STATUSTEXT_DATA::DEFAULT;
            s.severity = match severity {
                Severity::Info => MavSeverity::MAV_SEVERITY_INFO,
                Severity::Warning => MavSeverity::MAV_SEVERITY_WARNING,
                Severity::Critical => MavSeverity::MAV_SEVERITY_CRITICAL,
            };
            let text: String = text.chars().take(50).collect();
            s.text = text.as_str().into();
            MavMessage::STATUSTEXT(s)
        }
    })
}

fn heartbeat() -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: MavState::MAV_STATE_ACTIVE,
        mavlink_version: 3,
    })
}

/// Runs the agent until its mission ends; returns its exit status. The MAVLink reader
/// it starts is stopped and awaited on every way out.
pub async fn run(options: Options, cancel: CancellationToken) -> Result<u8> {
    let uri = &options.camera;
    if !is_frame_stream(uri) {
        check_capture_uri(uri).map_err(|why| Error::Config(format!("--camera {uri}: {why}")))?;
    }
    let conn = mavlink::connect_async::<MavMessage>(&options.mavlink)
        .await
        .map_err(|e| Error::Config(format!("--mavlink {}: {e}", options.mavlink)))?;
    let conn = Arc::new(conn);
    let (tx, incoming) = mpsc::channel(4096);
    let reader_stop = cancel.child_token();
    let reader = tokio::spawn(read_mavlink(conn.clone(), tx, reader_stop.clone()));
    let code = fly(options, conn, incoming, cancel).await;
    reader_stop.cancel();
    if let Err(e) = reader.await {
        tracing::error!("agent: the MAVLink reader failed: {e}");
    }
    code
}

/// Passes every message that comes on the link to `tx` until `stop` (or until nobody
/// listens); a full queue is waited on, but never past `stop`.
async fn read_mavlink<C: AsyncMavConnection<MavMessage>>(conn: Arc<C>, tx: mpsc::Sender<(MavHeader, MavMessage)>, stop: CancellationToken) {
    loop {
        let received = tokio::select! {
            _ = stop.cancelled() => return,
            r = conn.recv() => r,
        };
        match received {
            Ok(m) => {
                tokio::select! {
                    _ = stop.cancelled() => return,
                    sent = tx.send(m) => if sent.is_err() { return },
                }
            }
            Err(mavlink::error::MessageReadError::Io(e)) if e.kind() != std::io::ErrorKind::WouldBlock => {
                tracing::warn!("MAVLink link: {e}");
                tokio::select! {
                    _ = stop.cancelled() => return,
                    _ = tokio::time::sleep(Duration::from_millis(50)) => {}
                }
            }
            Err(_) => {}
        }
    }
}

/// The agent's flight: its camera, pipeline and mission, frame by frame, until the
/// mission ends.
async fn fly(
    options: Options,
    conn: Arc<mavlink::AsyncConnection<MavMessage>>,
    incoming: mpsc::Receiver<(MavHeader, MavMessage)>,
    cancel: CancellationToken,
) -> Result<u8> {
    let mut link = Link { conn, sent: 0, incoming, last_vehicle_sequence: None, vehicle: VehiclePick::new(options.vehicle_system) };
    let c = &options.config;
    let mut pipeline = FramePipeline::new(&options.layout, &options.camera_model, &c.detector)?;
    // Opened last: from here every way out passes `source.close()` below.
    let mut source = Source::open(&options.camera).await?;
    let mut mission = Mission::new(c);
    mission.set_camera(pipeline.body_from_camera(), options.camera_model.width, options.camera_model.height);
    let mut sightings = c.estimator.sighting_queue();
    let mut freeze = FreezeWatch::new(FREEZE_AFTER_US);
    let mut last_pose = None;
    let mut frozen_said = false;
    let mut vehicle = VehicleState { track: VehicleTrack::new(c.estimator.vehicle_position), status: VehicleStatus::default() };
    let mut last_heartbeat_sent: Option<u64> = None;
    let mut bad_frames = 0u32;
    let mut param_requests = 0u32;
    let mut now_us = 0u64;
    let camera_timeout = Duration::from_secs_f64(c.mission.camera_timeout_s);
    tracing::info!("agent: mission {:?}, camera {}, MAVLink {}", c.mission.kind, options.camera, options.mavlink);
    // The loop in a block of its own, so that every way out passes the summary below.
    let code = async {
        loop {
            let next = tokio::select! {
                _ = cancel.cancelled() => return Ok(1),
                r = tokio::time::timeout(camera_timeout, source.next()) => r,
            };
            let image = match next {
                Ok(Next::Frame(image)) => image,
                Ok(Next::End { finished, message }) => {
                    tracing::info!("agent: the frame stream ended ({message})");
                    return Ok(match (finished, c.mission.kind, mission.outcome()) {
                        (_, _, Some(Outcome::Landed)) => 0,
                        (_, _, Some(Outcome::SafeEnd(r))) => r.exit_code(),
                        (true, MissionKind::Follow, None) => 0,
                        (true, MissionKind::Land, None) => 6,
                        (false, _, None) => 5,
                    });
                }
                Ok(Next::Broken(why)) => {
                    tracing::error!("agent: camera broken: {why}");
                    return finish_camera_lost(&mut mission, &mut link, now_us).await;
                }
                Err(_) => {
                    tracing::error!("agent: no frame for {:.1} s: the camera is gone", camera_timeout.as_secs_f64());
                    return finish_camera_lost(&mut mission, &mut link, now_us).await;
                }
            };
            now_us = image.capture_time_us;
            // Lockstep: first everything the rig forwarded before this frame.
            if let Some(barrier) = image.barrier {
                let deadline = tokio::time::Instant::now() + BARRIER_TIMEOUT;
                while !reached(link.last_vehicle_sequence, barrier) {
                    match tokio::time::timeout_at(deadline, link.incoming.recv()).await {
                        Ok(Some((h, m))) => link.take(&mut vehicle, &h, &m, now_us),
                        Ok(None) => break,
                        Err(_) => {
                            tracing::warn!("agent: frame {}: MAVLink message {barrier} never came; going on", image.sequence);
                            break;
                        }
                    }
                }
            }
            // Without a barrier (a real camera), everything that has come counts; with one,
            // what came after it belongs to the next frame.
            if image.barrier.is_none() {
                while let Ok((h, m)) = link.incoming.try_recv() {
                    link.take(&mut vehicle, &h, &m, now_us);
                }
            }

            // The rig's frames carry the vehicle's clock, so the telemetry of a capture time
            // can be looked up; a camera of the agent's own (V4L2, GStreamer, a file) keeps
            // another clock, and its frames take the telemetry as it has come.
            let same_clock = image.barrier.is_some() || matches!(source, Source::Stream(_));
            let sample = if same_clock { vehicle.track.at(now_us) } else { vehicle.track.latest_as_of(now_us) };
            let mut pad = None;
            let mut sighting = None;
            let mut detected = false;
            if let Some((mono, width, height)) = image.mono {
                if width as u32 != options.camera_model.width || height as u32 != options.camera_model.height {
                    bad_frames += 1;
                    tracing::error!(
                        "agent: frame {}: {width}x{height} pixels, but the camera model is {}x{}",
                        image.sequence, options.camera_model.width, options.camera_model.height
                    );
                } else {
                    bad_frames = 0;
                    match freeze.look(mono, now_us) {
                        (Look::New, mono) => {
                            last_pose = pipeline.camera_from_pad(mono, width, height)?;
                            sighting = last_pose.map(|camera_from_pad| Sighting { capture_time_us: now_us, camera_from_pad });
                        }
                        // The same image again, briefly: the pad is still in view (a
                        // camera without noise over a still scene, or an attached
                        // vehicle's pose not yet updated, gives the same image twice),
                        // but the old pose is no new measurement.
                        (Look::Repeat, _) => {}
                        (Look::Frozen, _) => {
                            last_pose = None;
                            if !frozen_said {
                                tracing::warn!("agent: frame {}: the image has not changed for {:.1} s: the camera is frozen; nothing is seen until it changes", image.sequence, FREEZE_AFTER_US as f64 * 1e-6);
                            }
                        }
                    }
                    frozen_said = freeze.frozen();
                    pad = last_pose.zip(sample).map(|(pose, v)| crate::estimate::pad_relative(&pose, pipeline.body_from_camera(), &v.ned_from_body));
                    detected = pad.is_some();
                }
                if bad_frames >= MAX_BAD_FRAMES {
                    tracing::error!("agent: {bad_frames} unusable frames in a row: the camera is broken");
                    return finish_camera_lost(&mut mission, &mut link, now_us).await;
                }
            }
            let input = if same_clock {
                let measurements = sightings.place(sighting, now_us, &vehicle.track, pipeline.body_from_camera());
                FrameInput { time_us: now_us, status: vehicle.status, vehicle: sample, pad, measurements }
            } else {
                FrameInput::in_time(now_us, vehicle.status, sample, pad)
            };
            let actions = mission.update(&input);
            if last_heartbeat_sent.is_none_or(|t| now_us >= t + 1_000_000) {
                link.send(&heartbeat()).await?;
                last_heartbeat_sent = Some(now_us);
                if vehicle.status.xy_speed_limit_mps.is_none() && param_requests < PARAM_REQUESTS && vehicle.status.last_heartbeat_us.is_some() {
                    link.send(&param_request(XY_SPEED_PARAM, link.target())).await?;
                    param_requests += 1;
                }
            }
            for action in &actions {
                if let Action::Status(_, text) = action {
                    tracing::info!("{text}");
                }
                if let Some(m) = to_mavlink(action, now_us, link.target()) {
                    link.send(&m).await?;
                }
            }
            // Whether this frame's answer is the last: the mission is over.
            let last = match mission.outcome() {
                Some(Outcome::Landed) => !vehicle.status.armed,
                Some(Outcome::SafeEnd(_)) => true,
                None => false,
            };
            if image.answer {
                let answer = Answer { sequence: image.sequence, last_mavlink_sequence: link.last_sequence(), detected, last, processing_us: 0 };
                if let Err(e) = source.answer(&answer).await {
                    tracing::error!("agent: answering frame {}: {e}", image.sequence);
                    return finish_camera_lost(&mut mission, &mut link, now_us).await;
                }
            }
            match mission.outcome() {
                Some(Outcome::Landed) if !vehicle.status.armed => {
                    tracing::info!("agent: landed and disarmed");
                    return Ok(0);
                }
                Some(Outcome::SafeEnd(reason)) => {
                    tracing::error!("agent: mission ended safely: {reason:?}");
                    return Ok(reason.exit_code());
                }
                _ => {}
            }
        }
    }
    .await;
    source.close().await;
    tracing::info!(
        "agent: bundle poses held back for late telemetry {}, dropped waiting for it {}; frames repeating the last image {}",
        sightings.delayed(), sightings.dropped(), freeze.repeat_count()
    );
    let counts = pipeline.search_counts();
    tracing::info!(
        "agent: frames searched in the window around the last tags {}, in the window and then whole (a miss) {}, whole only {}",
        counts.window, counts.window_then_frame, counts.frame
    );
    code
}

async fn finish_camera_lost(mission: &mut Mission, link: &mut Link, now_us: u64) -> Result<u8> {
    for action in mission.camera_lost(now_us) {
        if let Some(m) = to_mavlink(&action, now_us, link.target()) {
            let _ = link.send(&m).await;
        }
    }
    Ok(crate::mission::SafeEndReason::CameraLost.exit_code())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_camera_uri_the_agent_cannot_mean_is_refused_before_it_starts() {
        let video = std::env::temp_dir().join(format!("agent-uri-test-{}.avi", std::process::id()));
        std::fs::write(&video, b"not opened here").unwrap();
        for good in ["v4l2:///dev/video0", "v4l2:///dev/video12", "gst:videotestsrc ! appsink", "rtsp://camera.local/stream", "frames/img_%04d.png", video.to_str().unwrap()] {
            assert_eq!(check_capture_uri(good), Ok(()), "{good}");
        }
        let _ = std::fs::remove_file(&video);
        for (bad, says) in [
            ("bogus://x", "unknown scheme bogus://"),
            ("v4l2://", "v4l2:///dev/videoN"),
            ("v4l2:///dev/videoX", "v4l2:///dev/videoN"),
            ("gst:", "GStreamer pipeline"),
            ("", "expected tcp://"),
            ("/no/such/video.avi", "No such file"),
            ("/", "a folder"),
        ] {
            let why = check_capture_uri(bad).expect_err(bad);
            assert!(why.contains(says), "{bad}: {why}");
        }
    }

    /// The defect this guards: the reader waited on a full queue outside its stop, so a
    /// flight that ended with the queue full left it waiting for good.
    #[tokio::test]
    async fn the_mavlink_reader_stops_when_told_even_waiting_on_a_full_queue() {
        let peer = std::net::UdpSocket::bind("127.0.0.1:0").unwrap();
        peer.set_read_timeout(Some(Duration::from_secs(30))).unwrap();
        let conn = Arc::new(mavlink::connect_async::<MavMessage>(&format!("udpout:{}", peer.local_addr().unwrap())).await.unwrap());
        conn.send(&MavHeader::default(), &heartbeat()).await.unwrap();
        let mut buf = [0u8; 300];
        let (_, agent_addr) = peer.recv_from(&mut buf).unwrap();
        let mut datagram = Vec::new();
        mavlink::write_v2_msg(&mut datagram, MavHeader::default(), &heartbeat()).unwrap();
        for _ in 0..3 {
            peer.send_to(&datagram, agent_addr).unwrap();
        }
        let (tx, rx) = mpsc::channel(1);
        let stop = CancellationToken::new();
        let reader = tokio::spawn(read_mavlink(conn, tx, stop.clone()));
        // One message queued, the next one received and waiting for room.
        tokio::time::timeout(Duration::from_secs(30), async {
            while rx.len() < 1 {
                tokio::time::sleep(Duration::from_millis(5)).await;
            }
        })
        .await
        .expect("the first message never reached the queue");
        tokio::time::sleep(Duration::from_millis(50)).await;
        stop.cancel();
        tokio::time::timeout(Duration::from_secs(30), reader).await.expect("the reader did not stop").unwrap();
        drop(rx);
    }

    #[test]
    fn sequence_window() {
        assert!(reached(Some(5), 5));
        assert!(reached(Some(6), 5));
        assert!(!reached(Some(4), 5));
        assert!(reached(Some(2), 250));
        assert!(!reached(Some(250), 2));
        assert!(!reached(None, 0));
    }
}
