//! The `attach` backend: a vehicle already flying with its own simulator (PX4 SITL
//! with Gazebo or SIH, say). Nothing can hold it, so the flight runs on the wall
//! clock; its telemetry (LOCAL_POSITION_NED, ATTITUDE_QUATERNION or ATTITUDE) places
//! the drone in the rig's world, where the rig's platform carries the pad and the
//! camera is rendered. The scenario's wind cannot reach it, and the rig says so.

use std::net::SocketAddr;
use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavAutopilot, MavCmd, MavLandedState, MavMessage, MavModeFlag, MavType, COMMAND_LONG_DATA, HEARTBEAT_DATA};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};
use tokio::net::UdpSocket;
use tokio_util::sync::CancellationToken;

use super::{SideEnd, SideSummary, VehicleClock, VehicleSide};
use crate::run::end::EndCause;
use crate::run::log::Log;
use crate::run::router::{Frames, From, Router, API_LINK, GCS_LINK};
use crate::run::setup::FlightSetup;
use crate::error::{Error, Result};
use crate::link::codec::{Decoded, Encoder};
use crate::record::topics::Party;
use crate::record::Recorder;
use crate::vehicle::autopilot::{GeoOrigin, Outgoing};
use crate::vehicle::modes::FlightMode;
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
/// How often the vehicle is asked to send its simulator's truth (50 Hz).
const TRUTH_INTERVAL_US: f32 = 20_000.0;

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
    /// centimetres in SIH, enough to land above the rig's deck or below it.
    fn ask_for_truth(&mut self, system: u8, component: u8) {
        let Some(peer) = self.peer else { return };
        self.truth_asked = true;
        let ask = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            target_system: system,
            target_component: component,
            command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            param1: crate::hil::HIL_STATE_QUATERNION_ID,
            param2: TRUTH_INTERVAL_US,
            ..Default::default()
        });
        self.send_as_rig(ask, peer);
    }

    /// What the vehicle's autopilot's telemetry says about its pose.
    fn absorb(&mut self, message: &MavMessage) {
        // The pose is used from the coming step on.
        self.clock.observe(message, self.world.time_us() + STEP_US);
        match message {
            MavMessage::HEARTBEAT(hb) => {
                self.armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                self.mode = FlightMode::from_custom_mode(hb.custom_mode).map_or_else(|| format!("custom {}", hb.custom_mode), |m| m.name().to_string());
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
        self.world.step_observed(STEP_US, self.state);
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
