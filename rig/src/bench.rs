//! The rig's own performance figures (`rig bench`): each a line `name: value unit`.

use std::time::Instant;

use crate::config::SimConfig;
use crate::link::codec::Encoder;
use crate::vehicle::telemetry::LinkProfile;
use crate::vehicle::BuiltinVehicle;
use crate::Result;

/// One measured figure.
#[derive(Debug, Clone)]
pub struct Figure {
    pub name: &'static str,
    pub value: f64,
    pub unit: &'static str,
}

impl std::fmt::Display for Figure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {:.1} {}", self.name, self.value, self.unit)
    }
}

/// Flies the built-in vehicle for `sim_seconds` (hovering after a scripted take-off),
/// with 1 kHz physics and every telemetry message of two links encoded, and reports
/// how many times faster than real time it ran on this thread.
pub fn builtin_vehicle_speed(sim_seconds: f64) -> Result<Figure> {
    let mut vehicle = BuiltinVehicle::new(&SimConfig::default(), &[LinkProfile::Onboard, LinkProfile::Normal])?;
    let mut encoders = [Encoder::new(1, 1), Encoder::new(1, 1)];
    let mut buf = Vec::with_capacity(1 << 16);
    let steps = (sim_seconds * 1000.0) as u64;
    let started = Instant::now();
    for i in 0..steps {
        if i == 2500 {
            crate::vehicle::script::arm_and_take_off(&mut vehicle.autopilot, 5.0);
        }
        vehicle.step();
        buf.clear();
        for out in vehicle.drain_outbox() {
            match out.link {
                Some(l) => {
                    encoders[l].encode(&out, &mut buf);
                }
                None => {
                    for e in &mut encoders {
                        e.encode(&out, &mut buf);
                    }
                }
            }
        }
        std::hint::black_box(&buf);
    }
    let wall = started.elapsed().as_secs_f64();
    Ok(Figure { name: "builtin_vehicle_realtime_factor", value: sim_seconds / wall, unit: "x" })
}
