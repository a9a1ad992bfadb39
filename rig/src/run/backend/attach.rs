//! The `attach` backend: a vehicle already flying with its own simulator (PX4 SITL
//! with Gazebo or SIH, say). Nothing can hold it, so the flight runs on the wall
//! clock; its telemetry (LOCAL_POSITION_NED, ATTITUDE_QUATERNION or ATTITUDE) places
//! the drone in the rig's world, where the rig's platform carries the pad and the
//! camera is rendered. The scenario's wind cannot reach it, and the rig says so.

use std::collections::VecDeque;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavAutopilot, MavCmd, MavLandedState, MavMessage, MavModeFlag, MavType, COMMAND_LONG_DATA, HEARTBEAT_DATA};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use super::{pose_stamp_ms, SideEnd, SideSummary, VehicleClock, VehicleSide};
use crate::run::end::EndCause;
use crate::run::log::Log;
use crate::run::router::{Frames, From, Router, API_LINK, GCS_LINK};
use crate::run::setup::FlightSetup;
use crate::error::{Error, Result};
use crate::link::codec::{Decoded, Encoder};
use crate::record::topics::Party;
use crate::record::Recorder;
use crate::vehicle::autopilot::{GeoOrigin, Outgoing};
use crate::vehicle::modes::px4_mode_name;
use crate::world::multicopter::{Airframe, BodyState};
use crate::world::wind::{Wind, WindConfig};
use crate::world::World;

/// Where the attached vehicle's MAVLink is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum AttachAddress {
    /// The rig listens here; the vehicle sends first (PX4 SITL's offboard link: 14540).
    Listen(SocketAddr),
    /// The rig sends here first.
    Send(SocketAddr),
}

impl AttachAddress {
    pub fn parse(text: &str) -> Option<Self> {
        let (kind, addr) = text.split_once(':')?;
        let addr: SocketAddr = addr.parse().ok()?;
        match kind {
            "udpin" => Some(Self::Listen(addr)),
            "udpout" => Some(Self::Send(addr)),
            _ => None,
        }
    }
}

/// The rig's step on an attached vehicle: the wall clock, 4 ms at a time.
const STEP_US: u64 = 4000;
/// How often the vehicle is asked to send its simulator's truth and its outputs (50 Hz).
const TRUTH_INTERVAL_US: f32 = 20_000.0;
/// MAVLink's HIL_ACTUATOR_CONTROLS.
const HIL_ACTUATOR_CONTROLS_ID: f32 = 93.0;

/// A vehicle flying elsewhere as the vehicle side: its telemetry places the drone in
/// the rig's world (the pad and the camera are the rig's), its MAVLink goes to the
/// agent and the agent's back to it.
pub(crate) struct AttachSide {
    world: World,
    socket: UdpSocket,
    /// Where the vehicle is (known at once for `udpout`, learned for `udpin`).
    peer: Option<SocketAddr>,
    telemetry_timeout: Duration,
    started: Instant,
    last_heard: Instant,
    /// The world's position of the vehicle's local origin (its first position maps to
    /// the world's take-off point).
    offset_in_ned: Option<Vector3<f64>>,
    /// Where the world's vehicle rests on the ground at the take-off point.
    rest_in_ned: Vector3<f64>,
    /// The vehicle says it is on the ground and has not yet flown: its height is held
    /// at the world's ground (see `absorb`).
    on_ground_before_flight: bool,
    flown: bool,
    /// The other simulator's truth (HIL_STATE_QUATERNION, which PX4 streams from its
    /// ground-truth topics when asked): asked for once the vehicle is known; its first
    /// position and where that is in the world.
    truth_asked: bool,
    truth_origin: Option<(GeoOrigin, Vector3<f64>)>,
    clock: VehicleClock,
    pose_times: PoseTimes,
    state: BodyState,
    armed: bool,
    mode: String,
    heard_any: bool,
    buf: Vec<u8>,
    frames: Frames,
}

