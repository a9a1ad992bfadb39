//! The flight loop: one flight of the agent process against a vehicle side (a
//! `backend::VehicleSide`), in lockstep. It only sequences the parts: the backend
//! steps the world, the router carries MAVLink, the camera renders and the frame
//! stream delivers, the barrier says when the world may step on (the agent has
//! answered the current frame and the MAVLink messages its answer names have arrived),
//! so a flight against the built-in vehicle is deterministic for a seed and as fast
//! as the machine allows (or paced by the wall clock with `realtime`). Everything
//! that crosses a wire, the true state and the agent's output go to the recorder.
//!
//! Its parts, by seam: `with_agent` (an agent's flight: its step and its end) and
//! `steps_alone` (a bench test's), both on `Flight` (here: the world's step, pacing,
//! the clock, the report); `fault_changes` (faults starting and ending), `records`
//! (truth, wind, calibration, contacts), `frames` (frames out), `answers` (answers
//! in, the lockstep wait), `agent` (the agent's start, stop, lines and end).

mod agent;
mod answers;
mod fault_changes;
mod frames;
mod records;
mod steps_alone;
mod with_agent;

use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;

use super::backend::VehicleSide;
use super::end::{record_run_end, EndCause, Ending, FlightReport};
use super::faults::Schedule;
use super::log::Log;
use super::router::Router;
use super::setup::FlightSetup;
use super::steps::drive::StepDriver;
use crate::error::Result;
use crate::landing::LandingSample;
use crate::record::topics::FlightProfile;
use crate::record::Recorder;
use frames::FrameCounts;

/// How long the world waits for an answer, or for the messages it names, before the
/// agent counts as hung.
pub const ANSWER_TIMEOUT: Duration = Duration::from_secs(5);
/// How a flight cut short by Ctrl-C or SIGTERM says so.
const INTERRUPTED: &str = "interrupted (Ctrl-C or SIGTERM)";

/// Flies the agent until it exits, hangs, the duration is over or `cancel` fires,
/// recording everything, the run's end last; the MCAP is finished by the caller.
pub(crate) async fn fly(setup: &FlightSetup, side: &mut impl VehicleSide, rec: &mut Recorder, cancel: CancellationToken) -> Result<FlightReport> {
    let mut report = if setup.with_agent { with_agent::fly_with_agent(setup, side, rec, cancel).await? } else { steps_alone::fly_steps(setup, side, rec, cancel).await? };
    let t_ns = report.end_time_ns;
    let mut log = Log { rec };
    let summary = side.finish(t_ns, &mut log).await?;
    if let Some(note) = summary.note {
        report.detail = format!("{} ({note})", report.detail);
    }
    report.link = summary.link;
    report.profile.vehicle_cpu_s = summary.vehicle_cpu_s;
    record_run_end(log.rec, &report)?;
    Ok(report)
}

/// The flight's router, for the side's vehicle and the scenario's link faults; with
/// `steps`, the steps speak on the GCS link.
async fn bind_router(setup: &FlightSetup, side: &impl VehicleSide, steps: bool) -> Result<Router> {
    let mut router = Router::bind(setup.gcs, side.vehicle_system(), side.speaker(), &setup.faults, setup.seed, steps).await?;
    if !side.takes_named_values() {
        router.hold_named_values();
    }
    Ok(router)
}

/// How a part of a flight's step leaves the flight: going on, or over with how it
/// ended when that is known now (None: the agent's exit, or the duration, says).
type Next = ControlFlow<Option<Ending>>;

