//! One flight of the agent process against the built-in vehicle, in lockstep: the
//! world advances only once the agent has answered the current frame and the MAVLink
//! messages its answer names have arrived, so a flight is deterministic for a seed and
//! as fast as the machine allows.
//!
//! Wires: MAVLink over UDP on 127.0.0.1 (the agent connects with `udpout:`, as a
//! companion computer to PX4's API port), frames over the frame stream (TCP).

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use nalgebra::Isometry3;
use serde::Serialize;
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;
use vision_contract::stream::{End, EndReason, FrameHeader};
use vision_contract::stream_io::{FrameServer, Offer};

use crate::camera::capture::{blur_reference, CameraTimeline, Exposure};
use crate::camera::render::{PadPose, RenderSettings, Renderer};
use crate::config::SimConfig;
use crate::error::{Error, Result};
use crate::link::codec::Encoder;
use crate::vehicle::autopilot::{COMPONENT_ID, SYSTEM_ID};
use crate::vehicle::telemetry::LinkProfile;
use crate::vehicle::BuiltinVehicle;
use crate::world::contact::{Surface, Touchdown};

/// The agent's MAVLink identity (MAV_COMP_ID_ONBOARD_COMPUTER of system 1).
const AGENT_SYSTEM: u32 = 1;
const AGENT_COMPONENT: u8 = 191;
/// How long the world waits for an answer, or for the messages it names.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(5);

pub struct FlightSetup {
    pub sim: SimConfig,
    pub layout: PadLayout,
    pub layout_path: PathBuf,
    pub camera: CameraModel,
    pub camera_path: PathBuf,
    pub render: RenderSettings,
    pub agent_program: PathBuf,
    pub agent_config: Option<PathBuf>,
    pub duration_s: f64,
    /// Where the agent's output goes.
    pub work_dir: PathBuf,
}

#[derive(Debug, Clone, Serialize)]
pub struct FlightReport {
    pub sim_time_s: f64,
    pub agent_exit_code: Option<i32>,
    pub frames_sent: u64,
    pub frames_dropped: u64,
    pub frames_detected: u64,
    pub lockstep_timeouts: u64,
    pub touchdowns: Vec<Touchdown>,
    pub landed_on_pad: bool,
    /// Distance of the vehicle's centre from the pad's centre at the first touchdown
    /// on the pad.
    pub touchdown_error_m: Option<f64>,
    pub crash: Option<String>,
    pub final_armed: bool,
    pub agent_log: PathBuf,
}

struct Agent {
    child: tokio::process::Child,
}

impl Agent {
    fn exited(&mut self) -> Option<i32> {
        match self.child.try_wait() {
            Ok(Some(status)) => Some(status.code().unwrap_or(-1)),
            _ => None,
        }
    }
}

fn io(path: &std::path::Path) -> impl Fn(std::io::Error) -> Error + '_ {
    move |e| Error::io(path, e)
}

