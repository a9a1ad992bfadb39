//! The paper's PID on one horizontal axis: position error in, velocity effort out, with
//! an integral limit, a low-passed derivative and an output limit. Time comes from the
//! caller (frame capture times).

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PidGains {
    pub kp: f64,
    pub ki: f64,
    pub kd: f64,
    pub integral_limit: f64,
    pub derivative_cutoff_hz: f64,
    pub output_limit: f64,
}

#[derive(Debug, Clone, Default)]
pub struct Pid {
    integral: f64,
    last_error: Option<f64>,
    derivative: f64,
}

impl Pid {
    pub fn reset(&mut self) {
        *self = Self::default();
    }

    pub fn update(&mut self, g: &PidGains, error: f64, dt: f64) -> f64 {
        let dt = dt.max(1e-4);
        if g.ki > 0.0 {
            let limit = g.integral_limit / g.ki;
            self.integral = (self.integral + error * dt).clamp(-limit, limit);
        }
        if let Some(last) = self.last_error {
            let raw = (error - last) / dt;
            let alpha = dt / (dt + 1.0 / (std::f64::consts::TAU * g.derivative_cutoff_hz));
            self.derivative += (raw - self.derivative) * alpha;
        }
        self.last_error = Some(error);
        (g.kp * error + g.ki * self.integral + g.kd * self.derivative).clamp(-g.output_limit, g.output_limit)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const G: PidGains = PidGains { kp: 0.5, ki: 0.0015, kd: 0.05, integral_limit: 1.0, derivative_cutoff_hz: 5.0, output_limit: 5.0 };

    #[test]
    fn proportional_dominates_and_output_is_limited() {
        let mut pid = Pid::default();
        let v = pid.update(&G, 2.0, 1.0 / 30.0);
        assert!((v - 1.0).abs() < 0.01, "{v}");
        let mut pid = Pid::default();
        assert_eq!(pid.update(&G, 100.0, 0.033), 5.0);
    }

    #[test]
    fn integral_is_bounded() {
        let mut pid = Pid::default();
        let mut v = 0.0;
        for _ in 0..1_000_000 {
            v = pid.update(&PidGains { kp: 0.0, kd: 0.0, ..G }, 1.0, 0.1);
        }
        assert!((v - 1.0).abs() < 1e-9, "{v}");
    }

    #[test]
    fn derivative_reacts_to_change_and_is_filtered() {
        let mut pid = Pid::default();
        let g = PidGains { kp: 0.0, ki: 0.0, ..G };
        pid.update(&g, 0.0, 0.033);
        let first = pid.update(&g, 1.0, 0.033);
        let raw = 0.05 / 0.033;
        assert!(first > 0.0 && first < raw, "{first} vs unfiltered {raw}");
    }
}
