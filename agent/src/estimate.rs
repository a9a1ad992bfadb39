//! What the agent believes: the vehicle's state from its telemetry (interpolated at a
//! frame's capture time) and the platform's position and velocity (a Kalman filter).

use std::collections::VecDeque;

use nalgebra::{Isometry3, UnitQuaternion, Vector2, Vector3};

/// The vehicle as the telemetry reports it, at one instant.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleSample {
    pub time_us: u64,
    pub ned_from_body: UnitQuaternion<f64>,
    /// Local position (origin at the vehicle's home), NED.
    pub pos_in_ned: Vector3<f64>,
    pub vel_in_ned: Vector3<f64>,
    /// How far `time_us` lies beyond the latest telemetry: 0 when it was interpolated
    /// between samples, the link's latency (and more) when the telemetry is late.
    pub telemetry_age_us: u64,
    /// What takes a horizontal position in the agent's frame (`pos_in_ned`'s: with
    /// `VehiclePosition::Velocity` the integrated velocity's) to the autopilot's own
    /// local frame, as its latest LOCAL_POSITION_NED gives it: what the two disagree by.
    /// Zero with `VehiclePosition::Telemetry`. Messages that name a place for the
    /// autopilot (LANDING_TARGET) add it.
    pub local_from_agent_xy: Vector2<f64>,
}

/// Where the vehicle's horizontal position comes from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum VehiclePosition {
    /// LOCAL_POSITION_NED's position as the autopilot reports it (the paper).
    #[default]
    Telemetry,
    /// LOCAL_POSITION_NED's velocity, integrated (its height stays the reported one).
    /// The autopilot flies the velocity setpoints against its own velocity estimate; an
    /// estimator whose velocity disagrees with its position (PX4's EKF2 on SIH's
    /// sensors: 0.2-0.3 m/s for seconds) would leave the vehicle a standing 0.2-0.3 m
    /// beside the pad, the bias over the position gain. Placed with the integrated
    /// velocity, the pad moves in the frame the setpoints act in, and the bias cancels.
    Velocity,
}

/// One LOCAL_POSITION_NED: the position reported, the velocity, and the position the
/// agent uses (`VehiclePosition`).
#[derive(Debug, Clone, Copy, PartialEq)]
struct PositionSample {
    reported: Vector3<f64>,
    vel: Vector3<f64>,
    pos: Vector3<f64>,
}

/// Recent ATTITUDE and LOCAL_POSITION_NED, for their values at a capture time.
#[derive(Debug, Clone, Default)]
pub struct VehicleTrack {
    source: VehiclePosition,
    attitude: VecDeque<(u64, UnitQuaternion<f64>)>,
    position: VecDeque<(u64, PositionSample)>,
}

const HISTORY_US: u64 = 2_000_000;

impl VehicleTrack {
    /// An empty track whose horizontal position comes from `source`.
    pub fn new(source: VehiclePosition) -> Self {
        Self { source, ..Self::default() }
    }

    pub fn push_attitude(&mut self, time_us: u64, roll: f64, pitch: f64, yaw: f64) {
        if ![roll, pitch, yaw].iter().all(|v| v.is_finite()) {
            return;
        }
        insert_in_time(&mut self.attitude, (time_us, UnitQuaternion::from_euler_angles(roll, pitch, yaw)));
    }

    pub fn push_position(&mut self, time_us: u64, pos: Vector3<f64>, vel: Vector3<f64>) {
        if !pos.iter().chain(vel.iter()).all(|v| v.is_finite()) {
            return;
        }
        let sample = PositionSample { reported: pos, vel, pos };
        let Some(at) = insert_in_time(&mut self.position, (time_us, sample)) else { return };
        if self.source == VehiclePosition::Velocity {
            // The first sample anchors the integral at its reported position. One older
            // than every sample kept is integrated back from the next, so that nothing
            // after it moves; any other goes on from the one before it, and the later
            // ones after it again (a late sample lands in the middle).
            if at == 0 {
                if let Some(&(t1, next)) = self.position.get(1) {
                    let (t0, first) = &mut self.position[0];
                    let xy = next.pos.xy() - (first.vel.xy() + next.vel.xy()) * (0.5 * (t1 - *t0) as f64 * 1e-6);
                    first.pos = Vector3::new(xy.x, xy.y, first.reported.z);
                }
                return;
            }
            for i in at..self.position.len() {
                let (t0, a) = self.position[i - 1];
                let (t1, b) = &mut self.position[i];
                let dt = (*t1 - t0) as f64 * 1e-6;
                let xy = a.pos.xy() + (a.vel.xy() + b.vel.xy()) * (0.5 * dt);
                b.pos = Vector3::new(xy.x, xy.y, b.reported.z);
            }
        }
    }

