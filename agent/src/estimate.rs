//! What the agent believes: the vehicle's state from its telemetry (interpolated at a
//! frame's capture time) and the platform's position and velocity (a Kalman filter).

use std::collections::VecDeque;

use nalgebra::{Isometry3, Matrix2, Matrix4, Matrix2x4, UnitQuaternion, Vector2, Vector3, Vector4};

/// The vehicle as the telemetry reports it, at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSample {
    pub time_us: u64,
    pub ned_from_body: UnitQuaternion<f64>,
    /// Local position (origin at the vehicle's home), NED.
    pub pos_in_ned: Vector3<f64>,
    pub vel_in_ned: Vector3<f64>,
}

/// Recent ATTITUDE and LOCAL_POSITION_NED, for their values at a capture time.
#[derive(Debug, Clone, Default)]
pub struct VehicleTrack {
    attitude: VecDeque<(u64, UnitQuaternion<f64>)>,
    position: VecDeque<(u64, Vector3<f64>, Vector3<f64>)>,
}

const HISTORY_US: u64 = 2_000_000;

impl VehicleTrack {
    pub fn push_attitude(&mut self, time_us: u64, roll: f64, pitch: f64, yaw: f64) {
        if ![roll, pitch, yaw].iter().all(|v| v.is_finite()) {
            return;
        }
        if self.attitude.back().is_some_and(|(t, _)| *t >= time_us) {
            self.attitude.clear();
        }
        self.attitude.push_back((time_us, UnitQuaternion::from_euler_angles(roll, pitch, yaw)));
        while self.attitude.front().is_some_and(|(t, _)| *t + HISTORY_US < time_us) {
            self.attitude.pop_front();
        }
    }

    pub fn push_position(&mut self, time_us: u64, pos: Vector3<f64>, vel: Vector3<f64>) {
        if !pos.iter().chain(vel.iter()).all(|v| v.is_finite()) {
            return;
        }
        if self.position.back().is_some_and(|(t, _, _)| *t >= time_us) {
            self.position.clear();
        }
        self.position.push_back((time_us, pos, vel));
        while self.position.front().is_some_and(|(t, _, _)| *t + HISTORY_US < time_us) {
            self.position.pop_front();
        }
    }

    /// The vehicle at `time_us`: attitude slerped and position interpolated between the
    /// samples around it, the nearest sample outside them.
    pub fn at(&self, time_us: u64) -> Option<VehicleSample> {
        let att = interpolate(&self.attitude, time_us, |a, b, f| a.1.slerp(&b.1, f), |s| s.1)?;
        let (pos, vel) = interpolate(
            &self.position,
            time_us,
            |a, b, f| (a.1.lerp(&b.1, f), a.2.lerp(&b.2, f)),
            |s| (s.1, s.2),
        )?;
        Some(VehicleSample { time_us, ned_from_body: att, pos_in_ned: pos, vel_in_ned: vel })
    }

    pub fn latest_time_us(&self) -> Option<u64> {
        self.attitude.back().map(|(t, _)| *t)
    }
}

trait Timed {
    fn time(&self) -> u64;
}
impl<T> Timed for (u64, T) {
    fn time(&self) -> u64 {
        self.0
    }
}
impl<T, U> Timed for (u64, T, U) {
    fn time(&self) -> u64 {
        self.0
    }
}

fn interpolate<S: Timed, R>(samples: &VecDeque<S>, t: u64, mix: impl Fn(&S, &S, f64) -> R, one: impl Fn(&S) -> R) -> Option<R> {
    let first = samples.front()?;
    let last = samples.back()?;
    if t <= first.time() {
        return Some(one(first));
    }
    if t >= last.time() {
        return Some(one(last));
    }
    let i = samples.partition_point(|s| s.time() <= t);
    let (a, b) = (&samples[i - 1], &samples[i]);
    let f = (t - a.time()) as f64 / (b.time() - a.time()).max(1) as f64;
    Some(mix(a, b, f))
}

/// The pad relative to the vehicle at one frame.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PadRelative {
    /// Pad centre minus vehicle centre, in the heading frame (x forward, y right,
    /// z down, level): the paper's horizontal error.
    pub pos_in_heading: Vector3<f64>,
    /// The same in NED.
    pub pos_in_ned: Vector3<f64>,
    /// Height of the camera above the pad's surface.
    pub camera_height_m: f64,
}

/// Turns a bundle pose (camera from pad) into the pad's position relative to the
/// vehicle, with the vehicle's attitude at the capture time.
pub fn pad_relative(camera_from_pad: &Isometry3<f64>, body_from_camera: &Isometry3<f64>, ned_from_body: &UnitQuaternion<f64>) -> PadRelative {
    let pad_in_camera = camera_from_pad.translation.vector;
    let pad_in_body = body_from_camera * nalgebra::Point3::from(pad_in_camera);
    let pos_in_ned = ned_from_body * pad_in_body.coords;
    let yaw = ned_from_body.euler_angles().2;
    let pos_in_heading = UnitQuaternion::from_euler_angles(0.0, 0.0, -yaw) * pos_in_ned;
    let camera_in_ned = ned_from_body * body_from_camera.translation.vector;
    PadRelative { pos_in_heading, pos_in_ned, camera_height_m: pos_in_ned.z - camera_in_ned.z }
}

