//! The `pixhawk` backend: a board in HITL mode on a serial port (`hil::HilSide`),
//! paced by the wall clock.

use std::path::Path;

use tokio_serial::SerialStream;

use super::hil::{hil_options, never_flown, HilSide};
use super::Start;
use crate::error::Result;
use crate::hil::HilSimulator;
use crate::record::Recorder;
use crate::run::end::EndCause;
use crate::run::log::Log;
use crate::run::setup::FlightSetup;
use crate::sensors::SensorConfig;

/// The `pixhawk` backend: a board in HITL mode on a serial port, paced by the wall
/// clock.
pub(crate) fn start(setup: &FlightSetup, serial: &Path, baud: u32, hitl_check: bool, reply_timeout_s: f64, rec: &mut Recorder) -> Result<Start<HilSide<SerialStream>>> {
    use tokio_serial::SerialPortBuilderExt;
    let port = match tokio_serial::new(serial.to_string_lossy(), baud).open_native_async() {
        Ok(p) => p,
        Err(e) => return Ok(Start::Ended(never_flown(&setup.sim, &setup.wind_series, rec, "pixhawk", EndCause::LinkError, format!("{}: cannot open the serial port: {e}", serial.display()))?)),
    };
    Log { rec }.event(0, 2, &format!("serial {} at {baud} baud", serial.display()))?;
    let sim = HilSimulator::with_wind_series(&setup.sim, setup.wind_series.clone(), &SensorConfig::default())?;
    let options = hil_options(reply_timeout_s, true, u64::from(baud), hitl_check);
    Ok(Start::Ready(HilSide::pixhawk(sim, port, &options)))
}

