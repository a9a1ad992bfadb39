//! `/camera/frames`: every frame the rig rendered for the agent, and its answer.

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::Payload;

/// One camera frame sent to the agent and the agent's answer
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CameraFrame {
    /// The frame stream's sequence number (from 0).
    pub sequence: u64,
    /// The exposure's middle, simulated seconds.
    pub capture_time_s: f64,
    /// When the frame went to the agent, simulated seconds.
    pub delivered_time_s: f64,
    /// The pad's tags truly in the picture.
    pub tags_in_view: Vec<u32>,
    /// The agent answered this frame.
    pub answered: bool,
    /// The agent's answer said it detected the pad.
    pub detected: bool,
    /// The frame stream's queue was full: the agent never got it.
    #[serde(default)]
    pub dropped: bool,
    /// The motion blur of the pad's centre over the exposure, pixels (x, y).
    #[serde(default)]
    pub blur_px: [f64; 2],
    /// What the scenario's camera faults did to the frame; absent when none is
    /// configured.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub fault: Option<CameraFrameFault>,
}

/// A frame under the scenario's camera faults.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct CameraFrameFault {
    /// The faults (their `[[faults]]` index) that acted on it.
    pub faults: Vec<usize>,
    /// Dropped by a fault: an image-less tick went instead.
    pub dropped: bool,
    /// A freeze held it: its image is the one from the freeze's start.
    pub frozen: bool,
    /// CRC-32 of the pixels the agent got (a frozen frame repeats its image's).
    pub image_crc32: Option<u32>,
}

impl Payload for CameraFrame {
    const SCHEMA: &'static str = "rig.CameraFrame";
}