impl AttachSide {
    pub async fn connect(setup: &FlightSetup, address: AttachAddress, telemetry_timeout_s: f64) -> Result<Self> {
        let (bind, peer) = match address {
            AttachAddress::Listen(a) => (a, None),
            AttachAddress::Send(a) => (SocketAddr::from(([0, 0, 0, 0], 0)), Some(a)),
        };
        let socket = UdpSocket::bind(bind).await.map_err(|e| Error::Address { address: bind.to_string(), message: e.to_string() })?;
        let world = World::new(Airframe::iris(), Wind::calm(), &setup.sim.platform, setup.sim.seed);
        let state = world.vehicle.state;
        let now = Instant::now();
        let side = Self {
            world,
            socket,
            peer,
            telemetry_timeout: Duration::from_secs_f64(telemetry_timeout_s),
            started: now,
            last_heard: now,
            offset_in_ned: None,
            rest_in_ned: state.pos_in_ned,
            on_ground_before_flight: false,
            flown: false,
            truth_asked: false,
            truth_origin: None,
            clock: VehicleClock::default(),
            pose_times: PoseTimes::default(),
            state,
            armed: false,
            mode: "unknown".into(),
            heard_any: false,
            buf: vec![0u8; 65_536],
            frames: Frames::default(),
        };
        if let Some(p) = side.peer {
            // Say hello as a ground station would, so that the vehicle starts sending.
            side.send_heartbeat(p);
        }
        Ok(side)
    }

    fn send_heartbeat(&self, peer: SocketAddr) {
        let heartbeat = MavMessage::HEARTBEAT(HEARTBEAT_DATA { mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER, autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID, ..Default::default() });
        self.send_as_rig(heartbeat, peer);
    }

    /// One message from the rig itself (not the agent) to the vehicle.
    fn send_as_rig(&self, message: MavMessage, peer: SocketAddr) {
        let mut frame = Vec::new();
        Encoder::new(RIG_SYSTEM, RIG_COMPONENT).encode(&Outgoing { link: None, message, command_id_override: None }, &mut frame);
        let _ = self.socket.try_send_to(&frame, peer);
    }

