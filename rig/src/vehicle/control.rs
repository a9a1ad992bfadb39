//! PX4's multicopter control cascade: position -> velocity -> thrust vector -> attitude
//! -> body rates -> normalised torque -> motor commands. Structure and gains follow
//! PX4's PositionControl, AttitudeControl, RateControl and the quad-X allocation; a NaN
//! component of a setpoint means "not controlled", as in PX4.

use nalgebra::{Rotation3, UnitQuaternion, Vector3};

use super::params::FlightParams;
use crate::world::frames::GRAVITY_MPS2;
use crate::world::multicopter::Airframe;

/// What the position controller is asked for; NaN components are not controlled.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrajectorySetpoint {
    pub pos_in_ned: Vector3<f64>,
    pub vel_in_ned: Vector3<f64>,
    pub accel_in_ned: Vector3<f64>,
    pub yaw: f64,
    pub yaw_rate: f64,
}

impl TrajectorySetpoint {
    pub fn none() -> Self {
        let nan = Vector3::repeat(f64::NAN);
        Self { pos_in_ned: nan, vel_in_ned: nan, accel_in_ned: nan, yaw: f64::NAN, yaw_rate: f64::NAN }
    }

    pub fn hold_at(pos_in_ned: Vector3<f64>, yaw: f64) -> Self {
        Self { pos_in_ned, vel_in_ned: Vector3::zeros(), yaw, ..Self::none() }
    }
}

/// The attitude the position controller wants and the collective thrust (0..1).
#[derive(Debug, Clone, Copy)]
pub struct AttitudeSetpoint {
    pub ned_from_body: UnitQuaternion<f64>,
    pub yaw_rate_ff: f64,
    pub thrust: f64,
}

fn nan_to_zero(v: Vector3<f64>) -> Vector3<f64> {
    v.map(|x| if x.is_finite() { x } else { 0.0 })
}

/// Horizontal limit that keeps the part towards `v0` and trims the rest (PX4's
/// ControlMath::constrainXY).
fn constrain_xy(v0: nalgebra::Vector2<f64>, v1: nalgebra::Vector2<f64>, max: f64) -> nalgebra::Vector2<f64> {
    if (v0 + v1).norm() <= max {
        return v0 + v1;
    }
    if v0.norm() >= max {
        return v0.normalize() * max;
    }
    if (v1 - v0).norm() < 1e-6 {
        return v0.normalize() * max;
    }
    if v0.norm() < 1e-6 {
        return v1.normalize() * max;
    }
    // Find s >= 0 with |v0 + s * u1| = max, u1 the unit of v1.
    let u1 = v1.normalize();
    let m = u1.dot(&v0);
    let c = v0.norm_squared() - max * max;
    let s = -m + (m * m - c).max(0.0).sqrt();
    v0 + u1 * s
}

#[derive(Debug, Clone, Default)]
pub struct PositionControl {
    vel_integral: Vector3<f64>,
    last_vel: Option<Vector3<f64>>,
    vel_dot_filtered: Vector3<f64>,
}

