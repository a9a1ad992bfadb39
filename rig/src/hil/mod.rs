//! The rig as PX4's simulator: the simulator API that PX4 SITL (TCP 4560 + instance)
//! and a Pixhawk in HITL (serial) speak. Without I/O: messages in, messages out, the
//! world stepped in 4 ms sensor periods.
//!
//! What it follows (`../shared/PX4.md`): PX4 connects, sends HEARTBEAT and
//! SET_MESSAGE_INTERVAL (HIL_STATE_QUATERNION), and waits for the first HIL_SENSOR.
//! Sensors free-run until PX4's first HIL_ACTUATOR_CONTROLS (it needs 13-17 of them to
//! start its modules; blocking on the first reply deadlocks); from then on lockstep:
//! one HIL_SENSOR(t), PX4's reply stamped t, the world steps 4 ms under its controls,
//! HIL_SENSOR(t + 4000). HIL_SENSOR at 250 Hz carries accel and gyro every time and
//! the magnetometer and barometer at 50 Hz (complete field groups); HIL_GPS at 10 Hz.

pub mod client;
pub mod px4;
pub mod stream;

use mavlink::dialects::common::{
    GpsFixType, HilActuatorControlsFlags, HilSensorUpdatedFlags, MavCmd, MavMessage, MavModeFlag, MavResult, COMMAND_ACK_DATA, HIL_GPS_DATA, HIL_SENSOR_DATA, HIL_STATE_QUATERNION_DATA,
};
use serde::Serialize;

use crate::config::SimConfig;
use crate::error::Result;
use crate::sensors::{SensorConfig, SensorFaults, Sensors, Truth};
use crate::vehicle::autopilot::GeoOrigin;
use crate::world::multicopter::Airframe;
use crate::world::wind::{read_wind_csv, Wind, WindSample};
use crate::world::{World, PHYSICS_STEP_US};

/// 250 Hz, PX4's IMU_INTEG_RATE.
pub const SENSOR_PERIOD_US: u64 = 4000;
/// Magnetometer and barometer every 5th sensor message (50 Hz).
pub const MAG_BARO_EVERY: u64 = 5;
/// HIL_GPS every 25th sensor period (10 Hz).
pub const GPS_EVERY: u64 = 25;
/// HIL_STATE_QUATERNION's interval until PX4 asks for another (it asks for 5000 us).
pub const DEFAULT_STATE_INTERVAL_US: u64 = 5000;
/// The simulator's MAVLink identity (PX4 does not check it).
pub const SYSTEM_ID: u8 = 1;
pub const COMPONENT_ID: u8 = 51;
pub(crate) const HIL_STATE_QUATERNION_ID: f32 = 115.0;

