//! The other side of the simulator API, for tests: the built-in flight stack as a
//! HIL client, a stand-in for PX4 SITL that flies. It speaks to the simulator as PX4
//! does (HEARTBEAT and SET_MESSAGE_INTERVAL first, one HIL_ACTUATOR_CONTROLS per
//! HIL_SENSOR, stamped with it) and serves its MAVLink API as the built-in vehicle
//! does. Unlike PX4 it has no estimator: it flies on the simulator's ground truth
//! (HIL_STATE_QUATERNION, asked for every sensor period). `HilClient` has no I/O;
//! `run` is its adapter to a stream (TCP as PX4 SITL, or a serial port as a Pixhawk,
//! whose one link carries the MAVLink API too).

use mavlink::dialects::common::{MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavState, MavType, COMMAND_LONG_DATA, HEARTBEAT_DATA, HIL_STATE_QUATERNION_DATA};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use std::net::SocketAddr;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use super::{actuator_controls, SENSOR_PERIOD_US};
use crate::error::{Error, Result};
use crate::link::codec::{decode, Decoded, Encoder, StreamDecoder};
use crate::vehicle::autopilot::Outgoing;
use crate::vehicle::autopilot::{Autopilot, GeoOrigin, VehicleTruth};

pub struct HilClient {
    pub autopilot: Autopilot,
    /// The flight stack's clock minus the simulator's: a Pixhawk in HITL keeps its own
    /// clock from power-on, PX4 SITL runs on the simulator's (0).
    pub clock_offset_us: u64,
    home: GeoOrigin,
    state: Option<HIL_STATE_QUATERNION_DATA>,
    origin_set: bool,
    /// Stop answering and close the link at the first HIL_SENSOR of this simulated
    /// time (µs): a flight stack dying mid-flight at the same moment of every run.
    pub stop_after_us: Option<u64>,
    /// The stop time has come.
    pub stopped: bool,
}

impl HilClient {
    pub fn new(autopilot: Autopilot, home: GeoOrigin) -> Self {
        Self { autopilot, clock_offset_us: 0, home, state: None, origin_set: false, stop_after_us: None, stopped: false }
    }

    /// What PX4 sends first on the simulator link (a board in HITL mode says so).
    pub fn hello(hitl: bool) -> Vec<MavMessage> {
        let base_mode = if hitl { MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_HIL_ENABLED } else { MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED };
        vec![
            MavMessage::HEARTBEAT(HEARTBEAT_DATA { mavtype: MavType::MAV_TYPE_QUADROTOR, autopilot: MavAutopilot::MAV_AUTOPILOT_PX4, base_mode, system_status: MavState::MAV_STATE_BOOT, ..Default::default() }),
            MavMessage::COMMAND_LONG(COMMAND_LONG_DATA { command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, param1: 115.0, param2: SENSOR_PERIOD_US as f32, ..Default::default() }),
        ]
    }

    fn truth(&self, s: &HIL_STATE_QUATERNION_DATA, accel: Vector3<f64>) -> VehicleTruth {
        let (north, east) = self.home.north_east_of(s.lat as f64 * 1e-7, s.lon as f64 * 1e-7);
        let q = s.attitude_quaternion;
        VehicleTruth {
            pos_in_ned: Vector3::new(north, east, self.home.alt_amsl_m - s.alt as f64 * 1e-3),
            vel_in_ned: Vector3::new(s.vx as f64, s.vy as f64, s.vz as f64) * 0.01,
            ned_from_body: UnitQuaternion::from_quaternion(Quaternion::new(q[0] as f64, q[1] as f64, q[2] as f64, q[3] as f64)),
            rate_in_body: Vector3::new(s.rollspeed as f64, s.pitchspeed as f64, s.yawspeed as f64),
            specific_force_in_body: accel,
        }
    }

    /// One message from the simulator; the reply it needs (for HIL_SENSOR, the
    /// actuators the flight stack commands at that time).
    pub fn on_simulator_message(&mut self, message: &MavMessage) -> Option<MavMessage> {
        match message {
            MavMessage::HIL_STATE_QUATERNION(s) => {
                self.state = Some(s.clone());
                None
            }
            MavMessage::HIL_SENSOR(sensor) if self.stop_after_us.is_some_and(|t| sensor.time_usec >= t) => {
                self.stopped = true;
                None
            }
            MavMessage::HIL_SENSOR(sensor) => {
                let accel = Vector3::new(sensor.xacc as f64, sensor.yacc as f64, sensor.zacc as f64);
                let motors = match self.state.clone() {
                    Some(s) => {
                        let truth = self.truth(&s, accel);
                        if !self.origin_set {
                            self.autopilot.set_origin(truth.pos_in_ned);
                            self.origin_set = true;
                        }
                        self.autopilot.update(sensor.time_usec + self.clock_offset_us, &truth)
                    }
                    None => [0.0; 4],
                };
                Some(actuator_controls(sensor.time_usec, motors.map(|m| m as f32), self.autopilot.armed))
            }
            _ => None,
        }
    }
}