    /// The vehicle at `time_us`: attitude slerped and position interpolated between the
    /// samples around it, the nearest sample before them. After the last samples (late
    /// telemetry) the attitude is the last one and the position runs on with the last
    /// velocity for `MAX_EXTRAPOLATION_US` at most; `telemetry_age_us` says how far
    /// beyond the telemetry `time_us` lies.
    pub fn at(&self, time_us: u64) -> Option<VehicleSample> {
        let att = interpolate(&self.attitude, time_us, |a, b, f| a.1.slerp(&b.1, f), |s| s.1)?;
        let (pos, vel) = interpolate(
            &self.position,
            time_us,
            |a, b, f| (a.1.pos.lerp(&b.1.pos, f), a.1.vel.lerp(&b.1.vel, f)),
            |s| (s.1.pos, s.1.vel),
        )?;
        let (_, PositionSample { pos: last_pos, vel: last_vel, .. }) = *self.position.back()?;
        let position_age_us = time_us.saturating_sub(self.position.back()?.0);
        let (pos, vel) = if position_age_us > 0 { (last_pos + last_vel * (position_age_us.min(MAX_EXTRAPOLATION_US) as f64 * 1e-6), last_vel) } else { (pos, vel) };
        let telemetry_age_us = self.age_at(time_us).unwrap_or(0);
        let latest = &self.position.back()?.1;
        let local_from_agent_xy = latest.reported.xy() - latest.pos.xy();
        Some(VehicleSample { time_us, ned_from_body: att, pos_in_ned: pos, vel_in_ned: vel, telemetry_age_us, local_from_agent_xy })
    }

    /// The latest telemetry, taken as the vehicle at `time_us` of another clock (a
    /// camera that does not share the vehicle's): no interpolation, no age.
    pub fn latest_as_of(&self, time_us: u64) -> Option<VehicleSample> {
        let latest = self.at(self.latest_time_us()?)?;
        Some(VehicleSample { time_us, telemetry_age_us: 0, ..latest })
    }

    /// The time of the latest sample of both attitude and position.
    pub fn latest_time_us(&self) -> Option<u64> {
        Some(self.attitude.back()?.0.min(self.position.back()?.0))
    }

    /// How far `time_us` lies beyond the latest telemetry (0 when the telemetry covers it).
    pub fn age_at(&self, time_us: u64) -> Option<u64> {
        Some(time_us.saturating_sub(self.latest_time_us()?))
    }
}

/// A position extrapolated past the telemetry runs on with its velocity this long at
/// most; later, it stays where it got.
pub const MAX_EXTRAPOLATION_US: u64 = 500_000;

/// Inserts a sample where its time belongs. Over a link with jitter, reordering and
/// duplicates, samples come out of order or twice: a duplicate is dropped, a late one
/// goes in its place. Only a clock that jumps back by more than the history (the
/// vehicle rebooted) starts the history again.
/// Returns where it went, None for a duplicate.
fn insert_in_time<S: Timed>(samples: &mut VecDeque<S>, sample: S) -> Option<usize> {
    let t = sample.time();
    match samples.back().map(|s| s.time()) {
        Some(last) if t + HISTORY_US < last => samples.clear(),
        Some(last) if t <= last => {
            let i = samples.partition_point(|s| s.time() < t);
            if samples.get(i).is_some_and(|s| s.time() == t) {
                return None;
            }
            samples.insert(i, sample);
            return Some(i);
        }
        _ => {}
    }
    samples.push_back(sample);
    while samples.front().is_some_and(|s| s.time() + HISTORY_US < t) {
        samples.pop_front();
    }
    Some(samples.len() - 1)
}

trait Timed {
    fn time(&self) -> u64;
}
impl<T> Timed for (u64, T) {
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

/// A bundle's pose in one frame, before the vehicle's state places it in NED.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Sighting {
    pub capture_time_us: u64,
    pub camera_from_pad: Isometry3<f64>,
}

/// A sighting placed with the vehicle's state at its capture time: what the platform
/// filter is fed.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Measurement {
    pub time_us: u64,
    pub vehicle: VehicleSample,
    pub pad: PadRelative,
}

impl Measurement {
    /// The pad's position in the local NED frame.
    pub fn pad_in_ned(&self) -> Vector3<f64> {
        self.vehicle.pos_in_ned + self.pad.pos_in_ned
    }
}

/// Places sightings in NED only with telemetry of their own time. A sighting's camera
/// pose is fresh, but the attitude and position that turn it into a pad position come
/// over the link: when they are late (latency, loss), the last attitude held would put
/// the pad where the vehicle's lean since then throws it (4 m up, 5 degrees of tilt is
/// 0.35 m), the platform filter would take that for the platform moving, and guidance
/// would chase its own lean. So a sighting whose telemetry is late waits until the
/// telemetry of its capture time has come, and one that waits too long is dropped.
#[derive(Debug, Clone)]
pub struct SightingQueue {
    pending: VecDeque<Sighting>,
    /// Telemetry up to this much older than the capture time is used at once (the
    /// vehicle's own telemetry period, in the normal case).
    max_lag_us: u64,
    /// A sighting older than this (against the newest frame) is dropped unplaced.
    max_age_us: u64,
    dropped: u64,
    delayed: u64,
}

impl SightingQueue {
    pub fn new(max_lag_s: f64, max_age_s: f64) -> Self {
        Self { pending: VecDeque::new(), max_lag_us: (max_lag_s * 1e6) as u64, max_age_us: (max_age_s * 1e6) as u64, dropped: 0, delayed: 0 }
    }

