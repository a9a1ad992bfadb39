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

/// Watches for a frozen camera: the same image again under a new capture time. A
/// sensor's noise makes every real frame differ from the last in some pixel, so a frame
/// equal to the last one byte for byte is a stuck driver or a stalled pipeline, not a
/// new look at the world; taken as one, a still pad under a moving vehicle would read
/// as a platform keeping pace with the vehicle.
#[derive(Debug, Clone, Default)]
pub struct FreezeWatch {
    last: Vec<u8>,
    /// Capture time of the first frame of the current run of repeats.
    frozen_since_us: Option<u64>,
    repeats: u64,
}

impl FreezeWatch {
    /// Whether `mono` repeats the image before it.
    pub fn repeats(&mut self, mono: &[u8], capture_time_us: u64) -> bool {
        let same = !self.last.is_empty() && self.last.as_slice() == mono;
        if same {
            self.repeats += 1;
            self.frozen_since_us.get_or_insert(capture_time_us);
        } else {
            self.frozen_since_us = None;
            self.last.clear();
            self.last.extend_from_slice(mono);
        }
        same
    }

    /// Since when the image has not changed (the first repeat's capture time).
    pub fn frozen_since_us(&self) -> Option<u64> {
        self.frozen_since_us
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
    fn a_repeated_image_is_a_freeze_and_a_new_one_ends_it() {
        let mut watch = FreezeWatch::default();
        let a = vec![10u8; 64];
        let mut b = a.clone();
        b[37] = 11; // one pixel of noise is a new frame
        assert!(!watch.repeats(&a, 0));
        assert!(!watch.repeats(&b, 33_333));
        assert!(watch.repeats(&b, 66_666));
        assert!(watch.repeats(&b, 99_999));
        assert_eq!(watch.frozen_since_us(), Some(66_666));
        assert!(!watch.repeats(&a, 133_332));
        assert_eq!(watch.frozen_since_us(), None);
        assert_eq!(watch.repeat_count(), 2);
    }
}
