//! Camera models: pinhole intrinsics, Brown-Conrady distortion (OpenCV's k1 k2 p1 p2
//! k3), resolution, timing, and the mount on the body.
//!
//! Camera frame: x right in the image, y down, z along the optical axis (OpenCV). Pixel
//! centres are at integer coordinates (OpenCV), not at +0.5 (AprilTag). The mount's
//! base orientation looks straight down with the image's top towards the body's front:
//! camera x = body y (right), camera y = -body x, camera z = body z (down). Roll,
//! pitch and yaw of the mount tilt it from there.

use std::path::Path;

use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use crate::error::{invalid, load_toml, parse_toml, Result};

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Distortion {
    #[serde(default)]
    #[schemars(range(min = -10, max = 10))]
    pub k1: f64,
    #[serde(default)]
    #[schemars(range(min = -10, max = 10))]
    pub k2: f64,
    #[serde(default)]
    #[schemars(range(min = -10, max = 10))]
    pub p1: f64,
    #[serde(default)]
    #[schemars(range(min = -10, max = 10))]
    pub p2: f64,
    #[serde(default)]
    #[schemars(range(min = -10, max = 10))]
    pub k3: f64,
}

#[derive(Debug, Clone, Copy, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Mount {
    /// Position of the optical centre in the body frame (FRD), metres.
    #[schemars(range(min = -2, max = 2))]
    pub x_m: f64,
    #[schemars(range(min = -2, max = 2))]
    pub y_m: f64,
    #[schemars(range(min = -2, max = 2))]
    pub z_m: f64,
    /// Rotations from the straight-down base orientation, degrees (about the camera's
    /// z, then y, then x).
    #[serde(default)]
    #[schemars(range(min = -180, max = 180))]
    pub roll_deg: f64,
    #[serde(default)]
    #[schemars(range(min = -180, max = 180))]
    pub pitch_deg: f64,
    #[serde(default)]
    #[schemars(range(min = -180, max = 180))]
    pub yaw_deg: f64,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct CameraModel {
    pub name: String,
    #[schemars(range(min = 16, max = 8192))]
    pub width: u32,
    #[schemars(range(min = 16, max = 8192))]
    pub height: u32,
    /// Focal lengths, pixels.
    #[schemars(range(min = 1, max = 100000))]
    pub fx: f64,
    #[schemars(range(min = 1, max = 100000))]
    pub fy: f64,
    /// Principal point, pixels (inside the image).
    #[schemars(range(min = 0, max = 8192))]
    pub cx: f64,
    #[schemars(range(min = 0, max = 8192))]
    pub cy: f64,
    #[serde(default)]
    pub distortion: Distortion,
    #[schemars(range(min = 0, max = 1000))]
    pub fps: f64,
    /// From the middle of the exposure to the frame reaching the agent.
    #[serde(default)]
    #[schemars(range(min = 0, max = 1))]
    pub latency_s: f64,
    #[serde(default)]
    #[schemars(range(min = 0, max = 1))]
    pub exposure_s: f64,
    pub mount: Mount,
}

impl CameraModel {
    pub fn load(path: &Path) -> Result<Self> {
        let model: CameraModel = load_toml(path)?;
        model.validate(path)?;
        Ok(model)
    }

