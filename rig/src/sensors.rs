//! The sensors PX4 flies on when the rig is its simulator: IMU (accelerometer and gyro
//! with white noise, a bias and its random walk, int16 saturation), magnetometer (the
//! World Magnetic Model's field at home, into the body, with noise), barometer (the
//! standard atmosphere, noise), GPS (a slowly wandering position error, velocity noise,
//! latency, fix, satellites, eph/epv). Every draw comes from one seeded generator, so
//! a seed gives the same readings. `SensorFaults` says what is wrong with them now (a
//! scenario's sensor faults, `crate::run::faults::vehicle`). No I/O.

use std::collections::VecDeque;

use nalgebra::{UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::vehicle::autopilot::GeoOrigin;
use crate::world::frames::GRAVITY_MPS2;

/// Noise and timing of the sensors; the defaults are what PX4 v1.16 passes with margin
/// (`../shared/PX4.md`: per sample accel 0.05 m/s^2, gyro 0.005 rad/s, mag 0.002 G,
/// baro 0.1 m, GPS 0.3 m wandering and 0.05 m/s).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields, default)]
pub struct SensorConfig {
    pub accel_noise_mps2: f64,
    /// Initial bias, each axis drawn from N(0, this).
    pub accel_bias_mps2: f64,
    /// Bias random walk, per square root of a second.
    pub accel_bias_walk: f64,
    pub gyro_noise_rads: f64,
    pub gyro_bias_rads: f64,
    pub gyro_bias_walk: f64,
    pub mag_noise_gauss: f64,
    pub baro_noise_m: f64,
    /// GPS position error: a first-order Gauss-Markov walk of this size and time constant.
    pub gps_position_error_m: f64,
    pub gps_error_time_constant_s: f64,
    pub gps_velocity_noise_mps: f64,
    /// From the position's time to the message leaving the receiver.
    pub gps_latency_s: f64,
    pub gps_satellites: u8,
    /// The World Magnetic Model's date, YYYY-MM-DD (fixed, so runs repeat).
    pub magnetic_model_date: String,
    /// Air temperature at sea level, degrees C (the standard atmosphere's 15).
    pub sea_level_temperature_c: f64,
}

impl Default for SensorConfig {
    fn default() -> Self {
        Self {
            accel_noise_mps2: 0.05,
            accel_bias_mps2: 0.02,
            accel_bias_walk: 0.001,
            gyro_noise_rads: 0.005,
            gyro_bias_rads: 0.001,
            gyro_bias_walk: 0.0001,
            mag_noise_gauss: 0.002,
            baro_noise_m: 0.1,
            gps_position_error_m: 0.3,
            gps_error_time_constant_s: 60.0,
            gps_velocity_noise_mps: 0.05,
            gps_latency_s: 0.1,
            gps_satellites: 12,
            magnetic_model_date: "2026-07-01".into(),
            sea_level_temperature_c: 15.0,
        }
    }
}

/// The IMU's int16 ranges: +-16 g and +-2000 deg/s (beyond, PX4's values would wrap).
pub const ACCEL_RANGE_MPS2: f64 = 16.0 * GRAVITY_MPS2;
pub const GYRO_RANGE_RADS: f64 = 2000.0 * std::f64::consts::PI / 180.0;

/// The true state the sensors read.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Truth {
    pub time_us: u64,
    pub pos_in_ned: Vector3<f64>,
    pub vel_in_ned: Vector3<f64>,
    pub ned_from_body: UnitQuaternion<f64>,
    pub rate_in_body: Vector3<f64>,
    pub specific_force_in_body: Vector3<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ImuReading {
    pub accel_in_body: Vector3<f64>,
    pub gyro_in_body: Vector3<f64>,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BaroReading {
    pub pressure_hpa: f64,
    pub pressure_alt_m: f64,
    pub temperature_c: f64,
}

#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GpsReading {
    /// The time the fix is of (the message leaves `latency` later).
    pub time_us: u64,
    pub lat_deg: f64,
    pub lon_deg: f64,
    pub alt_amsl_m: f64,
    pub vel_in_ned: Vector3<f64>,
    pub fix_type: u8,
    pub satellites: u8,
    pub eph_m: f64,
    pub epv_m: f64,
}

/// What is wrong with the sensors now; the default is nothing.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SensorFaults {
    pub gps: GpsFault,
    /// Added to every fix's position (a glitch: the fix jumps, and jumps back at its end).
    pub gps_offset_in_ned: Vector3<f64>,
    /// Added to the magnetometer's reading (interference, e.g. from a current nearby).
    pub mag_bias_in_body: Vector3<f64>,
    /// The barometer's height drifts at this rate, m/s (its error is gone at the end).
    pub baro_drift_mps: f64,
    /// The barometer repeats its last reading.
    pub baro_frozen: bool,
    /// Added to the IMU's readings on top of its own bias (a step).
    pub accel_bias_in_body: Vector3<f64>,
    pub gyro_bias_in_body: Vector3<f64>,
}

