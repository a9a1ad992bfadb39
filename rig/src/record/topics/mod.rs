//! The record as a typed contract: the run's topics and one serde type for every
//! payload, which every writer builds and every reader decodes. The JSON Schemas in
//! `schemas/topics/` and in every record are generated from these types, so a renamed
//! field is a compile error in the readers and a schema change a test failure.

use schemars::JsonSchema;
use serde::de::DeserializeOwned;
use serde::Serialize;

pub mod camera;
pub mod doc;
pub mod faults;
pub mod foxglove;
pub mod mavlink;
pub mod run_end;
pub mod truth;

pub use camera::{CameraFrame, CameraFrameFault};
pub use faults::{FaultEvent, FaultPhase, LinkCounts, LinkFate, LinkOutcome};
pub use foxglove::{CameraCalibration, CompressedImage, FrameTransform, FrameTransforms, Log, Pose, PoseInFrame, Quaternion, Time, Vector3};
pub use mavlink::{MavlinkMessage, Party};
pub use run_end::{EndCause, FlightProfile, LandingRule, RunEnd};
pub use truth::{Contact, CrashCause, Surface, TruthState, Wind};

/// A recorded message's type, named by its schema (`rig.TruthState`, ...).
pub trait Payload: Serialize + DeserializeOwned + JsonSchema {
    /// The schema's name in the record (records users already have carry these).
    const SCHEMA: &'static str;
}

/// The JSON Schema of a payload, titled with its schema name.
pub fn schema_of<P: Payload>() -> serde_json::Value {
    let mut schema = serde_json::to_value(schemars::schema_for!(P)).unwrap_or_default();
    if let Some(object) = schema.as_object_mut() {
        object.insert("title".into(), P::SCHEMA.into());
    }
    schema
}

/// One schema for each name, in the order of `Topic::ALL` (for `schemas/topics/`).
pub fn schemas() -> Vec<(&'static str, serde_json::Value)> {
    let mut out: Vec<(&'static str, serde_json::Value)> = Vec::new();
    for topic in Topic::ALL {
        if !out.iter().any(|(name, _)| *name == topic.schema_name()) {
            out.push((topic.schema_name(), topic.schema()));
        }
    }
    out
}

/// A message's JSON decoded into its type; the error names the topic, the schema and
/// what did not fit.
pub fn decode<P: Payload>(topic: &str, data: &[u8]) -> Result<P, String> {
    serde_json::from_slice(data).map_err(|e| format!("a {topic} message is not a valid {}: {e}", P::SCHEMA))
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Topic {
    Mavlink,
    CameraImage,
    CameraCalibration,
    CameraFrames,
    TruthDrone,
    TruthPlatform,
    Tf,
    TruthState,
    Wind,
    TruthContact,
    Events,
    AgentLog,
    /// PX4's own console output (the px4-sitl backend).
    Px4Log,
    /// The scenario's faults starting and ending.
    Faults,
    RunEnd,
}

impl Topic {
    pub const ALL: [Topic; 15] = [
        Topic::Mavlink,
        Topic::CameraImage,
        Topic::CameraCalibration,
        Topic::CameraFrames,
        Topic::TruthDrone,
        Topic::TruthPlatform,
        Topic::Tf,
        Topic::TruthState,
        Topic::Wind,
        Topic::TruthContact,
        Topic::Events,
        Topic::AgentLog,
        Topic::Px4Log,
        Topic::Faults,
        Topic::RunEnd,
    ];

    pub fn name(self) -> &'static str {
        match self {
            Topic::Mavlink => "/mavlink",
            Topic::CameraImage => "/camera/image",
            Topic::CameraCalibration => "/camera/calibration",
            Topic::CameraFrames => "/camera/frames",
            Topic::TruthDrone => "/truth/drone",
            Topic::TruthPlatform => "/truth/platform",
            Topic::Tf => "/tf",
            Topic::TruthState => "/truth/state",
            Topic::Wind => "/wind",
            Topic::TruthContact => "/truth/contact",
            Topic::Events => "/events",
            Topic::AgentLog => "/agent/log",
            Topic::Px4Log => "/px4/log",
            Topic::Faults => "/faults",
            Topic::RunEnd => "/run/end",
        }
    }

    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::Mavlink => MavlinkMessage::SCHEMA,
            Topic::CameraImage => CompressedImage::SCHEMA,
            Topic::CameraCalibration => CameraCalibration::SCHEMA,
            Topic::CameraFrames => CameraFrame::SCHEMA,
            Topic::TruthDrone | Topic::TruthPlatform => PoseInFrame::SCHEMA,
            Topic::Tf => FrameTransforms::SCHEMA,
            Topic::TruthState => TruthState::SCHEMA,
            Topic::Wind => Wind::SCHEMA,
            Topic::TruthContact => Contact::SCHEMA,
            Topic::Events | Topic::AgentLog | Topic::Px4Log => Log::SCHEMA,
            Topic::Faults => FaultEvent::SCHEMA,
            Topic::RunEnd => RunEnd::SCHEMA,
        }
    }

    /// The JSON Schema the record carries for this topic, generated from its type.
    pub fn schema(self) -> serde_json::Value {
        match self {
            Topic::Mavlink => schema_of::<MavlinkMessage>(),
            Topic::CameraImage => schema_of::<CompressedImage>(),
            Topic::CameraCalibration => schema_of::<CameraCalibration>(),
            Topic::CameraFrames => schema_of::<CameraFrame>(),
            Topic::TruthDrone | Topic::TruthPlatform => schema_of::<PoseInFrame>(),
            Topic::Tf => schema_of::<FrameTransforms>(),
            Topic::TruthState => schema_of::<TruthState>(),
            Topic::Wind => schema_of::<Wind>(),
            Topic::TruthContact => schema_of::<Contact>(),
            Topic::Events | Topic::AgentLog | Topic::Px4Log => schema_of::<Log>(),
            Topic::Faults => schema_of::<FaultEvent>(),
            Topic::RunEnd => schema_of::<RunEnd>(),
        }
    }

    pub fn from_name(name: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == name)
    }
}
