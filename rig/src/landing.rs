//! What counts as a landing on the pad, and which rule a run is judged by.
//!
//! The rig's own world carries a vehicle that lands on the deck with the platform, so
//! "still on the pad at the end" (`resting_on_pad`) says it landed. A vehicle flying
//! in another simulator (the `attach` backend) is not carried: the pad drives on from
//! under it, and that rule can never hold. There a landing is a touchdown on the pad
//! followed by disarming there (`disarmed_on_pad`).
//!
//! The same function judges the flight as it ends (`FlightReport`) and the record
//! afterwards (`rig eval`), on the same truth samples, so the two agree.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

/// Which rule decided `landed_on_pad`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LandingRule {
    /// The last touchdown on the pad, no crash, and the feet still on the pad in the
    /// last truth sample (the rig's world carries the vehicle with the pad).
    RestingOnPad,
    /// The last touchdown on the pad came while armed, no crash, and the first disarmed
    /// truth sample after it still has feet on the pad, with no touchdown on the
    /// ground in between (a vehicle in another simulator, which the pad does not carry).
    DisarmedOnPad,
}

impl LandingRule {
    /// The rule a vehicle side is judged by: `attach` flies in its own simulator, every
    /// other side in the rig's world.
    pub fn of_backend(backend: &str) -> Self {
        if backend == "attach" {
            Self::DisarmedOnPad
        } else {
            Self::RestingOnPad
        }
    }

    /// The rule as the record spells it (`resting_on_pad`, `disarmed_on_pad`).
    pub fn name(self) -> &'static str {
        match self {
            Self::RestingOnPad => "resting_on_pad",
            Self::DisarmedOnPad => "disarmed_on_pad",
        }
    }
}

/// What the rule reads of one `/truth/state` sample.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandingSample {
    pub time_s: f64,
    pub armed: bool,
    pub feet_on_pad: u8,
}

impl From<&crate::record::topics::TruthState> for LandingSample {
    fn from(s: &crate::record::topics::TruthState) -> Self {
        Self { time_s: s.time_s, armed: s.armed, feet_on_pad: s.feet_on_pad }
    }
}

/// One touchdown, in the order they happened.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LandingTouchdown {
    pub time_s: f64,
    pub on_pad: bool,
}

/// Below a step (4 ms) and far above the rounding of a time written to the record and
/// read back: a sample this close to a touchdown counts as at it.
const SAME_TIME_S: f64 = 1e-6;