/// A constant-velocity Kalman filter of the pad's horizontal position in the local NED
/// frame, and a smoothed estimate of its height.
#[derive(Debug, Clone)]
pub struct PadFilter {
    accel_noise: f64,
    position_noise: f64,
    state: Option<(u64, Vector4<f64>, Matrix4<f64>)>,
    pub z_in_ned: Option<f64>,
}

impl PadFilter {
    pub fn new(accel_noise: f64, position_noise: f64) -> Self {
        Self { accel_noise, position_noise, state: None, z_in_ned: None }
    }

    pub fn reset(&mut self) {
        self.state = None;
    }

    fn predict(&self, time_us: u64) -> Option<(Vector4<f64>, Matrix4<f64>)> {
        let (t0, x, p) = self.state?;
        let dt = time_us.saturating_sub(t0) as f64 * 1e-6;
        let f = Matrix4::new(1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0);
        let q = self.accel_noise * self.accel_noise;
        let (dt2, dt3, dt4) = (dt * dt, dt * dt * dt / 2.0, dt * dt * dt * dt / 4.0);
        let qm = Matrix4::new(dt4, 0.0, dt3, 0.0, 0.0, dt4, 0.0, dt3, dt3, 0.0, dt2, 0.0, 0.0, dt3, 0.0, dt2) * q;
        Some((f * x, f * p * f.transpose() + qm))
    }

    /// Folds in a measured pad position (local NED) at `time_us`.
    pub fn update(&mut self, time_us: u64, pos_in_ned: &Vector3<f64>) {
        self.z_in_ned = Some(match self.z_in_ned {
            Some(z) => z + (pos_in_ned.z - z) * 0.2,
            None => pos_in_ned.z,
        });
        let z = Vector2::new(pos_in_ned.x, pos_in_ned.y);
        let Some((x, p)) = self.predict(time_us) else {
            let mut p = Matrix4::identity();
            p[(0, 0)] = self.position_noise.powi(2);
            p[(1, 1)] = self.position_noise.powi(2);
            p[(2, 2)] = 4.0;
            p[(3, 3)] = 4.0;
            self.state = Some((time_us, Vector4::new(z.x, z.y, 0.0, 0.0), p));
            return;
        };
        let h = Matrix2x4::new(1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0);
        let r = Matrix2::identity() * self.position_noise.powi(2);
        let s = h * p * h.transpose() + r;
        let Some(s_inv) = s.try_inverse() else { return };
        let k = p * h.transpose() * s_inv;
        let x = x + k * (z - h * x);
        let p = (Matrix4::identity() - k * h) * p;
        self.state = Some((time_us, x, p));
    }

    /// Predicted position and velocity (local NED, horizontal) at `time_us`.
    pub fn estimate(&self, time_us: u64) -> Option<(Vector2<f64>, Vector2<f64>)> {
        let (x, _) = self.predict(time_us)?;
        Some((Vector2::new(x[0], x[1]), Vector2::new(x[2], x[3])))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn interpolates_attitude_and_position_at_capture_time() {
        let mut track = VehicleTrack::default();
        track.push_attitude(1_000_000, 0.0, 0.0, 0.0);
        track.push_attitude(1_010_000, 0.0, 0.0, 0.2);
        track.push_position(1_000_000, Vector3::new(0.0, 0.0, -2.0), Vector3::new(1.0, 0.0, 0.0));
        track.push_position(1_020_000, Vector3::new(0.02, 0.0, -2.0), Vector3::new(1.0, 0.0, 0.0));
        let s = track.at(1_005_000).unwrap();
        assert!((s.ned_from_body.euler_angles().2 - 0.1).abs() < 1e-9);
        assert!((s.pos_in_ned.x - 0.005).abs() < 1e-12);
    }

    #[test]
    fn pad_straight_ahead_of_a_yawed_level_vehicle() {
        // Camera looking down, pad 2 m below and 0.5 m "up" in the image (forward).
        let body_from_camera = Isometry3::from_parts(
            nalgebra::Translation3::new(0.1, 0.0, 0.05),
            UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::new(0.0, -1.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0))),
        );
        let camera_from_pad = Isometry3::translation(0.0, -0.5, 2.0);
        let yawed = UnitQuaternion::from_euler_angles(0.0, 0.0, std::f64::consts::FRAC_PI_2);
        let r = pad_relative(&camera_from_pad, &body_from_camera, &yawed);
        assert!((r.pos_in_heading - Vector3::new(0.6, 0.0, 2.05)).norm() < 1e-9, "{r:?}");
        // Facing east, forward is east.
        assert!((r.pos_in_ned - Vector3::new(0.0, 0.6, 2.05)).norm() < 1e-9);
        assert!((r.camera_height_m - 2.0).abs() < 1e-9);
    }

    #[test]
    fn kalman_filter_learns_a_platforms_velocity() {
        let mut f = PadFilter::new(0.5, 0.05);
        for i in 0..90u64 {
            let t = i * 33_333;
            let x = 0.75 * t as f64 * 1e-6;
            f.update(t, &Vector3::new(x, 1.0, -0.3));
        }
        let (p, v) = f.estimate(3_000_000).unwrap();
        assert!((v.x - 0.75).abs() < 0.05 && v.y.abs() < 0.05, "{v:?}");
        assert!((p.x - 2.25).abs() < 0.05, "{p:?}");
    }
}
