//! When the camera takes its frames, and where it and the pad were during each
//! exposure: a short history of true poses, sampled every physics step, so that a
//! frame rendered at the end of its exposure uses the middle of it and blurs over it.

use std::collections::VecDeque;

use nalgebra::{Isometry3, Vector3};
use vision_contract::camera::CameraModel;

use super::render::PadPose;

/// One exposure, ready to render.
#[derive(Debug, Clone)]
pub struct Exposure {
    /// Counts every exposure from 0.
    pub index: u64,
    /// Middle of the exposure: the frame's capture time.
    pub mid_us: u64,
    pub ned_from_camera_start: Isometry3<f64>,
    pub ned_from_camera_mid: Isometry3<f64>,
    pub ned_from_camera_end: Isometry3<f64>,
    pub pad_mid: PadPose,
    /// Where the pad was at the exposure's start and end: a pad moving with the camera
    /// does not blur.
    pub pad_start: PadPose,
    pub pad_end: PadPose,
}

pub struct CameraTimeline {
    body_from_camera: Isometry3<f64>,
    period_us: u64,
    exposure_us: u64,
    next_index: u64,
    history: VecDeque<(u64, Isometry3<f64>, PadPose)>,
}

impl CameraTimeline {
    pub fn new(camera: &CameraModel) -> Self {
        Self {
            body_from_camera: camera.body_from_camera(),
            period_us: (1e6 / camera.fps).round() as u64,
            exposure_us: (camera.exposure_s * 1e6).round() as u64,
            next_index: 0,
            history: VecDeque::new(),
        }
    }

    pub fn period_us(&self) -> u64 {
        self.period_us
    }

    /// Records the true poses at `t_us`; call every physics step, then `due`.
    pub fn record(&mut self, t_us: u64, ned_from_body: &Isometry3<f64>, pad: PadPose) {
        self.history.push_back((t_us, ned_from_body * self.body_from_camera, pad));
        // Keep a little more than one exposure.
        while self.history.front().is_some_and(|(t, _, _)| *t + self.exposure_us + 2_000 < t_us) {
            self.history.pop_front();
        }
    }

    /// The exposure that ended at or before `t_us`, once.
    pub fn due(&mut self, t_us: u64) -> Option<Exposure> {
        let mid = self.next_index * self.period_us + self.exposure_us / 2;
        let end = mid + self.exposure_us.div_ceil(2);
        if t_us < end {
            return None;
        }
        let at = |t: u64| self.history.iter().min_by_key(|(h, _, _)| h.abs_diff(t)).cloned();
        let (_, start_pose, pad_start) = at(mid.saturating_sub(self.exposure_us / 2))?;
        let (_, mid_pose, pad) = at(mid)?;
        let (_, end_pose, pad_end) = at(end)?;
        let exposure = Exposure {
            index: self.next_index,
            mid_us: mid,
            ned_from_camera_start: start_pose,
            ned_from_camera_mid: mid_pose,
            ned_from_camera_end: end_pose,
            pad_mid: pad,
            pad_start,
            pad_end,
        };
        self.next_index += 1;
        Some(exposure)
    }
}

/// The point whose image motion stands for the frame's blur, where it is at the
/// exposure's start and at its end: the pad's centre when it is ahead of the camera
/// (carried along by the platform: a vehicle keeping pace with its pad sees it sharp
/// while the ground beside it smears), else the ground under the optical axis (still).
pub fn blur_reference(exposure: &Exposure) -> (Vector3<f64>, Vector3<f64>) {
    let cam = &exposure.ned_from_camera_mid;
    let to_pad = exposure.pad_mid.centre_in_ned - cam.translation.vector;
    let axis = cam.rotation * Vector3::z();
    if to_pad.dot(&axis) > 0.0 {
        return (exposure.pad_start.centre_in_ned, exposure.pad_end.centre_in_ned);
    }
    let c = cam.translation.vector;
    let ground = if axis.z > 1e-3 { c + axis * (-c.z / axis.z) } else { c + axis * 10.0 };
    (ground, ground)
}

#[cfg(test)]
mod tests {
    use super::*;
    use vision_contract::camera::{Distortion, Mount};

    #[test]
    fn exposures_come_at_the_frame_rate_with_their_middle() {
        let camera = CameraModel {
            name: "t".into(),
            width: 64,
            height: 48,
            fx: 50.0,
            fy: 50.0,
            cx: 31.5,
            cy: 23.5,
            distortion: Distortion::default(),
            fps: 25.0,
            latency_s: 0.0,
            exposure_s: 0.01,
            mount: Mount::default(),
        };
        let mut tl = CameraTimeline::new(&camera);
        let pad = PadPose { centre_in_ned: Vector3::zeros(), heading: 0.0 };
        let mut got = Vec::new();
        for t in (0..1_000_000u64).step_by(1000) {
            let body = Isometry3::translation(t as f64 * 1e-6, 0.0, -2.0);
            tl.record(t, &body, pad);
            if let Some(e) = tl.due(t) {
                got.push(e);
            }
        }
        assert_eq!(got.len(), 25);
        assert_eq!(got[1].mid_us, 40_000 + 5_000);
        // Moving at 1 m/s north: 1 cm during the exposure.
        let moved = got[3].ned_from_camera_end.translation.vector - got[3].ned_from_camera_start.translation.vector;
        assert!((moved.x - 0.01).abs() < 1.1e-3, "{moved:?}");
    }

    /// The blur is the pad's motion in the image: none when the pad keeps pace with the
    /// camera (a vehicle over a fast rover), the camera's own speed over a still pad.
    #[test]
    fn a_pad_moving_with_the_camera_does_not_blur_a_still_one_does() {
        let camera = CameraModel::parse(include_str!("../../../fixtures/cameras/logitech-640x480.toml"), std::path::Path::new("logitech-640x480.toml")).unwrap();
        let layout = vision_contract::pad::PadLayout::parse(include_str!("../../../fixtures/pads/paper-pad.toml"), std::path::Path::new("paper-pad.toml")).unwrap();
        let renderer = crate::camera::render::Renderer::new(&camera, &layout, Default::default()).unwrap();
        let blur_at = |pad_speed: f64| {
            let mut tl = CameraTimeline::new(&camera);
            for t in (0..100_000u64).step_by(1000) {
                let north = 4.0 * t as f64 * 1e-6;
                tl.record(t, &Isometry3::translation(north, 0.0, -1.0), PadPose { centre_in_ned: Vector3::new(pad_speed * t as f64 * 1e-6, 0.0, 0.0), heading: 0.0 });
                if let Some(e) = tl.due(t) {
                    let (from, to) = blur_reference(&e);
                    return renderer.motion_blur_px(&e.ned_from_camera_start, &e.ned_from_camera_end, &from, &to);
                }
            }
            unreachable!("no exposure in 0.1 s");
        };
        let keeping_pace = blur_at(4.0);
        assert!(keeping_pace.norm() < 0.5, "{keeping_pace:?}");
        // 4 m/s over 8 ms is 3.2 cm, 1 m below a camera of fx 600: 19 px (the camera
        // sits 0.05 m below the body, 0.95 m above the pad; distortion aside).
        let still = blur_at(0.0);
        assert!((still.norm() - 0.032 * 600.0 / 0.95).abs() < 2.0, "{still:?}");
    }
}