/// Flies the agent until it exits or the duration is over.
pub async fn fly(setup: &FlightSetup, cancel: CancellationToken) -> Result<FlightReport> {
    let mut vehicle = BuiltinVehicle::new(&setup.sim, &[LinkProfile::Onboard])?;
    let socket = UdpSocket::bind("127.0.0.1:0").await.map_err(|e| Error::Address { address: "127.0.0.1:0".into(), message: e.to_string() })?;
    let mavlink_port = socket.local_addr().map_err(|e| Error::Address { address: "udp".into(), message: e.to_string() })?.port();
    let server = FrameServer::bind(&"tcp://127.0.0.1:0".parse().map_err(Error::Render)?).await?;

    std::fs::create_dir_all(&setup.work_dir).map_err(io(&setup.work_dir))?;
    let agent_log = setup.work_dir.join("agent.log");
    let log = std::fs::File::create(&agent_log).map_err(io(&agent_log))?;
    let log2 = log.try_clone().map_err(io(&agent_log))?;
    let mut command = tokio::process::Command::new(&setup.agent_program);
    command
        .arg("--mavlink")
        .arg(format!("udpout:127.0.0.1:{mavlink_port}"))
        .arg("--camera")
        .arg(server.endpoint.to_string())
        .arg("--pad")
        .arg(&setup.layout_path)
        .arg("--camera-model")
        .arg(&setup.camera_path)
        .stdin(std::process::Stdio::null())
        .stdout(log)
        .stderr(log2)
        .kill_on_drop(true);
    if let Some(config) = &setup.agent_config {
        command.arg("--config").arg(config);
    }
    let child = command.spawn().map_err(io(&setup.agent_program))?;
    let mut agent = Agent { child };
    let mut frames = tokio::select! {
        r = tokio::time::timeout(Duration::from_secs(10), server.accept()) => match r {
            Ok(link) => link?,
            Err(_) => return Err(Error::Render("the agent never connected to the frame stream".into())),
        },
        status = agent.child.wait() => {
            let code = status.ok().and_then(|s| s.code());
            return Ok(report(&vehicle, code, 0, 0, 0, 0, agent_log));
        }
    };

    let mut renderer = Renderer::new(&setup.camera, &setup.layout, setup.render)?;
    let mut timeline = CameraTimeline::new(&setup.camera);
    let latency_us = (setup.camera.latency_s * 1e6).round() as u64;
    let mut deliveries: VecDeque<(u64, Exposure)> = VecDeque::new();
    let mut encoder = Encoder::new(SYSTEM_ID, COMPONENT_ID);
    let mut last_sent: Option<u8> = None;
    let mut last_from_agent: Option<u8> = None;
    let mut agent_peer: Option<SocketAddr> = None;
    let mut datagram = Vec::with_capacity(2048);
    let mut buf = vec![0u8; 65_536];
    let (mut sent, mut detected, mut timeouts) = (0u64, 0u64, 0u64);
    let mut sequence = 0u64;
    let end_us = (setup.duration_s * 1e6) as u64;
    let mut exit_code = None;

    'flight: while vehicle.time_us() < end_us && !cancel.is_cancelled() {
        // Whatever the agent sent since the last step.
        loop {
            match socket.try_recv_from(&mut buf) {
                Ok((n, from)) => {
                    agent_peer = Some(from);
                    if let Some(h) = vehicle.receive_bytes(0, &buf[..n]) {
                        if h.system_id == AGENT_SYSTEM && h.component_id == AGENT_COMPONENT {
                            last_from_agent = Some(h.sequence);
                        }
                    }
                }
                Err(_) => break,
            }
        }
        vehicle.step();
        datagram.clear();
        for out in vehicle.drain_outbox() {
            let before = datagram.len();
            last_sent = Some(encoder.encode(&out, &mut datagram));
            if datagram.len() > 1400 {
                if let Some(peer) = agent_peer {
                    let _ = socket.try_send_to(&datagram[..before], peer);
                }
                datagram.drain(..before);
            }
        }
        if let (Some(peer), false) = (agent_peer, datagram.is_empty()) {
            let _ = socket.try_send_to(&datagram, peer);
        }
        let s = &vehicle.world.vehicle.state;
        let p = &vehicle.world.platform.state;
        timeline.record(vehicle.time_us(), &Isometry3::from_parts(s.pos_in_ned.into(), s.ned_from_body), PadPose { centre_in_ned: p.pad_centre_in_ned, heading: p.heading });
        if let Some(exposure) = timeline.due(vehicle.time_us()) {
            deliveries.push_back((exposure.mid_us + latency_us, exposure));
        }
        while deliveries.front().is_some_and(|(at, _)| *at <= vehicle.time_us()) {
            let (_, exposure) = deliveries.pop_front().expect("checked");
            let reference = blur_reference(&exposure);
            let blur = renderer.motion_blur_px(&exposure.ned_from_camera_start, &exposure.ned_from_camera_end, &reference);
            let frame = renderer.render(&exposure.ned_from_camera_mid, &exposure.pad_mid, blur)?;
            let pixels = frame_bytes(frame)?;
            let header = FrameHeader {
                sequence,
                capture_time_us: exposure.mid_us,
                mavlink_barrier: if agent_peer.is_some() { last_sent } else { None },
                pixel_format: setup.render.format,
                width: setup.camera.width,
                height: setup.camera.height,
                stride: setup.camera.width * setup.render.format.channels(),
                dropped_frames: 0,
            };
            sequence += 1;
            if frames.offer(&header, pixels)? != Offer::Queued {
                if frames.is_gone() {
                    // The agent has closed its side: the flight is over.
                    break 'flight;
                }
                tracing::warn!("lockstep: frame {} dropped (the agent's queue is full)", header.sequence);
                continue;
            }
            sent += 1;
            // Lockstep: the answer, then every message it names.
            let deadline = tokio::time::Instant::now() + ANSWER_TIMEOUT;
            let mut wanted: Option<Option<u8>> = None;
            loop {
                if let Some(w) = wanted {
                    if w.is_none() || seq_reached(last_from_agent, w.expect("some")) {
                        break;
                    }
                }
                tokio::select! {
                    answer = frames.next_answer(), if wanted.is_none() => match answer {
                        Some(Ok(a)) if a.sequence == header.sequence => {
                            if a.detected {
                                detected += 1;
                            }
                            wanted = Some(a.last_mavlink_sequence);
                        }
                        Some(Ok(_)) => {}
                        Some(Err(e)) => {
                            tracing::warn!("frame stream: {e}");
                            break 'flight;
                        }
                        None => break 'flight,
                    },
                    r = socket.recv_from(&mut buf) => if let Ok((n, from)) = r {
                        agent_peer = Some(from);
                        if let Some(h) = vehicle.receive_bytes(0, &buf[..n]) {
                            if h.system_id == AGENT_SYSTEM && h.component_id == AGENT_COMPONENT {
                                last_from_agent = Some(h.sequence);
                            }
                        }
                    },
                    status = agent.child.wait() => {
                        exit_code = status.ok().and_then(|s| s.code());
                        break 'flight;
                    }
                    _ = tokio::time::sleep_until(deadline) => {
                        timeouts += 1;
                        tracing::warn!("lockstep: frame {} not answered within {:?}", header.sequence, ANSWER_TIMEOUT);
                        break;
                    }
                    _ = cancel.cancelled() => break 'flight,
                }
            }
        }
        if let Some(code) = agent.exited() {
            exit_code = Some(code);
            break;
        }
    }
    // A last look at incoming messages, then the end of the stream.
    while let Ok((n, _)) = socket.try_recv_from(&mut buf) {
        vehicle.receive_bytes(0, &buf[..n]);
    }
    let dropped = frames.dropped();
    frames.end(&End { reason: EndReason::Finished, message: "the flight is over".into() }).await;
    if exit_code.is_none() {
        exit_code = match tokio::time::timeout(Duration::from_secs(5), agent.child.wait()).await {
            Ok(Ok(status)) => status.code(),
            _ => {
                let _ = agent.child.kill().await;
                None
            }
        };
    }
    Ok(report(&vehicle, exit_code, sent, dropped, detected, timeouts, agent_log))
}

