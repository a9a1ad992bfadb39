//! AprilTag detection with the AprilTag library's own detector, and the paper's
//! outlier rules (hamming distance, decision margin).

use apriltag::{DetectorBuilder, Family, Image};
use serde::Serialize;

use crate::error::{Error, Result};

use crate::config::DetectorConfig;

/// One detected tag. Corners in OpenCV's pixel convention (centres at integers), in
/// AprilTag's order (see `vision_contract::pad::TagPlacement::corners_in_pad`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TagDetection {
    pub id: u32,
    pub hamming: usize,
    pub decision_margin: f32,
    pub corners: [[f64; 2]; 4],
    pub centre: [f64; 2],
}

pub struct TagDetector {
    detector: apriltag::Detector,
    settings: DetectorConfig,
    image: Option<Image>,
}

impl TagDetector {
    pub fn new(settings: DetectorConfig) -> Result<Self> {
        let family: Family = "tag36h11".parse().map_err(|e| Error::Detector(format!("{e:?}")))?;
        let mut detector = DetectorBuilder::new()
            .add_family_bits(family, settings.max_hamming.min(2))
            .build()
            .map_err(|e| Error::Detector(e.to_string()))?;
        detector.set_decimation(settings.decimation);
        detector.set_thread_number(settings.threads.max(1));
        detector.set_refine_edges(true);
        let raw = detector.into_raw();
        // SAFETY: the pointer came from `into_raw` just now and goes back to a Detector
        // that owns it; only a plain field of the C struct is written.
        let detector = unsafe {
            (*raw.as_ptr()).qtp.min_white_black_diff = settings.min_white_black_diff as i32;
            apriltag::Detector::from_raw(raw.as_ptr())
        };
        Ok(Self { detector, settings, image: None })
    }

    /// Detects tags in a mono8 image.
    pub fn detect(&mut self, pixels: &[u8], width: usize, height: usize, stride: usize) -> Result<Vec<TagDetection>> {
        if stride < width || pixels.len() < stride * height || width == 0 || height == 0 {
            return Err(Error::BadImage { width, height, stride, len: pixels.len() });
        }
        let reuse = self.image.as_ref().is_some_and(|im| im.width() == width && im.height() == height);
        if !reuse {
            self.image = Some(Image::zeros_with_alignment(width, height, 1).map_err(|e| Error::Detector(e.to_string()))?);
        }
        let image = self.image.as_mut().expect("just made");
        let dst_stride = image.stride();
        let dst = image.as_slice_mut();
        for row in 0..height {
            dst[row * dst_stride..row * dst_stride + width].copy_from_slice(&pixels[row * stride..row * stride + width]);
        }
        let found = self.detector.detect(self.image.as_ref().expect("just made"));
        Ok(found
            .into_iter()
            .filter(|d| d.hamming() <= self.settings.max_hamming && d.decision_margin() >= self.settings.min_decision_margin)
            .map(|d| {
                // AprilTag puts pixel centres at +0.5; OpenCV, and everything here, at 0.
                let corners = d.corners().map(|[x, y]| [x - 0.5, y - 0.5]);
                let [cx, cy] = d.center();
                TagDetection { id: d.id() as u32, hamming: d.hamming(), decision_margin: d.decision_margin(), corners, centre: [cx - 0.5, cy - 0.5] }
            })
            .collect())
    }
}