    /// As `load`, from the text of the file at `path` (already read).
    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let model: CameraModel = parse_toml(text, path)?;
        model.validate(path)?;
        Ok(model)
    }

    pub fn validate(&self, file: &Path) -> Result<()> {
        let bad = |field: &str, expected: &str| Err(invalid(file, field, expected));
        if !(16..=8192).contains(&self.width) {
            return bad("width", "16 to 8192 pixels");
        }
        if !(16..=8192).contains(&self.height) {
            return bad("height", "16 to 8192 pixels");
        }
        for (field, v) in [("fx", self.fx), ("fy", self.fy)] {
            if !(v.is_finite() && v > 1.0 && v <= 100_000.0) {
                return bad(field, "a focal length above 1 pixel, at most 100000 pixels");
            }
        }
        if !(self.cx.is_finite() && self.cx >= 0.0 && self.cx <= self.width as f64) {
            return bad("cx", "a principal point inside the image width");
        }
        if !(self.cy.is_finite() && self.cy >= 0.0 && self.cy <= self.height as f64) {
            return bad("cy", "a principal point inside the image height");
        }
        let d = &self.distortion;
        for (field, v) in [("distortion.k1", d.k1), ("distortion.k2", d.k2), ("distortion.p1", d.p1), ("distortion.p2", d.p2), ("distortion.k3", d.k3)] {
            if !(v.is_finite() && v.abs() < 10.0) {
                return bad(field, "a coefficient between -10 and 10");
            }
        }
        if !(self.fps.is_finite() && self.fps > 0.0 && self.fps <= 1000.0) {
            return bad("fps", "a frame rate from 0 to 1000 Hz");
        }
        if !(self.latency_s.is_finite() && (0.0..=1.0).contains(&self.latency_s)) {
            return bad("latency_s", "a latency from 0 to 1 s");
        }
        if !(self.exposure_s.is_finite() && self.exposure_s >= 0.0 && self.exposure_s <= 1.0 / self.fps) {
            return bad("exposure_s", "an exposure from 0 s to one frame period");
        }
        let m = &self.mount;
        for (field, v) in [("mount.x_m", m.x_m), ("mount.y_m", m.y_m), ("mount.z_m", m.z_m)] {
            if !(v.is_finite() && v.abs() <= 2.0) {
                return bad(field, "an offset within 2 m of the centre of mass");
            }
        }
        for (field, v) in [("mount.roll_deg", m.roll_deg), ("mount.pitch_deg", m.pitch_deg), ("mount.yaw_deg", m.yaw_deg)] {
            if !(v.is_finite() && v.abs() <= 180.0) {
                return bad(field, "an angle within +-180 degrees");
            }
        }
        Ok(())
    }

    /// The camera matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    pub fn distortion_coefficients(&self) -> [f64; 5] {
        let d = &self.distortion;
        [d.k1, d.k2, d.p1, d.p2, d.k3]
    }

    /// Rotation and position of the camera in the body frame: maps camera-frame points
    /// into the body frame.
    pub fn body_from_camera(&self) -> Isometry3<f64> {
        let base = Rotation3::from_matrix_unchecked(Matrix3::new(
            0.0, -1.0, 0.0, //
            1.0, 0.0, 0.0, //
            0.0, 0.0, 1.0,
        ));
        let m = &self.mount;
        let tilt = Rotation3::from_euler_angles(m.roll_deg.to_radians(), m.pitch_deg.to_radians(), m.yaw_deg.to_radians());
        Isometry3::from_parts(
            Translation3::new(m.x_m, m.y_m, m.z_m),
            UnitQuaternion::from_rotation_matrix(&(base * tilt)),
        )
    }

    /// Brown-Conrady distortion of normalised image coordinates (OpenCV's model).
    pub fn distort(&self, x: f64, y: f64) -> (f64, f64) {
        let d = &self.distortion;
        let r2 = x * x + y * y;
        let radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
        let xd = x * radial + 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
        let yd = y * radial + d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
        (xd, yd)
    }

    /// Inverse of `distort`, by fixed-point iteration (as OpenCV's undistortPoints).
    pub fn undistort(&self, xd: f64, yd: f64) -> (f64, f64) {
        let d = &self.distortion;
        let (mut x, mut y) = (xd, yd);
        for _ in 0..20 {
            let r2 = x * x + y * y;
            let radial = 1.0 + r2 * (d.k1 + r2 * (d.k2 + r2 * d.k3));
            let dx = 2.0 * d.p1 * x * y + d.p2 * (r2 + 2.0 * x * x);
            let dy = d.p1 * (r2 + 2.0 * y * y) + 2.0 * d.p2 * x * y;
            x = (xd - dx) / radial;
            y = (yd - dy) / radial;
        }
        (x, y)
    }

    /// Pixel of a point in the camera frame, with distortion; None behind the camera.
    pub fn project(&self, p_in_camera: &Vector3<f64>) -> Option<Vector2<f64>> {
        if p_in_camera.z <= 1e-9 {
            return None;
        }
        let (xd, yd) = self.distort(p_in_camera.x / p_in_camera.z, p_in_camera.y / p_in_camera.z);
        Some(Vector2::new(self.fx * xd + self.cx, self.fy * yd + self.cy))
    }

    /// The viewing ray (unit, camera frame) through a pixel.
    pub fn ray(&self, pixel: &Vector2<f64>) -> Vector3<f64> {
        let (x, y) = self.undistort((pixel.x - self.cx) / self.fx, (pixel.y - self.cy) / self.fy);
        Vector3::new(x, y, 1.0).normalize()
    }

    pub fn in_image(&self, pixel: &Vector2<f64>) -> bool {
        pixel.x >= -0.5 && pixel.y >= -0.5 && pixel.x <= self.width as f64 - 0.5 && pixel.y <= self.height as f64 - 0.5
    }
}

pub fn schema() -> serde_json::Value {
    serde_json::to_value(schemars::schema_for!(CameraModel)).unwrap_or_default()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn model() -> CameraModel {
        CameraModel {
            name: "t".into(),
            width: 640,
            height: 480,
            fx: 600.0,
            fy: 600.0,
            cx: 319.5,
            cy: 239.5,
            distortion: Distortion { k1: -0.05, k2: 0.01, p1: 0.001, p2: -0.001, k3: 0.0 },
            fps: 30.0,
            latency_s: 0.03,
            exposure_s: 0.01,
            mount: Mount { x_m: 0.1, y_m: 0.0, z_m: 0.05, ..Default::default() },
        }
    }

    #[test]
    fn base_mount_looks_down_with_image_top_forward() {
        let m = model();
        let body_from_camera = m.body_from_camera();
        // The optical axis is body down; image up (-y) is body forward.
        let axis = body_from_camera.rotation * Vector3::z();
        let up = body_from_camera.rotation * -Vector3::y();
        let right = body_from_camera.rotation * Vector3::x();
        assert!((axis - Vector3::z()).norm() < 1e-12);
        assert!((up - Vector3::x()).norm() < 1e-12);
        assert!((right - Vector3::y()).norm() < 1e-12);
    }

    #[test]
    fn undistort_inverts_distort() {
        let m = model();
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.5, 0.4)] {
            let (xd, yd) = m.distort(x, y);
            let (xu, yu) = m.undistort(xd, yd);
            assert!((xu - x).abs() < 1e-9 && (yu - y).abs() < 1e-9);
        }
        let px = m.project(&Vector3::new(0.2, -0.1, 1.0)).unwrap();
        let ray = m.ray(&px);
        assert!((ray - Vector3::new(0.2, -0.1, 1.0).normalize()).norm() < 1e-9);
    }

    #[test]
    fn validation_names_the_field() {
        let mut m = model();
        m.exposure_s = 0.5;
        let err = m.validate(Path::new("cam.toml")).unwrap_err().to_string();
        assert!(err.contains("cam.toml") && err.contains("exposure_s"), "{err}");
        let mut m = model();
        m.fx = f64::NAN;
        assert!(m.validate(Path::new("c")).unwrap_err().to_string().contains("`fx`"));
    }
}