    /// Takes this frame's sighting, if any, and returns in capture order every sighting
    /// that can be placed now.
    pub fn place(&mut self, sighting: Option<Sighting>, now_us: u64, track: &VehicleTrack, body_from_camera: &Isometry3<f64>) -> Vec<Measurement> {
        let mut placed = Vec::new();
        let place = |s: &Sighting| {
            let vehicle = track.at(s.capture_time_us)?;
            Some(Measurement { time_us: s.capture_time_us, vehicle, pad: pad_relative(&s.camera_from_pad, body_from_camera, &vehicle.ned_from_body) })
        };
        // Older sightings first: the filter takes its measurements in time order.
        while let Some(s) = self.pending.front() {
            if now_us.saturating_sub(s.capture_time_us) > self.max_age_us {
                self.dropped += 1;
                self.pending.pop_front();
            } else if track.age_at(s.capture_time_us).is_some_and(|age| age == 0) {
                placed.extend(place(s));
                self.pending.pop_front();
            } else {
                break;
            }
        }
        if let Some(s) = sighting {
            if self.pending.is_empty() && track.age_at(s.capture_time_us).is_some_and(|age| age <= self.max_lag_us) {
                placed.extend(place(&s));
            } else {
                self.delayed += 1;
                self.pending.push_back(s);
            }
        }
        placed
    }

    /// Sightings dropped because their telemetry never came in time, and sightings held
    /// back for it.
    pub fn dropped(&self) -> u64 {
        self.dropped
    }

    pub fn delayed(&self) -> u64 {
        self.delayed
    }
}

/// How the platform is assumed to move between measurements.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, schemars::JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum MotionModel {
    /// Constant velocity, driven by white-noise acceleration (the first filter: fine
    /// for a rover at a steady speed, late in every turn and speed change).
    ConstantVelocity,
    /// Constant acceleration, driven by white-noise jerk: it learns a turn's centripetal
    /// acceleration and a speed change, so its prediction keeps up with both.
    ConstantAcceleration,
}

/// The platform's horizontal state on one NED axis: position, velocity, acceleration.
type AxisState = nalgebra::Vector3<f64>;
type AxisCovariance = nalgebra::Matrix3<f64>;

/// What a measurement did to the filter.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Fold {
    /// The first measurement, or one after too many rejections: the filter restarts on it.
    Started,
    Accepted { mahalanobis_sq: f64 },
    /// Outside the innovation gate: not folded in.
    Rejected { mahalanobis_sq: f64 },
}

/// The platform's estimated horizontal motion at one instant (local NED).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlatformEstimate {
    pub pos: Vector2<f64>,
    pub vel: Vector2<f64>,
    pub accel: Vector2<f64>,
    /// Standard deviation of the position, metres, and of the velocity, m/s (the
    /// larger axis).
    pub pos_sigma_m: f64,
    pub vel_sigma_mps: f64,
    /// Standard deviation of the acceleration, m/s^2 (the larger axis; 0 under the
    /// constant-velocity model, whose acceleration is none by assumption).
    pub accel_sigma_mps2: f64,
    /// How far the estimate lies beyond the last measurement folded in.
    pub since_measurement_s: f64,
}

/// A Kalman filter of the pad's horizontal motion in the local NED frame (the two axes
/// are independent under either model, so each is a 3-state filter of its own), fed the
/// pad's measured position at each frame's capture time; measurements whose innovation
/// lies outside the gate are rejected. Also a smoothed estimate of the pad's height.
#[derive(Debug, Clone)]
pub struct PadFilter {
    model: MotionModel,
    /// White-noise acceleration (constant velocity) or jerk (constant acceleration).
    process_noise: f64,
    /// Mahalanobis distance squared (2 degrees of freedom) beyond which a measurement is
    /// an outlier; `f64::INFINITY` gates nothing.
    gate_mahalanobis_sq: f64,
    /// Consecutive rejections after which the filter restarts on the measurement: the
    /// model, not the measurements, is wrong then.
    max_rejections: u32,
    rejections: u32,
    state: Option<(u64, [AxisState; 2], [AxisCovariance; 2])>,
    /// When the filter started (a restart after outliers keeps the velocity, and so the
    /// track): its track spans from there to the last measurement.
    started_us: u64,
    pub z_in_ned: Option<f64>,
}

/// Initial uncertainty of an unknown velocity (m/s) and acceleration (m/s^2).
const START_VEL_SIGMA: f64 = 3.0;
const START_ACCEL_SIGMA: f64 = 2.0;

impl PadFilter {
    pub fn new(model: MotionModel, process_noise: f64, gate_mahalanobis_sq: f64, max_rejections: u32) -> Self {
        Self { model, process_noise, gate_mahalanobis_sq, max_rejections, rejections: 0, state: None, started_us: 0, z_in_ned: None }
    }

    pub fn reset(&mut self) {
        self.state = None;
        self.rejections = 0;
    }

