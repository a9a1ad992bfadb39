//! The simulation's configuration file (`rig vehicle --world FILE`): seed, vehicle,
//! wind and platform. Scenario files embed the same sections.

use std::collections::BTreeMap;
use std::path::Path;

use serde::{Deserialize, Serialize};

use crate::error::{Error, Result};
use crate::vehicle::autopilot::GeoOrigin;
use crate::vehicle::params::{ParamSetError, ParamStore};
use crate::world::platform::{PlatformConfig, Segment};
use crate::world::wind::WindConfig;

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SimConfig {
    #[serde(default)]
    pub seed: u64,
    #[serde(default)]
    pub vehicle: VehicleConfig,
    #[serde(default)]
    pub wind: WindConfig,
    #[serde(default)]
    pub platform: PlatformConfig,
}

#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct HomeConfig {
    #[schemars(range(min = -89, max = 89))]
    pub lat_deg: f64,
    #[schemars(range(min = -180, max = 180))]
    pub lon_deg: f64,
    #[schemars(range(min = -500, max = 10000))]
    pub alt_amsl_m: f64,
}

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct VehicleConfig {
    /// PX4 parameters to change from their defaults, by name.
    #[serde(default)]
    pub params: BTreeMap<String, f64>,
    /// Where the take-off point is on the Earth (default: PX4 SITL's Zurich).
    #[serde(default, with = "home_serde")]
    #[schemars(with = "Option<HomeConfig>")]
    pub home: GeoOrigin,
}

mod home_serde {
    use super::{GeoOrigin, HomeConfig};
    use serde::{Deserialize, Deserializer, Serialize, Serializer};

    pub fn serialize<S: Serializer>(home: &GeoOrigin, s: S) -> Result<S::Ok, S::Error> {
        HomeConfig { lat_deg: home.lat_deg, lon_deg: home.lon_deg, alt_amsl_m: home.alt_amsl_m }.serialize(s)
    }

    pub fn deserialize<'de, D: Deserializer<'de>>(d: D) -> Result<GeoOrigin, D::Error> {
        let h = HomeConfig::deserialize(d)?;
        Ok(GeoOrigin { lat_deg: h.lat_deg, lon_deg: h.lon_deg, alt_amsl_m: h.alt_amsl_m })
    }
}

impl VehicleConfig {
    pub fn param_store(&self) -> Result<ParamStore> {
        let mut store = ParamStore::default();
        for (name, value) in &self.params {
            store.set(name, *value).map_err(|e| {
                let expected = match e {
                    ParamSetError::Unknown => "the name of a PX4 parameter the built-in vehicle has (see `rig vehicle --list-params`)".to_string(),
                    ParamSetError::NotFinite => "a finite number".to_string(),
                };
                Error::invalid("<vehicle config>", format!("vehicle.params.{name}"), expected)
            })?;
        }
        // PX4 takes 1-250 (MAVLink reserves 0 for broadcast and 251-255).
        if !(1.0..=250.0).contains(&store.real("MAV_SYS_ID")) {
            return Err(Error::invalid("<vehicle config>", "vehicle.params.MAV_SYS_ID", "a MAVLink system id from 1 to 250"));
        }
        Ok(store)
    }
}

/// The JSON Schema of world files, as `schemas/world.schema.json` holds it.
pub fn world_schema() -> serde_json::Value {
    serde_json::to_value(schemars::schema_for!(SimConfig)).unwrap_or_default()
}

