//! The vehicle's shortfall against the velocity the agent commands, trimmed out. An
//! autopilot holds its drag at speed with its velocity loop's slow integrator (PX4's
//! MPC_XY_VEL_I_ACC 0.4 against MPC_XY_VEL_P_ACC 1.8: a 4.5 s time constant), so
//! behind an 8 m/s platform the vehicle flies 0.3-0.4 m/s short of the command for
//! seconds at a time, and the last metre of the descent drifts back over the deck
//! while the agent sees the error and asks for more. The trim integrates the
//! shortfall (the command of the frame before against the velocity now) and adds it.

use nalgebra::Vector2;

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

#[cfg(test)]
mod tests {
    use super::*;

    const FRAME_US: u64 = 33_333;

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
