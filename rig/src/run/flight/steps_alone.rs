//! A flight of the scenario's steps alone, without an agent (a bench test).

use std::ops::ControlFlow;

use tokio_util::sync::CancellationToken;

use super::super::backend::VehicleSide;
use super::super::end::{EndCause, FlightReport};
use super::super::log::Log;
use super::super::setup::FlightSetup;
use super::super::steps::drive::StepDriver;
use super::frames::FrameCounts;
use super::records::{TRUTH_EVERY_US, WIND_EVERY_US};
use super::{bind_router, steps_over, Flight, INTERRUPTED};
use crate::error::Result;
use crate::record::Recorder;

/// The world steps, the steps act and check as a ground station on the vehicle's GCS
/// link, until every step has ended or the duration is over. Recorded as an agent's
/// flight is, without the camera.
pub(super) async fn fly_steps(setup: &FlightSetup, side: &mut impl VehicleSide, rec: &mut Recorder, cancel: CancellationToken) -> Result<FlightReport> {
    let mut log = Log { rec };
    let router = bind_router(setup, side, true).await?;
    let mut driver = StepDriver::new(&setup.steps, &setup.step_faults);
    log.event(0, 2, &format!("{} steps, no agent", setup.steps.len()))?;
    let mut flight = Flight::new(setup, side, log, router, cancel);
    let mut ended: Option<(EndCause, String)> = None;
    while flight.before_the_end() {
        if flight.cancel.is_cancelled() {
            ended = Some((EndCause::Interrupted, INTERRUPTED.into()));
            break;
        }
        let tick = match flight.step_world(None).await? {
            ControlFlow::Continue(tick) => tick,
            ControlFlow::Break(end) => {
                ended = Some(end);
                break;
            }
        };
        flight.drive_steps(&mut driver, tick.now_us)?;
        flight.router.flush();
        flight.start_platform_on_event(tick.t_ns())?;
        if tick.crossed(TRUTH_EVERY_US) {
            flight.record_truth(tick.t_ns())?;
        }
        if tick.crossed(WIND_EVERY_US) {
            flight.record_wind(tick.t_ns())?;
        }
        flight.record_contacts(tick.t_ns())?;
        if driver.is_done() {
            ended = Some((EndCause::StepsDone, steps_over(&driver).into()));
            break;
        }
        flight.pace().await;
    }
    flight.drain(Some(&mut driver))?;
    let (cause, detail) = ended.unwrap_or_else(|| (EndCause::DurationReached, format!("the duration of {} s was reached before the steps were over", setup.duration_s)));
    let flight_wall_s = flight.stop_clock();
    Ok(flight.report(cause, detail, None, &FrameCounts::default(), flight_wall_s))
}