impl PositionControl {
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// Runs one cycle. `current_yaw` is used when the setpoint's yaw is NaN.
    pub fn update(
        &mut self,
        p: &FlightParams,
        dt: f64,
        pos: &Vector3<f64>,
        vel: &Vector3<f64>,
        sp: &TrajectorySetpoint,
        current_yaw: f64,
    ) -> AttitudeSetpoint {
        // Velocity derivative, low-passed (PX4 uses the estimator's filtered one).
        let vel_dot = match self.last_vel {
            Some(last) => (vel - last) / dt,
            None => Vector3::zeros(),
        };
        self.last_vel = Some(*vel);
        let alpha = dt / (dt + 0.02);
        self.vel_dot_filtered += (vel_dot - self.vel_dot_filtered) * alpha;

        // Position: P to a velocity, added to the feed-forward velocity.
        let pos_gain = Vector3::new(p.pos_p_xy, p.pos_p_xy, p.pos_p_z);
        let vel_from_pos = nan_to_zero((sp.pos_in_ned - pos).component_mul(&pos_gain));
        let vel_ff = sp.vel_in_ned;
        let mut vel_sp = Vector3::zeros();
        for i in 0..3 {
            let ff = if vel_ff[i].is_finite() { vel_ff[i] } else { 0.0 };
            let from_pos = if sp.pos_in_ned[i].is_finite() { vel_from_pos[i] } else { 0.0 };
            let controlled = vel_ff[i].is_finite() || sp.pos_in_ned[i].is_finite();
            vel_sp[i] = if controlled { ff + from_pos } else { f64::NAN };
        }
        let xy = constrain_xy(vel_from_pos.xy(), nan_to_zero(vel_sp - vel_from_pos).xy(), p.vel_max_xy);
        if vel_sp.x.is_finite() || vel_sp.y.is_finite() {
            vel_sp.x = xy.x;
            vel_sp.y = xy.y;
        }
        vel_sp.z = vel_sp.z.clamp(-p.vel_max_up, p.vel_max_down);

        // Velocity: PID to an acceleration; an axis without a velocity setpoint takes
        // only the feed-forward acceleration.
        let gain_p = Vector3::new(p.vel_p_xy, p.vel_p_xy, p.vel_p_z);
        let gain_i = Vector3::new(p.vel_i_xy, p.vel_i_xy, p.vel_i_z);
        let gain_d = Vector3::new(p.vel_d_xy, p.vel_d_xy, p.vel_d_z);
        let mut vel_error = nan_to_zero(vel_sp - vel);
        let acc_from_vel = vel_error.component_mul(&gain_p) + self.vel_integral
            - self.vel_dot_filtered.component_mul(&gain_d);
        let mut acc_sp = nan_to_zero(sp.accel_in_ned);
        for i in 0..3 {
            if vel_sp[i].is_finite() {
                acc_sp[i] += acc_from_vel[i];
            }
        }

        // Acceleration to a thrust vector (PX4 _accelerationControl).
        let mut body_z = Vector3::new(-acc_sp.x, -acc_sp.y, GRAVITY_MPS2).normalize();
        limit_tilt(&mut body_z, p.tilt_max_rad);
        let mut collective = acc_sp.z * (p.hover_thrust / GRAVITY_MPS2) - p.hover_thrust;
        collective /= body_z.z.max(1e-3);
        collective = collective.min(-p.thrust_min);
        let mut thrust_sp = body_z * collective;

        // Vertical anti-windup.
        if (thrust_sp.z >= -p.thrust_min && vel_error.z >= 0.0) || (thrust_sp.z <= -p.thrust_max && vel_error.z <= 0.0) {
            vel_error.z = 0.0;
        }
        // Vertical priority: saturate, then give what is left to horizontal.
        thrust_sp.z = thrust_sp.z.max(-p.thrust_max);
        let thrust_max_sq = p.thrust_max * p.thrust_max;
        let horizontal_left = (thrust_max_sq - thrust_sp.z * thrust_sp.z).max(0.0).sqrt();
        let xy_norm = thrust_sp.xy().norm();
        if xy_norm > horizontal_left && xy_norm > 0.0 {
            let scale = horizontal_left / xy_norm;
            thrust_sp.x *= scale;
            thrust_sp.y *= scale;
        }
        // Horizontal tracking anti-windup (PX4).
        let arw_gain = 2.0 / p.vel_p_xy.max(1e-6);
        let acc_produced_xy = thrust_sp.xy() * (GRAVITY_MPS2 / p.hover_thrust);
        let acc_sp_xy = acc_sp.xy();
        if acc_sp_xy.norm_squared() > acc_produced_xy.norm_squared() {
            let lim = vel_error.xy() - (acc_sp_xy - acc_produced_xy) * arw_gain;
            vel_error.x = lim.x;
            vel_error.y = lim.y;
        }
        for i in 0..3 {
            if vel_sp[i].is_finite() {
                self.vel_integral[i] += vel_error[i] * gain_i[i] * dt;
            }
        }
        // PX4 limits the vertical integrator to gravity.
        self.vel_integral.z = self.vel_integral.z.clamp(-GRAVITY_MPS2, GRAVITY_MPS2);

        let yaw = if sp.yaw.is_finite() { sp.yaw } else { current_yaw };
        let yaw_rate_ff = if sp.yaw_rate.is_finite() { sp.yaw_rate } else { 0.0 };
        AttitudeSetpoint {
            ned_from_body: attitude_from_thrust(&thrust_sp, yaw),
            yaw_rate_ff,
            thrust: thrust_sp.norm(),
        }
    }
}

fn limit_tilt(body_z: &mut Vector3<f64>, tilt_max: f64) {
    let angle = body_z.z.clamp(-1.0, 1.0).acos();
    if angle <= tilt_max {
        return;
    }
    let horizontal = body_z.xy();
    let h = horizontal.norm();
    if h < 1e-9 {
        return;
    }
    let dir = horizontal / h;
    *body_z = Vector3::new(dir.x * tilt_max.sin(), dir.y * tilt_max.sin(), tilt_max.cos());
}