impl SimConfig {
    /// Reads a configuration file; relative paths inside it are taken from its folder.
    pub fn load(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::input(path, e))?;
        Self::parse(&text, path)
    }

    pub fn parse(text: &str, path: &Path) -> Result<Self> {
        let mut config: SimConfig =
            toml::from_str(text).map_err(|e| Error::Toml { file: path.to_path_buf(), message: e.to_string() })?;
        let base = path.parent().unwrap_or(Path::new("."));
        if let Some(csv) = &config.wind.csv {
            if csv.is_relative() {
                config.wind.csv = Some(base.join(csv));
            }
        }
        config.validate(path)?;
        Ok(config)
    }

    /// Checks what the types cannot: signs, ranges, and that parameters exist.
    pub fn validate(&self, file: &Path) -> Result<()> {
        let bad = |field: &str, expected: &str| Err(Error::invalid(file, field, expected));
        // The bounds are physical and generous (README, "Limits"); NaN and infinities
        // fail every comparison, so they are refused too.
        let finite_nonneg = |v: f64| v.is_finite() && v >= 0.0;
        let finite_pos = |v: f64| v.is_finite() && v > 0.0;
        let within = |v: f64, limit: f64| v.is_finite() && v.abs() <= limit;
        let speed_ok = |v: f64| finite_nonneg(v) && v <= 50.0;
        if let Some(s) = &self.wind.steady {
            if !finite_nonneg(s.speed_mps) || s.speed_mps > 60.0 {
                return bad("wind.steady.speed_mps", "a speed from 0 to 60 m/s");
            }
            if !within(s.from_deg, 360.0) {
                return bad("wind.steady.from_deg", "a bearing within +-360 degrees");
            }
        }
        if let Some(t) = &self.wind.turbulence {
            if !finite_nonneg(t.intensity_mps) || t.intensity_mps > 20.0 {
                return bad("wind.turbulence.intensity_mps", "a standard deviation from 0 to 20 m/s");
            }
        }
        for (i, g) in self.wind.gusts.iter().enumerate() {
            if !finite_nonneg(g.start_s) || g.start_s > 3600.0 {
                return bad(&format!("wind.gusts[{i}].start_s"), "a time from 0 to 3600 s");
            }
            if !finite_pos(g.duration_s) || g.duration_s > 3600.0 {
                return bad(&format!("wind.gusts[{i}].duration_s"), "a duration above 0 s, at most 3600 s");
            }
            if !within(g.from_deg, 360.0) {
                return bad(&format!("wind.gusts[{i}].from_deg"), "a bearing within +-360 degrees");
            }
            if !g.peak_mps.is_finite() || g.peak_mps.abs() > 60.0 {
                return bad(&format!("wind.gusts[{i}].peak_mps"), "a speed from -60 to 60 m/s");
            }
        }
        let p = &self.platform;
        for (field, v) in [("platform.start_north_m", p.start_north_m), ("platform.start_east_m", p.start_east_m)] {
            if !within(v, 10_000.0) {
                return bad(field, "a distance within +-10000 m of the take-off point");
            }
        }
        if !within(p.heading_deg, 360.0) {
            return bad("platform.heading_deg", "a heading within +-360 degrees");
        }
        if !finite_nonneg(p.deck_height_m) || p.deck_height_m > 5.0 {
            return bad("platform.deck_height_m", "a height from 0 to 5 m");
        }
        if !finite_pos(p.pad_size_m) || p.pad_size_m > 20.0 {
            return bad("platform.pad_size_m", "a size above 0 m, at most 20 m");
        }
        for (field, v) in [
            ("platform.max_accel_mps2", p.max_accel_mps2),
            ("platform.max_decel_mps2", p.max_decel_mps2),
            ("platform.max_lateral_accel_mps2", p.max_lateral_accel_mps2),
        ] {
            if !finite_pos(v) || v > 20.0 {
                return bad(field, "an acceleration above 0, at most 20 m/s^2");
            }
        }
        if !finite_nonneg(p.start_delay_s) || p.start_delay_s > 3600.0 {
            return bad("platform.start_delay_s", "a delay from 0 to 3600 s");
        }
        if let Some(start) = &p.start {
            use crate::world::platform::StartEvent;
            if p.start_delay_s != 0.0 {
                return bad("platform.start_delay_s", "0 (or left out) with platform.start: the delay is platform.start.delay_s, after the event");
            }
            if !finite_nonneg(start.delay_s) || start.delay_s > 3600.0 {
                return bad("platform.start.delay_s", "a delay from 0 to 3600 s after the event");
            }
            match (start.on, &start.stage) {
                (StartEvent::AgentStage, Some(stage)) if vision_contract::telemetry::STAGES.contains(&stage.as_str()) => {}
                (StartEvent::AgentStage, _) => return bad("platform.start.stage", &format!("one of the agent's stages: {}", vision_contract::telemetry::STAGES.join(", "))),
                (_, Some(_)) => return bad("platform.start.stage", "nothing unless platform.start.on = \"agent_stage\""),
                (_, None) => {}
            }
        }
        for (i, seg) in p.path.iter().enumerate() {
            let at = |f: &str| format!("platform.path[{i}].{f}");
            match seg {
                Segment::Straight { length_m, speed_mps } => {
                    if !finite_pos(*length_m) || *length_m > 100_000.0 {
                        return bad(&at("length_m"), "a length above 0 m, at most 100000 m");
                    }
                    if !speed_ok(*speed_mps) {
                        return bad(&at("speed_mps"), "a speed from 0 to 50 m/s");
                    }
                }
                Segment::Arc { radius_m, angle_deg, speed_mps } => {
                    if !finite_pos(*radius_m) || *radius_m > 10_000.0 {
                        return bad(&at("radius_m"), "a radius above 0 m, at most 10000 m");
                    }
                    if !within(*angle_deg, 3600.0) || *angle_deg == 0.0 {
                        return bad(&at("angle_deg"), "a non-zero angle within +-3600 degrees (positive turns right)");
                    }
                    if !speed_ok(*speed_mps) {
                        return bad(&at("speed_mps"), "a speed from 0 to 50 m/s");
                    }
                }
                Segment::Waypoints { points, speeds_mps } => {
                    if points.is_empty() || points.iter().flatten().any(|v| !within(*v, 10_000.0)) {
                        return bad(&at("points"), "one or more [north, east] points within +-10000 m");
                    }
                    if speeds_mps.is_empty() || speeds_mps.iter().any(|v| !speed_ok(*v)) {
                        return bad(&at("speeds_mps"), "one speed for all legs or one per leg, each 0 to 50 m/s");
                    }
                }
            }
        }
        self.vehicle.param_store().map_err(|e| match e {
            Error::Invalid { field, expected, .. } => Error::Invalid { file: file.to_path_buf(), field, expected },
            other => other,
        })?;
        for (field, v) in [("vehicle.home.lat_deg", self.vehicle.home.lat_deg), ("vehicle.home.lon_deg", self.vehicle.home.lon_deg)] {
            let limit = if field.ends_with("lat_deg") { 89.0 } else { 180.0 };
            if !v.is_finite() || v.abs() > limit {
                return bad(field, &format!("degrees within +-{limit}"));
            }
        }
        if !(self.vehicle.home.alt_amsl_m.is_finite() && (-500.0..=10_000.0).contains(&self.vehicle.home.alt_amsl_m)) {
            return bad("vehicle.home.alt_amsl_m", "an altitude from -500 to 10000 m above mean sea level");
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::PathBuf;

    #[test]
    fn errors_name_the_file_and_the_field() {
        let path = Path::new("fixtures/bad.toml");
        let err = SimConfig::parse("[wind]\nsteady = { speed_mps = 8.0, from = 270 }\n", path).unwrap_err().to_string();
        assert!(err.contains("bad.toml") && err.contains("line 2") && err.contains("from"), "{err}");
        let err = SimConfig::parse("[wind.steady]\nspeed_mps = -1\nfrom_deg = 0\n", path).unwrap_err().to_string();
        assert!(err.contains("wind.steady.speed_mps"), "{err}");
        let err = SimConfig::parse("[vehicle.params]\nMPC_NOPE = 1\n", path).unwrap_err().to_string();
        assert!(err.contains("bad.toml") && err.contains("vehicle.params.MPC_NOPE"), "{err}");
        let err = SimConfig::parse("[[platform.path]]\nkind = \"straight\"\nlength_m = 0\nspeed_mps = 1\n", path).unwrap_err().to_string();
        assert!(err.contains("platform.path[0].length_m"), "{err}");
    }

    #[test]
    fn relative_csv_is_taken_from_the_file_folder() {
        let c = SimConfig::parse("[wind]\ncsv = \"gusts.csv\"\n", Path::new("/data/runs/world.toml")).unwrap();
        assert_eq!(c.wind.csv.unwrap(), PathBuf::from("/data/runs/gusts.csv"));
    }
}