/// The GPS receiver's state under faults.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub enum GpsFault {
    #[default]
    Healthy,
    /// No fix: the receiver reports GPS_FIX_TYPE_NO_FIX (1) and no satellites.
    Lost,
    /// A poor fix: this horizontal error (1 sigma, reported as eph) and satellites.
    Degraded { eph_m: f64, satellites: u8 },
}

/// The standard atmosphere below 11 km: pressure (hPa) and temperature (deg C) at a
/// height above sea level.
pub fn standard_atmosphere(alt_amsl_m: f64, sea_level_temperature_c: f64) -> (f64, f64) {
    const LAPSE_K_PER_M: f64 = 0.0065;
    const P0_HPA: f64 = 1013.25;
    let t0 = sea_level_temperature_c + 273.15;
    let t = t0 - LAPSE_K_PER_M * alt_amsl_m;
    // g M / (R L) for dry air.
    let exponent = GRAVITY_MPS2 * 0.028_964_4 / (8.314_462_6 * LAPSE_K_PER_M);
    (P0_HPA * (t / t0).powf(exponent), t - 273.15)
}

/// The height the standard atmosphere gives for a pressure (what PX4 computes back).
pub fn pressure_altitude(pressure_hpa: f64) -> f64 {
    44_330.0 * (1.0 - (pressure_hpa / 1013.25).powf(1.0 / 5.255))
}

/// The Earth's field at home in NED, gauss, from WMM2025 on `date`.
pub fn magnetic_field_in_ned(home: &GeoOrigin, date: &str) -> Result<Vector3<f64>> {
    use world_magnetic_model::time::{Date, Month};
    use world_magnetic_model::uom::si::angle::degree;
    use world_magnetic_model::uom::si::f32::{Angle, Length};
    use world_magnetic_model::uom::si::length::meter;
    use world_magnetic_model::uom::si::magnetic_flux_density::gauss;
    let bad = |why: String| Error::invalid("sensors", "magnetic_model_date", why);
    let parts: Vec<&str> = date.split('-').collect();
    let parsed = match parts.as_slice() {
        [y, m, d] => (y.parse::<i32>().ok(), m.parse::<u8>().ok().and_then(|m| Month::try_from(m).ok()), d.parse::<u8>().ok()),
        _ => (None, None, None),
    };
    let (Some(y), Some(m), Some(d)) = parsed else { return Err(bad(format!("a date YYYY-MM-DD, not {date:?}"))) };
    let date = Date::from_calendar_date(y, m, d).map_err(|e| bad(format!("a real date ({e})")))?;
    let field = world_magnetic_model::GeomagneticField::new(Length::new::<meter>(home.alt_amsl_m as f32), Angle::new::<degree>(home.lat_deg as f32), Angle::new::<degree>(home.lon_deg as f32), date)
        .map_err(|e| bad(format!("a date the World Magnetic Model covers, 2020 to 2029 ({e:?})")))?;
    Ok(Vector3::new(field.x().get::<gauss>() as f64, field.y().get::<gauss>() as f64, field.z().get::<gauss>() as f64))
}

/// The sensor suite over the world's truth.
#[derive(Debug, Clone)]
pub struct Sensors {
    config: SensorConfig,
    home: GeoOrigin,
    field_in_ned: Vector3<f64>,
    rng: ChaCha8Rng,
    accel_bias: Vector3<f64>,
    gyro_bias: Vector3<f64>,
    gps_error: Vector3<f64>,
    /// Fixes taken, waiting out the receiver's latency.
    gps_queue: VecDeque<GpsReading>,
    last_imu_us: Option<u64>,
    last_gps_error_us: Option<u64>,
    faults: SensorFaults,
    /// The barometer's drift so far, m, and the time of its last reading.
    baro_drift_m: f64,
    last_baro_us: Option<u64>,
    last_baro: Option<BaroReading>,
}

