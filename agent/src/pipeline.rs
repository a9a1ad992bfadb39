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
        let detections = self.detector.detect(mono, width, height, width)?;
        let bundles = self.estimator.estimate(&detections)?;
        Ok(match (BundleEstimator::best(&bundles), vehicle) {
            (Some(best), Some(v)) => Some(pad_relative(&best.camera_from_pad, &self.body_from_camera, &v.ned_from_body)),
            _ => None,
        })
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
