//! A 6-DoF quad-X multicopter: rigid body, rotors with first-order motor lag, and drag
//! against the air so that wind pushes it.

use nalgebra::{Matrix3, UnitQuaternion, Vector2, Vector3};
use serde::{Deserialize, Serialize};

use super::frames::GRAVITY_MPS2;

/// Which way a rotor turns, seen from above.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Spin {
    Ccw,
    Cw,
}

impl Spin {
    /// Sign of the reaction torque about body down: a CCW rotor (seen from above) pushes
    /// the body clockwise seen from above, which is positive yaw in FRD.
    pub fn yaw_sign(self) -> f64 {
        match self {
            Spin::Ccw => 1.0,
            Spin::Cw => -1.0,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Rotor {
    /// Position in the body plane (x forward, y right), metres.
    pub pos_in_body: Vector2<f64>,
    pub spin: Spin,
}

/// The airframe's physical constants.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Airframe {
    pub mass_kg: f64,
    /// Principal moments of inertia about body x, y, z.
    pub inertia_kgm2: Vector3<f64>,
    /// In PX4's quad-X motor order (the order of HIL_ACTUATOR_CONTROLS).
    pub rotors: [Rotor; 4],
    pub max_thrust_per_rotor_n: f64,
    /// Reaction torque per unit thrust (m): yaw authority.
    pub torque_per_thrust_m: f64,
    /// Time constant of a rotor's thrust following its command.
    pub motor_time_constant_s: f64,
    /// Linear drag against the air along north, east and down, N per m/s. Taken in
    /// NED rather than body axes: a tilted body-frame drag would also lift, which PX4's
    /// controllers (and real quads, to first order) do not see.
    pub drag_linear: Vector3<f64>,
    /// Quadratic drag against the air along north, east and down, N per (m/s)^2.
    pub drag_quadratic: Vector3<f64>,
    /// The share of the horizontal drag the spinning rotors make (their H-force, in
    /// the rotor discs' plane), the rest being the body's. Rotor drag needs spinning
    /// rotors: it is whole at `rotor_drag_full_thrust_share` of the total maximum
    /// thrust and above (every armed flight: PX4's MPC_THR_MIN is 0.12) and fades
    /// with the rotors' speed (the square root of thrust) below, to none once they
    /// stop. A disarmed airframe on the deck of an 8 m/s rover then feels the body's
    /// drag, not a flying quad's.
    pub rotor_drag_share: f64,
    pub rotor_drag_full_thrust_share: f64,
    /// Rotational damping, N m per rad/s.
    pub angular_damping: f64,
    /// Landing-gear contact points in the body frame (z down from the centre of mass).
    pub feet_in_body: [Vector3<f64>; 4],
}

impl Airframe {
    /// The paper's 2.5 kg Iris-class quad with PX4 `none_iris` rotor geometry. The rotor
    /// thrust is chosen so that PX4's assumption holds: hover at 0.5 throttle with a
    /// linear thrust curve (MPC_THR_HOVER 0.5, THR_MDL_FAC 0).
    pub fn iris() -> Self {
        let mass_kg = 2.5;
        Self {
            mass_kg,
            // Gazebo's 1.5 kg Iris inertia scaled by mass.
            inertia_kgm2: Vector3::new(0.0485, 0.0485, 0.092),
            rotors: [
                Rotor { pos_in_body: Vector2::new(0.1515, 0.245), spin: Spin::Ccw },
                Rotor { pos_in_body: Vector2::new(-0.1515, -0.1875), spin: Spin::Ccw },
                Rotor { pos_in_body: Vector2::new(0.1515, -0.245), spin: Spin::Cw },
                Rotor { pos_in_body: Vector2::new(-0.1515, 0.1875), spin: Spin::Cw },
            ],
            max_thrust_per_rotor_n: mass_kg * GRAVITY_MPS2 / 4.0 / 0.5,
            torque_per_thrust_m: 0.05,
            motor_time_constant_s: 0.02,
            drag_linear: Vector3::new(0.25, 0.25, 0.1),
            // Horizontal: about 20 degrees of tilt holds against 8 m/s of wind.
            // Vertical: a terminal speed near 20 m/s.
            drag_quadratic: Vector3::new(0.15, 0.15, 0.06),
            // The body's share a quarter to a third: a 2.5 kg quad with its battery
            // shows the air about 0.05-0.1 m^2 of flat plate (2-4 N at 8 m/s, against
            // the 11.6 N of the flying drag above).
            rotor_drag_share: 0.7,
            rotor_drag_full_thrust_share: 0.1,
            angular_damping: 0.01,
            feet_in_body: [
                Vector3::new(0.12, 0.16, 0.12),
                Vector3::new(0.12, -0.16, 0.12),
                Vector3::new(-0.12, 0.16, 0.12),
                Vector3::new(-0.12, -0.16, 0.12),
            ],
        }
    }

    pub fn weight_n(&self) -> f64 {
        self.mass_kg * GRAVITY_MPS2
    }

    /// What share of the horizontal drag acts at this total rotor thrust: all of it
    /// from `rotor_drag_full_thrust_share` of the maximum up, the body's alone with the
    /// rotors stopped.
    pub fn horizontal_drag_scale(&self, thrust_total_n: f64) -> f64 {
        let full_n = self.rotor_drag_full_thrust_share * self.rotors.len() as f64 * self.max_thrust_per_rotor_n;
        let spin = if full_n > 0.0 { (thrust_total_n.max(0.0) / full_n).sqrt().min(1.0) } else { 1.0 };
        1.0 - self.rotor_drag_share * (1.0 - spin)
    }
}

/// The true kinematic state of the vehicle.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BodyState {
    pub pos_in_ned: Vector3<f64>,
    pub vel_in_ned: Vector3<f64>,
    pub ned_from_body: UnitQuaternion<f64>,
    /// Angular velocity in body FRD, rad/s.
    pub rate_in_body: Vector3<f64>,
}

impl BodyState {
    pub fn at_rest(pos_in_ned: Vector3<f64>, yaw: f64) -> Self {
        Self {
            pos_in_ned,
            vel_in_ned: Vector3::zeros(),
            ned_from_body: UnitQuaternion::from_euler_angles(0.0, 0.0, yaw),
            rate_in_body: Vector3::zeros(),
        }
    }