/// `fields_updated` groups: PX4 ignores partial ones.
pub const ACCEL_BITS: u32 = 0x7;
pub const GYRO_BITS: u32 = 0x38;
pub const MAG_BITS: u32 = 0x1C0;
pub const BARO_BITS: u32 = 0x1A00;

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum Phase {
    /// Nothing heard from PX4 yet.
    WaitingForPx4,
    /// PX4 is there, its first actuator message not yet: sensors run freely.
    FreeRun,
    /// One HIL_SENSOR, one reply.
    Lockstep,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct HilStats {
    pub sensors_sent: u64,
    pub gps_sent: u64,
    pub states_sent: u64,
    pub actuators_received: u64,
    /// Actuator messages stamped with another time than the last HIL_SENSOR's.
    pub actuators_out_of_step: u64,
    pub heartbeats_received: u64,
    pub interval_requests: u64,
}

#[derive(Clone)]
pub struct HilSimulator {
    pub world: World,
    sensors: Sensors,
    home: GeoOrigin,
    phase: Phase,
    /// The time of the last HIL_SENSOR sent, and whether its reply came.
    last_sensor_us: Option<u64>,
    answered: bool,
    motors: [f64; 4],
    armed: bool,
    state_interval_us: Option<u64>,
    next_state_us: u64,
    periods: u64,
    pub stats: HilStats,
}

impl HilSimulator {
    pub fn new(config: &SimConfig, sensor_config: &SensorConfig) -> Result<Self> {
        let series = match &config.wind.csv {
            Some(path) => read_wind_csv(path)?,
            None => Vec::new(),
        };
        Self::with_wind_series(config, series, sensor_config)
    }

    /// As `new`, with `[wind] csv` already read and checked (a prepared run's).
    pub fn with_wind_series(config: &SimConfig, series: Vec<WindSample>, sensor_config: &SensorConfig) -> Result<Self> {
        let world = World::new(Airframe::iris(), Wind::new(&config.wind, series), &config.platform, config.seed);
        let home = config.vehicle.home;
        let sensors = Sensors::new(sensor_config, home, config.seed)?;
        Ok(Self {
            world,
            sensors,
            home,
            phase: Phase::WaitingForPx4,
            last_sensor_us: None,
            answered: false,
            motors: [0.0; 4],
            armed: false,
            state_interval_us: Some(DEFAULT_STATE_INTERVAL_US),
            next_state_us: 0,
            periods: 0,
            stats: HilStats::default(),
        })
    }

    /// What is wrong with the sensors from now on (the scenario's sensor faults).
    pub fn set_sensor_faults(&mut self, faults: SensorFaults) {
        self.sensors.set_faults(faults);
    }

    pub fn phase(&self) -> Phase {
        self.phase
    }

    pub fn armed(&self) -> bool {
        self.armed
    }

    pub fn motors(&self) -> [f64; 4] {
        self.motors
    }

    /// The time of the last HIL_SENSOR, PX4's clock.
    pub fn time_us(&self) -> u64 {
        self.world.time_us()
    }

    /// In lockstep, the world may step only once PX4 has answered the last sensors.
    pub fn ready_to_step(&self) -> bool {
        match self.phase {
            Phase::WaitingForPx4 => false,
            Phase::FreeRun => true,
            Phase::Lockstep => self.answered,
        }
    }

    /// One message from PX4; returns the replies it needs.
    pub fn receive(&mut self, message: &MavMessage) -> Vec<MavMessage> {
        if self.phase == Phase::WaitingForPx4 {
            self.phase = Phase::FreeRun;
        }
        match message {
            MavMessage::HEARTBEAT(_) => {
                self.stats.heartbeats_received += 1;
                Vec::new()
            }
            MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                self.stats.interval_requests += 1;
                let accepted = c.param1 == HIL_STATE_QUATERNION_ID;
                if accepted {
                    self.state_interval_us = match c.param2 {
                        i if i < 0.0 => None,
                        i if i == 0.0 => Some(DEFAULT_STATE_INTERVAL_US),
                        i => Some((i as u64).max(SENSOR_PERIOD_US)),
                    };
                }
                let result = if accepted { MavResult::MAV_RESULT_ACCEPTED } else { MavResult::MAV_RESULT_UNSUPPORTED };
                vec![MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command: c.command, result, target_system: 0, target_component: 0, ..Default::default() })]
            }
            MavMessage::HIL_ACTUATOR_CONTROLS(a) => {
                self.stats.actuators_received += 1;
                self.armed = a.mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                // PX4's none_iris order is the world's rotor order.
                for (m, c) in self.motors.iter_mut().zip(a.controls) {
                    *m = if self.armed && c.is_finite() { f64::from(c).clamp(0.0, 1.0) } else { 0.0 };
                }
                // The first actuator message ends the free run, whatever sensors it
                // answers; from then on the world waits for the reply to the last ones.
                self.phase = Phase::Lockstep;
                if Some(a.time_usec) == self.last_sensor_us {
                    self.answered = true;
                } else {
                    self.stats.actuators_out_of_step += 1;
                }
                Vec::new()
            }
            _ => Vec::new(),
        }
    }

    fn truth(&self) -> Truth {
        let s = &self.world.vehicle.state;
        Truth { time_us: self.world.time_us(), pos_in_ned: s.pos_in_ned, vel_in_ned: s.vel_in_ned, ned_from_body: s.ned_from_body, rate_in_body: s.rate_in_body, specific_force_in_body: self.world.vehicle.specific_force_in_body }
    }

    /// Steps the world one sensor period under the latest controls and returns what is
    /// due at the new time: HIL_SENSOR, and HIL_GPS and HIL_STATE_QUATERNION when due.
    pub fn step(&mut self) -> Vec<MavMessage> {
        for _ in 0..SENSOR_PERIOD_US / PHYSICS_STEP_US {
            self.world.step(&self.motors);
        }
        self.periods += 1;
        let truth = self.truth();
        let t = truth.time_us;
        let mut out = Vec::with_capacity(3);
        let imu = self.sensors.imu(&truth);
        let mut bits = ACCEL_BITS | GYRO_BITS;
        let mut sensor = HIL_SENSOR_DATA {
            time_usec: t,
            xacc: imu.accel_in_body.x as f32,
            yacc: imu.accel_in_body.y as f32,
            zacc: imu.accel_in_body.z as f32,
            xgyro: imu.gyro_in_body.x as f32,
            ygyro: imu.gyro_in_body.y as f32,
            zgyro: imu.gyro_in_body.z as f32,
            id: 0,
            ..Default::default()
        };
        if self.periods % MAG_BARO_EVERY == 1 {
            let mag = self.sensors.mag(&truth);
            let baro = self.sensors.baro(&truth);
            (sensor.xmag, sensor.ymag, sensor.zmag) = (mag.x as f32, mag.y as f32, mag.z as f32);
            sensor.abs_pressure = baro.pressure_hpa as f32;
            sensor.pressure_alt = baro.pressure_alt_m as f32;
            sensor.temperature = baro.temperature_c as f32;
            bits |= MAG_BITS | BARO_BITS;
        }
        sensor.fields_updated = HilSensorUpdatedFlags::from_bits_truncate(bits);
        out.push(MavMessage::HIL_SENSOR(sensor));
        self.stats.sensors_sent += 1;
        self.last_sensor_us = Some(t);
        self.answered = false;
        // The receiver takes a fix every period; fixes leave at 10 Hz after their latency.
        let fixes = self.sensors.gps(&truth);
        if self.periods % GPS_EVERY == 0 {
            if let Some(g) = fixes.last() {
                let ground = (g.vel_in_ned.x.powi(2) + g.vel_in_ned.y.powi(2)).sqrt();
                let cog = if ground < 0.1 { u16::MAX } else { (g.vel_in_ned.y.atan2(g.vel_in_ned.x).to_degrees().rem_euclid(360.0) * 100.0) as u16 };
                out.push(MavMessage::HIL_GPS(HIL_GPS_DATA {
                    time_usec: t,
                    lat: (g.lat_deg * 1e7).round() as i32,
                    lon: (g.lon_deg * 1e7).round() as i32,
                    alt: (g.alt_amsl_m * 1000.0).round() as i32,
                    eph: (g.eph_m * 100.0) as u16,
                    epv: (g.epv_m * 100.0) as u16,
                    vel: (ground * 100.0) as u16,
                    vn: (g.vel_in_ned.x * 100.0) as i16,
                    ve: (g.vel_in_ned.y * 100.0) as i16,
                    vd: (g.vel_in_ned.z * 100.0) as i16,
                    cog,
                    fix_type: if g.fix_type >= 3 { GpsFixType::GPS_FIX_TYPE_3D_FIX as u8 } else { GpsFixType::GPS_FIX_TYPE_NO_FIX as u8 },
                    satellites_visible: g.satellites,
                    id: 0,
                    yaw: 0,
                }));
                self.stats.gps_sent += 1;
            }
        }
        if let Some(interval) = self.state_interval_us {
            if t >= self.next_state_us {
                // On the interval's own grid, so 5000 us averages 200 Hz over 4 ms periods.
                self.next_state_us += interval;
                if self.next_state_us <= t {
                    self.next_state_us = t + interval;
                }
                out.push(self.state_quaternion(&truth));
                self.stats.states_sent += 1;
            }
        }
        out
    }

    /// Ground truth for PX4's log.
    fn state_quaternion(&self, truth: &Truth) -> MavMessage {
        let q = truth.ned_from_body;
        let (lat, lon) = self.home.lat_lon_of(truth.pos_in_ned.x, truth.pos_in_ned.y);
        let air = (truth.vel_in_ned - self.world.air_vel_in_ned).norm();
        let mg = |a: f64| (a / crate::world::frames::GRAVITY_MPS2 * 1000.0).clamp(-32767.0, 32767.0) as i16;
        let cms = |v: f64| (v * 100.0).clamp(-32767.0, 32767.0) as i16;
        MavMessage::HIL_STATE_QUATERNION(HIL_STATE_QUATERNION_DATA {
            time_usec: truth.time_us,
            attitude_quaternion: [q.w as f32, q.i as f32, q.j as f32, q.k as f32],
            rollspeed: truth.rate_in_body.x as f32,
            pitchspeed: truth.rate_in_body.y as f32,
            yawspeed: truth.rate_in_body.z as f32,
            lat: (lat * 1e7).round() as i32,
            lon: (lon * 1e7).round() as i32,
            alt: ((self.home.alt_amsl_m - truth.pos_in_ned.z) * 1000.0).round() as i32,
            vx: cms(truth.vel_in_ned.x),
            vy: cms(truth.vel_in_ned.y),
            vz: cms(truth.vel_in_ned.z),
            ind_airspeed: (air * 100.0) as u16,
            true_airspeed: (air * 100.0) as u16,
            xacc: mg(truth.specific_force_in_body.x),
            yacc: mg(truth.specific_force_in_body.y),
            zacc: mg(truth.specific_force_in_body.z),
        })
    }
}

