//! `/faults`: when each of the scenario's faults started and ended, with its
//! parameters; and the types `/mavlink` and `/run/end` use to say what the link faults
//! did.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::{Party, Payload};

/// A fault of the scenario starting or ending
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FaultEvent {
    /// Simulated seconds.
    pub time_s: f64,
    /// The fault's place in the scenario's `[[faults]]` (from 0).
    pub index: usize,
    /// `start` or `end`.
    pub event: FaultPhase,
    /// The fault's kind (`loss`, `camera_freeze`, ...).
    pub kind: String,
    /// What it acts on (`agent->vehicle`, `camera`, ...).
    pub target: String,
    /// Its parameters as the scenario gave them.
    #[schemars(with = "serde_json::Map<String, serde_json::Value>")]
    pub params: serde_json::Value,
    /// Why it started now: `at 5 s`, or the trigger that fired.
    pub reason: String,
}

impl Payload for FaultEvent {
    const SCHEMA: &'static str = "rig.FaultEvent";
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum FaultPhase {
    Start,
    End,
}

/// What a link's faults did to one message.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum LinkOutcome {
    /// Delivered (maybe late, maybe more than once).
    Delivered,
    /// Never delivered: lost, in an outage, or the bandwidth cap's queue was full.
    Dropped,
    /// Delivered with a bit flipped: the receiver's MAVLink CRC refuses it.
    Corrupted,
}

/// What the link faults of a message's leg and direction did to it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LinkFate {
    pub outcome: LinkOutcome,
    /// The faults (their `[[faults]]` index) that acted on it.
    pub faults: Vec<usize>,
    /// Simulated seconds at which each copy reached the receiver (two with a
    /// duplicate; none when dropped).
    pub delivered_time_s: Vec<f64>,
}

/// One direction of a MAVLink leg: what the router carried and what faults did.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct LinkCounts {
    pub source: Option<Party>,
    pub destination: Option<Party>,
    /// Messages the router took from the source.
    pub sent: u64,
    /// Messages that reached the destination intact (a duplicate counts once more).
    pub delivered: u64,
    /// Messages never delivered intact: lost, in an outage, refused by a full
    /// bandwidth queue, or corrupted (those are in `corrupted` too).
    pub dropped: u64,
    /// Messages delivered with a bit flipped, which the receiver's CRC refuses.
    pub corrupted: u64,
    /// Messages delivered later than they were sent (latency, reordering, a queue).
    pub delayed: u64,
    /// Extra copies delivered of messages delivered intact.
    pub duplicated: u64,
    /// Messages sent before the destination was known (the agent not heard yet), so
    /// with nowhere to go.
    pub before_peer: u64,
}