/// PX4's bodyzToAttitude: body z against the thrust, body x towards the yaw.
fn attitude_from_thrust(thrust_sp: &Vector3<f64>, yaw: f64) -> UnitQuaternion<f64> {
    let body_z = if thrust_sp.norm_squared() > 1e-12 { -thrust_sp.normalize() } else { Vector3::z() };
    let y_c = Vector3::new(-yaw.sin(), yaw.cos(), 0.0);
    let mut body_x = y_c.cross(&body_z);
    if body_z.z < 0.0 {
        body_x = -body_x;
    }
    if body_x.norm_squared() < 1e-12 {
        body_x = Vector3::x();
    }
    let body_x = body_x.normalize();
    let body_y = body_z.cross(&body_x);
    let rot = Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[body_x, body_y, body_z]));
    UnitQuaternion::from_rotation_matrix(&rot)
}

/// PX4's quaternion attitude controller with yaw de-prioritised by its gain ratio.
pub fn attitude_control(
    p: &FlightParams,
    ned_from_body: &UnitQuaternion<f64>,
    sp: &AttitudeSetpoint,
) -> Vector3<f64> {
    let q = ned_from_body;
    let qd = sp.ned_from_body;
    let e_z = q * Vector3::z();
    let e_z_d = qd * Vector3::z();
    // Shortest rotation from the current to the desired thrust axis, then the full one.
    let qd_red = UnitQuaternion::rotation_between(&e_z, &e_z_d).unwrap_or_else(UnitQuaternion::identity) * q;
    let yaw_w = (p.att_p[2] / p.att_p[0].max(1e-6)).clamp(0.0, 1.0);
    let mut q_mix = qd_red.inverse() * qd;
    if q_mix.w < 0.0 {
        q_mix = UnitQuaternion::new_unchecked(-q_mix.into_inner());
    }
    let w = q_mix.w.clamp(-1.0, 1.0);
    let z = q_mix.k.clamp(-1.0, 1.0);
    let mixed = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(
        (yaw_w * w.acos()).cos(),
        0.0,
        0.0,
        (yaw_w * z.asin()).sin(),
    ));
    let qd_final = qd_red * mixed;
    let mut qe = q.inverse() * qd_final;
    if qe.w < 0.0 {
        qe = UnitQuaternion::new_unchecked(-qe.into_inner());
    }
    let eq = 2.0 * qe.imag();
    let mut rate_sp = Vector3::new(eq.x * p.att_p[0], eq.y * p.att_p[1], eq.z * p.att_p[2]);
    // Yaw-rate feed-forward, expressed in the body frame.
    rate_sp += (q.inverse() * Vector3::z()) * sp.yaw_rate_ff;
    for i in 0..3 {
        rate_sp[i] = rate_sp[i].clamp(-p.rate_max_rad[i], p.rate_max_rad[i]);
    }
    rate_sp
}

#[derive(Debug, Clone, Default)]
pub struct RateControl {
    integral: Vector3<f64>,
    last_rate: Option<Vector3<f64>>,
    rate_dot_filtered: Vector3<f64>,
}

impl RateControl {
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    /// Normalised torque (-1..1 about each axis) from the rate error, with PX4's
    /// derivative on the measurement and an integrator that stops when saturated or
    /// on the ground.
    pub fn update(
        &mut self,
        p: &FlightParams,
        dt: f64,
        rate: &Vector3<f64>,
        rate_sp: &Vector3<f64>,
        landed: bool,
    ) -> Vector3<f64> {
        let rate_dot = match self.last_rate {
            Some(last) => (rate - last) / dt,
            None => Vector3::zeros(),
        };
        self.last_rate = Some(*rate);
        let alpha = dt / (dt + 1.0 / (2.0 * std::f64::consts::PI * 30.0));
        self.rate_dot_filtered += (rate_dot - self.rate_dot_filtered) * alpha;
        let error = rate_sp - rate;
        let mut torque = Vector3::zeros();
        for i in 0..3 {
            torque[i] = p.rate_k[i] * (p.rate_p[i] * error[i] + self.integral[i] - p.rate_d[i] * self.rate_dot_filtered[i]);
            torque[i] = torque[i].clamp(-1.0, 1.0);
            if !landed {
                let lim = p.rate_int_lim[i];
                // I-term factor that fades it for large errors (PX4).
                let i_factor = (1.0 - (error[i] / 400f64.to_radians()).powi(2)).max(0.0);
                self.integral[i] = (self.integral[i] + i_factor * p.rate_i[i] * error[i] * dt).clamp(-lim, lim);
            }
        }
        torque
    }
}

