//! What the built-in flight stack's estimator knows of its position, in PX4's terms:
//! whether the GPS has a fix, and whether the position is still valid. PX4's EKF2
//! dead-reckons for EKF2_NOAID_TOUT after its last horizontal aiding (here, the GPS)
//! is gone; then local and global position are invalid, and every mode that needs
//! them falls back (`Autopilot`'s failsafe: Descend). The built-in flies on the truth,
//! so a lost fix changes what it reports and what it may do, not where it thinks it
//! is. No I/O.

/// The GPS fix and the position's validity, on simulated time.
#[derive(Debug, Clone, Default)]
pub struct Navigation {
    /// Since when the GPS has had no fix.
    gps_lost_at_us: Option<u64>,
}

impl Navigation {
    /// The receiver loses its fix (`lost`) or has it again, at `now_us`.
    pub fn set_gps_lost(&mut self, lost: bool, now_us: u64) {
        self.gps_lost_at_us = match (lost, self.gps_lost_at_us) {
            (true, Some(since)) => Some(since),
            (true, None) => Some(now_us),
            (false, _) => None,
        };
    }

    pub fn has_gps_fix(&self) -> bool {
        self.gps_lost_at_us.is_none()
    }

    /// Whether the estimator still has a position: with a fix, or dead-reckoning for
    /// less than `no_aid_timeout_s` since the fix went.
    pub fn position_valid(&self, now_us: u64, no_aid_timeout_s: f64) -> bool {
        self.gps_lost_at_us.is_none_or(|since| (now_us.saturating_sub(since) as f64) * 1e-6 < no_aid_timeout_s)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_position_outlives_the_fix_by_the_no_aid_timeout() {
        let mut n = Navigation::default();
        assert!(n.has_gps_fix() && n.position_valid(0, 5.0));
        n.set_gps_lost(true, 10_000_000);
        n.set_gps_lost(true, 12_000_000);
        assert!(!n.has_gps_fix(), "no fix from 10 s");
        assert!(n.position_valid(14_999_999, 5.0), "dead-reckoning");
        assert!(!n.position_valid(15_000_000, 5.0), "5 s after the fix went, not after the second call");
        n.set_gps_lost(false, 20_000_000);
        assert!(n.has_gps_fix() && n.position_valid(20_000_000, 5.0));
    }
}
