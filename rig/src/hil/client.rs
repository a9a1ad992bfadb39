//! The other side of the simulator API, for tests: the built-in flight stack as a
//! HIL client, a stand-in for PX4 SITL that flies. It speaks to the simulator as PX4
//! does (HEARTBEAT and SET_MESSAGE_INTERVAL first, one HIL_ACTUATOR_CONTROLS per
//! HIL_SENSOR, stamped with it) and serves its MAVLink API as the built-in vehicle
//! does. Unlike PX4 it has no estimator: it flies on the simulator's ground truth
//! (HIL_STATE_QUATERNION, asked for every sensor period). No I/O.

use mavlink::dialects::common::{MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavState, MavType, COMMAND_LONG_DATA, HEARTBEAT_DATA, HIL_STATE_QUATERNION_DATA};
use nalgebra::{Quaternion, UnitQuaternion, Vector3};

use super::{actuator_controls, SENSOR_PERIOD_US};
use crate::vehicle::autopilot::{Autopilot, GeoOrigin, VehicleTruth};

pub struct HilClient {
    pub autopilot: Autopilot,
    home: GeoOrigin,
    state: Option<HIL_STATE_QUATERNION_DATA>,
    origin_set: bool,
}

impl HilClient {
    pub fn new(autopilot: Autopilot, home: GeoOrigin) -> Self {
        Self { autopilot, home, state: None, origin_set: false }
    }

    /// What PX4 sends first on the simulator link.
    pub fn hello() -> Vec<MavMessage> {
        vec![
            MavMessage::HEARTBEAT(HEARTBEAT_DATA { mavtype: MavType::MAV_TYPE_QUADROTOR, autopilot: MavAutopilot::MAV_AUTOPILOT_PX4, base_mode: MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, system_status: MavState::MAV_STATE_BOOT, ..Default::default() }),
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
            MavMessage::HIL_SENSOR(sensor) => {
                let accel = Vector3::new(sensor.xacc as f64, sensor.yacc as f64, sensor.zacc as f64);
                let motors = match self.state.clone() {
                    Some(s) => {
                        let truth = self.truth(&s, accel);
                        if !self.origin_set {
                            self.autopilot.set_origin(truth.pos_in_ned);
                            self.origin_set = true;
                        }
                        self.autopilot.update(sensor.time_usec, &truth)
                    }
                    None => [0.0; 4],
                };
                Some(actuator_controls(sensor.time_usec, motors.map(|m| m as f32), self.autopilot.armed))
            }
            _ => None,
        }
    }
}