/// Quad-X control allocation: collective thrust and normalised torques to four motor
/// commands, giving up yaw first and then collective thrust when the motors saturate.
#[derive(Debug, Clone)]
pub struct Mixer {
    roll: [f64; 4],
    pitch: [f64; 4],
    yaw: [f64; 4],
}

impl Mixer {
    pub fn for_airframe(airframe: &Airframe) -> Self {
        let max_y = airframe.rotors.iter().map(|r| r.pos_in_body.y.abs()).fold(0.0, f64::max);
        let max_x = airframe.rotors.iter().map(|r| r.pos_in_body.x.abs()).fold(0.0, f64::max);
        let mut mixer = Self { roll: [0.0; 4], pitch: [0.0; 4], yaw: [0.0; 4] };
        for (i, r) in airframe.rotors.iter().enumerate() {
            // Roll right needs more thrust on the left (y < 0); pitch up more in front.
            mixer.roll[i] = -0.5 * r.pos_in_body.y / max_y;
            mixer.pitch[i] = 0.5 * r.pos_in_body.x / max_x;
            mixer.yaw[i] = 0.5 * r.spin.yaw_sign();
        }
        mixer
    }

    pub fn mix(&self, thrust: f64, torque: &Vector3<f64>) -> [f64; 4] {
        let rp: [f64; 4] = std::array::from_fn(|i| self.roll[i] * torque.x + self.pitch[i] * torque.y);
        let rp_max = rp.iter().cloned().fold(f64::MIN, f64::max);
        let rp_min = rp.iter().cloned().fold(f64::MAX, f64::min);
        // Shift collective so that roll and pitch fit in [0, 1].
        let mut collective = thrust;
        if collective + rp_max > 1.0 {
            collective = (1.0 - rp_max).max(-rp_min).max(0.0);
        }
        if collective + rp_min < 0.0 {
            collective = (-rp_min).min(1.0 - rp_max);
        }
        // Yaw takes what headroom is left.
        let mut yaw_scale: f64 = 1.0;
        for i in 0..4 {
            let y = self.yaw[i] * torque.z;
            let base = collective + rp[i];
            if y > 0.0 && base + y > 1.0 {
                yaw_scale = yaw_scale.min(((1.0 - base) / y).max(0.0));
            } else if y < 0.0 && base + y < 0.0 {
                yaw_scale = yaw_scale.min((base / -y).max(0.0));
            }
        }
        std::array::from_fn(|i| (collective + rp[i] + self.yaw[i] * torque.z * yaw_scale).clamp(0.0, 1.0))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::vehicle::params::ParamStore;

    #[test]
    fn level_attitude_from_upward_thrust() {
        let q = attitude_from_thrust(&Vector3::new(0.0, 0.0, -0.5), 0.3);
        let (roll, pitch, yaw) = q.euler_angles();
        assert!(roll.abs() < 1e-9 && pitch.abs() < 1e-9 && (yaw - 0.3).abs() < 1e-9);
        // Thrust forward (north) means pitching nose down.
        let q = attitude_from_thrust(&Vector3::new(0.2, 0.0, -0.5), 0.0);
        assert!(q.euler_angles().1 < -0.1);
    }

    #[test]
    fn mixer_roll_right_speeds_up_left_motors() {
        let mixer = Mixer::for_airframe(&Airframe::iris());
        let m = mixer.mix(0.5, &Vector3::new(0.2, 0.0, 0.0));
        // Motors 1 (rear left) and 2 (front left) have y < 0.
        assert!(m[1] > 0.5 && m[2] > 0.5 && m[0] < 0.5 && m[3] < 0.5, "{m:?}");
        let m = mixer.mix(0.5, &Vector3::new(0.0, 0.0, 0.2));
        // Yaw right: the CCW rotors 0 and 1 speed up.
        assert!(m[0] > 0.5 && m[1] > 0.5 && m[2] < 0.5, "{m:?}");
    }

    #[test]
    fn hover_setpoint_gives_hover_thrust() {
        let p = FlightParams::from_store(&ParamStore::default());
        let mut pc = PositionControl::default();
        let pos = Vector3::new(0.0, 0.0, -5.0);
        let att = pc.update(&p, 0.02, &pos, &Vector3::zeros(), &TrajectorySetpoint::hold_at(pos, 0.0), 0.0);
        assert!((att.thrust - p.hover_thrust).abs() < 1e-9);
    }
}
