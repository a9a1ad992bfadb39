//! The vehicle's shortfall against the velocity the agent commands, trimmed out. An
//! autopilot holds its drag at speed with its velocity loop's slow integrator (PX4's
//! MPC_XY_VEL_I_ACC 0.4 against MPC_XY_VEL_P_ACC 1.8: a 4.5 s time constant), so
//! behind an 8 m/s platform the vehicle flies 0.3-0.4 m/s short of the command for
//! seconds at a time, and the last metre of the descent drifts back over the deck
//! while the agent sees the error and asks for more. The trim integrates the
//! shortfall (the command of the frame before against the velocity now) and adds it;
//! `ShortfallFeedback` adds the shortfall, low-passed, at a gain, which meets a gust's
//! change in drag within a fraction of a second instead of over the trim's time
//! constant.

use std::collections::VecDeque;

use nalgebra::Vector2;

use super::low_pass_share;
use crate::config::GuidanceConfig;
use crate::estimate::VehicleSample;

#[derive(Debug, Clone, Copy, Default)]
pub struct VelocityTrim {
    trim: Vector2<f64>,
    /// The command (local NED, before the trim) the previous frame sent, and when.
    last_command: Option<(u64, Vector2<f64>)>,
}

/// A command older than this is no longer the one the vehicle is flying (a frame in
/// between sent none from guidance).
const COMMAND_STALE_US: u64 = 100_000;

impl VelocityTrim {
    /// Take in the vehicle's velocity at `now_us` against the command sent before it,
    /// remember `command` (this frame's, untrimmed), and return the trim to add to it.
    /// It does not grow while `may_grow` is false (the command is at its speed limit)
    /// and never past `max_mps`.
    pub fn update(&mut self, now_us: u64, tau_s: f64, max_mps: f64, vehicle_vel: &Vector2<f64>, command: &Vector2<f64>, may_grow: bool) -> Vector2<f64> {
        if tau_s <= 0.0 {
            return Vector2::zeros();
        }
        if let Some((then_us, last)) = self.last_command {
            let elapsed_us = now_us.saturating_sub(then_us);
            if elapsed_us > 0 && elapsed_us <= COMMAND_STALE_US && may_grow {
                self.trim += (last - vehicle_vel) * (elapsed_us as f64 * 1e-6 / tau_s);
                self.trim = self.trim.cap_magnitude(max_mps);
            }
        }
        self.last_command = Some((now_us, *command));
        self.trim
    }

    pub fn trim(&self) -> Vector2<f64> {
        self.trim
    }
}

/// Whether the vehicle's velocity is too old to feed back (more than
/// `velocity_shortfall_max_telemetry_age_s`): a velocity that late in the loop sets the
/// vehicle swinging about the pad.
fn too_late_to_feed_back(g: &GuidanceConfig, vehicle: &VehicleSample) -> bool {
    vehicle.telemetry_age_us as f64 * 1e-6 > g.velocity_shortfall_max_telemetry_age_s
}

/// The shortfall (the command against the vehicle's velocity), low-passed and fed back
/// at a gain: the vehicle's velocity loop made 1 + gain times as stiff against a
/// steady shortfall. The low-pass keeps it stable on a vehicle that flies its setpoint
/// at once, where the shortfall is only the command's own change: fed back
/// unfiltered at a gain over 1, each frame would undo the last one more than in full.
/// Velocity from late telemetry is not fed back: 200 ms of link latency in the loop
/// set the vehicle swinging a metre about the pad (`faults-agent-link-loss`).
#[derive(Debug, Clone, Default)]
pub struct ShortfallFeedback {
    low_passed: Vector2<f64>,
    last_us: Option<u64>,
    /// The commands of the last `velocity_shortfall_lag_s` and a frame (time, local NED).
    commands: VecDeque<(u64, Vector2<f64>)>,
}