/// PX4's actuator message for given controls (for stand-ins and tests).
pub fn actuator_controls(time_usec: u64, motors: [f32; 4], armed: bool) -> MavMessage {
    let mut controls = [0.0f32; 16];
    controls[..4].copy_from_slice(&motors);
    let mode = if armed { MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED } else { MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED };
    MavMessage::HIL_ACTUATOR_CONTROLS(mavlink::dialects::common::HIL_ACTUATOR_CONTROLS_DATA { time_usec, flags: HilActuatorControlsFlags::HIL_ACTUATOR_CONTROLS_FLAGS_LOCKSTEP, controls, mode })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sensor_of(m: &[MavMessage]) -> HIL_SENSOR_DATA {
        m.iter().find_map(|m| if let MavMessage::HIL_SENSOR(s) = m { Some(s.clone()) } else { None }).unwrap()
    }

    #[test]
    fn free_runs_until_the_first_reply_then_keeps_lockstep() {
        let mut sim = HilSimulator::new(&SimConfig::default(), &SensorConfig::default()).unwrap();
        assert!(!sim.ready_to_step(), "nothing before PX4 speaks");
        sim.receive(&MavMessage::HEARTBEAT(Default::default()));
        let mut times = Vec::new();
        for _ in 0..15 {
            assert!(sim.ready_to_step());
            times.push(sensor_of(&sim.step()).time_usec);
        }
        assert!(times.windows(2).all(|w| w[1] - w[0] == SENSOR_PERIOD_US), "{times:?}");
        // The first reply ends the free run; one to older sensors is not the answer.
        sim.receive(&actuator_controls(times[3], [0.0; 4], false));
        assert_eq!(sim.phase(), Phase::Lockstep);
        assert!(!sim.ready_to_step());
        sim.receive(&actuator_controls(*times.last().unwrap(), [0.0; 4], false));
        assert!(sim.ready_to_step());
        let next = sensor_of(&sim.step()).time_usec;
        assert!(!sim.ready_to_step(), "lockstep waits for the reply");
        sim.receive(&actuator_controls(next, [0.6; 4], true));
        assert!(sim.ready_to_step() && sim.armed() && sim.motors() == [0.6f32 as f64; 4]);
        assert_eq!(sim.stats.actuators_out_of_step, 1);
    }

    #[test]
    fn sensors_carry_complete_groups_in_px4_units() {
        let mut sim = HilSimulator::new(&SimConfig::default(), &SensorConfig::default()).unwrap();
        sim.receive(&MavMessage::HEARTBEAT(Default::default()));
        let mut with_mag = 0;
        let mut gps = 0;
        for _ in 0..250 {
            let out = sim.step();
            let s = sensor_of(&out);
            let bits = s.fields_updated.bits();
            assert_eq!(bits & (ACCEL_BITS | GYRO_BITS), ACCEL_BITS | GYRO_BITS);
            assert!(bits & MAG_BITS == 0 || bits & MAG_BITS == MAG_BITS);
            assert!(bits & BARO_BITS == 0 || bits & BARO_BITS == BARO_BITS);
            if bits & MAG_BITS != 0 {
                with_mag += 1;
                assert!((s.abs_pressure - 955.0).abs() < 10.0 && (s.temperature - 11.8).abs() < 1.0, "{s:?}");
                let field = (s.xmag.powi(2) + s.ymag.powi(2) + s.zmag.powi(2)).sqrt();
                assert!((field - 0.48).abs() < 0.02, "{field}");
            }
            assert!((s.zacc + 9.81).abs() < 0.5, "at rest, z reads the reaction to gravity: {}", s.zacc);
            for m in &out {
                if let MavMessage::HIL_GPS(g) = m {
                    gps += 1;
                    assert!(g.satellites_visible >= 6 && g.eph < 300 && g.epv < 500);
                    assert!((g.lat as f64 * 1e-7 - 47.397742).abs() < 1e-4 && (g.alt - 488_000).abs() < 3000, "{g:?}");
                }
            }
        }
        assert_eq!(with_mag, 50);
        // 10 Hz, the first slot (0.1 s) still inside the receiver's 0.1 s latency.
        assert_eq!(gps, 9);
    }

    #[test]
    fn armed_controls_lift_the_vehicle() {
        let mut sim = HilSimulator::new(&SimConfig::default(), &SensorConfig::default()).unwrap();
        sim.receive(&MavMessage::HEARTBEAT(Default::default()));
        for _ in 0..500 {
            let t = sensor_of(&sim.step()).time_usec;
            sim.receive(&actuator_controls(t, [0.7; 4], true));
        }
        assert!(sim.world.vehicle.state.pos_in_ned.z < -1.0, "{}", sim.world.vehicle.state.pos_in_ned.z);
    }
}