    /// Asks the vehicle for its simulator's truth at 50 Hz (MAV_CMD_SET_MESSAGE_INTERVAL
    /// of HIL_STATE_QUATERNION): PX4's estimate of its height wanders by tens of
    /// centimetres in SIH, enough to land above the rig's deck or below it. And for its
    /// motor outputs (HIL_ACTUATOR_CONTROLS), whose mode says armed 50 times a second:
    /// PX4 sends HEARTBEAT once a second and refuses to send it faster, and a vehicle
    /// the pad does not carry is judged where it disarms (`disarmed_on_pad`), so a
    /// disarm seen up to a second late had the pad 0.5 m further on.
    fn ask_for_truth(&mut self, system: u8, component: u8) {
        let Some(peer) = self.peer else { return };
        self.truth_asked = true;
        for message_id in [crate::hil::HIL_STATE_QUATERNION_ID, HIL_ACTUATOR_CONTROLS_ID] {
            let ask = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                target_system: system,
                target_component: component,
                command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
                param1: message_id,
                param2: TRUTH_INTERVAL_US,
                ..Default::default()
            });
            self.send_as_rig(ask, peer);
        }
    }

    /// The vehicle's own simulator decides where its ground is, and the rig's ground
    /// (or a flush deck) is that ground: a vehicle lower than where it stood before
    /// take-off is standing there. PX4 SIH's ground gives way while the thrust still
    /// carries the weight: after a landing its vehicle sank 8 cm below its start, which
    /// put the feet through the rig's pad and onto the ground under it.
    fn standing_on_the_ground(&self, mut state: BodyState) -> BodyState {
        if state.pos_in_ned.z > self.rest_in_ned.z {
            state.pos_in_ned.z = self.rest_in_ned.z;
            state.vel_in_ned.z = state.vel_in_ned.z.min(0.0);
        }
        state
    }

    /// What the vehicle's autopilot's telemetry says about its pose.
    fn absorb(&mut self, message: &MavMessage) {
        // The pose is used from the coming step on.
        self.clock.observe(message, self.world.time_us() + STEP_US);
        self.pose_times.observe(message);
        match message {
            MavMessage::HIL_ACTUATOR_CONTROLS(c) => self.armed = c.mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED),
            MavMessage::HEARTBEAT(hb) => {
                self.armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.mode = px4_mode_name(hb.custom_mode);
            }
            MavMessage::EXTENDED_SYS_STATE(s) => {
                // PX4's height estimate settles by tens of centimetres in its first
                // seconds on the ground (0.3 m seen on SIH, after its first position):
                // until its first take-off, a vehicle that says it is on the ground is
                // on the world's ground, or it lands later above or below the deck.
                match s.landed_state {
                    MavLandedState::MAV_LANDED_STATE_ON_GROUND => self.on_ground_before_flight = !self.flown,
                    MavLandedState::MAV_LANDED_STATE_TAKEOFF | MavLandedState::MAV_LANDED_STATE_IN_AIR => {
                        self.flown = true;
                        self.on_ground_before_flight = false;
                    }
                    _ => {}
                }
            }
            MavMessage::HIL_STATE_QUATERNION(h) => {
                // The other simulator's truth, from here on the world's pose.
                let here = GeoOrigin { lat_deg: h.lat as f64 * 1e-7, lon_deg: h.lon as f64 * 1e-7, alt_amsl_m: h.alt as f64 * 1e-3 };
                let at = self.state.pos_in_ned;
                let (origin, origin_in_ned) = *self.truth_origin.get_or_insert((here, at));
                // Flat earth about the first position: metres over a flight's few hundred.
                let (north, east) = origin.north_east_of(here.lat_deg, here.lon_deg);
                self.state.pos_in_ned = origin_in_ned + Vector3::new(north, east, origin.alt_amsl_m - here.alt_amsl_m);
                self.state.vel_in_ned = Vector3::new(h.vx as f64, h.vy as f64, h.vz as f64) * 0.01;
                let [w, x, y, z] = h.attitude_quaternion;
                self.state.ned_from_body = UnitQuaternion::from_quaternion(Quaternion::new(w as f64, x as f64, y as f64, z as f64));
                self.state.rate_in_body = Vector3::new(h.rollspeed as f64, h.pitchspeed as f64, h.yawspeed as f64);
            }
            // The estimate places the drone until the truth comes.
            _ if self.truth_origin.is_some() => {}
            MavMessage::LOCAL_POSITION_NED(p) => {
                let local = Vector3::new(p.x as f64, p.y as f64, p.z as f64);
                let rest = self.rest_in_ned;
                let offset = self.offset_in_ned.get_or_insert(rest - local);
                if self.on_ground_before_flight {
                    offset.z = rest.z - local.z;
                }
                let offset = *offset;
                self.state.pos_in_ned = local + offset;
                self.state.vel_in_ned = Vector3::new(p.vx as f64, p.vy as f64, p.vz as f64);
            }
            MavMessage::ATTITUDE_QUATERNION(a) => {
                self.state.ned_from_body = UnitQuaternion::from_quaternion(Quaternion::new(a.q1 as f64, a.q2 as f64, a.q3 as f64, a.q4 as f64));
                self.state.rate_in_body = Vector3::new(a.rollspeed as f64, a.pitchspeed as f64, a.yawspeed as f64);
            }
            MavMessage::ATTITUDE(a) => {
                self.state.ned_from_body = UnitQuaternion::from_euler_angles(a.roll as f64, a.pitch as f64, a.yaw as f64);
                self.state.rate_in_body = Vector3::new(a.rollspeed as f64, a.pitchspeed as f64, a.yawspeed as f64);
            }
            _ => {}
        }
    }
}