/// Whether the flight landed on the pad by `rule`. `touchdowns` in the order they
/// happened, `samples` in time order.
pub fn landed_on_pad(rule: LandingRule, touchdowns: &[LandingTouchdown], samples: &[LandingSample], crashed: bool) -> bool {
    let Some(last_on_pad) = touchdowns.iter().rposition(|t| t.on_pad) else { return false };
    if crashed {
        return false;
    }
    let touchdown_s = touchdowns[last_on_pad].time_s;
    match rule {
        LandingRule::RestingOnPad => samples.last().is_some_and(|s| s.feet_on_pad > 0),
        LandingRule::DisarmedOnPad => {
            // Armed when it touched down: a deck driving under a vehicle parked on the
            // ground is no landing.
            let armed_before = samples.iter().rfind(|s| s.time_s < touchdown_s - SAME_TIME_S).is_some_and(|s| s.armed);
            let Some(disarmed) = samples.iter().find(|s| s.time_s >= touchdown_s - SAME_TIME_S && !s.armed) else { return false };
            // Touchdowns after the last one on the pad are on the ground.
            let ground_between = touchdowns[last_on_pad + 1..].iter().any(|t| t.time_s <= disarmed.time_s + SAME_TIME_S);
            armed_before && disarmed.feet_on_pad > 0 && !ground_between
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Truth every 20 ms from 0 to `end_s`: armed from `armed_s` until `disarmed_s`,
    /// feet on the pad from `on_pad_s` until `off_pad_s`.
    fn truth(end_s: f64, armed: (f64, f64), on_pad: (f64, f64)) -> Vec<LandingSample> {
        (0..=(end_s / 0.02).round() as u32)
            .map(|i| {
                let t = f64::from(i) * 0.02;
                LandingSample { time_s: t, armed: t >= armed.0 && t < armed.1, feet_on_pad: if t >= on_pad.0 && t < on_pad.1 { 4 } else { 0 } }
            })
            .collect()
    }

    fn pad(time_s: f64) -> LandingTouchdown {
        LandingTouchdown { time_s, on_pad: true }
    }

    fn ground(time_s: f64) -> LandingTouchdown {
        LandingTouchdown { time_s, on_pad: false }
    }

    #[test]
    fn the_rule_follows_the_backend() {
        assert_eq!(LandingRule::of_backend("attach"), LandingRule::DisarmedOnPad);
        for other in ["builtin", "px4-sitl", "pixhawk"] {
            assert_eq!(LandingRule::of_backend(other), LandingRule::RestingOnPad);
        }
        assert_eq!(serde_json::to_value(LandingRule::DisarmedOnPad).unwrap(), "disarmed_on_pad");
        assert_eq!(serde_json::to_value(LandingRule::RestingOnPad).unwrap(), LandingRule::RestingOnPad.name());
    }

    #[test]
    fn resting_on_pad_carried_to_the_end() {
        // Touchdown at 10 s, disarmed at 11 s, carried by the deck to the end.
        let samples = truth(20.0, (2.0, 11.0), (10.0, 99.0));
        assert!(landed_on_pad(LandingRule::RestingOnPad, &[pad(10.0)], &samples, false));
        assert!(landed_on_pad(LandingRule::DisarmedOnPad, &[pad(10.0)], &samples, false));
        assert!(!landed_on_pad(LandingRule::RestingOnPad, &[pad(10.0)], &samples, true), "a crash is no landing");
        assert!(!landed_on_pad(LandingRule::RestingOnPad, &[ground(10.0)], &samples, false), "no touchdown on the pad");
    }

    #[test]
    fn disarmed_on_pad_when_the_pad_drives_on_from_under_it() {
        // Another simulator: the vehicle stays where it touched down, the pad leaves
        // it at 13 s, after the disarm at 11 s.
        let samples = truth(20.0, (2.0, 11.0), (10.0, 13.0));
        assert!(!landed_on_pad(LandingRule::RestingOnPad, &[pad(10.0)], &samples, false), "off the pad at the end");
        assert!(landed_on_pad(LandingRule::DisarmedOnPad, &[pad(10.0)], &samples, false));
        // Its ground touchdown as the pad slid away came after the disarm.
        assert!(landed_on_pad(LandingRule::DisarmedOnPad, &[pad(10.0), ground(13.0)], &samples, false));
        assert!(!landed_on_pad(LandingRule::DisarmedOnPad, &[pad(10.0)], &samples, true), "a crash is no landing");
    }

    #[test]
    fn a_disarm_off_the_pad_is_no_landing() {
        // It touched the pad at 10 s, slid off at 10.5 s and disarmed at 11 s.
        let samples = truth(20.0, (2.0, 11.0), (10.0, 10.5));
        assert!(!landed_on_pad(LandingRule::DisarmedOnPad, &[pad(10.0)], &samples, false));
        // Never disarmed: no landing either.
        let armed = truth(20.0, (2.0, 99.0), (10.0, 99.0));
        assert!(!landed_on_pad(LandingRule::DisarmedOnPad, &[pad(10.0)], &armed, false));
    }

    #[test]
    fn a_ground_touchdown_before_the_disarm_is_no_landing() {
        // Touched the pad at 10 s, bounced onto the ground at 10.4 s and disarmed at
        // 11 s, when the deck happened to be under it again.
        let samples = truth(20.0, (2.0, 11.0), (10.0, 99.0));
        assert!(!landed_on_pad(LandingRule::DisarmedOnPad, &[pad(10.0), ground(10.4)], &samples, false));
        // The landing is the last touchdown on the pad: a ground touchdown before it
        // does not count.
        assert!(landed_on_pad(LandingRule::DisarmedOnPad, &[ground(6.0), pad(10.0)], &samples, false));
    }

    #[test]
    fn a_deck_driving_under_a_parked_vehicle_is_no_landing() {
        // Never armed; the pad slides under it at 5 s.
        let samples = truth(20.0, (99.0, 99.0), (5.0, 99.0));
        assert!(!landed_on_pad(LandingRule::DisarmedOnPad, &[pad(5.0)], &samples, false));
    }
}
