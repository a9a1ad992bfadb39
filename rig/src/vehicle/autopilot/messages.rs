//! The telemetry the flight stack sends: each link's streams at their rates, and
//! every message it can build on request.

// PX4 still speaks the superseded BODY_NED frame and message-interval commands.
#![allow(deprecated)]

use super::*;

impl Autopilot {
    pub(super) fn stream_telemetry(&mut self) {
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

    pub(super) fn autopilot_version(&self) -> MavMessage {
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