    /// Velocity in NED of a point fixed to the body.
    pub fn vel_of_point_in_ned(&self, point_in_body: &Vector3<f64>) -> Vector3<f64> {
        self.vel_in_ned + self.ned_from_body * self.rate_in_body.cross(point_in_body)
    }

    pub fn point_in_ned(&self, point_in_body: &Vector3<f64>) -> Vector3<f64> {
        self.pos_in_ned + self.ned_from_body * point_in_body
    }
}

/// The multicopter: airframe, state and the rotors' current thrust.
#[derive(Debug, Clone)]
pub struct Multicopter {
    pub airframe: Airframe,
    pub state: BodyState,
    /// Each rotor's current thrust, N (lags its command).
    pub rotor_thrust_n: [f64; 4],
    /// Specific force in body FRD of the last step (what an accelerometer reads).
    pub specific_force_in_body: Vector3<f64>,
    /// The share of each rotor's thrust that it still gives (1: healthy, 0: dead), a
    /// motor fault's.
    pub rotor_health: [f64; 4],
    /// The motor commands of the last step, 0 to 1.
    pub motor_commands: [f64; 4],
    inertia: Matrix3<f64>,
    inertia_inv: Matrix3<f64>,
}

impl Multicopter {
    pub fn new(airframe: Airframe, state: BodyState) -> Self {
        let inertia = Matrix3::from_diagonal(&airframe.inertia_kgm2);
        let inertia_inv = Matrix3::from_diagonal(&airframe.inertia_kgm2.map(|i| 1.0 / i));
        Self {
            airframe,
            state,
            rotor_thrust_n: [0.0; 4],
            specific_force_in_body: Vector3::new(0.0, 0.0, -GRAVITY_MPS2),
            rotor_health: [1.0; 4],
            motor_commands: [0.0; 4],
            inertia,
            inertia_inv,
        }
    }