/// What a flight of an agent and a flight of steps alone share: the world (the vehicle
/// side), the router, the fault schedule, the record and the profile of the wall
/// clock. Its methods are the loop's common parts, by seam: the world's step (here),
/// the faults' changes (`fault_changes`), the world's records (`records`).
struct Flight<'a, V> {
    setup: &'a FlightSetup,
    side: &'a mut V,
    log: Log<'a>,
    router: Router,
    schedule: Schedule,
    cancel: CancellationToken,
    end_us: u64,
    /// What the landing rule reads of every truth sample recorded (eval reads the same).
    landing_samples: Vec<LandingSample>,
    /// How many touchdowns, and whether the crash, went into the record already.
    touchdowns_logged: usize,
    crash_logged: bool,
    started: Instant,
    rig_cpu_at_start: Option<f64>,
    profile: FlightProfile,
}

/// One step of the world: the simulated time before and after it.
#[derive(Clone, Copy)]
struct Tick {
    before_us: u64,
    now_us: u64,
}

impl Tick {
    fn t_ns(self) -> u64 {
        self.now_us * 1000
    }

    /// Whether the step crossed a multiple of `every_us` (a periodic record is due).
    fn crossed(self, every_us: u64) -> bool {
        self.now_us / every_us != self.before_us / every_us
    }
}

impl<'a, V: VehicleSide> Flight<'a, V> {
    /// The flight's wall clock and CPU figures start here, with its first step.
    fn new(setup: &'a FlightSetup, side: &'a mut V, log: Log<'a>, router: Router, cancel: CancellationToken) -> Self {
        let schedule = Schedule::with_step_faults(&setup.faults, &setup.step_faults.iter().flatten().copied().collect::<Vec<_>>());
        Flight {
            setup,
            side,
            log,
            router,
            schedule,
            cancel,
            end_us: (setup.duration_s * 1e6) as u64,
            landing_samples: Vec::new(),
            touchdowns_logged: 0,
            crash_logged: false,
            started: Instant::now(),
            rig_cpu_at_start: crate::process_group::own_cpu_s(),
            profile: FlightProfile::default(),
        }
    }

    fn before_the_end(&self) -> bool {
        self.side.time_us() < self.end_us
    }

    /// Steps the world once: the faults due start and end, what the ground station sent
    /// goes in, the vehicle side steps, the router releases what its faults held back.
    /// Break with how the side ended the flight when it did.
    async fn step_world(&mut self, camera_faults: Option<&mut super::faults::camera::CameraFaults>) -> Result<ControlFlow<(EndCause, String), Tick>> {
        let before_us = self.side.time_us();
        // Faults start and end before the step, so that one due now acts on what the
        // step sends.
        self.start_and_end_faults(before_us, camera_faults)?;
        let side = &mut *self.side;
        self.router.poll_gcs(before_us * 1000, &mut self.log, &mut |from, bytes| side.receive(from, bytes))?;
        if let Some((cause, detail)) = timed(&mut self.profile.vehicle_s, self.side.step(&mut self.router, &mut self.log, &self.cancel)).await? {
            self.log.event(self.side.time_us() * 1000, 4, &detail)?;
            return Ok(ControlFlow::Break((cause, detail)));
        }
        let now_us = self.side.time_us();
        let side = &mut *self.side;
        self.router.release(now_us, &mut |from, bytes| side.receive(from, bytes));
        Ok(ControlFlow::Continue(Tick { before_us, now_us }))
    }

    /// The steps act and check as a ground station, and start the faults they name.
    fn drive_steps(&mut self, driver: &mut StepDriver, now_us: u64) -> Result<()> {
        let side = &mut *self.side;
        driver.drive(&mut self.router, &mut self.log, now_us, &mut |from, bytes| side.receive(from, bytes))?;
        for (fault, step) in driver.take_fault_starts() {
            self.schedule.start_by_step(fault, now_us, step + 1);
        }
        Ok(())
    }

