//! What the flight stack does with each message it receives: parameters, commands
//! (arming, take-off, modes), offboard setpoints, landing targets.

// PX4 still speaks the superseded BODY_NED frame and message-interval commands.
#![allow(deprecated)]

use super::*;

impl Autopilot {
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
            crate::vehicle::params::ParamValue::Real(_) => MavParamType::MAV_PARAM_TYPE_REAL32,
            crate::vehicle::params::ParamValue::Int(_) => MavParamType::MAV_PARAM_TYPE_INT32,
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
                let force = p[1] == PX4_FORCE_MAGIC;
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

    pub(super) fn disarm(&mut self, reason: &str) {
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

    pub(super) fn set_mode(&mut self, mode: FlightMode) {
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
}
