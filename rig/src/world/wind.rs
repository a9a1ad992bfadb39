//! Wind: steady, Dryden turbulence, discrete gusts and a time series from a CSV file,
//! summed. Everything random draws from the world's seeded generator.

use std::path::{Path, PathBuf};

use nalgebra::Vector3;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rand_distr::StandardNormal;
use serde::{Deserialize, Serialize};

use super::frames::toward_from_bearing;
use crate::error::{Error, Result};

#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct WindConfig {
    pub steady: Option<SteadyWind>,
    pub turbulence: Option<Turbulence>,
    #[serde(default)]
    pub gusts: Vec<Gust>,
    /// CSV time series `t,north,east,down` (s, m/s), relative to the file that names it.
    pub csv: Option<PathBuf>,
}

/// A constant wind. `from_deg` is where the wind comes from, clockwise from north.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct SteadyWind {
    #[schemars(range(min = 0, max = 60))]
    pub speed_mps: f64,
    #[schemars(range(min = -360, max = 360))]
    pub from_deg: f64,
}

/// Dryden turbulence (MIL-F-8785C low-altitude form). `intensity_mps` is the horizontal
/// standard deviation; the vertical one follows from the altitude as in the standard.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Turbulence {
    #[schemars(range(min = 0, max = 20))]
    pub intensity_mps: f64,
}

/// A discrete 1-cosine gust that peaks half-way through its duration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize, schemars::JsonSchema)]
#[serde(deny_unknown_fields)]
pub struct Gust {
    #[schemars(range(min = 0, max = 3600))]
    pub start_s: f64,
    #[schemars(range(min = 0, max = 3600))]
    pub duration_s: f64,
    #[schemars(range(min = -60, max = 60))]
    pub peak_mps: f64,
    #[schemars(range(min = -360, max = 360))]
    pub from_deg: f64,
}

/// One sample of a wind time series.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct WindSample {
    pub t_s: f64,
    pub vel_in_ned: Vector3<f64>,
}

#[derive(Debug, Deserialize)]
struct CsvRow {
    t: f64,
    north: f64,
    east: f64,
    down: f64,
}

/// Reads a wind CSV: header `t,north,east,down`, times strictly increasing, values finite.
pub fn read_wind_csv(path: &Path) -> Result<Vec<WindSample>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::Csv { file: path.to_path_buf(), line: 1, message: format!("{}{e}", vision_contract::error::text_hint(&e)) })?;
    parse_wind_csv(&text, path)
}

/// As `read_wind_csv`, from the text of the file at `path` (already read).
pub fn parse_wind_csv(text: &str, path: &Path) -> Result<Vec<WindSample>> {
    let mut reader = csv::ReaderBuilder::new().trim(csv::Trim::All).from_reader(text.as_bytes());
    let headers = reader.headers().map_err(|e| csv_error(path, &e, 1))?.clone();
    let expected = ["t", "north", "east", "down"];
    if headers.iter().collect::<Vec<_>>() != expected {
        return Err(Error::Csv {
            file: path.to_path_buf(),
            line: 1,
            message: format!("expected the header `t,north,east,down`, found `{}`", headers.iter().collect::<Vec<_>>().join(",")),
        });
    }
    let mut samples: Vec<WindSample> = Vec::new();
    for record in reader.deserialize::<CsvRow>() {
        let row = record.map_err(|e| {
            let line = e.position().map(|p| p.line()).unwrap_or(0);
            csv_error(path, &e, line)
        })?;
        let line = samples.len() as u64 + 2;
        let values = [row.t, row.north, row.east, row.down];
        if values.iter().any(|v| !v.is_finite()) {
            return Err(Error::Csv { file: path.to_path_buf(), line, message: "expected finite numbers".into() });
        }
        if let Some(last) = samples.last() {
            if row.t <= last.t_s {
                return Err(Error::Csv {
                    file: path.to_path_buf(),
                    line,
                    message: format!("field `t`: expected a time after {} s, found {} s", last.t_s, row.t),
                });
            }
        }
        samples.push(WindSample { t_s: row.t, vel_in_ned: Vector3::new(row.north, row.east, row.down) });
    }
    if samples.is_empty() {
        return Err(Error::Csv { file: path.to_path_buf(), line: 2, message: "expected at least one row".into() });
    }
    Ok(samples)
}