    /// Starts the platform when the scenario's start event has come (`platform.start`),
    /// and says when in the record. A bench test's steps arm and fly the vehicle too,
    /// so its platform starts as an agent's flight's does.
    fn start_platform_on_event(&mut self, t_ns: u64) -> Result<()> {
        use crate::world::platform::StartEvent;
        let Some(start) = &self.setup.sim.platform.start else { return Ok(()) };
        if self.side.world().platform.departs_at_s().is_some() {
            return Ok(());
        }
        let (came, what) = match start.on {
            StartEvent::Armed => (self.side.armed(), "the vehicle armed".to_string()),
            StartEvent::Airborne => (self.side.world().last_contact.feet_in_contact == 0, "the vehicle left the ground".to_string()),
            StartEvent::AgentStage => {
                let stage = start.stage.as_deref().unwrap_or("");
                (self.router.agent_stage().is_some_and(|code| vision_contract::telemetry::stage_name(code) == stage), format!("the agent reached {stage}"))
            }
        };
        if let (true, Some(at)) = (came, came.then(|| self.side.world_mut().platform.start_event()).flatten()) {
            self.log.event(t_ns, 2, &format!("platform start: {what} at {:.3} s; the rover drives off at {at:.3} s", t_ns as f64 * 1e-9))?;
        }
        Ok(())
    }

    /// With `realtime`, sleeps while the world is ahead of the wall clock.
    async fn pace(&mut self) {
        if self.setup.realtime {
            let ahead = Duration::from_micros(self.side.time_us()).saturating_sub(self.started.elapsed());
            if ahead > Duration::from_millis(2) {
                tokio::time::sleep(ahead).await;
                self.profile.paced_s += ahead.as_secs_f64();
            }
        }
    }

    /// What the router still holds goes through, and the steps still going end.
    fn drain(&mut self, steps: Option<&mut StepDriver>) -> Result<()> {
        let side = &mut *self.side;
        self.router.drain(side.time_us() * 1000, &mut self.log, &mut |from, bytes| side.receive(from, bytes))?;
        if let Some(driver) = steps {
            driver.finish(&mut self.log, self.side.time_us())?;
        }
        Ok(())
    }

    /// The flight's wall seconds; the profile's loop share (what the parts it counts
    /// did not take) and the rig's CPU seconds, as of now.
    fn stop_clock(&mut self) -> f64 {
        let flight_wall_s = self.started.elapsed().as_secs_f64();
        let p = &mut self.profile;
        p.loop_s = (flight_wall_s - p.vehicle_s - p.agent_wait_s - p.camera_wait_s - p.paced_s).max(0.0);
        p.rig_cpu_s = crate::process_group::own_cpu_s().zip(self.rig_cpu_at_start).map(|(end, start)| end - start);
        flight_wall_s
    }

    /// The flight's report, with the router's counts and the profile.
    fn report(self, cause: EndCause, detail: String, agent_exit_code: Option<i32>, frames: &FrameCounts, flight_wall_s: f64) -> FlightReport {
        let mut report = report(&*self.side, &self.landing_samples, cause, detail, agent_exit_code, frames);
        report.links = self.router.counts();
        report.flight_wall_s = flight_wall_s;
        report.profile = self.profile;
        report
    }
}

/// How the steps' end reads in the run's end.
fn steps_over(driver: &StepDriver) -> &'static str {
    if driver.failed() { "the steps are over: one failed, the rest were skipped" } else { "the steps are over: every one passed" }
}

/// Awaits `work`, adding the wall-clock seconds it took to `total` (the flight's profile).
async fn timed<T>(total: &mut f64, work: impl std::future::Future<Output = T>) -> T {
    let started = Instant::now();
    let out = work.await;
    *total += started.elapsed().as_secs_f64();
    out
}

fn report(side: &impl VehicleSide, samples: &[LandingSample], cause: EndCause, detail: String, agent_exit_code: Option<i32>, frames: &FrameCounts) -> FlightReport {
    let world = side.world();
    let mut report = FlightReport::from_world(world, samples, side.time_us(), cause, detail, side.name());
    report.agent_exit_code = agent_exit_code;
    report.frames_sent = frames.sent;
    report.frames_dropped = frames.dropped;
    report.frames_detected = frames.detected;
    report.lockstep_timeouts = frames.timeouts;
    report.final_armed = side.armed();
    report
}
