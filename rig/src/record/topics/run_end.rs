//! `/run/end`: how the run ended, the last message of a finished run.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::Payload;
pub use crate::landing::LandingRule;
pub use crate::run::end::EndCause;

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
    /// Where the flight's wall-clock time went and the CPU each process used
    /// (information only, not a metric: it depends on the machine).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub flight_profile: Option<FlightProfile>,
    /// Each direction of each MAVLink leg the router carried: sent, delivered,
    /// dropped, corrupted, delayed (empty in records from before it was written).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub links: Vec<super::LinkCounts>,
}

/// Where a flight's wall-clock time went, and the CPU each process used.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FlightProfile {
    /// Wall seconds in the vehicle side's steps: the built-in vehicle's physics and
    /// flight stack, or the rig's simulator-link work with PX4's own turn in lockstep.
    pub vehicle_s: f64,
    /// Wall seconds waiting for the agent's answers and the MAVLink they name.
    pub agent_wait_s: f64,
    /// Wall seconds waiting for the camera thread's frames.
    pub camera_wait_s: f64,
    /// Wall seconds asleep to keep to the wall clock (`--realtime`).
    pub paced_s: f64,
    /// The rest of the flight: the loop's own work (recording, truth, frames out).
    pub loop_s: f64,
    /// CPU seconds of the rig (all its threads) during the flight.
    pub rig_cpu_s: Option<f64>,
    /// CPU seconds of the agent process from its start to the flight's end (an agent
    /// that exited by itself: to its last whole simulated second).
    pub agent_cpu_s: Option<f64>,
    /// CPU seconds of PX4 SITL from its start to the flight's end (px4-sitl only).
    pub vehicle_cpu_s: Option<f64>,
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
            flight_profile: None,
            links: Vec::new(),
        }
    }
}

impl EndCause {
    /// The cause as the record spells it (`duration_reached`, ...).
    pub fn name(self) -> String {
        serde_json::to_value(self).ok().and_then(|v| v.as_str().map(str::to_string)).unwrap_or_default()
    }
}
