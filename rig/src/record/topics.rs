//! The run's topics and their JSON Schemas (kept in `schemas/topics/`).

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
    RunEnd,
}

impl Topic {
    pub const ALL: [Topic; 14] = [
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
            Topic::RunEnd => "/run/end",
        }
    }

    pub fn schema_name(self) -> &'static str {
        match self {
            Topic::Mavlink => "rig.MavlinkMessage",
            Topic::CameraImage => "foxglove.CompressedImage",
            Topic::CameraCalibration => "foxglove.CameraCalibration",
            Topic::CameraFrames => "rig.CameraFrame",
            Topic::TruthDrone | Topic::TruthPlatform => "foxglove.PoseInFrame",
            Topic::Tf => "foxglove.FrameTransforms",
            Topic::TruthState => "rig.TruthState",
            Topic::Wind => "rig.Wind",
            Topic::TruthContact => "rig.Contact",
            Topic::Events | Topic::AgentLog | Topic::Px4Log => "foxglove.Log",
            Topic::RunEnd => "rig.RunEnd",
        }
    }

    pub fn schema_json(self) -> &'static str {
        match self.schema_name() {
            "rig.MavlinkMessage" => include_str!("../../../schemas/topics/rig.MavlinkMessage.json"),
            "foxglove.CompressedImage" => include_str!("../../../schemas/topics/foxglove.CompressedImage.json"),
            "foxglove.CameraCalibration" => include_str!("../../../schemas/topics/foxglove.CameraCalibration.json"),
            "rig.CameraFrame" => include_str!("../../../schemas/topics/rig.CameraFrame.json"),
            "foxglove.PoseInFrame" => include_str!("../../../schemas/topics/foxglove.PoseInFrame.json"),
            "foxglove.FrameTransforms" => include_str!("../../../schemas/topics/foxglove.FrameTransforms.json"),
            "rig.TruthState" => include_str!("../../../schemas/topics/rig.TruthState.json"),
            "rig.Wind" => include_str!("../../../schemas/topics/rig.Wind.json"),
            "rig.Contact" => include_str!("../../../schemas/topics/rig.Contact.json"),
            "foxglove.Log" => include_str!("../../../schemas/topics/foxglove.Log.json"),
            _ => include_str!("../../../schemas/topics/rig.RunEnd.json"),
        }
    }

    pub fn from_name(name: &str) -> Option<Topic> {
        Topic::ALL.into_iter().find(|t| t.name() == name)
    }
}
