//! `/mavlink`: every MAVLink message the rig carried.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::Payload;

/// A party to the rig's MAVLink traffic.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum Party {
    /// The agent under test (its API link).
    Agent,
    /// A ground station on the vehicle's GCS link.
    Gcs,
    /// The built-in vehicle, or an attached one.
    Vehicle,
    /// PX4 (px4-sitl, pixhawk): its API link, and its side of the simulator link.
    Px4,
    /// The rig's simulator on PX4's simulator link (px4-sitl, pixhawk).
    Simulator,
}

impl Party {
    pub fn name(self) -> &'static str {
        match self {
            Party::Agent => "agent",
            Party::Gcs => "gcs",
            Party::Vehicle => "vehicle",
            Party::Px4 => "px4",
            Party::Simulator => "simulator",
        }
    }
}

/// One MAVLink message the rig's router carried
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct MavlinkMessage {
    /// Who sent it.
    pub source: Party,
    /// Where the router sent it.
    pub destination: Party,
    /// The sender's MAVLink system id.
    pub system_id: u32,
    /// The sender's MAVLink component id.
    pub component_id: u8,
    /// The frame's sequence number.
    pub sequence: u8,
    /// The MAVLink message id, e.g. 0 for HEARTBEAT.
    pub message_id: u32,
    /// The message's name, e.g. HEARTBEAT.
    pub name: String,
    /// The message's fields as rust-mavlink's serde names them (with `type` naming
    /// the message).
    #[schemars(with = "serde_json::Map<String, serde_json::Value>")]
    pub fields: serde_json::Value,
    /// The MAVLink 2 frame as it travelled, base64.
    #[schemars(extend("contentEncoding" = "base64"))]
    pub raw: String,
    /// What the scenario's link faults on this leg and direction did to it; absent
    /// when none acted (delivered at once, intact).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fault: Option<super::LinkFate>,
}

impl Payload for MavlinkMessage {
    const SCHEMA: &'static str = "rig.MavlinkMessage";
}

impl MavlinkMessage {
    /// The message of a decoded frame, with its raw bytes.
    pub fn of(source: Party, destination: Party, decoded: &crate::link::codec::Decoded, raw: &[u8]) -> Self {
        use base64::Engine;
        use mavlink::Message;
        let (header, id, name, fields) = match decoded {
            crate::link::codec::Decoded::Message(h, m) => (*h, m.message_id(), m.message_name(), serde_json::to_value(m).unwrap_or_default()),
            crate::link::codec::Decoded::UnknownCommand { header, command_id, .. } => (*header, 76, "COMMAND_LONG", serde_json::json!({ "command": command_id, "unknown_command": true })),
        };
        Self {
            source,
            destination,
            system_id: u32::from(header.system_id),
            component_id: header.component_id,
            sequence: header.sequence,
            message_id: id,
            name: name.to_string(),
            fields,
            raw: base64::engine::general_purpose::STANDARD.encode(raw),
            fault: None,
        }
    }

    /// The value of a NAMED_VALUE_FLOAT called `name` (its name's NUL padding dropped).
    pub fn named_value(&self, name: &str) -> Option<f64> {
        if self.name != "NAMED_VALUE_FLOAT" {
            return None;
        }
        let field_name = self.fields.get("name")?.as_str()?.trim_end_matches('\0');
        (field_name == name).then(|| self.fields.get("value").and_then(serde_json::Value::as_f64)).flatten()
    }
}