/// How long the vehicle's times of the world's poses are kept: frames are stamped
/// at delivery, up to the camera's latency (and a latency fault) after exposure.
const POSE_TIMES_KEPT_US: u64 = 2_000_000;

/// The vehicle's time of the pose the world held after each step. A frame shows that
/// pose, so it carries that time, and the agent places what it sees with the attitude
/// and position of the same moment. One offset for the whole flight (the least
/// delayed pose) does not do: the other simulator's clock drifts from the rig's wall
/// clock (SIH on a loaded machine ran 0.12 s slow in 18 s), and after a stall the rig
/// catches up in a burst of steps; either way frames were stamped up to a few tenths
/// of a second ahead of the pose they show, and a vehicle pitching at 3 rad/s put the
/// pad a metre off, which the agent chased as the platform's speed.
#[derive(Debug, Default)]
struct PoseTimes {
    /// The newest time the vehicle's pose messages carried (µs of its boot).
    newest_us: Option<u64>,
    /// (the rig's time after a step, the vehicle's time of the world's pose then).
    steps: VecDeque<(u64, u64)>,
}

impl PoseTimes {
    /// A message from the vehicle. Its simulator's truth (HIL_STATE_QUATERNION) carries
    /// no time in PX4 (time_usec stays 0): it comes with the stamped telemetry of the
    /// same moment, whose time it takes.
    fn observe(&mut self, message: &MavMessage) {
        let Some(stamp_ms) = pose_stamp_ms(message) else { return };
        let stamp_us = u64::from(stamp_ms) * 1000;
        self.newest_us = Some(self.newest_us.map_or(stamp_us, |n| n.max(stamp_us)));
    }

    /// The world stepped to `rig_time_us` with the pose absorbed so far.
    fn stepped(&mut self, rig_time_us: u64) {
        let Some(vehicle_us) = self.newest_us else { return };
        self.steps.push_back((rig_time_us, vehicle_us));
        while self.steps.front().is_some_and(|(t, _)| t + POSE_TIMES_KEPT_US < rig_time_us) {
            self.steps.pop_front();
        }
    }

    /// The vehicle's time of the pose at `rig_time_us`, between steps interpolated as
    /// the camera's timeline interpolates the poses; None before any stamped pose.
    fn at(&self, rig_time_us: u64) -> Option<u64> {
        let after = self.steps.partition_point(|(t, _)| *t < rig_time_us);
        match (after.checked_sub(1).and_then(|i| self.steps.get(i)), self.steps.get(after)) {
            (Some(&(t0, v0)), Some(&(t1, v1))) => {
                let f = (rig_time_us - t0) as f64 / (t1 - t0) as f64;
                Some(v0 + ((v1 - v0) as f64 * f).round() as u64)
            }
            // Past the newest step: that pose; before the oldest kept: the oldest's time,
            // run back on the rig's clock.
            (Some(&(_, v)), None) => Some(v),
            (None, Some(&(t, v))) => Some(v.saturating_sub(t - rig_time_us)),
            (None, None) => None,
        }
    }
}

/// The rig's identity towards an attached vehicle before the agent speaks.
const RIG_SYSTEM: u8 = 255;
const RIG_COMPONENT: u8 = 190;

