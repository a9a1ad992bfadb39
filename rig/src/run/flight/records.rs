//! The world's periodic records: the truth (poses, frames, state), the wind, the
//! camera's calibration, and the contacts as they happen.

use nalgebra::{UnitQuaternion, Vector3};
use vision_contract::camera::CameraModel;

use super::super::backend::VehicleSide;
use super::super::log::Log;
use crate::error::Result;
use crate::record::topics::{CameraCalibration, Contact, FrameTransform, FrameTransforms, Pose, PoseInFrame, Quaternion, Time, TruthState, Vector3 as Vec3};
use crate::record::topics::Wind;
use crate::record::Topic;
use crate::landing::LandingSample;

use super::Flight;

impl<V: VehicleSide> Flight<'_, V> {
    /// The truth now, and what the landing rule reads of it.
    pub(super) fn record_truth(&mut self, t_ns: u64) -> Result<()> {
        let state = record_truth(&mut self.log, t_ns, &*self.side, &self.setup.camera)?;
        self.landing_samples.push(LandingSample::from(&state));
        Ok(())
    }

    pub(super) fn record_wind(&mut self, t_ns: u64) -> Result<()> {
        let w = self.side.world().air_vel_in_ned;
        self.log.rec.write(Topic::Wind, t_ns, &Wind { time_s: t_ns as f64 * 1e-9, air_vel_ned: w.into() })
    }

    /// The touchdowns and the crash since the last step.
    pub(super) fn record_contacts(&mut self, t_ns: u64) -> Result<()> {
        record_contacts(&mut self.log, t_ns, &self.side.world().contact, &mut self.touchdowns_logged, &mut self.crash_logged)
    }
}

/// How often the truth, the wind and the camera's calibration go into the record.
pub(super) const TRUTH_EVERY_US: u64 = 20_000;
pub(super) const WIND_EVERY_US: u64 = 100_000;
pub(super) const CALIBRATION_EVERY_US: u64 = 1_000_000;

/// Records the world's truth now; the state recorded.
fn record_truth(log: &mut Log, t_ns: u64, side: &impl VehicleSide, camera: &CameraModel) -> Result<TruthState> {
    let world = side.world();
    let s = &world.vehicle.state;
    let p = &world.platform.state;
    let q = s.ned_from_body;
    let pad_q = UnitQuaternion::from_euler_angles(0.0, 0.0, p.heading);
    let pose = |pos: &Vector3<f64>, q: &UnitQuaternion<f64>| PoseInFrame { timestamp: Time::from_ns(t_ns), frame_id: "ned".into(), pose: Pose { position: Vec3::of(pos), orientation: Quaternion::of(q) } };
    log.rec.write(Topic::TruthDrone, t_ns, &pose(&s.pos_in_ned, &q))?;
    log.rec.write(Topic::TruthPlatform, t_ns, &pose(&p.pad_centre_in_ned, &pad_q))?;
    let cam = camera.body_from_camera();
    let tf = |parent: &str, child: &str, pos: &Vector3<f64>, q: &UnitQuaternion<f64>| FrameTransform {
        timestamp: Time::from_ns(t_ns),
        parent_frame_id: parent.into(),
        child_frame_id: child.into(),
        translation: Vec3::of(pos),
        rotation: Quaternion::of(q),
    };
    // ENU map -> NED: swap x and y, flip z (a half turn about the NE diagonal).
    let enu_from_ned = UnitQuaternion::from_quaternion(nalgebra::Quaternion::new(0.0, std::f64::consts::FRAC_1_SQRT_2, std::f64::consts::FRAC_1_SQRT_2, 0.0));
    log.rec.write(
        Topic::Tf,
        t_ns,
        &FrameTransforms {
            transforms: vec![
                tf("map", "ned", &Vector3::zeros(), &enu_from_ned),
                tf("ned", "drone", &s.pos_in_ned, &q),
                tf("drone", "camera", &cam.translation.vector, &cam.rotation),
                tf("ned", "platform", &p.pad_centre_in_ned, &pad_q),
            ],
        },
    )?;
    let state = TruthState::of(world, t_ns, side.armed(), &side.mode_name());
    log.rec.write(Topic::TruthState, t_ns, &state)?;
    Ok(state)
}

pub(super) fn record_calibration(log: &mut Log, t_ns: u64, camera: &CameraModel) -> Result<()> {
    let k = camera.k();
    log.rec.write(
        Topic::CameraCalibration,
        t_ns,
        &CameraCalibration {
            timestamp: Time::from_ns(t_ns),
            frame_id: "camera".into(),
            width: camera.width,
            height: camera.height,
            distortion_model: "plumb_bob".into(),
            d: camera.distortion_coefficients().to_vec(),
            k: [k[(0, 0)], 0.0, k[(0, 2)], 0.0, k[(1, 1)], k[(1, 2)], 0.0, 0.0, 1.0],
            r: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
            p: [k[(0, 0)], 0.0, k[(0, 2)], 0.0, 0.0, k[(1, 1)], k[(1, 2)], 0.0, 0.0, 0.0, 1.0, 0.0],
        },
    )
}

/// The touchdowns and the crash the contact tracker has seen since the last call, on
/// `/truth/contact` and `/events` (`logged` and `crash_logged` say what went already).
fn record_contacts(log: &mut Log, t_ns: u64, contact: &crate::world::contact::ContactTracker, logged: &mut usize, crash_logged: &mut bool) -> Result<()> {
    for td in &contact.touchdowns[*logged..] {
        log.rec.write(Topic::TruthContact, t_ns, &Contact::touchdown(td))?;
        log.event(t_ns, 2, &format!("touchdown on the {:?} at {:.2} s, {:.2} m/s", td.surface, td.time_s, td.impact_speed_mps))?;
    }
    *logged = contact.touchdowns.len();
    if let (Some((t, cause)), false) = (contact.crash, *crash_logged) {
        *crash_logged = true;
        log.rec.write(Topic::TruthContact, t_ns, &Contact::Crash { time_s: t, cause: cause.into() })?;
        log.event(t_ns, 4, &format!("crash: {cause:?} at {t:.2} s"))?;
    }
    Ok(())
}