    /// Advances one step of `dt` under motor commands in [0, 1], the air's velocity and
    /// external contact force and torque (NED force at the centre of mass, body torque).
    pub fn step(
        &mut self,
        dt: f64,
        motor_commands: &[f64; 4],
        air_vel_in_ned: &Vector3<f64>,
        contact_force_in_ned: &Vector3<f64>,
        contact_torque_in_body: &Vector3<f64>,
    ) {
        self.motor_commands = motor_commands.map(|c| c.clamp(0.0, 1.0));
        let af = &self.airframe;
        // First-order lag, exact for a constant command over the step.
        let lag = 1.0 - (-dt / af.motor_time_constant_s).exp();
        let mut thrust_total = 0.0;
        let mut torque_in_body = Vector3::zeros();
        for (i, rotor) in af.rotors.iter().enumerate() {
            let command = motor_commands[i].clamp(0.0, 1.0);
            let target = command * af.max_thrust_per_rotor_n * self.rotor_health[i];
            self.rotor_thrust_n[i] += (target - self.rotor_thrust_n[i]) * lag;
            let thrust = self.rotor_thrust_n[i];
            thrust_total += thrust;
            // Thrust acts along body -z at (x, y, 0): r x F = (-y F, x F, 0).
            torque_in_body.x += -rotor.pos_in_body.y * thrust;
            torque_in_body.y += rotor.pos_in_body.x * thrust;
            torque_in_body.z += rotor.spin.yaw_sign() * af.torque_per_thrust_m * thrust;
        }

        let s = &mut self.state;
        let body_from_ned = s.ned_from_body.inverse();
        let air_rel_in_ned = s.vel_in_ned - air_vel_in_ned;
        let mut drag_in_ned = -(af.drag_linear.component_mul(&air_rel_in_ned)
            + af.drag_quadratic.component_mul(&air_rel_in_ned.abs().component_mul(&air_rel_in_ned)));
        let horizontal_drag_scale = af.horizontal_drag_scale(thrust_total);
        drag_in_ned.x *= horizontal_drag_scale;
        drag_in_ned.y *= horizontal_drag_scale;
        let thrust_in_body = Vector3::new(0.0, 0.0, -thrust_total);
        let non_gravity_in_body = thrust_in_body + body_from_ned * (drag_in_ned + contact_force_in_ned);
        self.specific_force_in_body = non_gravity_in_body / af.mass_kg;

        let accel_in_ned =
            s.ned_from_body * self.specific_force_in_body + Vector3::new(0.0, 0.0, GRAVITY_MPS2);
        torque_in_body += contact_torque_in_body - af.angular_damping * s.rate_in_body;
        let gyroscopic = s.rate_in_body.cross(&(self.inertia * s.rate_in_body));
        let angular_accel = self.inertia_inv * (torque_in_body - gyroscopic);

        // Semi-implicit Euler: velocities first, then positions with the new velocities.
        s.vel_in_ned += accel_in_ned * dt;
        s.pos_in_ned += s.vel_in_ned * dt;
        s.rate_in_body += angular_accel * dt;
        s.ned_from_body *= UnitQuaternion::from_scaled_axis(s.rate_in_body * dt);
        s.ned_from_body.renormalize_fast();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hover_command_balances_weight() {
        let af = Airframe::iris();
        let hover_total = 4.0 * 0.5 * af.max_thrust_per_rotor_n;
        assert!((hover_total - af.weight_n()).abs() < 1e-9);
    }

    #[test]
    fn free_fall_without_drag_follows_g() {
        let mut airframe = Airframe::iris();
        airframe.drag_linear = Vector3::zeros();
        airframe.drag_quadratic = Vector3::zeros();
        let mut mc = Multicopter::new(airframe, BodyState::at_rest(Vector3::new(0.0, 0.0, -100.0), 0.0));
        let dt = 0.001;
        for _ in 0..2000 {
            mc.step(dt, &[0.0; 4], &Vector3::zeros(), &Vector3::zeros(), &Vector3::zeros());
        }
        let t = 2.0;
        assert!((mc.state.vel_in_ned.z - GRAVITY_MPS2 * t).abs() < 1e-9);
        // Semi-implicit Euler: the fall is g t^2 / 2 within one step's worth.
        let fallen = mc.state.pos_in_ned.z + 100.0;
        assert!((fallen - 0.5 * GRAVITY_MPS2 * t * t).abs() < GRAVITY_MPS2 * t * dt, "{fallen}");
        // An accelerometer in free fall reads nothing.
        assert!(mc.specific_force_in_body.norm() < 1e-12);
        assert_eq!(mc.state.ned_from_body, UnitQuaternion::identity());
    }

    #[test]
    fn drag_bounds_the_fall() {
        let mut mc = Multicopter::new(Airframe::iris(), BodyState::at_rest(Vector3::new(0.0, 0.0, -1000.0), 0.0));
        for _ in 0..20_000 {
            mc.step(0.001, &[0.0; 4], &Vector3::zeros(), &Vector3::zeros(), &Vector3::zeros());
        }
        let vz = mc.state.vel_in_ned.z;
        assert!(vz > 12.0 && vz < 25.0, "terminal speed {vz}");
    }

    #[test]
    fn stopped_rotors_leave_the_body_s_horizontal_drag_and_flight_keeps_all_of_it() {
        let af = Airframe::iris();
        let max_total = 4.0 * af.max_thrust_per_rotor_n;
        assert_eq!(af.horizontal_drag_scale(0.12 * max_total), 1.0, "MPC_THR_MIN and up: flying drag");
        assert_eq!(af.horizontal_drag_scale(af.weight_n()), 1.0);
        assert!((af.horizontal_drag_scale(0.0) - 0.3).abs() < 1e-12);
        // In an 8 m/s airflow: a disarmed airframe drifts downwind with a third of the
        // acceleration of one whose rotors spin.
        let air = Vector3::new(8.0, 0.0, 0.0);
        let push = |command: f64| {
            let mut mc = Multicopter::new(af.clone(), BodyState::at_rest(Vector3::new(0.0, 0.0, -100.0), 0.0));
            mc.rotor_thrust_n = [command * af.max_thrust_per_rotor_n; 4];
            mc.step(0.001, &[command; 4], &air, &Vector3::zeros(), &Vector3::zeros());
            mc.state.vel_in_ned.x / 0.001
        };
        let (stopped, spinning) = (push(0.0), push(0.5));
        assert!(spinning > 4.0 && (stopped / spinning - 0.3).abs() < 0.01, "{stopped:.2} against {spinning:.2} m/s^2");
    }
}
