//! The built-in flight stack: PX4's commander (modes, arming, offboard rules, failsafe,
//! land detector), its controllers and its MAVLink interface, as one I/O-free state
//! machine fed messages and simulated time. Sockets live in `crate::link`.

// PX4 still speaks the superseded BODY_NED frame and message-interval commands.
#![allow(deprecated)]

mod flight;
mod incoming;
mod messages;

use mavlink::dialects::common::*;
use mavlink::MavHeader;
use nalgebra::{UnitQuaternion, Vector3};

use super::control::{attitude_control, AttitudeSetpoint, Mixer, PositionControl, RateControl, TrajectorySetpoint};
use super::modes::FlightMode;
use super::navigation::Navigation;
use super::params::{FlightParams, ParamSetError, ParamStore};
use super::telemetry::{self, IntervalRequest, LinkProfile, StreamSchedule};
use crate::world::frames::{yaw_of, GRAVITY_MPS2};
use crate::world::multicopter::Airframe;
use vision_contract::vehicle::PX4_FORCE_MAGIC;

/// PX4's default MAV_SYS_ID; the vehicle's own is its MAV_SYS_ID at start.
pub const SYSTEM_ID: u8 = 1;
pub const COMPONENT_ID: u8 = 1;
/// Boot until "ready": PX4 reports STANDBY about 2 s after boot.
const READY_AFTER_US: u64 = 2_000_000;
/// The 2 Hz proof-of-life rule: a stream is alive while setpoints are < 0.5 s apart.
const OFFBOARD_STREAM_ALIVE_US: u64 = 500_000;
const POSITION_LOOP_US: u64 = 20_000;
const ATTITUDE_LOOP_US: u64 = 4_000;
/// Motor command of an armed vehicle on the ground (props spinning at idle).
const ARMED_IDLE: f64 = 0.05;
const EARTH_RADIUS_M: f64 = 6_378_137.0;
/// Setpoints beyond these are refused as nonsense rather than flown.
const MAX_POSITION_M: f64 = 100_000.0;
const MAX_VELOCITY_MPS: f64 = 1_000.0;
const MAX_ACCEL_MPS2: f64 = 100.0;

/// A MAVLink link of the vehicle, by index.
pub type LinkId = usize;

/// Where the vehicle's local frame sits on the Earth.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GeoOrigin {
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_amsl_m: f64,
}

impl Default for GeoOrigin {
    /// PX4 SITL's default home, Zurich.
    fn default() -> Self {
        Self { lat_deg: 47.397742, lon_deg: 8.545594, alt_amsl_m: 488.0 }
    }
}

impl GeoOrigin {
    pub fn lat_lon_of(&self, north_m: f64, east_m: f64) -> (f64, f64) {
        let lat = self.lat_deg + (north_m / EARTH_RADIUS_M).to_degrees();
        let lon = self.lon_deg + (east_m / (EARTH_RADIUS_M * self.lat_deg.to_radians().cos())).to_degrees();
        (lat, lon)
    }

    /// The inverse of `lat_lon_of`: metres north and east of the origin.
    pub fn north_east_of(&self, lat_deg: f64, lon_deg: f64) -> (f64, f64) {
        let north = (lat_deg - self.lat_deg).to_radians() * EARTH_RADIUS_M;
        let east = (lon_deg - self.lon_deg).to_radians() * EARTH_RADIUS_M * self.lat_deg.to_radians().cos();
        (north, east)
    }
}

