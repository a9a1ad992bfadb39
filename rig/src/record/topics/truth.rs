//! The world's truth: `/truth/state`, `/wind`, `/truth/contact` (NED, metres, m/s,
//! radians, simulated seconds from the run's start).

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::Payload;

/// The true state of the world (NED, metres, m/s, radians)
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct TruthState {
    /// Simulated seconds.
    pub time_s: f64,
    /// The drone's centre of mass, m.
    pub drone_pos_ned: [f64; 3],
    /// m/s.
    pub drone_vel_ned: [f64; 3],
    /// The drone's attitude, NED from body (FRD), w x y z.
    pub drone_quat_wxyz: [f64; 4],
    /// The pad's centre, m.
    pub platform_pos_ned: [f64; 3],
    /// m/s.
    pub platform_vel_ned: [f64; 3],
    /// The platform's heading, radians from north, clockwise.
    pub platform_heading: f64,
    /// Feet touching any surface.
    pub feet_in_contact: u8,
    /// Feet touching the pad.
    pub feet_on_pad: u8,
    /// The vehicle side reports its motors armed.
    pub armed: bool,
    /// The flight mode's name as the vehicle side reports it.
    pub mode: String,
    /// Each rotor's thrust, N, in PX4's motor order (a motor fault shows here). Absent
    /// in records written before it was.
    #[serde(default)]
    pub rotor_thrust_n: [f64; 4],
    /// The motor commands the rotors were given, 0 to 1 (a weak motor is driven
    /// harder). Absent in older records.
    #[serde(default)]
    pub motor_commands: [f64; 4],
}

impl Payload for TruthState {
    const SCHEMA: &'static str = "rig.TruthState";
}

impl TruthState {
    /// The world now.
    pub fn of(world: &crate::world::World, t_ns: u64, armed: bool, mode: &str) -> Self {
        let s = &world.vehicle.state;
        let p = &world.platform.state;
        let q = s.ned_from_body;
        let c = &world.last_contact;
        Self {
            time_s: t_ns as f64 * 1e-9,
            drone_pos_ned: s.pos_in_ned.into(),
            drone_vel_ned: s.vel_in_ned.into(),
            drone_quat_wxyz: [q.w, q.i, q.j, q.k],
            platform_pos_ned: p.pad_centre_in_ned.into(),
            platform_vel_ned: p.vel_in_ned.into(),
            platform_heading: p.heading,
            feet_in_contact: c.feet_in_contact,
            feet_on_pad: c.on_pad_feet,
            armed,
            mode: mode.to_string(),
            rotor_thrust_n: world.vehicle.rotor_thrust_n,
            motor_commands: world.vehicle.motor_commands,
        }
    }
}

/// The air's velocity at the vehicle, NED, m/s
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct Wind {
    /// Simulated seconds.
    pub time_s: f64,
    /// m/s.
    pub air_vel_ned: [f64; 3],
}

impl Payload for Wind {
    const SCHEMA: &'static str = "rig.Wind";
}

/// What a touchdown touched.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "lowercase")]
pub enum Surface {
    Ground,
    Pad,
}

impl From<crate::world::contact::Surface> for Surface {
    fn from(s: crate::world::contact::Surface) -> Self {
        match s {
            crate::world::contact::Surface::Ground => Surface::Ground,
            crate::world::contact::Surface::Pad => Surface::Pad,
        }
    }
}

/// Why the vehicle counts as crashed.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
pub enum CrashCause {
    /// A touchdown faster than the contact model's crash speed.
    HardImpact,
    /// Tilted past the contact model's tip-over angle.
    TippedOver,
}

impl From<crate::world::contact::CrashCause> for CrashCause {
    fn from(c: crate::world::contact::CrashCause) -> Self {
        match c {
            crate::world::contact::CrashCause::HardImpact => CrashCause::HardImpact,
            crate::world::contact::CrashCause::TippedOver => CrashCause::TippedOver,
        }
    }
}

/// A touchdown or a crash
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Contact {
    /// The first contact after flight.
    Touchdown {
        /// Simulated seconds.
        time_s: f64,
        /// What it touched.
        surface: Surface,
        /// The centre of mass at touchdown, NED, m.
        pos_ned: [f64; 3],
        /// Where it touched from the pad's centre, in the pad's frame (x along the
        /// rover's heading), m; null off the pad.
        offset_in_pad_m: Option<[f64; 2]>,
        /// Vertical speed relative to the surface, m/s.
        impact_speed_mps: f64,
        /// Horizontal speed relative to the surface, m/s.
        slip_speed_mps: f64,
    },
    /// The vehicle crashed (once per run, with the first cause).
    Crash {
        /// Simulated seconds.
        time_s: f64,
        cause: CrashCause,
    },
}

impl Payload for Contact {
    const SCHEMA: &'static str = "rig.Contact";
}

impl Contact {
    pub fn touchdown(td: &crate::world::contact::Touchdown) -> Self {
        Contact::Touchdown {
            time_s: td.time_s,
            surface: td.surface.into(),
            pos_ned: td.pos_in_ned,
            offset_in_pad_m: td.offset_in_pad_m,
            impact_speed_mps: td.impact_speed_mps,
            slip_speed_mps: td.slip_speed_mps,
        }
    }
}