impl ShortfallFeedback {
    /// This frame's feedback (to add to `command`, local NED), at most
    /// `velocity_trim_max_mps`: the command of `shortfall_lag_s` ago against the
    /// vehicle's velocity now. Late telemetry, or a gap of more than a frame or two
    /// without guidance, starts the low-pass afresh.
    pub fn update(&mut self, g: &GuidanceConfig, now_us: u64, vehicle: &VehicleSample, command: &Vector2<f64>, platform_speed_mps: f64) -> Vector2<f64> {
        let late = too_late_to_feed_back(g, vehicle);
        if g.velocity_shortfall_gain <= 0.0 || late {
            *self = Self::default();
            return Vector2::zeros();
        }
        let elapsed_us = self.last_us.map(|then| now_us.saturating_sub(then));
        let fresh = !matches!(elapsed_us, Some(e) if e <= COMMAND_STALE_US);
        if fresh {
            // Afresh: the commands before the gap are not what the vehicle flies.
            self.low_passed = Vector2::zeros();
            self.commands.clear();
        }
        let lag_us = (shortfall_lag_s(g, platform_speed_mps) * 1e6) as u64;
        self.commands.push_back((now_us, *command));
        while self.commands.get(1).is_some_and(|&(t, _)| t + lag_us <= now_us) {
            self.commands.pop_front();
        }
        if !fresh {
            let dt = elapsed_us.unwrap_or(0) as f64 * 1e-6;
            let shortfall = command_at(&self.commands, now_us.saturating_sub(lag_us)) - vehicle.vel_in_ned.xy();
            self.low_passed += (shortfall - self.low_passed) * low_pass_share(dt, g.velocity_shortfall_tau_s);
        }
        self.last_us = Some(now_us);
        (self.low_passed * g.velocity_shortfall_gain).cap_magnitude(g.velocity_trim_max_mps)
    }
}

/// How long ago the command the shortfall is measured against was sent (s): the
/// configured lag on a still platform, fading to none at `velocity_shortfall_lag_until_mps`.
fn shortfall_lag_s(g: &GuidanceConfig, platform_speed_mps: f64) -> f64 {
    let until = g.velocity_shortfall_lag_until_mps;
    let slow = if until > 0.0 { (1.0 - platform_speed_mps / until).clamp(0.0, 1.0) } else { 1.0 };
    g.velocity_shortfall_lag_s * slow
}

/// The command in force at `time_us` (held between frames), the oldest kept before them.
fn command_at(commands: &VecDeque<(u64, Vector2<f64>)>, time_us: u64) -> Vector2<f64> {
    let after = commands.partition_point(|&(t, _)| t <= time_us);
    commands.get(after.saturating_sub(1)).map_or_else(Vector2::zeros, |&(_, c)| c)
}

/// The acceleration the vehicle's velocity model does not explain, taken out of the
/// setpoint (`disturbance_tau_s`). The model: the velocity closes on the setpoint sent
/// with `vehicle_velocity_tau_s`, `dv/dt = (sent - v) / tau + d`; `d` is estimated from
/// successive velocities and low-passed, and `-tau * d` added to the next setpoint
/// cancels it in that model. A step in the command, followed as the model says, moves
/// no estimate, where the shortfall would answer it; a gust's drag does.
#[derive(Debug, Clone, Copy, Default)]
pub struct DisturbanceObserver {
    estimate: Vector2<f64>,
    /// The vehicle's velocity at the last frame and the setpoint (local NED, all
    /// compensation in, after the speed limit) sent then.
    last: Option<(u64, Vector2<f64>, Vector2<f64>)>,
}

