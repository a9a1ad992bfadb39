//! One frame in, the pad relative to the vehicle out: detection (in the window around
//! the last frame's tags when `detector.roi` is on), the best bundle's pose, and the
//! vehicle's attitude at the capture time. The runtime and the benchmark share it.

use nalgebra::Isometry3;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

use crate::config::DetectorConfig;
use crate::detect::{RoiDetector, Search, SearchCounts};
use crate::estimate::{pad_relative, PadRelative, VehicleSample};
use crate::pose::BundleEstimator;
use crate::Result;

pub struct FramePipeline {
    detector: RoiDetector,
    estimator: BundleEstimator,
    body_from_camera: Isometry3<f64>,
}

impl FramePipeline {
    pub fn new(layout: &PadLayout, camera: &CameraModel, detector: &DetectorConfig) -> Result<Self> {
        Ok(Self {
            detector: RoiDetector::new(*detector)?,
            estimator: BundleEstimator::new(layout, camera)?,
            body_from_camera: camera.body_from_camera(),
        })
    }

    /// The pad relative to the vehicle in a mono8 frame, if a bundle was seen and the
    /// vehicle's attitude at the capture time is known.
    pub fn process(&mut self, mono: &[u8], width: usize, height: usize, vehicle: Option<&VehicleSample>) -> Result<Option<PadRelative>> {
        Ok(match (self.camera_from_pad(mono, width, height)?, vehicle) {
            (Some(camera_from_pad), Some(v)) => Some(pad_relative(&camera_from_pad, &self.body_from_camera, &v.ned_from_body)),
            _ => None,
        })
    }

    /// The best bundle's pose in a mono8 frame, if one was seen.
    pub fn camera_from_pad(&mut self, mono: &[u8], width: usize, height: usize) -> Result<Option<Isometry3<f64>>> {
        let detections = self.detector.detect(mono, width, height, width)?;
        let bundles = self.estimator.estimate(&detections)?;
        Ok(BundleEstimator::best(&bundles).map(|best| best.camera_from_pad))
    }

    pub fn body_from_camera(&self) -> &Isometry3<f64> {
        &self.body_from_camera
    }

    /// How the last frame was searched.
    pub fn last_search(&self) -> Search {
        self.detector.last_search()
    }

    /// Frames searched each way so far.
    pub fn search_counts(&self) -> SearchCounts {
        self.detector.counts()
    }
}

/// What a frame is against the one before it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Look {
    /// A new image.
    New,
    /// The same image again, for less than the freeze time: nothing new, nothing lost.
    Repeat,
    /// The same image for the freeze time or longer: the camera is frozen.
    Frozen,
}

/// Watches for a frozen camera: the same image again and again under new capture
/// times. Sensor noise makes every real frame differ from the last in some pixel; a
/// noiseless camera over a still scene (or one rendered from telemetry that has not
/// changed) repeats a frame now and then, but not for long. An image unchanged for
/// `freeze_after_us` is a stuck driver or a stalled pipeline, not a new look at the
/// world; taken as one, a still pad under a moving vehicle would read as a platform
/// keeping pace with the vehicle.
#[derive(Debug, Clone, Default)]
pub struct FreezeWatch {
    last: Vec<u8>,
    freeze_after_us: u64,
    /// Capture time of the last new image, while it repeats.
    unchanged_since_us: Option<u64>,
    frozen: bool,
    repeats: u64,
}

impl FreezeWatch {
    pub fn new(freeze_after_us: u64) -> Self {
        Self { freeze_after_us, ..Self::default() }
    }

    /// Compares `mono` with the image before it, and keeps it for the next (moved, not
    /// copied: a frame's pixels are copied once, by the kernel); the image, for the
    /// frame's detection. Noise makes the first pixels differ, so the comparison of
    /// two real frames stops at once.
    pub fn look(&mut self, mono: Vec<u8>, capture_time_us: u64) -> (Look, &[u8]) {
        let look = if self.last.is_empty() || self.last != mono {
            self.unchanged_since_us = Some(capture_time_us);
            self.frozen = false;
            Look::New
        } else {
            self.repeats += 1;
            let since = *self.unchanged_since_us.get_or_insert(capture_time_us);
            self.frozen = capture_time_us.saturating_sub(since) >= self.freeze_after_us;
            if self.frozen { Look::Frozen } else { Look::Repeat }
        };
        self.last = mono;
        (look, &self.last)
    }

    /// Whether the last image looked at was a frozen camera's.
    pub fn frozen(&self) -> bool {
        self.frozen
    }

    /// Frames that repeated the one before, so far.
    pub fn repeat_count(&self) -> u64 {
        self.repeats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_brief_repeat_is_a_still_scene_a_long_one_a_freeze_and_a_new_image_ends_it() {
        let mut watch = FreezeWatch::new(200_000);
        let a = vec![10u8; 64];
        let mut b = a.clone();
        b[37] = 11; // one pixel of noise is a new frame
        assert_eq!(watch.look(a.clone(), 0).0, Look::New);
        assert_eq!(watch.look(b.clone(), 33_333), (Look::New, b.as_slice()));
        // b again at 30 fps: a repeat for under 0.2 s after b came (six frames), then
        // frozen.
        let looks: Vec<Look> = (2..=9u64).map(|i| watch.look(b.clone(), i * 33_333).0).collect();
        assert_eq!(&looks[..6], &[Look::Repeat; 6], "{looks:?}");
        assert_eq!(&looks[6..], &[Look::Frozen; 2], "{looks:?}");
        assert!(watch.frozen());
        assert_eq!(watch.look(a.clone(), 10 * 33_333).0, Look::New);
        assert!(!watch.frozen());
        assert_eq!(watch.repeat_count(), 8);
    }
}
