//! Sensor and vehicle faults: what the active ones add up to, for the backend that
//! injects them. The rig's sensor models take `SensorFaults` (px4-sitl, pixhawk), the
//! built-in flight stack takes the GPS's loss, the world takes the motors' health,
//! and PX4's own failure injection becomes MAV_CMD_INJECT_FAILURE. No I/O.

use nalgebra::Vector3;

use super::{FaultKind, FaultSpec, PX4_FAILURE_TYPES, PX4_FAILURE_UNITS};
use crate::sensors::{GpsFault, SensorFaults};

/// What the active sensor and vehicle faults do now.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct VehicleFaults {
    pub sensors: SensorFaults,
    /// The share of each motor's thrust it gives, in the world's (PX4's) motor order.
    pub rotor_health: [f64; 4],
}

impl Default for VehicleFaults {
    fn default() -> Self {
        Self { sensors: SensorFaults::default(), rotor_health: [1.0; 4] }
    }
}

impl VehicleFaults {
    /// The sum of the active faults: offsets and biases add, the worst GPS state and
    /// the weakest motor win.
    pub fn of<'a>(active: impl IntoIterator<Item = &'a FaultSpec>) -> Self {
        let mut out = Self::default();
        let s = &mut out.sensors;
        for f in active {
            let p = &f.params;
            let v = |x: Option<f64>, y: Option<f64>, z: Option<f64>| Vector3::new(x.unwrap_or(0.0), y.unwrap_or(0.0), z.unwrap_or(0.0));
            match f.kind {
                FaultKind::GpsLoss => s.gps = GpsFault::Lost,
                FaultKind::GpsDegraded => {
                    let degraded = GpsFault::Degraded { eph_m: p.eph_m.unwrap_or(5.0), satellites: p.satellites.unwrap_or(5) };
                    s.gps = match s.gps {
                        GpsFault::Lost => GpsFault::Lost,
                        GpsFault::Degraded { eph_m, .. } if eph_m >= p.eph_m.unwrap_or(5.0) => s.gps,
                        _ => degraded,
                    };
                }
                FaultKind::GpsGlitch => s.gps_offset_in_ned += v(p.north_m, p.east_m, p.down_m),
                FaultKind::MagInterference => {
                    let bearing = p.bearing_deg.unwrap_or(90.0).to_radians();
                    s.mag_bias_in_body += Vector3::new(bearing.cos(), bearing.sin(), 0.0) * p.gauss.unwrap_or(0.0);
                }
                FaultKind::BaroDrift => s.baro_drift_mps += p.rate_mps.unwrap_or(0.0),
                FaultKind::BaroFreeze => s.baro_frozen = true,
                FaultKind::ImuBias => {
                    s.accel_bias_in_body += v(p.accel_x_mps2, p.accel_y_mps2, p.accel_z_mps2);
                    s.gyro_bias_in_body += v(p.gyro_x_rads, p.gyro_y_rads, p.gyro_z_rads);
                }
                FaultKind::MotorFailure => {
                    if let Some(m) = p.motor.filter(|m| (1..=4).contains(m)) {
                        let health = &mut out.rotor_health[usize::from(m - 1)];
                        *health = health.min(p.thrust.unwrap_or(0.0));
                    }
                }
                _ => {}
            }
        }
        out
    }

    pub fn gps_lost(&self) -> bool {
        self.sensors.gps == GpsFault::Lost
    }
}

/// PX4's failure injection: MAV_CMD_INJECT_FAILURE's first three parameters (unit,
/// type, instance) for a fault starting (its failure) or ending (FAILURE_TYPE_OK).
pub fn inject_failure_params(spec: &FaultSpec, active: bool) -> Option<[f32; 3]> {
    let value = |table: &[(&str, u32)], name: Option<&str>| table.iter().find(|(n, _)| Some(*n) == name).map(|(_, v)| *v as f32);
    let unit = value(&PX4_FAILURE_UNITS, spec.params.unit.as_deref())?;
    let failure = if active { value(&PX4_FAILURE_TYPES, spec.params.failure.as_deref())? } else { 0.0 };
    Some([unit, failure, f32::from(spec.params.instance.unwrap_or(0))])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::run::faults::FaultParams;
    use mavlink::dialects::common::{FailureType, FailureUnit};

    fn spec(kind: FaultKind, params: FaultParams) -> FaultSpec {
        FaultSpec { kind, target: String::new(), at_s: None, duration_s: None, trigger: None, params }
    }

    #[test]
    fn active_faults_add_up_and_the_worst_wins() {
        assert_eq!(VehicleFaults::of([]), VehicleFaults::default());
        let glitch = spec(FaultKind::GpsGlitch, FaultParams { north_m: Some(10.0), ..Default::default() });
        let glitch2 = spec(FaultKind::GpsGlitch, FaultParams { east_m: Some(-3.0), ..Default::default() });
        let degraded = spec(FaultKind::GpsDegraded, FaultParams { eph_m: Some(4.0), ..Default::default() });
        let lost = spec(FaultKind::GpsLoss, FaultParams::default());
        let f = VehicleFaults::of([&glitch, &glitch2, &degraded]);
        assert_eq!(f.sensors.gps_offset_in_ned, Vector3::new(10.0, -3.0, 0.0));
        assert_eq!(f.sensors.gps, GpsFault::Degraded { eph_m: 4.0, satellites: 5 });
        assert!(!f.gps_lost() && VehicleFaults::of([&degraded, &lost]).gps_lost() && VehicleFaults::of([&lost, &degraded]).gps_lost());
        let mag = spec(FaultKind::MagInterference, FaultParams { gauss: Some(0.3), ..Default::default() });
        let m = VehicleFaults::of([&mag]).sensors.mag_bias_in_body;
        assert!(m.x.abs() < 1e-12 && (m.y - 0.3).abs() < 1e-12, "90 degrees: to the right, {m:?}");
        let weak = spec(FaultKind::MotorFailure, FaultParams { motor: Some(2), thrust: Some(0.6), ..Default::default() });
        let dead = spec(FaultKind::MotorFailure, FaultParams { motor: Some(2), ..Default::default() });
        assert_eq!(VehicleFaults::of([&weak]).rotor_health, [1.0, 0.6, 1.0, 1.0]);
        assert_eq!(VehicleFaults::of([&dead, &weak]).rotor_health, [1.0, 0.0, 1.0, 1.0]);
    }

    #[test]
    fn px4s_failure_names_are_mavlinks() {
        for (name, value) in PX4_FAILURE_UNITS {
            let unit = spec(FaultKind::Px4Failure, FaultParams { unit: Some(name.into()), failure: Some("OFF".into()), instance: Some(1), ..Default::default() });
            assert_eq!(inject_failure_params(&unit, true), Some([value as f32, 1.0, 1.0]));
            assert_eq!(inject_failure_params(&unit, false), Some([value as f32, 0.0, 1.0]), "its end: OK");
        }
        assert_eq!(FailureUnit::FAILURE_UNIT_SENSOR_GPS as u32, 4);
        assert_eq!(FailureUnit::FAILURE_UNIT_SYSTEM_MAVLINK_SIGNAL as u32, 105);
        assert_eq!(FailureType::FAILURE_TYPE_INTERMITTENT as u32, 7);
    }
}
