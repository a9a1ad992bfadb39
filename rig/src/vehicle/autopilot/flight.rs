//! The periodic part: the commander (failsafes, mode stages), the land detector and
//! the position and attitude loops, run at PX4's rates on simulated time.

// PX4 still speaks the superseded BODY_NED frame and message-interval commands.
#![allow(deprecated)]

use super::*;

impl Autopilot {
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
}