fn csv_error(path: &Path, e: &csv::Error, line: u64) -> Error {
    let message = match e.kind() {
        csv::ErrorKind::Deserialize { err, .. } => match err.field() {
            Some(i) => format!("column {}: expected a number ({err})", i + 1),
            None => err.to_string(),
        },
        _ => e.to_string(),
    };
    Error::Csv { file: path.to_path_buf(), line, message }
}

/// The wind field as the world sees it: a function of time and altitude.
#[derive(Debug, Clone)]
pub struct Wind {
    steady_in_ned: Vector3<f64>,
    turbulence: Option<Turbulence>,
    gusts: Vec<Gust>,
    series: Vec<WindSample>,
    /// Turbulence state along (u: along the mean wind, v: across, w: down).
    gust_state: Vector3<f64>,
}

impl Wind {
    pub fn new(config: &WindConfig, series: Vec<WindSample>) -> Self {
        let steady_in_ned = config
            .steady
            .map(|s| toward_from_bearing(s.from_deg) * s.speed_mps)
            .unwrap_or_else(Vector3::zeros);
        Self {
            steady_in_ned,
            turbulence: config.turbulence,
            gusts: config.gusts.clone(),
            series,
            gust_state: Vector3::zeros(),
        }
    }

    pub fn calm() -> Self {
        Self::new(&WindConfig::default(), Vec::new())
    }

    /// Advances the turbulence filters by `dt` at `altitude_m` and returns the air's
    /// velocity in NED at time `t_s`.
    pub fn step(&mut self, t_s: f64, dt: f64, altitude_m: f64, rng: &mut ChaCha8Rng) -> Vector3<f64> {
        let mut vel = self.steady_in_ned + self.gusts_at(t_s) + self.series_at(t_s);
        if let Some(turbulence) = self.turbulence {
            let mean = vel;
            vel += self.turbulence_step(turbulence, &mean, dt, altitude_m, rng);
        }
        vel
    }

    fn gusts_at(&self, t_s: f64) -> Vector3<f64> {
        let mut sum = Vector3::zeros();
        for g in &self.gusts {
            let tau = t_s - g.start_s;
            if tau >= 0.0 && tau <= g.duration_s && g.duration_s > 0.0 {
                let speed = 0.5 * g.peak_mps * (1.0 - (std::f64::consts::TAU * tau / g.duration_s).cos());
                sum += toward_from_bearing(g.from_deg) * speed;
            }
        }
        sum
    }

    fn series_at(&self, t_s: f64) -> Vector3<f64> {
        let s = &self.series;
        match s.len() {
            0 => Vector3::zeros(),
            _ if t_s <= s[0].t_s => s[0].vel_in_ned,
            n if t_s >= s[n - 1].t_s => s[n - 1].vel_in_ned,
            _ => {
                let i = s.partition_point(|x| x.t_s <= t_s);
                let (a, b) = (&s[i - 1], &s[i]);
                let f = (t_s - a.t_s) / (b.t_s - a.t_s);
                a.vel_in_ned.lerp(&b.vel_in_ned, f)
            }
        }
    }

