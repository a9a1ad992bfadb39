//! What the agent reports over MAVLink besides its setpoints, so that the rig's
//! reviews can read it back: NAMED_VALUE_FLOAT `stage` carries the mission stage as
//! its index in `STAGES`, `detected` 1 or 0 per frame.

/// NAMED_VALUE_FLOAT name of the mission stage.
pub const STAGE_VALUE: &str = "stage";

/// NAMED_VALUE_FLOAT name of the count of landings the agent abandoned so far (its
/// landing gate failed below the commit height and it climbed away).
pub const ABORTS_VALUE: &str = "aborts";

/// The mission stages, by code.
pub const STAGES: [&str; 14] = [
    "WAIT_VEHICLE",
    "PRESTREAM",
    "ARMING",
    "OFFBOARD",
    "CLIMB",
    "SEARCH",
    "FOLLOW",
    "APPROACH",
    "DESCEND",
    "COMMIT",
    "LOST",
    "TOUCHDOWN",
    "LANDED",
    "SAFE_END",
];

/// A stage's name from its code ("?" for a code no stage has).
pub fn stage_name(code: f64) -> &'static str {
    if code.is_finite() && code >= 0.0 {
        STAGES.get(code.round() as usize).copied().unwrap_or("?")
    } else {
        "?"
    }
}
