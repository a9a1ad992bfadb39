//! Foxglove's well-known schemas, as the record writes them in JSON, with Foxglove's
//! own field names (so its panels read them as they are).
//! <https://docs.foxglove.dev/docs/visualization/message-schemas/introduction>

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::Payload;

/// A time as Foxglove writes it: whole seconds and nanoseconds.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub struct Time {
    /// Whole seconds.
    pub sec: u32,
    /// Nanoseconds past `sec`.
    #[schemars(range(max = 999_999_999))]
    pub nsec: u32,
}

impl Time {
    /// Nanoseconds of simulated time (from the run's start) as `{sec, nsec}`.
    pub fn from_ns(time_ns: u64) -> Self {
        Self { sec: (time_ns / 1_000_000_000) as u32, nsec: (time_ns % 1_000_000_000) as u32 }
    }

    pub fn as_ns(self) -> u64 {
        u64::from(self.sec) * 1_000_000_000 + u64::from(self.nsec)
    }
}

/// A vector or a point; metres for positions and translations.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Vector3 {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

/// A rotation as a unit quaternion.
#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Quaternion {
    pub x: f64,
    pub y: f64,
    pub z: f64,
    pub w: f64,
}

impl Vector3 {
    pub fn of(v: &nalgebra::Vector3<f64>) -> Self {
        Self { x: v.x, y: v.y, z: v.z }
    }
}

impl Quaternion {
    pub fn of(q: &nalgebra::UnitQuaternion<f64>) -> Self {
        Self { x: q.i, y: q.j, z: q.k, w: q.w }
    }
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Pose {
    pub position: Vector3,
    pub orientation: Quaternion,
}

/// A timestamped pose in a named frame (Foxglove's well-known schema).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct PoseInFrame {
    pub timestamp: Time,
    /// The frame the pose is in (`ned`).
    pub frame_id: String,
    /// Position in metres, orientation from the body (FRD) frame.
    pub pose: Pose,
}

impl Payload for PoseInFrame {
    const SCHEMA: &'static str = "foxglove.PoseInFrame";
}

/// The pose of a child frame in its parent.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FrameTransform {
    pub timestamp: Time,
    /// `map` (ENU), `ned`, `drone` (FRD body), `camera`, `platform`.
    pub parent_frame_id: String,
    pub child_frame_id: String,
    /// Metres, in the parent frame.
    pub translation: Vector3,
    /// The parent from the child.
    pub rotation: Quaternion,
}

/// Transforms between frames (Foxglove's well-known schema).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct FrameTransforms {
    pub transforms: Vec<FrameTransform>,
}

impl Payload for FrameTransforms {
    const SCHEMA: &'static str = "foxglove.FrameTransforms";
}

/// A compressed image (Foxglove's well-known schema).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CompressedImage {
    /// When the exposure's middle was (simulated time).
    pub timestamp: Time,
    pub frame_id: String,
    /// The compressed image, base64.
    #[schemars(extend("contentEncoding" = "base64"))]
    pub data: String,
    /// jpeg, png, ...
    pub format: String,
}

impl Payload for CompressedImage {
    const SCHEMA: &'static str = "foxglove.CompressedImage";
}

/// Camera calibration parameters (Foxglove's well-known schema): pixels, row-major
/// matrices.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CameraCalibration {
    pub timestamp: Time,
    /// The camera's frame (`camera`: x right, y down, z forward).
    pub frame_id: String,
    /// Pixels.
    pub width: u32,
    /// Pixels.
    pub height: u32,
    /// plumb_bob: D is k1 k2 p1 p2 k3.
    pub distortion_model: String,
    /// The distortion coefficients of `distortion_model`.
    #[serde(rename = "D")]
    pub d: Vec<f64>,
    /// The intrinsic matrix (pixels), row-major 3x3.
    #[serde(rename = "K")]
    pub k: [f64; 9],
    /// The rectification matrix, row-major 3x3.
    #[serde(rename = "R")]
    pub r: [f64; 9],
    /// The projection matrix (pixels), row-major 3x4.
    #[serde(rename = "P")]
    pub p: [f64; 12],
}

impl Payload for CameraCalibration {
    const SCHEMA: &'static str = "foxglove.CameraCalibration";
}

/// A log message (Foxglove's well-known schema); level 1 DEBUG, 2 INFO, 3 WARNING,
/// 4 ERROR, 5 FATAL.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Log {
    pub timestamp: Time,
    /// 1 DEBUG, 2 INFO, 3 WARNING, 4 ERROR, 5 FATAL.
    #[schemars(range(max = 5))]
    pub level: u8,
    /// The line, without its newline.
    pub message: String,
    /// Who wrote it: rig, rig hil, rig serve, agent, px4.
    pub name: String,
    /// Empty: the rig records no source files.
    pub file: String,
    /// 0: the rig records no source lines.
    pub line: u32,
}

impl Log {
    /// A line from `name` at `time_ns`, with no source file.
    pub fn line(time_ns: u64, level: u8, name: &str, message: impl Into<String>) -> Self {
        Self { timestamp: Time::from_ns(time_ns), level, message: message.into(), name: name.into(), file: String::new(), line: 0 }
    }
}

impl Payload for Log {
    const SCHEMA: &'static str = "foxglove.Log";
}
