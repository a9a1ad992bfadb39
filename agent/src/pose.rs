//! A bundle's pose from every detected corner of its tags at once (PnP), with tags
//! whose corners do not fit the solution rejected, and the best visible bundle chosen.

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
use opencv::core::{Mat, Point2d, Point3d, Vector};
use opencv::prelude::*;
use serde::Serialize;
use vision_contract::camera::CameraModel;
use vision_contract::pad::PadLayout;

use crate::detect::TagDetection;
use crate::error::Result;

/// A tag whose corners reproject worse than this (pixels, RMS) is an outlier.
const OUTLIER_RMS_PX: f64 = 2.0;

#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct BundlePose {
    pub bundle: String,
    pub tag_ids: Vec<u32>,
    /// Maps pad-frame points into the camera frame.
    #[serde(skip)]
    pub camera_from_pad: Isometry3<f64>,
    /// The camera's optical centre in the pad frame, metres.
    pub camera_in_pad: [f64; 3],
    /// The camera's orientation in the pad frame (maps camera axes into pad axes).
    pub pad_from_camera_wxyz: [f64; 4],
    pub reprojection_rms_px: f64,
    pub rejected_tag_ids: Vec<u32>,
}

impl BundlePose {
    pub fn pad_from_camera(&self) -> Isometry3<f64> {
        self.camera_from_pad.inverse()
    }
}

pub struct BundleEstimator {
    layout: PadLayout,
    camera_matrix: Mat,
    distortion: Mat,
    camera: CameraModel,
}

impl BundleEstimator {
    pub fn new(layout: &PadLayout, camera: &CameraModel) -> Result<Self> {
        let k = camera.k();
        let rows: Vec<Vec<f64>> = (0..3).map(|r| (0..3).map(|c| k[(r, c)]).collect()).collect();
        let camera_matrix = Mat::from_slice_2d(&rows)?;
        let distortion = Mat::from_slice(&camera.distortion_coefficients())?.try_clone()?;
        Ok(Self { layout: layout.clone(), camera_matrix, distortion, camera: camera.clone() })
    }

    /// The pose of every bundle with at least one detected tag.
    pub fn estimate(&self, detections: &[TagDetection]) -> Result<Vec<BundlePose>> {
        let mut out = Vec::new();
        for bundle in &self.layout.bundles {
            let mut tags: Vec<(&vision_contract::pad::TagPlacement, &TagDetection)> = bundle
                .tags
                .iter()
                .filter_map(|t| detections.iter().find(|d| d.id == t.id).map(|d| (t, d)))
                .collect();
            if tags.is_empty() {
                continue;
            }
            let mut rejected = Vec::new();
            let mut pose = self.solve(&tags)?;
            // One round of outlier rejection: drop tags that do not fit, solve again.
            if tags.len() > 1 {
                let (keep, drop): (Vec<_>, Vec<_>) = tags.iter().partition(|(t, d)| self.tag_rms(&pose, t, d) <= OUTLIER_RMS_PX);
                if !drop.is_empty() && !keep.is_empty() {
                    rejected = drop.iter().map(|(t, _)| t.id).collect();
                    tags = keep;
                    pose = self.solve(&tags)?;
                }
            }
            let sq: f64 = tags.iter().map(|(t, d)| self.tag_rms(&pose, t, d).powi(2)).sum();
            let rms = (sq / tags.len() as f64).sqrt();
            let pad_from_camera = pose.inverse();
            let c = pad_from_camera.translation.vector;
            let q = pad_from_camera.rotation;
            out.push(BundlePose {
                pad_from_camera_wxyz: [q.w, q.i, q.j, q.k],
                bundle: bundle.name.clone(),
                tag_ids: tags.iter().map(|(t, _)| t.id).collect(),
                camera_from_pad: pose,
                camera_in_pad: [c.x, c.y, c.z],
                reprojection_rms_px: rms,
                rejected_tag_ids: rejected,
            });
        }
        Ok(out)
    }

    /// The best bundle: the most tags, then the smallest reprojection error.
    pub fn best(poses: &[BundlePose]) -> Option<&BundlePose> {
        poses.iter().min_by(|a, b| {
            b.tag_ids.len().cmp(&a.tag_ids.len()).then(a.reprojection_rms_px.total_cmp(&b.reprojection_rms_px))
        })
    }

    fn tag_rms(&self, camera_from_pad: &Isometry3<f64>, tag: &vision_contract::pad::TagPlacement, d: &TagDetection) -> f64 {
        let mut sq = 0.0;
        for (c, px) in tag.corners_in_pad().iter().zip(&d.corners) {
            let p = camera_from_pad * nalgebra::Point3::from(*c);
            match self.camera.project(&p.coords) {
                Some(q) => sq += (q.x - px[0]).powi(2) + (q.y - px[1]).powi(2),
                None => return f64::INFINITY,
            }
        }
        (sq / 4.0).sqrt()
    }

    fn solve(&self, tags: &[(&vision_contract::pad::TagPlacement, &TagDetection)]) -> Result<Isometry3<f64>> {
        let mut object = Vector::<Point3d>::new();
        let mut image = Vector::<Point2d>::new();
        for (t, d) in tags {
            for (c, px) in t.corners_in_pad().iter().zip(&d.corners) {
                object.push(Point3d::new(c.x, c.y, c.z));
                image.push(Point2d::new(px[0], px[1]));
            }
        }
        let mut rvec = Mat::default();
        let mut tvec = Mat::default();
        // IPPE for a planar target, then Levenberg-Marquardt over all corners.
        opencv::calib3d::solve_pnp(&object, &image, &self.camera_matrix, &self.distortion, &mut rvec, &mut tvec, false, opencv::calib3d::SOLVEPNP_IPPE)?;
        opencv::calib3d::solve_pnp(&object, &image, &self.camera_matrix, &self.distortion, &mut rvec, &mut tvec, true, opencv::calib3d::SOLVEPNP_ITERATIVE)?;
        let mut rot = Mat::default();
        opencv::calib3d::rodrigues(&rvec, &mut rot, &mut opencv::core::no_array())?;
        let r = |i: i32, j: i32| -> Result<f64> { Ok(*rot.at_2d::<f64>(i, j)?) };
        let m = Matrix3::new(r(0, 0)?, r(0, 1)?, r(0, 2)?, r(1, 0)?, r(1, 1)?, r(1, 2)?, r(2, 0)?, r(2, 1)?, r(2, 2)?);
        let t = Vector3::new(*tvec.at::<f64>(0)?, *tvec.at::<f64>(1)?, *tvec.at::<f64>(2)?);
        Ok(Isometry3::from_parts(Translation3::from(t), UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(m))))
    }
}