impl VehicleSide for AttachSide {
    fn name(&self) -> &'static str {
        "attach"
    }

    fn speaker(&self) -> Party {
        Party::Vehicle
    }

    fn time_us(&self) -> u64 {
        self.world.time_us()
    }

    fn world(&self) -> &World {
        &self.world
    }

    fn world_mut(&mut self) -> &mut World {
        &mut self.world
    }

    fn armed(&self) -> bool {
        self.armed
    }

    fn mode_name(&self) -> String {
        self.mode.clone()
    }

    fn clock_offset_us(&self) -> i64 {
        self.clock.offset_us()
    }

    fn capture_time_us(&self, rig_time_us: u64) -> u64 {
        self.pose_times.at(rig_time_us).unwrap_or_else(|| rig_time_us.saturating_add_signed(self.clock.offset_us()))
    }

    async fn step(&mut self, router: &mut Router, log: &mut Log<'_>, cancel: &CancellationToken) -> Result<Option<SideEnd>> {
        if self.world.time_us() == 0 {
            // The wall clock paces the world from its first step, not from the connect:
            // the run's start-up in between (the agent starting, ~2 s) would otherwise
            // be caught up in a burst of steps that read the vehicle's newest messages
            // at a world time near 0, and the vehicle's clock (the least delayed pose)
            // would run ahead by the start-up: frames stamped that far ahead of the
            // telemetry they are rendered from.
            self.started = Instant::now();
        }
        let due = self.started + Duration::from_micros(self.world.time_us() + STEP_US);
        loop {
            let received = tokio::select! {
                r = self.socket.recv_from(&mut self.buf) => r.ok(),
                _ = tokio::time::sleep_until(due.into()) => break,
                _ = cancel.cancelled() => return Ok(Some((EndCause::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into()))),
            };
            let Some((n, from)) = received else { continue };
            self.peer = Some(from);
            self.last_heard = Instant::now();
            self.heard_any = true;
            let t_ns = (self.world.time_us() + STEP_US) * 1000;
            let datagram = self.buf[..n].to_vec();
            let mut frames = std::mem::take(&mut self.frames);
            let forwarded = frames.each(&datagram, |d, raw| {
                // Sent first: a first HEARTBEAT there tells whose this one is.
                router.send(API_LINK, t_ns, Party::Vehicle, d, raw, log)?;
                if router.has_gcs() {
                    router.send(GCS_LINK, t_ns, Party::Vehicle, d, raw, log)?;
                }
                if let Decoded::Message(h, m) = d {
                    if router.is_vehicle(h) {
                        if !self.truth_asked {
                            self.ask_for_truth(h.system_id as u8, h.component_id);
                        }
                        self.absorb(m);
                    } else if !router.vehicle_known() {
                        // The clock from the first pose on, not from the first
                        // heartbeat (up to 1 s later): frames stamped on the rig's time
                        // and then the vehicle's jump by its uptime, and the agent
                        // takes the jump for a lost vehicle.
                        self.clock.observe(m, self.world.time_us() + STEP_US);
                    }
                }
                Ok(())
            });
            self.frames = frames;
            forwarded?;
        }
        if self.last_heard.elapsed() >= self.telemetry_timeout {
            let what = if self.heard_any { "the vehicle's telemetry stopped" } else { "the vehicle sent nothing" };
            return Ok(Some((EndCause::VehicleLost, format!("{what} for {:.1} s", self.telemetry_timeout.as_secs_f64()))));
        }
        if !self.heard_any {
            if let Some(p) = self.peer {
                if self.world.time_us() % 1_000_000 == 0 {
                    self.send_heartbeat(p);
                }
            }
        }
        self.world.step_observed(STEP_US, self.standing_on_the_ground(self.state));
        self.pose_times.stepped(self.world.time_us());
        Ok(None)
    }

    fn receive(&mut self, _from: From, bytes: &[u8]) {
        if let Some(p) = self.peer {
            let _ = self.socket.try_send_to(bytes, p);
        }
    }

    async fn finish(&mut self, _t_ns: u64, _log: &mut Log<'_>) -> Result<SideSummary> {
        Ok(SideSummary::default())
    }
}