/// What the flight stack knows of the vehicle: the true state (the built-in vehicle's
/// estimator is perfect).
#[derive(Debug, Clone, Copy)]
pub struct VehicleTruth {
    pub pos_in_ned: Vector3<f64>,
    pub vel_in_ned: Vector3<f64>,
    pub ned_from_body: UnitQuaternion<f64>,
    pub rate_in_body: Vector3<f64>,
    pub specific_force_in_body: Vector3<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LandedState {
    OnGround,
    InAir,
}

/// One message for one link (or every link).
#[derive(Debug, Clone)]
pub struct Outgoing {
    pub link: Option<LinkId>,
    pub message: MavMessage,
    /// For a COMMAND_ACK of a command the dialect does not know: its number.
    pub command_id_override: Option<u16>,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum RtlStage {
    Climb,
    Return,
    Descend,
}

#[derive(Debug, Clone, Copy)]
struct OffboardSetpoint {
    /// In the local frame (origin at home).
    setpoint: TrajectorySetpoint,
    received_us: u64,
}

#[derive(Clone)]
pub struct Autopilot {
    pub params: ParamStore,
    /// MAV_SYS_ID when the flight stack started (PX4 reads it at boot only).
    system_id: u8,
    fp: FlightParams,
    pub geo_origin: GeoOrigin,
    links: Vec<StreamSchedule>,
    outbox: Vec<Outgoing>,
    pub armed: bool,
    armed_at_us: u64,
    took_off_since_arming: bool,
    pub mode: FlightMode,
    /// Local-frame origin in world NED: where the vehicle booted.
    origin_in_ned: Vector3<f64>,
    home_set: bool,
    pub landed: LandedState,
    maybe_landed_since_us: Option<u64>,
    landed_since_us: u64,
    offboard: Option<OffboardSetpoint>,
    hold_pos: Vector3<f64>,
    hold_yaw: f64,
    takeoff_target_z: f64,
    rtl_stage: RtlStage,
    landing_target: Option<(u64, f64, f64)>,
    pos_ctrl: PositionControl,
    rate_ctrl: RateControl,
    mixer: Mixer,
    att_sp: Option<AttitudeSetpoint>,
    rate_sp: Vector3<f64>,
    motors: [f64; 4],
    last_position_loop_us: Option<u64>,
    last_attitude_loop_us: Option<u64>,
    last_truth: Option<VehicleTruth>,
    now_us: u64,
    due: Vec<u32>,
    /// Counts what was received but could not be used, for the bench and the logs.
    pub rejected_messages: u64,
    /// The GPS fix and whether the position is valid (a GPS fault takes them away).
    navigation: Navigation,
    /// The mode the navigation-loss failsafe took over from, to go back to.
    intended_mode: Option<FlightMode>,
    /// The id of the last STATUSTEXT sent in chunks.
    statustext_id: u16,
}

impl Autopilot {
    pub fn new(airframe: &Airframe, params: ParamStore, geo_origin: GeoOrigin, link_profiles: &[LinkProfile]) -> Self {
        let fp = FlightParams::from_store(&params);
        Self {
            system_id: params.real("MAV_SYS_ID").clamp(1.0, 250.0) as u8,
            params,
            fp,
            geo_origin,
            links: link_profiles.iter().map(|&p| StreamSchedule::new(p)).collect(),
            outbox: Vec::new(),
            armed: false,
            armed_at_us: 0,
            took_off_since_arming: false,
            mode: FlightMode::Hold,
            origin_in_ned: Vector3::zeros(),
            home_set: false,
            landed: LandedState::OnGround,
            maybe_landed_since_us: None,
            landed_since_us: 0,
            offboard: None,
            hold_pos: Vector3::zeros(),
            hold_yaw: 0.0,
            takeoff_target_z: 0.0,
            rtl_stage: RtlStage::Climb,
            landing_target: None,
            pos_ctrl: PositionControl::default(),
            rate_ctrl: RateControl::default(),
            mixer: Mixer::for_airframe(airframe),
            att_sp: None,
            rate_sp: Vector3::zeros(),
            motors: [0.0; 4],
            last_position_loop_us: None,
            last_attitude_loop_us: None,
            last_truth: None,
            now_us: 0,
            due: Vec::new(),
            rejected_messages: 0,
            navigation: Navigation::default(),
            intended_mode: None,
            statustext_id: 0,
        }
    }

    /// The GPS receiver loses its fix, or has it again (a scenario's GPS fault). The
    /// telemetry says so at once (GPS_RAW_INT, SYS_STATUS); the failsafe acts once the
    /// estimator has dead-reckoned for EKF2_NOAID_TOUT.
    pub fn set_gps_lost(&mut self, lost: bool) {
        let had_fix = self.navigation.has_gps_fix();
        self.navigation.set_gps_lost(lost, self.now_us);
        match (had_fix, lost) {
            (true, true) => self.status_text(MavSeverity::MAV_SEVERITY_WARNING, "GNSS data fusion stopped"),
            (false, false) => self.status_text(MavSeverity::MAV_SEVERITY_INFO, "GNSS data fusion started"),
            _ => {}
        }
    }