fn seq_reached(seen: Option<u8>, wanted: u8) -> bool {
    seen.is_some_and(|s| (s.wrapping_sub(wanted) as i8) >= 0)
}

fn frame_bytes(frame: &opencv::core::Mat) -> Result<&[u8]> {
    use opencv::prelude::*;
    frame.data_bytes().map_err(|e| Error::Render(e.to_string()))
}

fn report(vehicle: &BuiltinVehicle, agent_exit_code: Option<i32>, sent: u64, dropped: u64, detected: u64, timeouts: u64, agent_log: PathBuf) -> FlightReport {
    let touchdowns = vehicle.world.contact.touchdowns.clone();
    let on_pad = touchdowns.iter().find(|t| t.surface == Surface::Pad);
    FlightReport {
        sim_time_s: vehicle.time_us() as f64 * 1e-6,
        agent_exit_code,
        frames_sent: sent,
        frames_dropped: dropped,
        frames_detected: detected,
        lockstep_timeouts: timeouts,
        landed_on_pad: on_pad.is_some() && vehicle.world.contact.crash.is_none() && vehicle.world.last_contact.on_pad_feet > 0,
        touchdown_error_m: on_pad.and_then(|t| t.offset_in_pad_m).map(|[x, y]| (x * x + y * y).sqrt()),
        crash: vehicle.world.contact.crash.map(|(t, c)| format!("{c:?} at {t:.2} s")),
        final_armed: vehicle.autopilot.armed,
        touchdowns,
        agent_log,
    }
}