/// Flies `client` against the simulator on `sim` until the link closes or `cancel`:
/// answers the simulator, and serves the flight stack's MAVLink on `api` (a UDP socket
/// and whom to send to before anyone speaks) or, with none, on `sim` itself.
pub async fn run<S: AsyncRead + AsyncWrite>(client: &mut HilClient, sim: S, api: Option<(UdpSocket, Option<SocketAddr>)>, hitl: bool, cancel: CancellationToken) -> Result<()> {
    let (mut reader, mut writer) = tokio::io::split(sim);
    // PX4 speaks as MAV_SYS_ID on every link (instance N of PX4 SITL: N + 1).
    let system = client.autopilot.system_id();
    let (mut sim_encoder, mut api_encoder) = (Encoder::new(system, 1), Encoder::new(system, 1));
    let mut out = Vec::new();
    for m in HilClient::hello(hitl) {
        sim_encoder.encode(&Outgoing { link: None, message: m, command_id_override: None }, &mut out);
    }
    let gone = |e: std::io::Error| Error::Address { address: "the simulator link".into(), message: e.to_string() };
    writer.write_all(&out).await.map_err(gone)?;
    let (socket, mut peers) = match api {
        Some((socket, first)) => (Some(socket), first.into_iter().collect::<Vec<_>>()),
        None => (None, Vec::new()),
    };
    let (mut frames, mut chunk, mut datagram) = (StreamDecoder::default(), vec![0u8; 65_536], vec![0u8; 65_536]);
    loop {
        tokio::select! {
            _ = cancel.cancelled() => break,
            r = reader.read(&mut chunk) => {
                let n = match r { Ok(0) | Err(_) => break, Ok(n) => n };
                out.clear();
                let mut from_link = Vec::new();
                for (d, _) in frames.push(&chunk[..n]) {
                    if let Decoded::Message(_, m) = d {
                        if let Some(reply) = client.on_simulator_message(m) {
                            sim_encoder.encode(&Outgoing { link: None, message: reply, command_id_override: None }, &mut out);
                            continue;
                        }
                    }
                    if socket.is_none() {
                        from_link.push(d.clone());
                    }
                }
                // Stopped: it dies as PX4 would, with nothing more said (what came
                // after the stop in this read has no reply either).
                if client.stopped {
                    break;
                }
                // A Pixhawk's link carries the ground's messages too.
                for d in from_link {
                    client.handle_api(&d);
                }
                // The flight stack's telemetry: on the link itself, or to whoever talks
                // to its API port.
                let mut packet = Vec::new();
                for o in client.autopilot.drain_outbox() {
                    api_encoder.encode(&o, &mut packet);
                }
                match &socket {
                    None => out.extend_from_slice(&packet),
                    Some(api) if !packet.is_empty() => {
                        for p in &peers {
                            let _ = api.send_to(&packet, p).await;
                        }
                    }
                    Some(_) => {}
                }
                if !out.is_empty() && writer.write_all(&out).await.is_err() {
                    break;
                }
            }
            r = recv_api(socket.as_ref(), &mut datagram) => {
                let Ok((n, from)) = r else { continue };
                if !peers.contains(&from) {
                    peers.push(from);
                }
                let mut messages = Vec::new();
                decode(&datagram[..n], &mut messages);
                for d in &messages {
                    client.handle_api(d);
                }
            }
        }
    }
    Ok(())
}

async fn recv_api(socket: Option<&UdpSocket>, buf: &mut [u8]) -> std::io::Result<(usize, SocketAddr)> {
    match socket {
        Some(s) => s.recv_from(buf).await,
        None => std::future::pending().await,
    }
}

impl HilClient {
    /// A message for the flight stack from its API link.
    pub fn handle_api(&mut self, d: &Decoded) {
        match d {
            Decoded::Message(h, m) => self.autopilot.handle_message(0, h, m),
            Decoded::UnknownCommand { header, command_id, target_system, target_component } => self.autopilot.handle_unknown_command(0, header, *command_id, *target_system, *target_component),
        }
    }
}