/// The `attach` backend: connects to a vehicle already running, and says in the record
/// what of the scenario cannot reach it.
pub(crate) async fn start(setup: &FlightSetup, address: &str, telemetry_timeout_s: f64, rec: &mut Recorder) -> Result<AttachSide> {
    // Checked when the scenario was read.
    let address = AttachAddress::parse(address).ok_or_else(|| Error::Address { address: address.into(), message: "expected udpin:HOST:PORT or udpout:HOST:PORT".into() })?;
    let side = AttachSide::connect(setup, address, telemetry_timeout_s).await?;
    let wind_note = if setup.sim.wind == WindConfig::default() {
        (2, "attach: the vehicle flies in its own simulator; the rig renders the camera from its telemetry and cannot set wind")
    } else {
        (3, "attach: the scenario's wind is NOT applied: the vehicle flies in its own simulator, and no MAVLink message sets wind; use the px4-sitl backend for wind")
    };
    if wind_note.0 == 3 {
        tracing::warn!("{}", wind_note.1);
    }
    Log { rec }.event(0, wind_note.0, wind_note.1)?;
    let deck_m = setup.sim.platform.deck_height_m;
    if deck_m != 0.0 {
        // Warned, not refused: another simulator with the same deck (a Gazebo world
        // built to match) is fine; SIH's flat ground is not.
        let deck_note = format!(
            "attach: the deck is {deck_m} m high in the rig's world only: a vehicle whose own simulator has no deck there (PX4 SIH) descends through it to that simulator's ground; use deck_height_m = 0 unless its simulator has the same deck"
        );
        tracing::warn!("{deck_note}");
        Log { rec }.event(0, 3, &deck_note)?;
    }
    Ok(side)
}

#[cfg(test)]
mod tests {
    use super::*;
    use super::super::tests::attitude;
    use mavlink::dialects::common::HIL_STATE_QUATERNION_DATA;

    #[test]
    fn a_frame_carries_the_vehicles_time_of_the_pose_it_shows() {
        let mut times = PoseTimes::default();
        assert_eq!(times.at(4_000), None, "no stamped pose yet");
        times.stepped(4_000);
        assert_eq!(times.at(4_000), None);
        // Booted 60 s earlier; a pose every 8 ms, its clock running 1% slow.
        times.observe(&attitude(60_000));
        times.stepped(8_000);
        times.observe(&MavMessage::HIL_STATE_QUATERNION(HIL_STATE_QUATERNION_DATA::default()));
        times.stepped(12_000);
        times.observe(&attitude(60_008));
        times.stepped(16_000);
        assert_eq!(times.at(8_000), Some(60_000_000));
        assert_eq!(times.at(12_000), Some(60_000_000), "the truth took the time of the telemetry before it");
        assert_eq!(times.at(14_000), Some(60_004_000), "between steps interpolated");
        assert_eq!(times.at(16_000), Some(60_008_000));
        assert_eq!(times.at(20_000), Some(60_008_000), "no newer pose: the same pose");
        assert_eq!(times.at(6_000), Some(59_998_000), "before the first: run back on the rig's clock");
        // A burst after a stall: many steps, no newer pose; then the vehicle's clock,
        // not the rig's, says what the next frame shows.
        for k in 0..50 {
            times.stepped(20_000 + k * 4_000);
        }
        times.observe(&attitude(60_100));
        times.stepped(220_000);
        assert_eq!(times.at(216_000), Some(60_008_000));
        assert_eq!(times.at(220_000), Some(60_100_000));
        // A stale stamp never takes the time back.
        times.observe(&attitude(60_050));
        times.stepped(224_000);
        assert_eq!(times.at(224_000), Some(60_100_000));
    }

    #[test]
    fn old_pose_times_are_let_go() {
        let mut times = PoseTimes::default();
        for k in 0..2_000u64 {
            times.observe(&attitude((k * 4) as u32));
            times.stepped(k * 4_000);
        }
        assert!(times.steps.len() <= (POSE_TIMES_KEPT_US / 4_000 + 2) as usize, "{}", times.steps.len());
        assert_eq!(times.at(7_996_000), Some(7_996_000));
    }
}
