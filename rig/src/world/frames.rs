//! Small helpers for the world's frames: NED (north, east, down) with its origin at the
//! take-off point, and body FRD (forward, right, down).

use nalgebra::{UnitQuaternion, Vector3};

pub const GRAVITY_MPS2: f64 = 9.80665;

/// Yaw (heading, rad, clockwise from north) of a body attitude.
pub fn yaw_of(ned_from_body: &UnitQuaternion<f64>) -> f64 {
    ned_from_body.euler_angles().2
}

/// The rotation about down by `yaw` rad: maps heading-frame vectors into NED.
pub fn ned_from_heading(yaw: f64) -> UnitQuaternion<f64> {
    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw)
}

/// Angle between body down and NED down: 0 when level.
pub fn tilt_of(ned_from_body: &UnitQuaternion<f64>) -> f64 {
    let down_of_body_in_ned = ned_from_body * Vector3::z();
    down_of_body_in_ned.z.clamp(-1.0, 1.0).acos()
}

/// Wraps an angle into (-pi, pi].
pub fn wrap_pi(angle: f64) -> f64 {
    let mut a = angle % std::f64::consts::TAU;
    if a > std::f64::consts::PI {
        a -= std::f64::consts::TAU;
    } else if a <= -std::f64::consts::PI {
        a += std::f64::consts::TAU;
    }
    a
}

/// Unit vector in the NED horizontal plane that points the way a wind "from" a bearing
/// blows: meteorological convention, bearing in degrees clockwise from north.
pub fn toward_from_bearing(from_deg: f64) -> Vector3<f64> {
    let toward = (from_deg + 180.0).to_radians();
    Vector3::new(toward.cos(), toward.sin(), 0.0)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wind_from_west_blows_east() {
        let v = toward_from_bearing(270.0);
        assert!((v.y - 1.0).abs() < 1e-12 && v.x.abs() < 1e-12);
    }

    #[test]
    fn wrap_keeps_range() {
        for a in [-10.0, -3.2, 0.0, 3.2, 10.0_f64] {
            let w = wrap_pi(a);
            assert!(w > -std::f64::consts::PI && w <= std::f64::consts::PI);
            assert!(((w - a) / std::f64::consts::TAU).fract().abs() < 1e-9 || ((w - a) / std::f64::consts::TAU).fract().abs() > 1.0 - 1e-9);
        }
    }
}