impl Sensors {
    pub fn new(config: &SensorConfig, home: GeoOrigin, seed: u64) -> Result<Self> {
        let field_in_ned = magnetic_field_in_ned(&home, &config.magnetic_model_date)?;
        // A stream of its own, so that adding sensors does not change the world's draws.
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5e45_0125);
        let mut draw = |sigma: f64| Vector3::from_fn(|_, _| sigma * <StandardNormal as Distribution<f64>>::sample(&StandardNormal, &mut rng));
        let accel_bias = draw(config.accel_bias_mps2);
        let gyro_bias = draw(config.gyro_bias_rads);
        let gps_error = Vector3::new(draw(config.gps_position_error_m).x, draw(config.gps_position_error_m).y, draw(config.gps_position_error_m * 1.5).z);
        Ok(Self { config: config.clone(), home, field_in_ned, rng, accel_bias, gyro_bias, gps_error, gps_queue: VecDeque::new(), last_imu_us: None, last_gps_error_us: None, faults: SensorFaults::default(), baro_drift_m: 0.0, last_baro_us: None, last_baro: None })
    }

    /// What is wrong with the sensors from now on. A drift that ends is gone.
    pub fn set_faults(&mut self, faults: SensorFaults) {
        if faults.baro_drift_mps == 0.0 {
            self.baro_drift_m = 0.0;
        }
        self.faults = faults;
    }

    pub fn faults(&self) -> &SensorFaults {
        &self.faults
    }

    pub fn field_in_ned(&self) -> Vector3<f64> {
        self.field_in_ned
    }

    fn noise(&mut self, sigma: f64) -> Vector3<f64> {
        let rng = &mut self.rng;
        Vector3::from_fn(|_, _| sigma * <StandardNormal as Distribution<f64>>::sample(&StandardNormal, rng))
    }

    fn scalar(&mut self, sigma: f64) -> f64 {
        let n: f64 = StandardNormal.sample(&mut self.rng);
        sigma * n
    }

    pub fn imu(&mut self, truth: &Truth) -> ImuReading {
        let dt = self.last_imu_us.map_or(0.0, |t| truth.time_us.saturating_sub(t) as f64 * 1e-6);
        self.last_imu_us = Some(truth.time_us);
        let walk = dt.sqrt();
        let (accel_walk, gyro_walk) = (self.config.accel_bias_walk * walk, self.config.gyro_bias_walk * walk);
        let (accel_step, gyro_step) = (self.noise(accel_walk), self.noise(gyro_walk));
        self.accel_bias += accel_step;
        self.gyro_bias += gyro_step;
        let accel = truth.specific_force_in_body + self.accel_bias + self.faults.accel_bias_in_body + self.noise(self.config.accel_noise_mps2);
        let gyro = truth.rate_in_body + self.gyro_bias + self.faults.gyro_bias_in_body + self.noise(self.config.gyro_noise_rads);
        ImuReading { accel_in_body: accel.map(|v| v.clamp(-ACCEL_RANGE_MPS2, ACCEL_RANGE_MPS2)), gyro_in_body: gyro.map(|v| v.clamp(-GYRO_RANGE_RADS, GYRO_RANGE_RADS)) }
    }

    /// The field in body FRD, gauss.
    pub fn mag(&mut self, truth: &Truth) -> Vector3<f64> {
        truth.ned_from_body.inverse() * self.field_in_ned + self.faults.mag_bias_in_body + self.noise(self.config.mag_noise_gauss)
    }

    pub fn baro(&mut self, truth: &Truth) -> BaroReading {
        let dt = self.last_baro_us.map_or(0.0, |t| truth.time_us.saturating_sub(t) as f64 * 1e-6);
        self.last_baro_us = Some(truth.time_us);
        self.baro_drift_m += self.faults.baro_drift_mps * dt;
        // The noise is drawn frozen or not, so that a freeze does not shift later draws.
        let noise = self.scalar(self.config.baro_noise_m);
        if let (true, Some(last)) = (self.faults.baro_frozen, self.last_baro) {
            return last;
        }
        let alt = self.home.alt_amsl_m - truth.pos_in_ned.z + self.baro_drift_m + noise;
        let (pressure_hpa, temperature_c) = standard_atmosphere(alt, self.config.sea_level_temperature_c);
        let reading = BaroReading { pressure_hpa, pressure_alt_m: pressure_altitude(pressure_hpa), temperature_c };
        self.last_baro = Some(reading);
        reading
    }

    /// Takes a fix of the truth now; returns the fixes whose latency is over.
    pub fn gps(&mut self, truth: &Truth) -> Vec<GpsReading> {
        let dt = self.last_gps_error_us.map_or(0.0, |t| truth.time_us.saturating_sub(t) as f64 * 1e-6);
        self.last_gps_error_us = Some(truth.time_us);
        // First-order Gauss-Markov: wanders slowly, stays near its size.
        let tau = self.config.gps_error_time_constant_s.max(1e-3);
        let decay = (-dt / tau).exp();
        let sigma = self.config.gps_position_error_m * (1.0 - decay * decay).sqrt();
        let step = Vector3::new(self.scalar(sigma), self.scalar(sigma), self.scalar(sigma * 1.5));
        self.gps_error = self.gps_error * decay + step;
        let mut p = truth.pos_in_ned + self.gps_error + self.faults.gps_offset_in_ned;
        let mut vel = truth.vel_in_ned + self.noise(self.config.gps_velocity_noise_mps);
        let e = self.config.gps_position_error_m;
        let (mut fix_type, mut satellites, mut eph_m, mut epv_m) = (3, self.config.gps_satellites, (e * 2.0).max(0.5), (e * 3.0).max(0.8));
        match self.faults.gps {
            GpsFault::Healthy => {}
            GpsFault::Lost => (fix_type, satellites, eph_m, epv_m) = (0, 0, 99.99, 99.99),
            GpsFault::Degraded { eph_m: eph, satellites: sats } => {
                // White noise of the fix's error on top of the wander, the velocity worse too.
                let scatter = self.noise(eph);
                p += Vector3::new(scatter.x, scatter.y, 1.5 * scatter.z);
                vel += self.noise(eph * 0.2);
                (satellites, eph_m, epv_m) = (sats, eph, eph * 1.5);
            }
        }
        let (lat_deg, lon_deg) = self.home.lat_lon_of(p.x, p.y);
        self.gps_queue.push_back(GpsReading { time_us: truth.time_us, lat_deg, lon_deg, alt_amsl_m: self.home.alt_amsl_m - p.z, vel_in_ned: vel, fix_type, satellites, eph_m, epv_m });
        let latency_us = (self.config.gps_latency_s * 1e6) as u64;
        let mut due = Vec::new();
        while self.gps_queue.front().is_some_and(|g| g.time_us + latency_us <= truth.time_us) {
            if let Some(g) = self.gps_queue.pop_front() {
                due.push(g);
            }
        }
        due
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at_rest(t: u64) -> Truth {
        Truth { time_us: t, pos_in_ned: Vector3::zeros(), vel_in_ned: Vector3::zeros(), ned_from_body: UnitQuaternion::identity(), rate_in_body: Vector3::zeros(), specific_force_in_body: Vector3::new(0.0, 0.0, -GRAVITY_MPS2) }
    }

    /// PX4's own tables at its default home (PX4.md): decl 3.406, incl 63.157, 0.4824 G.
    #[test]
    fn the_field_at_zurich_agrees_with_px4s_tables() {
        let f = magnetic_field_in_ned(&GeoOrigin::default(), "2026-07-01").unwrap();
        let strength = f.norm();
        let declination = f.y.atan2(f.x).to_degrees();
        let inclination = f.z.atan2((f.x * f.x + f.y * f.y).sqrt()).to_degrees();
        assert!((strength - 0.4824).abs() < 0.01, "{strength}");
        assert!((declination - 3.406).abs() < 1.0, "{declination}");
        assert!((inclination - 63.157).abs() < 1.0, "{inclination}");
        assert!(magnetic_field_in_ned(&GeoOrigin::default(), "2031-01-01").is_err());
        assert!(magnetic_field_in_ned(&GeoOrigin::default(), "July").unwrap_err().to_string().contains("magnetic_model_date"));
    }

    #[test]
    fn readings_are_seeded_noisy_and_in_px4s_units() {
        let mut a = Sensors::new(&SensorConfig::default(), GeoOrigin::default(), 7).unwrap();
        let mut b = Sensors::new(&SensorConfig::default(), GeoOrigin::default(), 7).unwrap();
        let (ra, rb) = (a.imu(&at_rest(0)), b.imu(&at_rest(0)));
        assert_eq!(ra, rb);
        assert!((ra.accel_in_body.z + GRAVITY_MPS2).abs() < 0.3 && ra.accel_in_body.norm() > 9.0);
        let again = a.imu(&at_rest(4000));
        assert_ne!(again, ra, "readings repeat exactly: PX4 flags them stale");
        let baro = a.baro(&at_rest(0));
        assert!((baro.pressure_alt_m - 488.0).abs() < 1.0 && baro.pressure_hpa > 950.0 && baro.pressure_hpa < 960.0, "{baro:?}");
        let mut fixes = Vec::new();
        for i in 0..50 {
            fixes.extend(a.gps(&at_rest(i * 100_000)));
        }
        assert_eq!(fixes.len(), 50 - 1, "100 ms latency holds one fix back");
        let wander = fixes.windows(2).map(|w| (w[1].lat_deg - w[0].lat_deg).abs() * 111_000.0).fold(0.0, f64::max);
        assert!(wander < 0.05, "the GPS error jumps {wander} m in 0.1 s");
        let spun = Truth { rate_in_body: Vector3::new(100.0, 0.0, 0.0), specific_force_in_body: Vector3::new(0.0, 0.0, -40.0 * GRAVITY_MPS2), ..at_rest(8000) };
        let r = a.imu(&spun);
        assert!(r.gyro_in_body.x <= GYRO_RANGE_RADS && r.accel_in_body.z >= -ACCEL_RANGE_MPS2);
    }
}