    /// One axis's transition and process noise over `dt`.
    fn transition(&self, dt: f64) -> (nalgebra::Matrix3<f64>, AxisCovariance) {
        let q = self.process_noise * self.process_noise;
        let (dt2, dt3, dt4, dt5) = (dt * dt, dt.powi(3), dt.powi(4), dt.powi(5));
        match self.model {
            MotionModel::ConstantVelocity => (
                nalgebra::Matrix3::new(1.0, dt, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0),
                nalgebra::Matrix3::new(dt4 / 4.0, dt3 / 2.0, 0.0, dt3 / 2.0, dt2, 0.0, 0.0, 0.0, 0.0) * q,
            ),
            MotionModel::ConstantAcceleration => (
                nalgebra::Matrix3::new(1.0, dt, dt2 / 2.0, 0.0, 1.0, dt, 0.0, 0.0, 1.0),
                nalgebra::Matrix3::new(dt5 / 20.0, dt4 / 8.0, dt3 / 6.0, dt4 / 8.0, dt3 / 3.0, dt2 / 2.0, dt3 / 6.0, dt2 / 2.0, dt) * q,
            ),
        }
    }

    fn predict(&self, time_us: u64) -> Option<([AxisState; 2], [AxisCovariance; 2])> {
        let (t0, x, p) = self.state?;
        let dt = time_us.saturating_sub(t0) as f64 * 1e-6;
        let (f, q) = self.transition(dt);
        Some(([f * x[0], f * x[1]], [f * p[0] * f.transpose() + q, f * p[1] * f.transpose() + q]))
    }

    fn start(&mut self, time_us: u64, z: Vector2<f64>, sigma_m: f64, vel: Vector2<f64>) {
        let accel_var = if self.model == MotionModel::ConstantAcceleration { START_ACCEL_SIGMA.powi(2) } else { 0.0 };
        let p = AxisCovariance::from_diagonal(&nalgebra::Vector3::new(sigma_m * sigma_m, START_VEL_SIGMA.powi(2), accel_var));
        self.state = Some((time_us, [AxisState::new(z.x, vel.x, 0.0), AxisState::new(z.y, vel.y, 0.0)], [p, p]));
        self.started_us = time_us;
        self.rejections = 0;
    }

    /// Folds in a measured pad position (local NED) at `time_us`, with the measurement's
    /// standard deviation (it grows with the camera's height).
    pub fn update(&mut self, time_us: u64, pos_in_ned: &Vector3<f64>, sigma_m: f64) -> Fold {
        let z = Vector2::new(pos_in_ned.x, pos_in_ned.y);
        let Some((x, p)) = self.predict(time_us) else {
            self.z_in_ned = Some(pos_in_ned.z);
            self.start(time_us, z, sigma_m, Vector2::zeros());
            return Fold::Started;
        };
        let r = sigma_m * sigma_m;
        let innovation = [z.x - x[0][0], z.y - x[1][0]];
        let s = [p[0][(0, 0)] + r, p[1][(0, 0)] + r];
        let mahalanobis_sq = innovation[0].powi(2) / s[0] + innovation[1].powi(2) / s[1];
        if mahalanobis_sq > self.gate_mahalanobis_sq {
            self.rejections += 1;
            if self.rejections <= self.max_rejections {
                return Fold::Rejected { mahalanobis_sq };
            }
            // The model lost the platform (it turned or braked harder than it allows):
            // start again here, keeping the velocity it had; the track goes on.
            self.z_in_ned = Some(pos_in_ned.z);
            let track_since = self.started_us;
            self.start(time_us, z, sigma_m, Vector2::new(x[0][1], x[1][1]));
            self.started_us = track_since;
            return Fold::Started;
        }
        self.rejections = 0;
        self.z_in_ned = Some(match self.z_in_ned {
            Some(h) => h + (pos_in_ned.z - h) * 0.2,
            None => pos_in_ned.z,
        });
        let mut xs = x;
        let mut ps = p;
        for axis in 0..2 {
            let k = p[axis].column(0) / s[axis];
            xs[axis] = x[axis] + k * innovation[axis];
            ps[axis] = p[axis] - k * p[axis].row(0);
        }
        self.state = Some((time_us, xs, ps));
        Fold::Accepted { mahalanobis_sq }
    }

    /// Predicted position and velocity (local NED, horizontal) at `time_us`.
    pub fn estimate(&self, time_us: u64) -> Option<(Vector2<f64>, Vector2<f64>)> {
        self.predict_full(time_us).map(|e| (e.pos, e.vel))
    }

    /// The whole prediction at `time_us`, its uncertainty included.
    pub fn predict_full(&self, time_us: u64) -> Option<PlatformEstimate> {
        let (t0, _, _) = self.state?;
        let (x, p) = self.predict(time_us)?;
        Some(PlatformEstimate {
            pos: Vector2::new(x[0][0], x[1][0]),
            vel: Vector2::new(x[0][1], x[1][1]),
            accel: Vector2::new(x[0][2], x[1][2]),
            pos_sigma_m: p[0][(0, 0)].max(p[1][(0, 0)]).max(0.0).sqrt(),
            vel_sigma_mps: p[0][(1, 1)].max(p[1][(1, 1)]).max(0.0).sqrt(),
            accel_sigma_mps2: p[0][(2, 2)].max(p[1][(2, 2)]).max(0.0).sqrt(),
            since_measurement_s: time_us.saturating_sub(t0) as f64 * 1e-6,
        })
    }

    /// How long the filter has tracked the platform: from its start to the last
    /// measurement folded in.
    pub fn track_span_s(&self) -> f64 {
        self.state.map_or(0.0, |(t, _, _)| t.saturating_sub(self.started_us) as f64 * 1e-6)
    }

