//! `/run/end`: how the run ended, the last message of a finished run.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::Payload;
pub use crate::landing::LandingRule;
pub use crate::run::lockstep::EndCause;

/// How the run ended: the last message of a finished run
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct RunEnd {
    /// Simulated seconds at the end.
    pub time_s: f64,
    /// Why it ended (see the README's end causes).
    pub cause: EndCause,
    /// The end in words, for people.
    pub detail: String,
    /// The agent's exit status, when it exited by itself.
    pub agent_exit_code: Option<i32>,
    /// Frames the rig sent the agent.
    #[serde(default)]
    pub frames_sent: u64,
    /// Frames the frame stream's queue had no room for.
    #[serde(default)]
    pub frames_dropped: u64,
    /// Frames the agent did not answer in time.
    #[serde(default)]
    pub lockstep_timeouts: u64,
    /// Wall-clock seconds of the flight (information only, not a metric).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flight_wall_s: Option<f64>,
    /// Wall-clock seconds of the whole run, record opened to run ended (the JUnit
    /// time; absent in records from before it was written).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub wall_s: Option<f64>,
    /// Which vehicle side flew: builtin, px4-sitl, pixhawk, attach.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub backend: Option<String>,
    /// The rule `landed_on_pad` is judged by, chosen by the backend: `resting_on_pad`
    /// (still on the pad at the end, the rig's world) or `disarmed_on_pad` (touched
    /// down on the pad and disarmed there, a vehicle in another simulator); absent in
    /// records from before it was written (the backend's rule then).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub landing_rule: Option<LandingRule>,
    /// The simulator link's figures (px4-sitl, pixhawk, `rig hil`): messages each way,
    /// overruns of the wall-clock pacing, serial link load; null for the other sides.
    #[serde(default)]
    #[schemars(with = "Option<serde_json::Map<String, serde_json::Value>>")]
    pub hil: Option<serde_json::Value>,
}

impl Payload for RunEnd {
    const SCHEMA: &'static str = "rig.RunEnd";
}

impl RunEnd {
    /// The end of a run the rig itself could not go on with.
    pub fn rig_error(time_ns: u64, message: &str) -> Self {
        Self {
            time_s: time_ns as f64 * 1e-9,
            cause: EndCause::RigError,
            detail: message.to_string(),
            agent_exit_code: None,
            frames_sent: 0,
            frames_dropped: 0,
            lockstep_timeouts: 0,
            flight_wall_s: None,
            wall_s: None,
            backend: None,
            landing_rule: None,
            hil: None,
        }
    }
}

impl EndCause {
    /// The cause as the record spells it (`duration_reached`, ...).
    pub fn name(self) -> String {
        serde_json::to_value(self).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
    }
}