impl DisturbanceObserver {
    /// The compensation to add to this frame's command, from the vehicle's velocity now
    /// against the setpoint sent last frame (see `sent`). Telemetry later than the
    /// shortfall's limit (`velocity_shortfall_max_telemetry_age_s`) or a gap starts the
    /// estimate afresh.
    pub fn update(&mut self, g: &GuidanceConfig, now_us: u64, vehicle: &VehicleSample) -> Vector2<f64> {
        let late = too_late_to_feed_back(g, vehicle);
        if g.disturbance_tau_s <= 0.0 || late {
            *self = Self::default();
            return Vector2::zeros();
        }
        let vel = vehicle.vel_in_ned.xy();
        match self.last {
            Some((then_us, last_vel, sent)) if now_us > then_us && now_us - then_us <= COMMAND_STALE_US => {
                let dt = (now_us - then_us) as f64 * 1e-6;
                let unexplained = (vel - last_vel) / dt - (sent - last_vel) / g.vehicle_velocity_tau_s;
                self.estimate += (unexplained - self.estimate) * low_pass_share(dt, g.disturbance_tau_s);
            }
            Some((then_us, ..)) if now_us == then_us => {}
            _ => self.estimate = Vector2::zeros(),
        }
        // Until `sent` says what went out, this frame's velocity with no setpoint.
        self.last = Some((now_us, vel, vel));
        (-self.estimate * g.vehicle_velocity_tau_s).cap_magnitude(g.velocity_trim_max_mps)
    }

