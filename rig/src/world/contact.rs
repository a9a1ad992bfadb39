//! Contact of the landing gear with the ground and the pad: soft spring-damper feet with
//! friction (an inelastic contact would read tens of g on an IMU), and the touchdown,
//! tip-over and crash events a verdict needs.

use nalgebra::Vector3;
use serde::Serialize;

use super::multicopter::{Airframe, BodyState};
use super::platform::Platform;

/// Per-foot contact constants.
#[derive(Debug, Clone, Copy)]
pub struct ContactModel {
    pub stiffness_n_per_m: f64,
    pub damping_n_s_per_m: f64,
    pub friction_coefficient: f64,
    /// Viscous regularisation of Coulomb friction, N per m/s of slip.
    pub slip_damping_n_s_per_m: f64,
    /// Impact speeds above this count as a crash.
    pub crash_impact_speed_mps: f64,
    /// Tilt while touching a surface above this counts as tipped over.
    pub tip_over_tilt_rad: f64,
}

impl Default for ContactModel {
    fn default() -> Self {
        Self {
            stiffness_n_per_m: 800.0,
            damping_n_s_per_m: 40.0,
            friction_coefficient: 0.8,
            slip_damping_n_s_per_m: 150.0,
            crash_impact_speed_mps: 3.0,
            tip_over_tilt_rad: 60f64.to_radians(),
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "lowercase")]
pub enum Surface {
    Ground,
    Pad,
}

/// The first contact after flight.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Touchdown {
    pub time_s: f64,
    pub surface: Surface,
    /// Centre of mass at touchdown, NED.
    pub pos_in_ned: [f64; 3],
    /// Where it touched relative to the pad's centre, in the pad's frame (x along the
    /// rover's heading); present when it touched the pad.
    pub offset_in_pad_m: Option<[f64; 2]>,
    /// Vertical speed relative to the surface.
    pub impact_speed_mps: f64,
    /// Horizontal speed relative to the surface.
    pub slip_speed_mps: f64,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum CrashCause {
    HardImpact,
    TippedOver,
}

/// Forces this step plus what the contact tracker learned.
#[derive(Debug, Clone, Copy)]
pub struct ContactForces {
    pub force_in_ned: Vector3<f64>,
    pub torque_in_body: Vector3<f64>,
    pub feet_in_contact: u8,
    pub on_pad_feet: u8,
}

/// Remembers contact history: when the vehicle has flown, the touchdowns that followed,
/// and a crash.
#[derive(Debug, Clone, Default)]
pub struct ContactTracker {
    airborne: bool,
    pub touchdowns: Vec<Touchdown>,
    pub crash: Option<(f64, CrashCause)>,
}

/// Clearance that makes the vehicle count as having flown.
const AIRBORNE_CLEARANCE_M: f64 = 0.15;

pub fn surface_under(platform: &Platform, point_in_ned: &Vector3<f64>) -> (Surface, f64, Vector3<f64>) {
    let deck_z = platform.state.pad_centre_in_ned.z;
    // A foot above (or slightly into) the deck, inside its outline, stands on the pad.
    if platform.is_over_pad(point_in_ned) && point_in_ned.z <= deck_z + 0.05 {
        (Surface::Pad, deck_z, platform.vel_of_point_in_ned(point_in_ned))
    } else {
        (Surface::Ground, 0.0, Vector3::zeros())
    }
}

impl ContactTracker {
    pub fn step(
        &mut self,
        time_s: f64,
        model: &ContactModel,
        airframe: &Airframe,
        state: &BodyState,
        platform: &Platform,
    ) -> ContactForces {
        let mut force_in_ned = Vector3::zeros();
        let mut torque_in_body = Vector3::zeros();
        let mut feet_in_contact = 0u8;
        let mut on_pad_feet = 0u8;
        let mut min_clearance = f64::INFINITY;
        let mut first_contact: Option<(Surface, Vector3<f64>, Vector3<f64>)> = None;
        for foot_in_body in &airframe.feet_in_body {
            let foot_in_ned = state.point_in_ned(foot_in_body);
            let (surface, surface_z, surface_vel) = surface_under(platform, &foot_in_ned);
            let penetration = foot_in_ned.z - surface_z;
            min_clearance = min_clearance.min(-penetration);
            if penetration <= 0.0 {
                continue;
            }
            let rel_vel = state.vel_of_point_in_ned(foot_in_body) - surface_vel;
            let normal = (model.stiffness_n_per_m * penetration + model.damping_n_s_per_m * rel_vel.z).max(0.0);
            let slip = rel_vel.xy();
            let friction_mag = (model.slip_damping_n_s_per_m * slip.norm()).min(model.friction_coefficient * normal);
            let friction = if slip.norm() > 1e-9 { -slip.normalize() * friction_mag } else { slip * 0.0 };
            let f = Vector3::new(friction.x, friction.y, -normal);
            force_in_ned += f;
            torque_in_body += foot_in_body.cross(&(state.ned_from_body.inverse() * f));
            feet_in_contact += 1;
            if surface == Surface::Pad {
                on_pad_feet += 1;
            }
            if first_contact.is_none() {
                first_contact = Some((surface, rel_vel, foot_in_ned));
            }
        }

        if min_clearance > AIRBORNE_CLEARANCE_M {
            self.airborne = true;
        }
        if let Some((surface, rel_vel, _)) = first_contact {
            if self.airborne {
                self.airborne = false;
                let pos = state.pos_in_ned;
                let offset_in_pad_m = (surface == Surface::Pad).then(|| {
                    let p = platform.point_in_pad(&pos);
                    [p.x, p.y]
                });
                let touchdown = Touchdown {
                    time_s,
                    surface,
                    pos_in_ned: [pos.x, pos.y, pos.z],
                    offset_in_pad_m,
                    impact_speed_mps: rel_vel.z.max(0.0),
                    slip_speed_mps: rel_vel.xy().norm(),
                };
                if touchdown.impact_speed_mps > model.crash_impact_speed_mps && self.crash.is_none() {
                    self.crash = Some((time_s, CrashCause::HardImpact));
                }
                self.touchdowns.push(touchdown);
            }
            if self.crash.is_none() && super::frames::tilt_of(&state.ned_from_body) > model.tip_over_tilt_rad {
                self.crash = Some((time_s, CrashCause::TippedOver));
            }
        }
        ContactForces { force_in_ned, torque_in_body, feet_in_contact, on_pad_feet }
    }
}
