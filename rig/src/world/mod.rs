//! The simulated world: the multicopter, the wind, the platform carrying the pad and the
//! contact between them, advanced by a simulated clock in fixed steps.

pub mod contact;
pub mod frames;
pub mod multicopter;
pub mod platform;
pub mod wind;

use nalgebra::Vector3;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use contact::{ContactForces, ContactModel, ContactTracker};
use multicopter::{Airframe, BodyState, Multicopter};
use platform::{Platform, PlatformConfig};
use wind::Wind;

/// The physics step: 1 kHz.
pub const PHYSICS_STEP_US: u64 = 1000;

#[derive(Clone)]
pub struct World {
    time_us: u64,
    pub vehicle: Multicopter,
    pub wind: Wind,
    pub platform: Platform,
    pub contact_model: ContactModel,
    pub contact: ContactTracker,
    /// The air's velocity at the vehicle in the last step, NED.
    pub air_vel_in_ned: Vector3<f64>,
    pub last_contact: ContactForces,
    rng: ChaCha8Rng,
}

impl World {
    /// A world with the vehicle resting level on the ground at the take-off point
    /// (the NED origin), its springs already settled.
    pub fn new(airframe: Airframe, wind: Wind, platform: &PlatformConfig, seed: u64) -> Self {
        let contact_model = ContactModel::default();
        let feet_depth = airframe.feet_in_body[0].z;
        let settle = airframe.weight_n() / (airframe.feet_in_body.len() as f64 * contact_model.stiffness_n_per_m);
        let start = BodyState::at_rest(Vector3::new(0.0, 0.0, -feet_depth + settle), 0.0);
        let mut vehicle = Multicopter::new(airframe, start);
        vehicle.specific_force_in_body = Vector3::new(0.0, 0.0, -frames::GRAVITY_MPS2);
        Self {
            time_us: 0,
            vehicle,
            wind,
            platform: Platform::new(platform),
            contact_model,
            contact: ContactTracker::default(),
            air_vel_in_ned: Vector3::zeros(),
            last_contact: ContactForces {
                force_in_ned: Vector3::zeros(),
                torque_in_body: Vector3::zeros(),
                feet_in_contact: 4,
                on_pad_feet: 0,
            },
            rng: ChaCha8Rng::seed_from_u64(seed),
        }
    }

    pub fn time_us(&self) -> u64 {
        self.time_us
    }

    pub fn time_s(&self) -> f64 {
        self.time_us as f64 * 1e-6
    }

    /// One physics step under the given motor commands (PX4 order, 0..1).
    pub fn step(&mut self, motor_commands: &[f64; 4]) {
        let dt = PHYSICS_STEP_US as f64 * 1e-6;
        let t = self.time_s();
        self.platform.step(dt);
        let altitude = -self.vehicle.state.pos_in_ned.z;
        self.air_vel_in_ned = self.wind.step(t, dt, altitude, &mut self.rng);
        let contact = self.contact.step(
            t,
            &self.contact_model,
            &self.vehicle.airframe,
            &self.vehicle.state,
            &self.platform,
        );
        self.vehicle.step(
            dt,
            motor_commands,
            &self.air_vel_in_ned,
            &contact.force_in_ned,
            &contact.torque_in_body,
        );
        self.last_contact = contact;
        self.time_us += PHYSICS_STEP_US;
    }

    /// A step with the vehicle's state given from outside (an attached vehicle's
    /// telemetry, flown by another simulator): the platform moves on and the contact
    /// tracker watches the vehicle's pose; nothing integrates it, and no wind reaches
    /// it.
    pub fn step_observed(&mut self, dt_us: u64, state: BodyState) {
        let t = self.time_s();
        self.platform.step(dt_us as f64 * 1e-6);
        self.air_vel_in_ned = Vector3::zeros();
        self.vehicle.state = state;
        self.last_contact = self.contact.step(t, &self.contact_model, &self.vehicle.airframe, &self.vehicle.state, &self.platform);
        self.time_us += dt_us;
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn resting_vehicle_stays_put() {
        let mut world = World::new(Airframe::iris(), Wind::calm(), &PlatformConfig::default(), 1);
        let start = world.vehicle.state.pos_in_ned;
        for _ in 0..5000 {
            world.step(&[0.0; 4]);
        }
        let moved = (world.vehicle.state.pos_in_ned - start).norm();
        assert!(moved < 2e-3, "moved {moved} m");
        assert!(world.contact.touchdowns.is_empty());
        // At rest the accelerometer reads the reaction to gravity.
        assert!((world.vehicle.specific_force_in_body.z + frames::GRAVITY_MPS2).abs() < 0.05);
    }
}