    /// The setpoint this frame sent (local NED), compensation and limit included.
    pub fn sent(&mut self, setpoint: &Vector2<f64>) {
        if let Some((_, _, sent)) = &mut self.last {
            *sent = *setpoint;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{UnitQuaternion, Vector3};

    fn vehicle(vel: &Vector2<f64>, telemetry_age_us: u64) -> VehicleSample {
        VehicleSample { time_us: 0, ned_from_body: UnitQuaternion::identity(), pos_in_ned: Vector3::zeros(), vel_in_ned: Vector3::new(vel.x, vel.y, 0.0), telemetry_age_us, local_from_agent_xy: Vector2::zeros() }
    }

    fn gain(gain: f64) -> GuidanceConfig {
        GuidanceConfig { velocity_shortfall_gain: gain, velocity_shortfall_tau_s: 0.3, velocity_trim_max_mps: 1.0, ..GuidanceConfig::default() }
    }

    const FRAME_US: u64 = 33_333;
    /// A platform fast enough that the shortfall's lag has faded out.
    const FAST: f64 = 8.0;

    /// A vehicle whose velocity goes a share of the way to the command each frame and
    /// loses `drag` m/s of it: a velocity loop without enough integral.
    fn fly(trim_tau_s: f64, seconds: f64) -> (Vector2<f64>, VelocityTrim) {
        let (mut trim, mut vel) = (VelocityTrim::default(), Vector2::zeros());
        let want = Vector2::new(8.0, 1.0);
        let drag = Vector2::new(0.4, 0.05);
        for k in 0..(seconds * 30.0) as u64 {
            let t = trim.update(k * FRAME_US, trim_tau_s, 1.0, &vel, &want, true);
            let sent = want + t;
            vel += (sent - drag - vel) * 0.2;
        }
        (vel, trim)
    }

    #[test]
    fn the_trim_takes_out_a_steady_shortfall_and_off_it_is_none() {
        let (vel, trim) = fly(1.0, 20.0);
        assert!((vel - Vector2::new(8.0, 1.0)).norm() < 0.01, "flies {vel:?}");
        assert!((trim.trim() - Vector2::new(0.4, 0.05)).norm() < 0.01, "trim {:?}", trim.trim());
        let (vel, trim) = fly(0.0, 20.0);
        assert!((vel.x - 7.6).abs() < 0.01 && trim.trim() == Vector2::zeros());
    }

    #[test]
    fn the_shortfall_fed_back_cuts_a_steady_one_by_one_plus_the_gain_and_is_capped() {
        let want = Vector2::new(8.0, 1.0);
        let drag = Vector2::new(0.4, 0.05);
        // A vehicle that goes a share of the way to its setpoint each frame, less drag.
        let fly = |g: f64| {
            let (mut feedback, mut vel) = (ShortfallFeedback::default(), Vector2::zeros());
            for k in 0..600 {
                let sent = want + feedback.update(&gain(g), k * FRAME_US, &vehicle(&vel, 0), &want, FAST);
                vel += (sent - drag - vel) * 0.2;
            }
            want - vel
        };
        assert!((fly(0.0) - drag).norm() < 1e-9);
        assert!((fly(1.0) - drag / 2.0).norm() < 1e-6, "short by {:?}", fly(1.0));
        assert!((fly(2.0) - drag / 3.0).norm() < 1e-6, "short by {:?}", fly(2.0));
        let mut capped = ShortfallFeedback::default();
        let mut out = Vector2::zeros();
        for k in 0..100 {
            out = capped.update(&gain(2.0), k * FRAME_US, &vehicle(&Vector2::zeros(), 0), &want, FAST);
        }
        assert!((out.norm() - 1.0).abs() < 1e-12 && out.x > 0.0, "{out:?}");
        // On telemetry older than the limit (0.1 s by default) there is none.
        let late = capped.update(&gain(2.0), 100 * FRAME_US, &vehicle(&Vector2::zeros(), 200_000), &want, FAST);
        assert_eq!(late, Vector2::zeros());
    }

    #[test]
    fn on_a_vehicle_that_flies_its_setpoint_at_once_the_feedback_dies_away() {
        // Each frame's shortfall is only the command's change; a step in the command
        // must not set the setpoints ringing.
        let mut feedback = ShortfallFeedback::default();
        let mut flown = Vector2::zeros();
        let mut sent = Vector2::zeros();
        for k in 0..150 {
            let want = if k < 10 { Vector2::zeros() } else { Vector2::new(3.0, 0.0) };
            sent = want + feedback.update(&gain(2.0), k * FRAME_US, &vehicle(&flown, 0), &want, FAST);
            flown = sent;
        }
        assert!((sent - Vector2::new(3.0, 0.0)).norm() < 1e-3, "still {sent:?} after 4.7 s");
    }

    #[test]
    fn on_a_slow_platform_the_shortfall_is_the_lagged_command_against_the_velocity() {
        let g = gain(2.0);
        assert_eq!(shortfall_lag_s(&g, 0.0), 0.5);
        assert!((shortfall_lag_s(&g, 1.5) - 0.25).abs() < 1e-12);
        assert_eq!(shortfall_lag_s(&g, 3.0), 0.0);
        assert_eq!(shortfall_lag_s(&GuidanceConfig { velocity_shortfall_lag_until_mps: 0.0, ..g.clone() }, 9.0), 0.5);
        // A velocity that follows the command 0.5 s late, short by `drag` (the
        // feedback itself left out of it): on a still platform a step in the command is
        // no shortfall and the drag is; behind a fast one the step counts in full.
        let drag = Vector2::new(0.3, 0.0);
        let frames_late = (0.5e6 / FRAME_US as f64).ceil() as u64;
        let want = |k: u64| if k < 120 { Vector2::zeros() } else { Vector2::new(2.0, 0.0) };
        let fly = |speed: f64| {
            let mut feedback = ShortfallFeedback::default();
            (0..240u64).map(|k| feedback.update(&g, k * FRAME_US, &vehicle(&(want(k.saturating_sub(frames_late)) - drag), 0), &want(k), speed)).collect::<Vec<_>>()
        };
        let answer = |extras: &[Vector2<f64>]| extras[120..150].iter().map(|e| (e - extras[119]).norm()).fold(0.0, f64::max);
        let (still, fast) = (fly(0.0), fly(FAST));
        assert!(answer(&still) < 1e-3, "a still platform answered the step with {} m/s", answer(&still));
        // Up to the cap (1 m/s) from the drag's 0.6.
        assert!(answer(&fast) > 0.39, "behind a fast platform the step is answered: {} m/s", answer(&fast));
        for extras in [&still, &fast] {
            assert!((extras[239] - drag * 2.0).norm() < 1e-3, "the drag is fed back at the gain: {:?}", extras[239]);
        }
    }

    /// A vehicle whose velocity closes on the setpoint sent with a 0.55 s time constant
    /// (the observer's model), pushed by `push(t)` m/s^2; the observer on or off.
    fn fly_observed(tau_s: f64, want: impl Fn(f64) -> Vector2<f64>, push: impl Fn(f64) -> Vector2<f64>) -> Vec<(Vector2<f64>, Vector2<f64>)> {
        let g = GuidanceConfig { disturbance_tau_s: tau_s, velocity_shortfall_gain: 0.0, ..GuidanceConfig::default() };
        let (mut observer, mut vel) = (DisturbanceObserver::default(), Vector2::zeros());
        let dt = FRAME_US as f64 * 1e-6;
        (0..300u64)
            .map(|k| {
                let t = k as f64 * dt;
                let command = want(t);
                let sent = command + observer.update(&g, k * FRAME_US, &vehicle(&vel, 0));
                observer.sent(&sent);
                vel += ((sent - vel) / g.vehicle_velocity_tau_s + push(t)) * dt;
                (vel, sent - command)
            })
            .collect()
    }

    #[test]
    fn the_observer_takes_out_a_steady_push_and_leaves_a_step_alone() {
        let want = |_| Vector2::new(8.0, 0.0);
        let drag = |_| Vector2::new(-0.8, 0.3);
        let (unobserved, _) = *fly_observed(0.0, want, drag).last().unwrap();
        assert!((unobserved - Vector2::new(7.56, 0.165)).norm() < 0.01, "without: {unobserved:?}");
        let (observed, compensation) = *fly_observed(0.3, want, drag).last().unwrap();
        assert!((observed - want(0.0)).norm() < 0.01, "flies {observed:?}");
        assert!((compensation - Vector2::new(0.44, -0.165)).norm() < 0.01, "{compensation:?}");
        // A step in the command, flown as the model says: nothing to take out.
        let step = |t: f64| if t < 1.0 { Vector2::zeros() } else { Vector2::new(3.0, -1.0) };
        let worst = fly_observed(0.3, step, |_| Vector2::zeros()).iter().map(|(_, c)| c.norm()).fold(0.0, f64::max);
        assert!(worst < 1e-9, "answered the step with {worst} m/s");
        // Late telemetry: none.
        let g = GuidanceConfig { disturbance_tau_s: 0.3, ..GuidanceConfig::default() };
        let mut observer = DisturbanceObserver::default();
        assert_eq!(observer.update(&g, 0, &vehicle(&Vector2::new(1.0, 0.0), 200_000)), Vector2::zeros());
    }

    #[test]
    fn the_trim_is_capped_holds_when_told_and_skips_a_stale_command() {
        let mut trim = VelocityTrim::default();
        let slow = Vector2::zeros();
        let want = Vector2::new(10.0, 0.0);
        for k in 0..300 {
            trim.update(k * FRAME_US, 0.5, 1.0, &slow, &want, true);
        }
        assert!((trim.trim().norm() - 1.0).abs() < 1e-9, "capped at 1 m/s: {:?}", trim.trim());
        let mut held = VelocityTrim::default();
        for k in 0..300 {
            held.update(k * FRAME_US, 0.5, 1.0, &slow, &want, false);
        }
        assert_eq!(held.trim(), Vector2::zeros());
        let mut gapped = VelocityTrim::default();
        gapped.update(0, 0.5, 1.0, &slow, &want, true);
        gapped.update(COMMAND_STALE_US + 1, 0.5, 1.0, &slow, &want, true);
        assert_eq!(gapped.trim(), Vector2::zeros(), "a command 0.1 s old is not the one flown");
    }
}