    /// First-order discrete Dryden filters, with the low-altitude scale lengths and
    /// intensities of MIL-F-8785C. The frozen-turbulence speed is the mean wind speed,
    /// at least 1 m/s, so that a hovering vehicle still sees the air change.
    fn turbulence_step(
        &mut self,
        turbulence: Turbulence,
        mean_in_ned: &Vector3<f64>,
        dt: f64,
        altitude_m: f64,
        rng: &mut ChaCha8Rng,
    ) -> Vector3<f64> {
        let h_ft = (altitude_m.max(1.0) * 3.2808).min(1000.0);
        let denom = 0.177 + 0.000823 * h_ft;
        let length_uv_m = h_ft / denom.powf(1.2) / 3.2808;
        let length_w_m = h_ft / 3.2808;
        let sigma_uv = turbulence.intensity_mps;
        let sigma_w = sigma_uv * denom.powf(0.4);
        let speed = mean_in_ned.xy().norm().max(1.0);
        let mut advance = |x: f64, length: f64, sigma: f64| {
            let a = (-speed * dt / length).exp();
            let n: f64 = rng.sample(StandardNormal);
            a * x + sigma * (1.0 - a * a).sqrt() * n
        };
        let g = &mut self.gust_state;
        g.x = advance(g.x, length_uv_m, sigma_uv);
        g.y = advance(g.y, length_uv_m, sigma_uv);
        g.z = advance(g.z, length_w_m, sigma_w);
        // u along the mean wind's horizontal direction, v to its right, w down.
        let along = if mean_in_ned.xy().norm() > 1e-6 {
            let d = mean_in_ned.xy().normalize();
            Vector3::new(d.x, d.y, 0.0)
        } else {
            Vector3::x()
        };
        let across = Vector3::new(-along.y, along.x, 0.0);
        along * g.x + across * g.y + Vector3::z() * g.z
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn gust_peaks_half_way() {
        let config = WindConfig {
            gusts: vec![Gust { start_s: 1.0, duration_s: 2.0, peak_mps: 6.0, from_deg: 0.0 }],
            ..Default::default()
        };
        let mut wind = Wind::new(&config, Vec::new());
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(wind.step(0.5, 0.001, 5.0, &mut rng), Vector3::zeros());
        let peak = wind.step(2.0, 0.001, 5.0, &mut rng);
        // From north: blows south, i.e. negative north.
        assert!((peak.x + 6.0).abs() < 1e-9, "{peak:?}");
    }

    #[test]
    fn turbulence_has_the_intensity_it_was_given() {
        let config = WindConfig { turbulence: Some(Turbulence { intensity_mps: 2.0 }), ..Default::default() };
        let mut wind = Wind::new(&config, Vec::new());
        let mut rng = ChaCha8Rng::seed_from_u64(7);
        let dt = 0.01;
        let n = 200_000;
        let mut sum_sq = 0.0;
        for i in 0..n {
            let v = wind.step(i as f64 * dt, dt, 10.0, &mut rng);
            sum_sq += v.x * v.x;
        }
        let sigma = (sum_sq / n as f64).sqrt();
        assert!((sigma - 2.0).abs() < 0.3, "measured sigma {sigma}");
    }

    #[test]
    fn csv_interpolates_and_holds_its_ends() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("wind.csv");
        std::fs::write(&path, "t,north,east,down\n0,0,0,0\n10,10,-10,1\n").unwrap();
        let series = read_wind_csv(&path).unwrap();
        let mut wind = Wind::new(&WindConfig::default(), series);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        assert_eq!(wind.step(5.0, 0.001, 1.0, &mut rng), Vector3::new(5.0, -5.0, 0.5));
        assert_eq!(wind.step(20.0, 0.001, 1.0, &mut rng), Vector3::new(10.0, -10.0, 1.0));
    }

    #[test]
    fn csv_bad_row_names_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("bad.csv");
        std::fs::write(&path, "t,north,east,down\n0,0,0,0\n1,2,x,0\n").unwrap();
        let err = read_wind_csv(&path).unwrap_err().to_string();
        assert!(err.contains("bad.csv") && err.contains("line 3"), "{err}");
        std::fs::write(&path, "t,north,east,down\n0,0,0,0\n0,1,1,0\n").unwrap();
        let err = read_wind_csv(&path).unwrap_err().to_string();
        assert!(err.contains("line 3") && err.contains("`t`"), "{err}");
        std::fs::write(&path, "time,n,e,d\n0,0,0,0\n").unwrap();
        let err = read_wind_csv(&path).unwrap_err().to_string();
        assert!(err.contains("line 1") && err.contains("header"), "{err}");
    }
}
