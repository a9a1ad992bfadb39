//! The agent's own sense of touchdown in the final descent: it still commands the
//! descent, and the vehicle has stopped sinking. On a platform faster than PX4's
//! LNDMC_XY_VEL_MAX the autopilot's land detector never fires, and an armed vehicle on
//! the deck of a fast platform slides back: its thrust, tilted into the airflow, takes
//! its weight off the feet, so friction cannot hold it against its drag (8 m/s: 0.13 m
//! and 0.4 m/s backwards in the 0.45 s the first sense took, then off the deck's rear
//! edge once disarmed).

/// Sinking slower than this (m/s down) is not sinking.
const SINK_MPS: f64 = 0.15;
/// A vehicle that was seen sinking in this descent and stops is on the deck once it has
/// stopped this long: contact stops it within a telemetry sample or two, and nothing in
/// the air stops a commanded descent for three samples of 30 Hz telemetry.
const HOLD_AFTER_SINKING_US: u64 = 100_000;
/// One that was never seen sinking (the descent began at the deck, or the telemetry
/// came late) waits longer: the descent it was just told may not have started yet.
const HOLD_UNSUNK_US: u64 = 300_000;

/// Fed each frame of the final descent; reset when the descent begins.
#[derive(Debug, Clone, Copy, Default)]
pub struct TouchdownSense {
    sank: bool,
    still_since_us: Option<u64>,
}

impl TouchdownSense {
    /// Whether the vehicle, sinking at `down_mps` (NED, positive down; `None` without
    /// telemetry, taken as sinking) at `now`, has come to rest on a surface.
    pub fn on_deck(&mut self, down_mps: Option<f64>, now_us: u64) -> bool {
        if down_mps.is_none_or(|v| v > SINK_MPS) {
            self.sank = true;
            self.still_since_us = None;
            return false;
        }
        let since = *self.still_since_us.get_or_insert(now_us);
        let hold = if self.sank { HOLD_AFTER_SINKING_US } else { HOLD_UNSUNK_US };
        now_us.saturating_sub(since) >= hold
    }

    /// Whether the vehicle is sinking now, as `on_deck` last judged it.
    pub fn sinking(&self) -> bool {
        self.still_since_us.is_none()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const SAMPLE_US: u64 = 33_333;

    #[test]
    fn a_descent_that_stops_is_a_touchdown_a_tenth_of_a_second_later() {
        let mut sense = TouchdownSense::default();
        for k in 0..10 {
            assert!(!sense.on_deck(Some(0.5), k * SAMPLE_US));
        }
        let stop = 10 * SAMPLE_US;
        let felt = (0..20).map(|k| stop + k * SAMPLE_US).find(|&t| sense.on_deck(Some(0.02), t)).unwrap();
        assert!(felt - stop >= HOLD_AFTER_SINKING_US && felt - stop < HOLD_AFTER_SINKING_US + SAMPLE_US, "felt {} us after the stop", felt - stop);
    }

    #[test]
    fn a_descent_not_yet_begun_waits_longer_and_a_sink_between_restarts_the_wait() {
        let mut sense = TouchdownSense::default();
        assert!(!sense.on_deck(Some(0.0), 0));
        assert!(!sense.on_deck(Some(0.0), HOLD_AFTER_SINKING_US + SAMPLE_US), "not seen sinking yet: the longer hold");
        assert!(!sense.on_deck(Some(0.4), HOLD_UNSUNK_US - SAMPLE_US));
        assert!(sense.sinking());
        assert!(!sense.on_deck(Some(0.1), HOLD_UNSUNK_US));
        assert!(!sense.sinking());
        assert!(sense.on_deck(Some(0.1), HOLD_UNSUNK_US + HOLD_AFTER_SINKING_US));
    }

    #[test]
    fn without_telemetry_the_vehicle_counts_as_sinking() {
        let mut sense = TouchdownSense::default();
        for k in 0..30 {
            assert!(!sense.on_deck(None, k * SAMPLE_US));
        }
    }
}
