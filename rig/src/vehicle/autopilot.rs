//! The built-in flight stack: PX4's commander (modes, arming, offboard rules, failsafe,
//! land detector), its controllers and its MAVLink interface, as one I/O-free state
//! machine fed messages and simulated time. Sockets live in `crate::link`.

// PX4 still speaks the superseded BODY_NED frame and message-interval commands.
#![allow(deprecated)]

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

/// PX4's default MAV_SYS_ID; the vehicle's own is its MAV_SYS_ID at start.
pub const SYSTEM_ID: u8 = 1;
pub const COMPONENT_ID: u8 = 1;
/// PX4's magic number that forces arming or disarming.
const FORCE_MAGIC: f32 = 21196.0;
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

    // ----- incoming messages -----

    /// Handles one parsed message that arrived on `link` at the current time.
    pub fn handle_message(&mut self, link: LinkId, header: &MavHeader, message: &MavMessage) {
        match message {
            MavMessage::COMMAND_LONG(c) => {
                if self.is_for_us(c.target_system, c.target_component) {
                    let params = [c.param1, c.param2, c.param3, c.param4, c.param5, c.param6, c.param7];
                    self.handle_command(link, header, c.command, params);
                }
            }
            MavMessage::COMMAND_INT(c) => {
                if self.is_for_us(c.target_system, c.target_component) {
                    let params = [c.param1, c.param2, c.param3, c.param4, c.x as f32 * 1e-7, c.y as f32 * 1e-7, c.z];
                    self.handle_command(link, header, c.command, params);
                }
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => {
                if self.is_for_us(sp.target_system, sp.target_component) {
                    self.handle_setpoint(sp);
                }
            }
            MavMessage::PARAM_REQUEST_LIST(r) => {
                if self.is_for_us(r.target_system, r.target_component) {
                    for index in 0..self.params.len() {
                        self.send_param(Some(link), index);
                    }
                }
            }
            MavMessage::PARAM_REQUEST_READ(r) => {
                if self.is_for_us(r.target_system, r.target_component) {
                    let index = if r.param_index >= 0 {
                        Some(r.param_index as usize).filter(|&i| i < self.params.len())
                    } else {
                        r.param_id.to_str().ok().and_then(|name| self.params.index_of(name))
                    };
                    match index {
                        Some(i) => self.send_param(Some(link), i),
                        None => self.rejected_messages += 1,
                    }
                }
            }
            MavMessage::PARAM_SET(s) => {
                if self.is_for_us(s.target_system, s.target_component) {
                    self.handle_param_set(link, s);
                }
            }
            MavMessage::TIMESYNC(t) => {
                if t.tc1 == 0 {
                    let data = TIMESYNC_DATA {
                        tc1: (self.now_us * 1000) as i64,
                        ts1: t.ts1,
                        target_system: header.system_id as u8,
                        target_component: header.component_id,
                    };
                    self.send(Some(link), MavMessage::TIMESYNC(data));
                }
            }
            MavMessage::LANDING_TARGET(t) => {
                if t.frame == MavFrame::MAV_FRAME_LOCAL_NED && t.x.is_finite() && t.y.is_finite() {
                    self.landing_target = Some((self.now_us, t.x as f64, t.y as f64));
                }
            }
            _ => {}
        }
    }

    /// A COMMAND_LONG or COMMAND_INT whose command number this dialect does not know.
    pub fn handle_unknown_command(&mut self, link: LinkId, header: &MavHeader, command_id: u16, target_system: u8, target_component: u8) {
        if !self.is_for_us(target_system, target_component) {
            return;
        }
        // The ACK must carry the number we could not parse; MavCmd cannot hold it, so
        // encode it by hand.
        self.rejected_messages += 1;
        let mut ack = unsupported_ack(command_id, header);
        ack.link = Some(link);
        self.outbox.push(ack);
    }

    fn send_param(&mut self, link: Option<LinkId>, index: usize) {
        let entry = &self.params.entries()[index];
        let param_type = match entry.value {
            super::params::ParamValue::Real(_) => MavParamType::MAV_PARAM_TYPE_REAL32,
            super::params::ParamValue::Int(_) => MavParamType::MAV_PARAM_TYPE_INT32,
        };
        let data = PARAM_VALUE_DATA {
            param_value: entry.value.to_wire(),
            param_count: self.params.len() as u16,
            param_index: index as u16,
            param_id: entry.name.into(),
            param_type,
        };
        self.send(link, MavMessage::PARAM_VALUE(data));
    }

    fn handle_param_set(&mut self, link: LinkId, s: &PARAM_SET_DATA) {
        let Ok(name) = s.param_id.to_str() else {
            self.rejected_messages += 1;
            return;
        };
        let name = name.trim_end_matches('\0').to_string();
        match self.params.set_from_wire(&name, s.param_value) {
            Ok(index) => {
                self.fp = FlightParams::from_store(&self.params);
                // PX4 announces a change on every link.
                self.send_param(None, index);
            }
            Err(ParamSetError::Unknown) => {
                self.rejected_messages += 1;
                self.status_text(MavSeverity::MAV_SEVERITY_WARNING, &format!("[param] unknown parameter {name}"));
            }
            Err(ParamSetError::NotFinite) => {
                self.rejected_messages += 1;
                self.status_text(MavSeverity::MAV_SEVERITY_WARNING, &format!("[param] {name}: value must be finite"));
                if let Some(index) = self.params.index_of(&name) {
                    self.send_param(Some(link), index);
                }
            }
        }
    }

    fn handle_command(&mut self, link: LinkId, header: &MavHeader, command: MavCmd, p: [f32; 7]) {
        use MavCmd::*;
        use MavResult::*;
        let result = match command {
            MAV_CMD_COMPONENT_ARM_DISARM => {
                let force = p[1] == FORCE_MAGIC;
                if p[0] == 1.0 { self.try_arm(force) } else if p[0] == 0.0 { self.try_disarm(force) } else { MAV_RESULT_DENIED }
            }
            MAV_CMD_NAV_TAKEOFF => self.command_takeoff(p[6]),
            MAV_CMD_NAV_LAND => self.command_mode(FlightMode::Land),
            MAV_CMD_NAV_RETURN_TO_LAUNCH => self.command_mode(FlightMode::Rtl),
            MAV_CMD_DO_SET_MODE => {
                // param1 must say "custom mode"; param2 main mode, param3 sub mode.
                if (p[0] as u32) & 1 == 0 || !p[1].is_finite() || !p[2].is_finite() {
                    MAV_RESULT_DENIED
                } else {
                    match FlightMode::from_main_sub(p[1] as u8, p[2] as u8) {
                        Some(mode) => self.command_mode(mode),
                        None => MAV_RESULT_DENIED,
                    }
                }
            }
            MAV_CMD_SET_MESSAGE_INTERVAL => {
                let request = if p[1] == -1.0 {
                    Some(IntervalRequest::Disable)
                } else if p[1] == 0.0 {
                    Some(IntervalRequest::Default)
                } else if p[1].is_finite() && p[1] > 0.0 {
                    Some(IntervalRequest::Every(p[1] as u64))
                } else {
                    None
                };
                let now = self.now_us;
                let changed = match (request, self.links.get_mut(link)) {
                    (Some(r), Some(schedule)) if p[0].is_finite() => schedule.set_interval(p[0] as u32, r, now),
                    _ => false,
                };
                if changed { MAV_RESULT_ACCEPTED } else { MAV_RESULT_DENIED }
            }
            MAV_CMD_GET_MESSAGE_INTERVAL => {
                let id = p[0] as u32;
                match self.links.get(link).and_then(|s| s.interval_us(id)) {
                    Some(us) => {
                        let interval_us = if us == 0 { -1 } else { us as i32 };
                        self.send(Some(link), MavMessage::MESSAGE_INTERVAL(MESSAGE_INTERVAL_DATA { interval_us, message_id: id as u16 }));
                        MAV_RESULT_ACCEPTED
                    }
                    None => MAV_RESULT_DENIED,
                }
            }
            MAV_CMD_REQUEST_MESSAGE => {
                let id = if p[0].is_finite() { p[0] as u32 } else { u32::MAX };
                if id == 148 {
                    let v = self.autopilot_version();
                    self.send(Some(link), v);
                    MAV_RESULT_ACCEPTED
                } else if telemetry::STREAMABLE.contains(&id) && self.last_truth.is_some() {
                    if let Some(m) = self.build_message(id) {
                        self.send(Some(link), m);
                    }
                    MAV_RESULT_ACCEPTED
                } else {
                    MAV_RESULT_DENIED
                }
            }
            MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES => {
                let v = self.autopilot_version();
                self.send(Some(link), v);
                MAV_RESULT_ACCEPTED
            }
            _ => MAV_RESULT_UNSUPPORTED,
        };
        self.ack(link, header, command, result);
    }

    fn try_arm(&mut self, force: bool) -> MavResult {
        if self.armed {
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        let refusal = if !self.is_ready() {
            Some("system not ready")
        } else if self.landed != LandedState::OnGround {
            Some("not landed")
        } else if self.mode == FlightMode::Offboard && !self.offboard_stream_alive() {
            Some("offboard signal lost")
        } else if matches!(self.mode, FlightMode::Land | FlightMode::Rtl | FlightMode::Precland | FlightMode::Descend) {
            Some("mode not suitable for arming")
        } else if self.mode.needs_position() && !self.position_valid() {
            Some("no position estimate")
        } else {
            None
        };
        if let (Some(reason), false) = (refusal, force) {
            self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, &format!("Arming denied: {reason}"));
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        self.armed = true;
        self.armed_at_us = self.now_us;
        self.took_off_since_arming = false;
        self.pos_ctrl.reset();
        self.rate_ctrl.reset();
        if let Some(truth) = self.last_truth {
            self.hold_pos = self.local(&truth);
            self.hold_yaw = yaw_of(&truth.ned_from_body);
        }
        self.status_text(MavSeverity::MAV_SEVERITY_INFO, "Armed by external command");
        MavResult::MAV_RESULT_ACCEPTED
    }

    fn try_disarm(&mut self, force: bool) -> MavResult {
        if !self.armed {
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        if self.landed != LandedState::OnGround && !force {
            self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "Disarming denied: not landed");
            return MavResult::MAV_RESULT_DENIED;
        }
        self.disarm("Disarmed by external command");
        MavResult::MAV_RESULT_ACCEPTED
    }

    fn disarm(&mut self, reason: &str) {
        self.armed = false;
        self.motors = [0.0; 4];
        self.att_sp = None;
        self.status_text(MavSeverity::MAV_SEVERITY_INFO, reason);
    }

    fn command_takeoff(&mut self, altitude_amsl: f32) -> MavResult {
        let Some(truth) = self.last_truth else { return MavResult::MAV_RESULT_TEMPORARILY_REJECTED };
        if !self.armed {
            self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "Takeoff denied: disarmed");
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        if !self.position_valid() {
            self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "Switching to mode 'AUTO.TAKEOFF' is currently not possible");
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        let local = self.local(&truth);
        let relative = if altitude_amsl.is_finite() {
            altitude_amsl as f64 - self.geo_origin.alt_amsl_m
        } else {
            self.fp.takeoff_alt
        };
        if !(0.0..=10_000.0).contains(&relative) {
            self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "Takeoff denied: altitude out of range");
            return MavResult::MAV_RESULT_DENIED;
        }
        self.takeoff_target_z = (-relative).min(local.z);
        self.hold_pos = Vector3::new(local.x, local.y, self.takeoff_target_z);
        self.hold_yaw = yaw_of(&truth.ned_from_body);
        self.set_mode(FlightMode::Takeoff);
        MavResult::MAV_RESULT_ACCEPTED
    }

    fn command_mode(&mut self, mode: FlightMode) -> MavResult {
        if mode.needs_position() && !self.position_valid() {
            // PX4 keeps the failsafe's mode and says why.
            self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, &format!("Switching to mode '{}' is currently not possible", mode.name()));
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        if mode.needs_manual_control() || (mode == FlightMode::Posctl && self.mode != FlightMode::Posctl) {
            // Accepted, but without a stick stream PX4 stays where it is.
            return MavResult::MAV_RESULT_ACCEPTED;
        }
        if mode == FlightMode::Offboard && self.armed && !self.offboard_stream_alive() {
            self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "Switching to Offboard is currently not available");
            return MavResult::MAV_RESULT_TEMPORARILY_REJECTED;
        }
        if mode == FlightMode::Takeoff {
            return self.command_takeoff(f32::NAN);
        }
        self.set_mode(mode);
        MavResult::MAV_RESULT_ACCEPTED
    }

    fn set_mode(&mut self, mode: FlightMode) {
        if let Some(truth) = self.last_truth {
            let local = self.local(&truth);
            match mode {
                FlightMode::Hold | FlightMode::Posctl => {
                    // Hold where a braking vehicle comes to rest.
                    let v = truth.vel_in_ned;
                    let brake = v.xy() * (v.xy().norm() / (2.0 * 3.0));
                    self.hold_pos = Vector3::new(local.x + brake.x, local.y + brake.y, local.z);
                    self.hold_yaw = yaw_of(&truth.ned_from_body);
                }
                FlightMode::Land | FlightMode::Precland => {
                    self.hold_pos = local;
                    self.hold_yaw = yaw_of(&truth.ned_from_body);
                }
                FlightMode::Rtl => {
                    self.rtl_stage = RtlStage::Climb;
                    self.hold_pos = local;
                    self.hold_yaw = yaw_of(&truth.ned_from_body);
                }
                FlightMode::Offboard => {
                    self.hold_yaw = yaw_of(&truth.ned_from_body);
                }
                _ => {}
            }
        }
        if mode != self.mode {
            tracing::debug!(target: "vehicle", "mode {} -> {}", self.mode.name(), mode.name());
        }
        self.mode = mode;
    }

    /// SET_POSITION_TARGET_LOCAL_NED: checked, turned into the local NED frame with the
    /// yaw at receipt (PX4 rotates BODY_NED by the current yaw), and kept as the
    /// offboard setpoint. A bad one is dropped and does not count as proof of life.
    fn handle_setpoint(&mut self, sp: &SET_POSITION_TARGET_LOCAL_NED_DATA) {
        let Some(truth) = self.last_truth else { return };
        let mask = sp.type_mask.bits();
        let use_bit = |bit: u16| mask & bit == 0;
        let pick = |bits: [u16; 3], v: [f32; 3]| -> Vector3<f64> {
            Vector3::new(
                if use_bit(bits[0]) { v[0] as f64 } else { f64::NAN },
                if use_bit(bits[1]) { v[1] as f64 } else { f64::NAN },
                if use_bit(bits[2]) { v[2] as f64 } else { f64::NAN },
            )
        };
        let pos = pick([1, 2, 4], [sp.x, sp.y, sp.z]);
        let vel = pick([8, 16, 32], [sp.vx, sp.vy, sp.vz]);
        let acc = if mask & 0x200 != 0 { Vector3::repeat(f64::NAN) } else { pick([64, 128, 256], [sp.afx, sp.afy, sp.afz]) };
        let yaw = if use_bit(0x400) { sp.yaw as f64 } else { f64::NAN };
        let yaw_rate = if use_bit(0x800) { sp.yaw_rate as f64 } else { f64::NAN };
        let used_is_sane = |v: &Vector3<f64>, bits: [u16; 3], max: f64| {
            (0..3).all(|i| !use_bit(bits[i]) || (v[i].is_finite() && v[i].abs() <= max))
        };
        let sane = used_is_sane(&pos, [1, 2, 4], MAX_POSITION_M)
            && used_is_sane(&vel, [8, 16, 32], MAX_VELOCITY_MPS)
            && (mask & 0x200 != 0 || used_is_sane(&acc, [64, 128, 256], MAX_ACCEL_MPS2))
            && (!use_bit(0x400) || yaw.is_finite())
            && (!use_bit(0x800) || (yaw_rate.is_finite() && yaw_rate.abs() <= 100.0));
        if !sane {
            self.rejected_messages += 1;
            self.status_text(MavSeverity::MAV_SEVERITY_WARNING, "Offboard setpoint rejected: non-finite or out of range");
            return;
        }
        let local = self.local(&truth);
        let yaw_now = yaw_of(&truth.ned_from_body);
        let heading = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), yaw_now);
        let nan_safe_rotate = |v: Vector3<f64>| {
            // Rotate only the horizontal pair; an ignored pair stays ignored.
            let xy = heading * Vector3::new(v.x, v.y, 0.0);
            Vector3::new(xy.x, xy.y, v.z)
        };
        let (pos_local, vel_local, acc_local, yaw_local) = match sp.coordinate_frame {
            MavFrame::MAV_FRAME_LOCAL_NED => (pos, vel, acc, yaw),
            MavFrame::MAV_FRAME_LOCAL_OFFSET_NED => (pos + local, vel, acc, yaw),
            MavFrame::MAV_FRAME_BODY_NED | MavFrame::MAV_FRAME_BODY_FRD => {
                (nan_safe_rotate(pos) + local, nan_safe_rotate(vel), nan_safe_rotate(acc), yaw + yaw_now)
            }
            MavFrame::MAV_FRAME_BODY_OFFSET_NED => {
                (nan_safe_rotate(pos) + local, nan_safe_rotate(vel), nan_safe_rotate(acc), yaw + yaw_now)
            }
            _ => {
                self.rejected_messages += 1;
                self.status_text(MavSeverity::MAV_SEVERITY_WARNING, "Offboard setpoint rejected: unsupported frame");
                return;
            }
        };
        let mut setpoint = TrajectorySetpoint {
            pos_in_ned: pos_local,
            vel_in_ned: vel_local.zip_map(&Vector3::new(self.fp.vel_max_xy, self.fp.vel_max_xy, self.fp.vel_max_down.max(self.fp.vel_max_up)), |v, m| if v.is_finite() { v.clamp(-m, m) } else { v }),
            accel_in_ned: acc_local,
            yaw: yaw_local,
            yaw_rate: yaw_rate.clamp(-self.fp.rate_max_rad[2], self.fp.rate_max_rad[2]),
        };
        if !setpoint.yaw_rate.is_finite() {
            setpoint.yaw_rate = f64::NAN;
        }
        self.offboard = Some(OffboardSetpoint { setpoint, received_us: self.now_us });
    }

    // ----- the periodic part -----

    /// Advances the flight stack to `now_us` with the vehicle's current state; returns
    /// the motor commands for the next physics step. Call it every physics step.
    pub fn update(&mut self, now_us: u64, truth: &VehicleTruth) -> [f64; 4] {
        self.now_us = now_us;
        self.last_truth = Some(*truth);
        if !self.home_set && self.is_ready() {
            self.home_set = true;
        }
        let position_due = self.last_position_loop_us.is_none_or(|t| now_us >= t + POSITION_LOOP_US);
        if position_due {
            let dt = self.last_position_loop_us.map_or(POSITION_LOOP_US, |t| now_us - t) as f64 * 1e-6;
            self.last_position_loop_us = Some(now_us);
            self.commander(dt, truth);
            self.position_loop(dt, truth);
        }
        let attitude_due = self.last_attitude_loop_us.is_none_or(|t| now_us >= t + ATTITUDE_LOOP_US);
        if attitude_due {
            let dt = self.last_attitude_loop_us.map_or(ATTITUDE_LOOP_US, |t| now_us - t) as f64 * 1e-6;
            self.last_attitude_loop_us = Some(now_us);
            self.attitude_loop(dt, truth);
        }
        self.stream_telemetry();
        self.motors
    }

    fn commander(&mut self, dt: f64, truth: &VehicleTruth) {
        let _ = dt;
        self.land_detector(truth);
        let now = self.now_us;
        if self.armed {
            if self.landed == LandedState::InAir {
                self.took_off_since_arming = true;
            }
            let landed_for = now.saturating_sub(self.landed_since_us) as f64 * 1e-6;
            if self.landed == LandedState::OnGround && self.took_off_since_arming && self.fp.disarm_land_s > 0.0 && landed_for >= self.fp.disarm_land_s {
                self.disarm("Disarmed by landing");
            } else if !self.took_off_since_arming
                && self.fp.disarm_preflight_s > 0.0
                && now.saturating_sub(self.armed_at_us) as f64 * 1e-6 >= self.fp.disarm_preflight_s
            {
                self.disarm("Disarmed by auto preflight disarming");
            }
        }
        // Offboard loss failsafe.
        if self.armed && self.mode == FlightMode::Offboard {
            let lost = self.offboard.is_none_or(|o| now.saturating_sub(o.received_us) as f64 * 1e-6 > self.fp.offboard_loss_s);
            if lost {
                self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "Failsafe activated");
                match self.fp.offboard_loss_action {
                    3 => self.set_mode(FlightMode::Rtl),
                    4 => self.set_mode(FlightMode::Land),
                    5 => self.set_mode(FlightMode::Hold),
                    6 | 7 => {
                        self.set_mode(FlightMode::Hold);
                        self.disarm("Disarmed by failsafe");
                    }
                    _ => self.set_mode(FlightMode::Posctl),
                }
            }
        }
        // Navigation loss: no mode that needs a position can run, and PX4's failsafe
        // falls back to Descend (RTL and Land need a position too); it goes back to the
        // mode it took over from once the position is valid again.
        let position_valid = self.position_valid();
        if self.armed && !position_valid && self.mode.needs_position() {
            self.status_text(MavSeverity::MAV_SEVERITY_CRITICAL, "Failsafe activated: Autopilot disengaged, switching to Descend");
            self.intended_mode = Some(self.mode);
            self.set_mode(FlightMode::Descend);
        } else if position_valid && self.mode == FlightMode::Descend {
            if let Some(mode) = self.intended_mode.take().filter(|_| self.armed) {
                self.status_text(MavSeverity::MAV_SEVERITY_INFO, &format!("Failsafe cleared, switching to {}", mode.name()));
                self.set_mode(mode);
            }
        }
        // Takeoff finishes in Hold, as PX4 does.
        if self.mode == FlightMode::Takeoff && self.armed {
            let z = self.local(truth).z;
            if (z - self.takeoff_target_z).abs() < self.fp.alt_acceptance.min(0.3) {
                self.set_mode(FlightMode::Hold);
                self.hold_pos.z = self.takeoff_target_z;
            }
        }
    }

    /// PX4's multicopter land detector in spirit: landed after LNDMC_TRIG_TIME of low
    /// thrust with little motion; flying once the thrust lifts the vehicle.
    fn land_detector(&mut self, truth: &VehicleTruth) {
        let now = self.now_us;
        if !self.armed {
            if self.landed != LandedState::OnGround && truth.vel_in_ned.norm() < 0.5 {
                self.landed = LandedState::OnGround;
                self.landed_since_us = now;
            }
            self.maybe_landed_since_us = None;
            return;
        }
        let thrust = self.att_sp.map_or(0.0, |a| a.thrust);
        let hover = self.fp.hover_thrust;
        match self.landed {
            LandedState::OnGround => {
                if thrust > hover * 0.9 && truth.vel_in_ned.z < -0.2 {
                    self.landed = LandedState::InAir;
                    self.status_text(MavSeverity::MAV_SEVERITY_INFO, "Takeoff detected");
                }
            }
            LandedState::InAir => {
                let quiet = truth.vel_in_ned.z.abs() < self.fp.land_vel_z_max
                    && truth.vel_in_ned.xy().norm() < self.fp.land_vel_xy_max
                    && thrust < hover * 0.3;
                if quiet {
                    let since = *self.maybe_landed_since_us.get_or_insert(now);
                    if now.saturating_sub(since) as f64 * 1e-6 >= self.fp.land_trigger_s {
                        self.landed = LandedState::OnGround;
                        self.landed_since_us = now;
                        self.maybe_landed_since_us = None;
                        self.status_text(MavSeverity::MAV_SEVERITY_INFO, "Landing detected");
                    }
                } else {
                    self.maybe_landed_since_us = None;
                }
            }
        }
    }

    fn trajectory_setpoint(&mut self, truth: &VehicleTruth) -> Option<TrajectorySetpoint> {
        let local = self.local(truth);
        let fp = &self.fp;
        Some(match self.mode {
            FlightMode::Offboard => match self.offboard {
                Some(o) => {
                    let mut sp = o.setpoint;
                    if !sp.yaw.is_finite() && !sp.yaw_rate.is_finite() {
                        sp.yaw = self.hold_yaw;
                    } else if sp.yaw.is_finite() {
                        self.hold_yaw = sp.yaw;
                    } else {
                        // Yaw rate only: keep integrating where yaw is now.
                        self.hold_yaw = yaw_of(&truth.ned_from_body);
                    }
                    if !sp.pos_in_ned.iter().chain(sp.vel_in_ned.iter()).chain(sp.accel_in_ned.iter()).any(|v| v.is_finite()) {
                        sp.pos_in_ned = self.hold_pos;
                    } else {
                        self.hold_pos = local;
                    }
                    sp
                }
                None => TrajectorySetpoint::hold_at(self.hold_pos, self.hold_yaw),
            },
            FlightMode::Takeoff => {
                let vz = (fp.pos_p_z * (self.takeoff_target_z - local.z)).clamp(-fp.takeoff_speed, fp.land_speed);
                TrajectorySetpoint {
                    pos_in_ned: Vector3::new(self.hold_pos.x, self.hold_pos.y, f64::NAN),
                    vel_in_ned: Vector3::new(0.0, 0.0, vz),
                    ..TrajectorySetpoint::hold_at(self.hold_pos, self.hold_yaw)
                }
            }
            FlightMode::Land | FlightMode::Precland => {
                if self.mode == FlightMode::Precland {
                    if let Some((t, x, y)) = self.landing_target {
                        if self.now_us.saturating_sub(t) < 1_000_000 {
                            self.hold_pos.x = x;
                            self.hold_pos.y = y;
                        }
                    }
                }
                let altitude = -local.z;
                let vz = if altitude > 5.0 { fp.vel_max_down } else { fp.land_speed };
                TrajectorySetpoint {
                    pos_in_ned: Vector3::new(self.hold_pos.x, self.hold_pos.y, f64::NAN),
                    vel_in_ned: Vector3::new(0.0, 0.0, vz),
                    ..TrajectorySetpoint::hold_at(self.hold_pos, self.hold_yaw)
                }
            }
            // Level (no horizontal acceleration asked), down at the landing speed: the
            // wind carries the vehicle where it will.
            FlightMode::Descend => TrajectorySetpoint {
                pos_in_ned: Vector3::repeat(f64::NAN),
                vel_in_ned: Vector3::new(f64::NAN, f64::NAN, fp.land_speed),
                accel_in_ned: Vector3::new(0.0, 0.0, f64::NAN),
                ..TrajectorySetpoint::hold_at(self.hold_pos, self.hold_yaw)
            },
            FlightMode::Rtl => {
                let return_z = (-fp.rtl_return_alt).min(self.hold_pos.z);
                match self.rtl_stage {
                    RtlStage::Climb => {
                        if (local.z - return_z).abs() < 0.5 {
                            self.rtl_stage = RtlStage::Return;
                        }
                        TrajectorySetpoint::hold_at(Vector3::new(self.hold_pos.x, self.hold_pos.y, return_z), self.hold_yaw)
                    }
                    RtlStage::Return => {
                        if local.xy().norm() < 1.0 {
                            self.rtl_stage = RtlStage::Descend;
                            self.hold_pos = Vector3::new(0.0, 0.0, local.z);
                        }
                        let to_home = -local.xy();
                        let dist = to_home.norm().max(1e-6);
                        let speed = (fp.pos_p_xy * dist).min(fp.vel_cruise_xy);
                        TrajectorySetpoint {
                            pos_in_ned: Vector3::new(f64::NAN, f64::NAN, return_z),
                            vel_in_ned: Vector3::new(to_home.x / dist * speed, to_home.y / dist * speed, f64::NAN),
                            ..TrajectorySetpoint::hold_at(self.hold_pos, self.hold_yaw)
                        }
                    }
                    RtlStage::Descend => TrajectorySetpoint {
                        pos_in_ned: Vector3::new(0.0, 0.0, f64::NAN),
                        vel_in_ned: Vector3::new(0.0, 0.0, if -local.z > 5.0 { fp.vel_max_down } else { fp.land_speed }),
                        ..TrajectorySetpoint::hold_at(self.hold_pos, self.hold_yaw)
                    },
                }
            }
            FlightMode::Hold | FlightMode::Posctl | FlightMode::Manual | FlightMode::Altctl | FlightMode::Stabilized => {
                TrajectorySetpoint::hold_at(self.hold_pos, self.hold_yaw)
            }
        })
    }

    fn position_loop(&mut self, dt: f64, truth: &VehicleTruth) {
        if !self.armed {
            self.att_sp = None;
            self.pos_ctrl.reset();
            return;
        }
        let Some(sp) = self.trajectory_setpoint(truth) else { return };
        let local = self.local(truth);
        if self.landed == LandedState::OnGround {
            // On the ground PX4 idles until a setpoint asks to climb.
            let wants_up = sp.vel_in_ned.z < -0.1 || sp.pos_in_ned.z < local.z - 0.2 || sp.accel_in_ned.z < -GRAVITY_MPS2 * 0.1;
            if !wants_up || matches!(self.mode, FlightMode::Land | FlightMode::Precland | FlightMode::Descend) {
                self.att_sp = None;
                self.pos_ctrl.reset();
                self.hold_pos.x = local.x;
                self.hold_pos.y = local.y;
                return;
            }
        }
        let yaw_now = yaw_of(&truth.ned_from_body);
        let att = self.pos_ctrl.update(&self.fp, dt, &local, &truth.vel_in_ned, &sp, yaw_now);
        self.att_sp = Some(att);
    }

    fn attitude_loop(&mut self, dt: f64, truth: &VehicleTruth) {
        match (self.armed, self.att_sp) {
            (false, _) => {
                self.motors = [0.0; 4];
                self.rate_ctrl.reset();
            }
            (true, None) => {
                self.motors = [ARMED_IDLE; 4];
                self.rate_ctrl.reset();
            }
            (true, Some(att)) => {
                self.rate_sp = attitude_control(&self.fp, &truth.ned_from_body, &att);
                let landed = self.landed == LandedState::OnGround;
                let torque = self.rate_ctrl.update(&self.fp, dt, &truth.rate_in_body, &self.rate_sp, landed);
                self.motors = self.mixer.mix(att.thrust, &torque).map(|m| m.max(ARMED_IDLE));
            }
        }
    }

    // ----- telemetry -----

    fn stream_telemetry(&mut self) {
        let now = self.now_us;
        for link in 0..self.links.len() {
            let mut due = std::mem::take(&mut self.due);
            due.clear();
            self.links[link].due(now, &mut due);
            for &id in &due {
                if id == telemetry::HOME_POSITION && !self.home_set {
                    continue;
                }
                if let Some(m) = self.build_message(id) {
                    self.send(Some(link), m);
                }
            }
            self.due = due;
        }
    }

    fn autopilot_version(&self) -> MavMessage {
        let mut data = AUTOPILOT_VERSION_DATA::DEFAULT;
        data.capabilities = MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MISSION_INT
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_COMMAND_INT
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_SET_POSITION_TARGET_LOCAL_NED
            | MavProtocolCapability::MAV_PROTOCOL_CAPABILITY_MAVLINK2;
        // PX4 v1.16.2, release build: major.minor.patch.type packed as PX4 does.
        data.flight_sw_version = (1 << 24) | (16 << 16) | (2 << 8) | 255;
        data.uid = 0x5249_4700_0000_0001;
        data.vendor_id = 0;
        data.product_id = 0;
        MavMessage::AUTOPILOT_VERSION(data)
    }

    fn system_status(&self) -> MavState {
        if !self.is_ready() {
            MavState::MAV_STATE_BOOT
        } else if self.armed {
            MavState::MAV_STATE_ACTIVE
        } else {
            MavState::MAV_STATE_STANDBY
        }
    }

    /// Builds a telemetry message from the current state.
    pub fn build_message(&self, id: u32) -> Option<MavMessage> {
        let truth = self.last_truth?;
        let now = self.now_us;
        let time_boot_ms = (now / 1000) as u32;
        let local = self.local(&truth);
        let (roll, pitch, yaw) = truth.ned_from_body.euler_angles();
        let rate = truth.rate_in_body;
        let (lat, lon) = self.geo_origin.lat_lon_of(local.x, local.y);
        let alt_amsl = self.geo_origin.alt_amsl_m - local.z;
        let v = truth.vel_in_ned;
        let q = truth.ned_from_body.into_inner();
        Some(match id {
            telemetry::HEARTBEAT => {
                let mut base_mode = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED;
                if self.mode.is_auto() {
                    base_mode |= MavModeFlag::MAV_MODE_FLAG_AUTO_ENABLED | MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
                }
                if matches!(self.mode, FlightMode::Offboard | FlightMode::Posctl) {
                    base_mode |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
                }
                if self.armed {
                    base_mode |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
                }
                MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                    custom_mode: self.mode.custom_mode(),
                    mavtype: MavType::MAV_TYPE_QUADROTOR,
                    autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                    base_mode,
                    system_status: self.system_status(),
                    mavlink_version: 3,
                })
            }
            telemetry::SYS_STATUS => {
                use MavSysStatusSensor as S;
                let sensors = S::MAV_SYS_STATUS_SENSOR_3D_GYRO
                    | S::MAV_SYS_STATUS_SENSOR_3D_ACCEL
                    | S::MAV_SYS_STATUS_SENSOR_3D_MAG
                    | S::MAV_SYS_STATUS_SENSOR_ABSOLUTE_PRESSURE
                    | S::MAV_SYS_STATUS_SENSOR_GPS
                    | S::MAV_SYS_STATUS_SENSOR_ANGULAR_RATE_CONTROL
                    | S::MAV_SYS_STATUS_SENSOR_ATTITUDE_STABILIZATION
                    | S::MAV_SYS_STATUS_SENSOR_YAW_POSITION
                    | S::MAV_SYS_STATUS_SENSOR_Z_ALTITUDE_CONTROL
                    | S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL
                    | S::MAV_SYS_STATUS_SENSOR_MOTOR_OUTPUTS
                    | S::MAV_SYS_STATUS_AHRS
                    | S::MAV_SYS_STATUS_SENSOR_BATTERY
                    | S::MAV_SYS_STATUS_PREARM_CHECK;
                let mut health = sensors;
                if !self.is_ready() {
                    health.remove(S::MAV_SYS_STATUS_PREARM_CHECK | S::MAV_SYS_STATUS_SENSOR_GPS | S::MAV_SYS_STATUS_AHRS);
                }
                if !self.navigation.has_gps_fix() {
                    health.remove(S::MAV_SYS_STATUS_SENSOR_GPS);
                }
                if !self.position_valid() {
                    health.remove(S::MAV_SYS_STATUS_SENSOR_XY_POSITION_CONTROL);
                }
                let mut data = SYS_STATUS_DATA::DEFAULT;
                data.onboard_control_sensors_present = sensors;
                data.onboard_control_sensors_enabled = sensors;
                data.onboard_control_sensors_health = health;
                data.load = 200;
                data.voltage_battery = 16_200;
                data.current_battery = -1;
                data.battery_remaining = 100;
                MavMessage::SYS_STATUS(data)
            }
            telemetry::SYSTEM_TIME => MavMessage::SYSTEM_TIME(SYSTEM_TIME_DATA { time_unix_usec: 0, time_boot_ms }),
            telemetry::GPS_RAW_INT => {
                let mut data = GPS_RAW_INT_DATA::DEFAULT;
                data.time_usec = now;
                data.lat = (lat * 1e7) as i32;
                data.lon = (lon * 1e7) as i32;
                data.alt = (alt_amsl * 1000.0) as i32;
                data.eph = 70;
                data.epv = 100;
                data.vel = (v.xy().norm() * 100.0) as u16;
                data.cog = ((v.y.atan2(v.x).to_degrees().rem_euclid(360.0)) * 100.0) as u16;
                let fix = self.is_ready() && self.navigation.has_gps_fix();
                data.fix_type = if fix { GpsFixType::GPS_FIX_TYPE_3D_FIX } else { GpsFixType::GPS_FIX_TYPE_NO_FIX };
                data.satellites_visible = if self.navigation.has_gps_fix() { 12 } else { 0 };
                if !self.navigation.has_gps_fix() {
                    // MAVLink's "unknown".
                    (data.eph, data.epv) = (u16::MAX, u16::MAX);
                }
                MavMessage::GPS_RAW_INT(data)
            }
            telemetry::ATTITUDE => MavMessage::ATTITUDE(ATTITUDE_DATA {
                time_boot_ms,
                roll: roll as f32,
                pitch: pitch as f32,
                yaw: yaw as f32,
                rollspeed: rate.x as f32,
                pitchspeed: rate.y as f32,
                yawspeed: rate.z as f32,
            }),
            telemetry::ATTITUDE_QUATERNION => MavMessage::ATTITUDE_QUATERNION(ATTITUDE_QUATERNION_DATA {
                time_boot_ms,
                q1: q.w as f32,
                q2: q.i as f32,
                q3: q.j as f32,
                q4: q.k as f32,
                rollspeed: rate.x as f32,
                pitchspeed: rate.y as f32,
                yawspeed: rate.z as f32,
                repr_offset_q: [0.0; 4],
            }),
            telemetry::LOCAL_POSITION_NED => MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
                time_boot_ms,
                x: local.x as f32,
                y: local.y as f32,
                z: local.z as f32,
                vx: v.x as f32,
                vy: v.y as f32,
                vz: v.z as f32,
            }),
            telemetry::GLOBAL_POSITION_INT => MavMessage::GLOBAL_POSITION_INT(GLOBAL_POSITION_INT_DATA {
                time_boot_ms,
                lat: (lat * 1e7) as i32,
                lon: (lon * 1e7) as i32,
                alt: (alt_amsl * 1000.0) as i32,
                relative_alt: (-local.z * 1000.0) as i32,
                vx: (v.x * 100.0) as i16,
                vy: (v.y * 100.0) as i16,
                vz: (v.z * 100.0) as i16,
                hdg: ((yaw.to_degrees().rem_euclid(360.0) * 100.0) as u16).min(35999),
            }),
            telemetry::VFR_HUD => MavMessage::VFR_HUD(VFR_HUD_DATA {
                airspeed: v.norm() as f32,
                groundspeed: v.xy().norm() as f32,
                alt: alt_amsl as f32,
                climb: -v.z as f32,
                heading: yaw.to_degrees().rem_euclid(360.0) as i16,
                throttle: (self.att_sp.map_or(0.0, |a| a.thrust) * 100.0) as u16,
            }),
            telemetry::HIGHRES_IMU => {
                let f = truth.specific_force_in_body;
                let mut data = HIGHRES_IMU_DATA::DEFAULT;
                data.time_usec = now;
                data.xacc = f.x as f32;
                data.yacc = f.y as f32;
                data.zacc = f.z as f32;
                data.xgyro = rate.x as f32;
                data.ygyro = rate.y as f32;
                data.zgyro = rate.z as f32;
                data.abs_pressure = (1013.25 * (1.0 - 2.25577e-5 * alt_amsl).powf(5.25588)) as f32;
                data.pressure_alt = alt_amsl as f32;
                data.temperature = 15.0;
                data.fields_updated = HighresImuUpdatedFlags::from_bits_truncate(0x1A3F);
                MavMessage::HIGHRES_IMU(data)
            }
            telemetry::ALTITUDE => {
                let mut data = ALTITUDE_DATA::DEFAULT;
                data.time_usec = now;
                data.altitude_monotonic = alt_amsl as f32;
                data.altitude_amsl = alt_amsl as f32;
                data.altitude_local = -local.z as f32;
                data.altitude_relative = -local.z as f32;
                data.altitude_terrain = f32::NAN;
                data.bottom_clearance = f32::NAN;
                MavMessage::ALTITUDE(data)
            }
            telemetry::BATTERY_STATUS => {
                let mut data = BATTERY_STATUS_DATA::DEFAULT;
                data.id = 0;
                data.battery_function = MavBatteryFunction::MAV_BATTERY_FUNCTION_ALL;
                data.mavtype = MavBatteryType::MAV_BATTERY_TYPE_LIPO;
                data.temperature = i16::MAX;
                data.voltages = [4050, 4050, 4050, 4050, u16::MAX, u16::MAX, u16::MAX, u16::MAX, u16::MAX, u16::MAX];
                data.current_battery = -1;
                data.current_consumed = -1;
                data.energy_consumed = -1;
                data.battery_remaining = 100;
                MavMessage::BATTERY_STATUS(data)
            }
            telemetry::HOME_POSITION => {
                let (hlat, hlon) = (self.geo_origin.lat_deg, self.geo_origin.lon_deg);
                let mut data = HOME_POSITION_DATA::DEFAULT;
                data.latitude = (hlat * 1e7) as i32;
                data.longitude = (hlon * 1e7) as i32;
                data.altitude = (self.geo_origin.alt_amsl_m * 1000.0) as i32;
                data.q = [1.0, 0.0, 0.0, 0.0];
                data.time_usec = now;
                MavMessage::HOME_POSITION(data)
            }
            telemetry::EXTENDED_SYS_STATE => {
                let landed_state = match (self.landed, self.mode) {
                    (LandedState::OnGround, _) => MavLandedState::MAV_LANDED_STATE_ON_GROUND,
                    (LandedState::InAir, FlightMode::Takeoff) => MavLandedState::MAV_LANDED_STATE_TAKEOFF,
                    (LandedState::InAir, FlightMode::Land | FlightMode::Precland | FlightMode::Descend) => MavLandedState::MAV_LANDED_STATE_LANDING,
                    (LandedState::InAir, _) => MavLandedState::MAV_LANDED_STATE_IN_AIR,
                };
                MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA { vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED, landed_state })
            }
            telemetry::ODOMETRY => {
                let vel_in_body = truth.ned_from_body.inverse() * v;
                let mut data = ODOMETRY_DATA::DEFAULT;
                data.time_usec = now;
                data.x = local.x as f32;
                data.y = local.y as f32;
                data.z = local.z as f32;
                data.q = [q.w as f32, q.i as f32, q.j as f32, q.k as f32];
                data.vx = vel_in_body.x as f32;
                data.vy = vel_in_body.y as f32;
                data.vz = vel_in_body.z as f32;
                data.rollspeed = rate.x as f32;
                data.pitchspeed = rate.y as f32;
                data.yawspeed = rate.z as f32;
                data.pose_covariance = [f32::NAN; 21];
                data.velocity_covariance = [f32::NAN; 21];
                data.frame_id = MavFrame::MAV_FRAME_LOCAL_NED;
                data.child_frame_id = MavFrame::MAV_FRAME_BODY_FRD;
                data.estimator_type = MavEstimatorType::MAV_ESTIMATOR_TYPE_AUTOPILOT;
                data.quality = 100;
                MavMessage::ODOMETRY(data)
            }
            _ => return None,
        })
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