    /// Whether the estimator has a position now.
    pub fn position_valid(&self) -> bool {
        self.navigation.position_valid(self.now_us, self.fp.no_aid_timeout_s)
    }

    pub fn link_count(&self) -> usize {
        self.links.len()
    }

    /// Sets the local frame's origin (where the vehicle boots, in world NED).
    pub fn set_origin(&mut self, origin_in_ned: Vector3<f64>) {
        self.origin_in_ned = origin_in_ned;
    }

    pub fn is_ready(&self) -> bool {
        self.now_us >= READY_AFTER_US
    }

    /// What the position controller asked of the attitude controller last.
    pub fn attitude_setpoint(&self) -> Option<AttitudeSetpoint> {
        self.att_sp
    }

    pub fn motors(&self) -> [f64; 4] {
        self.motors
    }

    pub fn drain_outbox(&mut self) -> std::vec::Drain<'_, Outgoing> {
        self.outbox.drain(..)
    }

    fn local(&self, truth: &VehicleTruth) -> Vector3<f64> {
        truth.pos_in_ned - self.origin_in_ned
    }

    fn send(&mut self, link: Option<LinkId>, message: MavMessage) {
        self.outbox.push(Outgoing { link, message, command_id_override: None });
    }

    /// A STATUSTEXT; one longer than its 50 bytes goes in chunks, as PX4 sends them
    /// (a shared `id`, `chunk_seq` from 0; the last chunk ends before 50 bytes, or an
    /// empty one follows).
    pub fn status_text(&mut self, severity: MavSeverity, text: &str) {
        tracing::info!(target: "vehicle", "{text}");
        const CHUNK: usize = 50;
        let bytes = text.as_bytes();
        let id = if bytes.len() > CHUNK {
            self.statustext_id = self.statustext_id.wrapping_add(1).max(1);
            self.statustext_id
        } else {
            0
        };
        let chunks = if id == 0 { 1 } else { bytes.len() / CHUNK + 1 };
        for seq in 0..chunks {
            let part = &bytes[(seq * CHUNK).min(bytes.len())..((seq + 1) * CHUNK).min(bytes.len())];
            let mut data = STATUSTEXT_DATA::DEFAULT;
            data.severity = severity;
            let mut raw = [0u8; CHUNK];
            raw[..part.len()].copy_from_slice(part);
            data.text = raw.into();
            data.id = id;
            data.chunk_seq = seq as u8;
            self.send(None, MavMessage::STATUSTEXT(data));
        }
    }

    fn ack(&mut self, link: LinkId, header: &MavHeader, command: MavCmd, result: MavResult) {
        let data = COMMAND_ACK_DATA {
            command,
            result,
            progress: 0,
            result_param2: 0,
            target_system: header.system_id as u8,
            target_component: header.component_id,
        };
        self.send(Some(link), MavMessage::COMMAND_ACK(data));
    }

    fn offboard_stream_alive(&self) -> bool {
        self.offboard.is_some_and(|o| self.now_us.saturating_sub(o.received_us) <= OFFBOARD_STREAM_ALIVE_US)
    }

    /// Its MAVLink system id (MAV_SYS_ID at start).
    pub fn system_id(&self) -> u8 {
        self.system_id
    }

    fn is_for_us(&self, target_system: u8, target_component: u8) -> bool {
        (target_system == 0 || target_system == self.system_id) && (target_component == 0 || target_component == COMPONENT_ID)
    }
}

/// A COMMAND_ACK for a command number outside the dialect. The generated MavCmd enum
/// cannot carry an unknown number, so the encoder writes it into the frame
/// (`Outgoing::command_id_override`).
fn unsupported_ack(command_id: u16, header: &MavHeader) -> Outgoing {
    let message = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
        command: MavCmd::DEFAULT,
        result: MavResult::MAV_RESULT_UNSUPPORTED,
        progress: 0,
        result_param2: 0,
        target_system: header.system_id as u8,
        target_component: header.component_id,
    });
    Outgoing { link: None, message, command_id_override: Some(command_id) }
}

#[cfg(test)]
pub(crate) mod tests_support {
    pub fn unsupported_ack_for(command_id: u16, header: &mavlink::MavHeader) -> super::Outgoing {
        super::unsupported_ack(command_id, header)
    }
}