    /// When the last measurement was folded in.
    pub fn last_measurement_us(&self) -> Option<u64> {
        self.state.map(|(t, _, _)| t)
    }

    /// A prediction far ahead (a search after a loss): the acceleration is trusted for
    /// `accel_horizon_s` at most, then the platform keeps the velocity it reached, so a
    /// turn's acceleration does not fling the prediction off over many seconds.
    pub fn predict_ahead(&self, time_us: u64, accel_horizon_s: f64) -> Option<PlatformEstimate> {
        let (t0, _, _) = self.state?;
        let horizon_us = t0 + (accel_horizon_s.max(0.0) * 1e6) as u64;
        if time_us <= horizon_us {
            return self.predict_full(time_us);
        }
        let at = self.predict_full(horizon_us)?;
        let later = time_us.saturating_sub(horizon_us) as f64 * 1e-6;
        // Past the horizon the position's uncertainty grows with the velocity's only,
        // as the prediction now assumes (the full model's would grow with the cube of
        // the time and say nothing about this prediction).
        let (_, p) = self.predict(horizon_us)?;
        let pos_var = |p: &AxisCovariance| p[(0, 0)] + 2.0 * p[(0, 1)] * later + p[(1, 1)] * later * later;
        Some(PlatformEstimate {
            pos: at.pos + at.vel * later,
            vel: at.vel,
            accel: Vector2::zeros(),
            pos_sigma_m: pos_var(&p[0]).max(pos_var(&p[1])).max(0.0).sqrt(),
            vel_sigma_mps: at.vel_sigma_mps,
            accel_sigma_mps2: at.accel_sigma_mps2,
            since_measurement_s: time_us.saturating_sub(t0) as f64 * 1e-6,
        })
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
    fn a_track_by_velocity_follows_the_velocity_not_a_position_that_disagrees() {
        // The estimator reports 0.3 m/s east while its position stays put (PX4's EKF2
        // on SIH's sensors): the velocity setpoints act on the velocity, so the track
        // goes east; the height stays the reported one.
        let mut by_velocity = VehicleTrack::new(VehiclePosition::Velocity);
        let mut by_telemetry = VehicleTrack::default();
        for i in 0..=10u64 {
            let t = 1_000_000 + i * 100_000;
            for track in [&mut by_velocity, &mut by_telemetry] {
                track.push_attitude(t, 0.0, 0.0, 0.0);
                track.push_position(t, Vector3::new(1.0, 2.0, -3.0 - 0.01 * i as f64), Vector3::new(0.0, 0.3, 0.0));
            }
        }
        let end = by_velocity.at(2_000_000).unwrap();
        assert!((end.pos_in_ned - Vector3::new(1.0, 2.3, -3.1)).norm() < 1e-9, "{end:?}");
        assert!((by_telemetry.at(2_000_000).unwrap().pos_in_ned - Vector3::new(1.0, 2.0, -3.1)).norm() < 1e-9);
        // Halfway between samples, interpolated as the reported positions are.
        assert!((by_velocity.at(1_950_000).unwrap().pos_in_ned.y - 2.285).abs() < 1e-9);
        // What the two frames disagree by, to put a place back in the autopilot's.
        assert!((end.local_from_agent_xy - Vector2::new(0.0, -0.3)).norm() < 1e-9, "{end:?}");
        assert_eq!(by_telemetry.at(2_000_000).unwrap().local_from_agent_xy, Vector2::zeros());
    }

    #[test]
    fn a_late_sample_by_velocity_goes_in_its_place_and_moves_what_follows() {
        let mut track = VehicleTrack::new(VehiclePosition::Velocity);
        track.push_attitude(0, 0.0, 0.0, 0.0);
        let vel = |t: u64| Vector3::new(if (100_000..300_000).contains(&t) { 1.0 } else { 0.0 }, 0.0, 0.0);
        for t in [100_000, 200_000, 400_000] {
            track.push_position(t, Vector3::zeros(), vel(t));
        }
        // Without the sample at 0.3 s: 1.0 m/s to 0.2 s, then 0.5 m/s on average.
        assert!((track.at(400_000).unwrap().pos_in_ned.x - 0.2).abs() < 1e-9);
        track.push_position(300_000, Vector3::zeros(), vel(300_000));
        assert!((track.at(300_000).unwrap().pos_in_ned.x - 0.15).abs() < 1e-9);
        assert!((track.at(400_000).unwrap().pos_in_ned.x - 0.15).abs() < 1e-9);
        // One older than all kept is placed back from the first: nothing after it moves.
        track.push_position(0, Vector3::new(9.0, 0.0, 0.0), Vector3::new(1.0, 0.0, 0.0));
        assert!((track.at(0).unwrap().pos_in_ned.x + 0.1).abs() < 1e-9);
        assert!((track.at(400_000).unwrap().pos_in_ned.x - 0.15).abs() < 1e-9);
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
        let mut f = PadFilter::new(MotionModel::ConstantVelocity, 0.5, f64::INFINITY, 0);
        for i in 0..90u64 {
            let t = i * 33_333;
            let x = 0.75 * t as f64 * 1e-6;
            f.update(t, &Vector3::new(x, 1.0, -0.3), 0.05);
        }
        let (p, v) = f.estimate(3_000_000).unwrap();
        assert!((v.x - 0.75).abs() < 0.05 && v.y.abs() < 0.05, "{v:?}");
        assert!((p.x - 2.25).abs() < 0.05, "{p:?}");
    }

    /// A synthetic rover: `pos(t)`, sampled at 30 Hz, with a little seeded noise.
    fn feed(filter: &mut PadFilter, pos: impl Fn(f64) -> Vector2<f64>, until_s: f64, noise_m: f64) -> u64 {
        let mut state = 0x2545_f491_4f6c_dd1du64;
        let mut noise = || {
            // xorshift: deterministic, no dependency
            state ^= state << 13;
            state ^= state >> 7;
            state ^= state << 17;
            (state as f64 / u64::MAX as f64 - 0.5) * 2.0 * noise_m
        };
        let mut t = 0u64;
        while (t as f64) * 1e-6 <= until_s {
            let p = pos(t as f64 * 1e-6);
            filter.update(t, &Vector3::new(p.x + noise(), p.y + noise(), -0.3), 0.03);
            t += 33_333;
        }
        t - 33_333
    }

    /// A rover circling at 2.5 m/s on a 6 m radius.
    fn circle(t: f64) -> Vector2<f64> {
        let (r, w) = (6.0, 2.5 / 6.0);
        Vector2::new(r * (w * t).sin(), r * (1.0 - (w * t).cos()))
    }

    fn filter(model: MotionModel) -> PadFilter {
        let noise = if model == MotionModel::ConstantAcceleration { 3.0 } else { 0.5 };
        PadFilter::new(model, noise, 25.0, 6)
    }

    #[test]
    fn constant_acceleration_keeps_up_with_a_turn_where_constant_velocity_lags() {
        let mut errors = Vec::new();
        for model in [MotionModel::ConstantVelocity, MotionModel::ConstantAcceleration] {
            let mut f = filter(model);
            let last = feed(&mut f, circle, 10.0, 0.02);
            // Where the pad will be 0.3 s on (a frame's latency and the vehicle's lag).
            let ahead = last + 300_000;
            let e = f.predict_full(ahead).unwrap();
            errors.push((e.pos - circle(ahead as f64 * 1e-6)).norm());
            let e = f.predict_full(last).unwrap();
            if model == MotionModel::ConstantAcceleration {
                // The centripetal acceleration v^2/r, pointing at the centre.
                let centre = Vector2::new(0.0, 6.0);
                let to_centre = (centre - circle(last as f64 * 1e-6)).normalize();
                assert!((e.accel.dot(&to_centre) - 2.5 * 2.5 / 6.0).abs() < 0.25, "{:?}", e.accel);
                assert!((e.vel.norm() - 2.5).abs() < 0.2, "{:?}", e.vel);
            }
        }
        assert!(errors[1] < 0.06, "constant acceleration {:.3} m off 0.3 s ahead", errors[1]);
        assert!(errors[0] > 2.0 * errors[1], "constant velocity {:.3} m, constant acceleration {:.3} m", errors[0], errors[1]);
    }

    #[test]
    fn constant_acceleration_learns_a_speed_ramp() {
        // 1 m/s, then speeding up at 0.8 m/s^2.
        let ramp = |t: f64| Vector2::new(t + 0.4 * (t - 3.0).max(0.0).powi(2), 0.0);
        let mut f = filter(MotionModel::ConstantAcceleration);
        let last = feed(&mut f, ramp, 6.0, 0.02);
        let e = f.predict_full(last).unwrap();
        assert!((e.accel.x - 0.8).abs() < 0.2, "{:?}", e.accel);
        assert!((e.vel.x - (1.0 + 0.8 * last as f64 * 1e-6 - 2.4)).abs() < 0.1, "{:?}", e.vel);
    }

    #[test]
    fn the_innovation_gate_rejects_an_outlier_and_restarts_after_a_run_of_them() {
        let straight = |t: f64| Vector2::new(3.0 * t, 0.0);
        let mut f = filter(MotionModel::ConstantAcceleration);
        let last = feed(&mut f, straight, 3.0, 0.02);
        let before = f.predict_full(last + 33_333).unwrap();
        // A bundle pose 1.5 m off (a wrong tag): rejected, the estimate unchanged.
        let t = last + 33_333;
        let fold = f.update(t, &Vector3::new(3.0 * t as f64 * 1e-6, 1.5, -0.3), 0.03);
        assert!(matches!(fold, Fold::Rejected { mahalanobis_sq } if mahalanobis_sq > 25.0), "{fold:?}");
        assert_eq!(f.predict_full(t).unwrap().pos, before.pos);
        // The platform really is there now (the model was wrong): after six rejections
        // the seventh restarts the filter on it, keeping the velocity.
        let mut folds = Vec::new();
        for i in 2..=7u64 {
            let t = last + i * 33_333;
            folds.push(f.update(t, &Vector3::new(3.0 * t as f64 * 1e-6, 1.5, -0.3), 0.03));
        }
        assert!(folds[..5].iter().all(|f| matches!(f, Fold::Rejected { .. })), "{folds:?}");
        assert_eq!(folds[5], Fold::Started);
        let e = f.predict_full(last + 7 * 33_333).unwrap();
        assert!((e.pos.y - 1.5).abs() < 1e-9 && (e.vel.x - 3.0).abs() < 0.2, "{e:?}");
    }

    #[test]
    fn uncertainty_grows_without_measurements_and_far_predictions_drop_the_acceleration() {
        let mut f = filter(MotionModel::ConstantAcceleration);
        let last = feed(&mut f, circle, 10.0, 0.02);
        let now = f.predict_full(last).unwrap();
        let later = f.predict_full(last + 2_000_000).unwrap();
        assert!(now.pos_sigma_m < 0.03 && later.pos_sigma_m > 5.0 * now.pos_sigma_m, "{now:?} {later:?}");
        // Five seconds after a loss the turn's acceleration would put the prediction
        // far outside the circle; with the acceleration trusted for 1 s only, the
        // prediction runs on along the tangent it had by then.
        let ahead = f.predict_ahead(last + 5_000_000, 1.0).unwrap();
        let at_horizon = f.predict_full(last + 1_000_000).unwrap();
        assert_eq!(ahead.accel, Vector2::zeros());
        assert!((ahead.pos - (at_horizon.pos + at_horizon.vel * 4.0)).norm() < 1e-9);
        assert_eq!(ahead.vel, at_horizon.vel);
    }

    #[test]
    fn the_history_survives_duplicates_and_reordering_and_restarts_on_a_reboot() {
        let mut track = VehicleTrack::default();
        // 50 Hz telemetry over a link that reorders and duplicates: 0, 40, 20, 20, 60 ms.
        for (t, x) in [(0u64, 0.0), (40_000, 0.4), (20_000, 0.2), (20_000, 0.2), (60_000, 0.6)] {
            track.push_attitude(t, 0.0, 0.0, 0.0);
            track.push_position(t, Vector3::new(x, 0.0, -2.0), Vector3::new(10.0, 0.0, 0.0));
        }
        assert_eq!(track.position.len(), 4, "one sample each, in time order: {:?}", track.position);
        assert!(track.position.iter().zip(track.position.iter().skip(1)).all(|(a, b)| a.0 < b.0));
        let s = track.at(30_000).unwrap();
        assert!((s.pos_in_ned.x - 0.3).abs() < 1e-9 && s.telemetry_age_us == 0, "{s:?}");
        // The clock jumps back by more than the history: the vehicle rebooted.
        track.push_attitude(5_000_000, 0.0, 0.0, 0.0);
        track.push_position(5_000_000, Vector3::zeros(), Vector3::zeros());
        track.push_attitude(1_000, 0.0, 0.0, 0.0);
        track.push_position(1_000, Vector3::new(7.0, 0.0, 0.0), Vector3::zeros());
        assert_eq!(track.position.len(), 1);
        assert_eq!(track.at(1_000).unwrap().pos_in_ned.x, 7.0);
    }

    #[test]
    fn late_telemetry_runs_the_position_on_with_the_velocity_for_a_bounded_time_and_says_its_age() {
        let mut track = VehicleTrack::default();
        for i in 0..=10u64 {
            let t = i * 20_000;
            track.push_attitude(t, 0.0, 0.1, 0.0);
            track.push_position(t, Vector3::new(2.0 * t as f64 * 1e-6, 0.0, -3.0), Vector3::new(2.0, 0.0, 0.0));
        }
        // 200 ms after the last sample (at 0.2 s): 0.4 m further on, the attitude held.
        let s = track.at(400_000).unwrap();
        assert_eq!(s.telemetry_age_us, 200_000);
        assert!((s.pos_in_ned.x - 0.8).abs() < 1e-9, "{s:?}");
        assert!((s.ned_from_body.euler_angles().1 - 0.1).abs() < 1e-9);
        // Five seconds late: it ran on for half a second only.
        let s = track.at(5_200_000).unwrap();
        assert_eq!(s.telemetry_age_us, 5_000_000);
        assert!((s.pos_in_ned.x - (0.4 + 2.0 * MAX_EXTRAPOLATION_US as f64 * 1e-6)).abs() < 1e-9, "{s:?}");
    }

    /// A vehicle hovering 4 m over a still pad, rocking in pitch by 8 degrees at 1 Hz,
    /// the pad at the origin; the camera looks straight down from the body's centre.
    fn rocking_pitch(t_us: u64) -> f64 {
        8f64.to_radians() * (2.0 * std::f64::consts::PI * t_us as f64 * 1e-6).sin()
    }

    fn rocking_sighting(t_us: u64, body_from_camera: &Isometry3<f64>) -> Sighting {
        let ned_from_body = UnitQuaternion::from_euler_angles(0.0, rocking_pitch(t_us), 0.0);
        let body_from_pad = Isometry3::from_parts(nalgebra::Translation3::from(ned_from_body.inverse() * Vector3::new(0.0, 0.0, 4.0)), ned_from_body.inverse());
        Sighting { capture_time_us: t_us, camera_from_pad: body_from_camera.inverse() * body_from_pad }
    }

    #[test]
    fn a_bundle_pose_waits_for_the_telemetry_of_its_capture_time_and_finds_a_still_pad_still() {
        let body_from_camera = Isometry3::identity();
        let frame_us = 33_333u64;
        let latency_us = 200_000u64;
        let mut queue = SightingQueue::new(0.05, 0.6);
        let mut track = VehicleTrack::default();
        let mut placed = Vec::new();
        let mut held_attitude_errors = Vec::new();
        // Telemetry at 100 Hz, delivered 200 ms late; frames at 30 Hz, fresh.
        let mut next_telemetry = 0u64;
        for frame in 1..=150u64 {
            let now = frame * frame_us;
            while next_telemetry + latency_us <= now {
                track.push_attitude(next_telemetry, 0.0, rocking_pitch(next_telemetry), 0.0);
                track.push_position(next_telemetry, Vector3::new(0.0, 0.0, -4.0), Vector3::zeros());
                next_telemetry += 10_000;
            }
            let sighting = rocking_sighting(now, &body_from_camera);
            // What the last attitude held would have made of it.
            if let Some(v) = track.at(now) {
                let held = pad_relative(&sighting.camera_from_pad, &body_from_camera, &v.ned_from_body);
                held_attitude_errors.push((v.pos_in_ned + held.pos_in_ned).xy().norm());
            }
            placed.extend(queue.place(Some(sighting), now, &track, &body_from_camera));
        }
        let worst_held = held_attitude_errors.iter().cloned().fold(0.0, f64::max);
        assert!(worst_held > 0.3, "the held attitude puts the pad {worst_held:.2} m off at worst");
        // Every frame but the last 200 ms' was placed, in order, at its own capture time
        // and where the pad is.
        assert!(placed.len() >= 150 - 7, "{} placed", placed.len());
        assert!(placed.iter().zip(placed.iter().skip(1)).all(|(a, b)| a.time_us < b.time_us));
        for m in &placed {
            assert_eq!(m.vehicle.telemetry_age_us, 0);
            assert!(m.pad_in_ned().xy().norm() < 0.01, "at {} the pad placed {:?} off", m.time_us, m.pad_in_ned());
        }
        assert_eq!(queue.dropped(), 0);
        // The filter fed these sees a pad standing still.
        let mut filter = PadFilter::new(MotionModel::ConstantAcceleration, 3.0, 25.0, 6);
        for m in &placed {
            filter.update(m.time_us, &m.pad_in_ned(), 0.04);
        }
        let e = filter.predict_full(placed.last().unwrap().time_us).unwrap();
        assert!(e.vel.norm() < 0.05 && e.pos.norm() < 0.01, "{e:?}");
    }

    #[test]
    fn a_bundle_pose_whose_telemetry_never_comes_is_dropped() {
        let body_from_camera = Isometry3::identity();
        let mut queue = SightingQueue::new(0.05, 0.6);
        let mut track = VehicleTrack::default();
        track.push_attitude(0, 0.0, 0.0, 0.0);
        track.push_position(0, Vector3::new(0.0, 0.0, -4.0), Vector3::zeros());
        // The link goes silent: frames keep coming (from 0.1 s on, past the 50 ms that
        // are used at once), their poses wait, then go.
        let mut placed = 0;
        for frame in 3..=32u64 {
            placed += queue.place(Some(rocking_sighting(frame * 33_333, &body_from_camera)), frame * 33_333, &track, &body_from_camera).len();
        }
        assert_eq!(placed, 0);
        assert_eq!(queue.delayed(), 30);
        // Those captured more than 0.6 s before the last frame (1.07 s): 0.1-0.43 s.
        assert_eq!(queue.dropped(), 11, "poses older than 0.6 s dropped");
        // The telemetry comes after all: the poses still young enough are placed, in
        // order, where the pad is.
        for t in (0..=1_100_000u64).step_by(10_000) {
            track.push_attitude(t, 0.0, rocking_pitch(t), 0.0);
            track.push_position(t, Vector3::new(0.0, 0.0, -4.0), Vector3::zeros());
        }
        let now = 33 * 33_333;
        let late = queue.place(None, now, &track, &body_from_camera);
        assert_eq!(late.len() as u64 + queue.dropped(), 30);
        assert!(!late.is_empty() && late.iter().all(|m| now - m.time_us <= 600_000 && m.pad_in_ned().xy().norm() < 0.01), "{late:?}");
    }

    #[test]
    fn past_the_acceleration_horizon_the_uncertainty_grows_with_the_velocitys_only() {
        let mut f = filter(MotionModel::ConstantAcceleration);
        let last = feed(&mut f, |t| Vector2::new(2.0 * t, 0.0), 5.0, 0.02);
        let at = |s: f64| f.predict_ahead(last + (s * 1e6) as u64, 1.0).unwrap();
        // Linear in the time past the horizon: equal steps add about equal sigma.
        let (s3, s5, s7) = (at(3.0).pos_sigma_m, at(5.0).pos_sigma_m, at(7.0).pos_sigma_m);
        assert!(((s7 - s5) - (s5 - s3)).abs() < 0.1 * (s5 - s3), "{s3} {s5} {s7}");
        assert!(s7 < f.predict_full(last + 7_000_000).unwrap().pos_sigma_m / 3.0);
        assert!((at(4.0).since_measurement_s - 4.0).abs() < 1e-6);
    }
}
