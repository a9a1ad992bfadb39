//! The flight of an agent: the world steps, the steps (if any) act and check, the
//! world's records go out, the camera's frames go to the agent and its answers come
//! back, in lockstep, until the agent exits, hangs, the duration is over or the steps
//! end a run with no agent flying.

use std::ops::ControlFlow;
use std::time::Duration;

use tokio_util::sync::CancellationToken;

use super::super::backend::VehicleSide;
use super::super::end::{agent_exit, EndCause, Ending, FlightReport};
use super::super::log::Log;
use super::super::setup::FlightSetup;
use super::super::steps::drive::StepDriver;
use super::super::steps::Action as StepAction;
use super::agent::{AgentProcess, Exiting, AGENT_STOP_GRACE};
use super::answers::await_answer;
use super::frames::{FrameCounts, FramesOut};
use super::records::{record_calibration, CALIBRATION_EVERY_US, TRUTH_EVERY_US, WIND_EVERY_US};
use super::{bind_router, report, steps_over, Flight, Next, Tick, INTERRUPTED};
use crate::error::Result;
use crate::record::Recorder;

pub(super) async fn fly_with_agent<V: VehicleSide>(setup: &FlightSetup, side: &mut V, rec: &mut Recorder, cancel: CancellationToken) -> Result<FlightReport> {
    let mut log = Log { rec };
    let router = bind_router(setup, side, !setup.steps.is_empty()).await?;
    let steps = (!setup.steps.is_empty()).then(|| StepDriver::new(&setup.steps, &setup.step_faults));
    let mut agent = AgentProcess::bind(router.agent_port()?).await?;
    // The renderer is built on its thread while the agent starts.
    let mut frames = FramesOut::start(setup)?;
    // The agent starts with the run, unless a step starts it (`start_agent`).
    let started_by_step = setup.steps.iter().any(|s| s.action == StepAction::StartAgent);
    if !started_by_step && let Some((cause, detail, code)) = agent.start(setup, &mut log, 0).await? {
        return Ok(report(side, &[], cause, detail, code, &FrameCounts::default()));
    }
    frames.ready().await?;
    let flight = Flight::new(setup, side, log, router, cancel);
    AgentFlight { flight, agent, frames, steps, armed_ever: false, platform_stopped: false }.fly().await
}

/// An agent's flight under way: the world's part (`Flight`), the agent's, the camera's
/// and the steps'.
struct AgentFlight<'a, V> {
    flight: Flight<'a, V>,
    agent: AgentProcess,
    frames: FramesOut,
    steps: Option<StepDriver>,
    armed_ever: bool,
    platform_stopped: bool,
}

impl<V: VehicleSide> AgentFlight<'_, V> {
    async fn fly(mut self) -> Result<FlightReport> {
        let mut ended = None;
        while self.flight.before_the_end() {
            if let ControlFlow::Break(end) = self.tick().await? {
                ended = end;
                break;
            }
        }
        self.end(ended).await
    }

    /// One step of the flight, its parts in the order that makes a run the same for a
    /// seed.
    async fn tick(&mut self) -> Result<Next> {
        let setup = self.flight.setup;
        if setup.stop_with_platform && self.flight.side.world().platform.arrived() {
            self.platform_stopped = true;
            return Ok(ControlFlow::Break(None));
        }
        if self.flight.cancel.is_cancelled() {
            return Ok(ControlFlow::Break(Some((EndCause::Interrupted, INTERRUPTED.into(), None))));
        }
        let tick = match self.flight.step_world(Some(&mut self.frames.faults)).await? {
            ControlFlow::Continue(tick) => tick,
            ControlFlow::Break((cause, detail)) => return Ok(ControlFlow::Break(Some((cause, detail, None)))),
        };
        if let ControlFlow::Break(end) = self.act_on_steps(tick.now_us).await? {
            return Ok(ControlFlow::Break(end));
        }
        self.flight.router.flush();
        if self.frames.dead {
            // Nothing waits on frames now: what the agent sends is taken as it comes,
            // and its exit ends the flight.
            let side = &mut *self.flight.side;
            self.flight.router.poll_agent(tick.t_ns(), &mut self.flight.log, &mut |from, bytes| side.receive(from, bytes))?;
            if self.agent.exited() {
                return Ok(ControlFlow::Break(None));
            }
        }
        self.armed_ever |= self.flight.side.armed();
        self.flight.start_platform_on_event(tick.t_ns())?;
        self.record_world(tick)?;
        if let ControlFlow::Break(end) = self.frames.send_due(&mut self.flight, &mut self.agent.flying, tick.now_us).await? {
            return Ok(ControlFlow::Break(end));
        }
        self.flight.pace().await;
        Ok(ControlFlow::Continue(()))
    }

    /// The steps act and check, start the faults they name, and start and stop the
    /// agent; with no agent flying, their end ends the run.
    async fn act_on_steps(&mut self, now_us: u64) -> Result<Next> {
        let Some(driver) = self.steps.as_mut() else { return Ok(ControlFlow::Continue(())) };
        let t_ns = now_us * 1000;
        self.flight.drive_steps(driver, now_us)?;
        for (step, start) in driver.take_agent_actions() {
            if start && self.agent.flying.is_none() {
                self.flight.log.event(t_ns, 2, &format!("step {} starts the agent", step + 1))?;
                if let Some(ending) = self.agent.start(self.flight.setup, &mut self.flight.log, t_ns).await? {
                    return Ok(ControlFlow::Break(Some(ending)));
                }
            } else if !start && let Some(stopped) = self.agent.flying.take() {
                self.frames.abandon(&mut self.flight.log, t_ns).await?;
                self.agent.stop_by_step(stopped, step, &mut self.flight.log, &mut self.flight.profile, t_ns).await?;
            }
        }
        // No agent flies now (not started yet, or stopped): the steps end the run.
        if self.agent.flying.is_none() && driver.is_done() {
            return Ok(ControlFlow::Break(Some((EndCause::StepsDone, steps_over(driver).into(), self.agent.stopped_exit.flatten()))));
        }
        Ok(ControlFlow::Continue(()))
    }

    /// The truth with the agent's lines so far, the wind, the camera's calibration when
    /// their periods come round; the contacts since the last step.
    fn record_world(&mut self, tick: Tick) -> Result<()> {
        let t_ns = tick.t_ns();
        if tick.crossed(TRUTH_EVERY_US) {
            self.flight.record_truth(t_ns)?;
            self.agent.record_lines(&mut self.flight.log, t_ns)?;
        }
        if tick.crossed(WIND_EVERY_US) {
            self.flight.record_wind(t_ns)?;
        }
        if tick.crossed(CALIBRATION_EVERY_US) {
            record_calibration(&mut self.flight.log, t_ns, &self.flight.setup.camera)?;
            // Read while it runs: an agent that exits by itself takes its figure along.
            self.flight.profile.agent_cpu_s = self.agent.cpu_s().or(self.flight.profile.agent_cpu_s);
        }
        self.flight.record_contacts(t_ns)
    }

    /// The end of the flight: the last frame's answer, what the router holds, the
    /// steps' end, the agent's (told, let exit or stopped), the report.
    async fn end(mut self, mut ended: Option<Ending>) -> Result<FlightReport> {
        // The last frame's answer, when the flight ended with one outstanding (pipelined);
        // its wait is the agent's in the profile, as every other frame's.
        if let (Some((previous, record)), None, Some(a)) = (self.frames.pending.take(), &ended, self.agent.flying.as_mut()) {
            let t_ns = self.flight.side.time_us() * 1000;
            if !a.frames.is_gone() && let ControlFlow::Break(end) = await_answer(&mut self.flight, a, &mut self.frames.counts, &previous, record, t_ns).await? {
                ended = end;
            }
        }
        self.flight.drain(self.steps.as_mut())?;
        let t_ns = self.flight.side.time_us() * 1000;
        let (dropped, mut last) = self.agent.tell_the_run_is_over(self.frames.gone_at_end).await;
        let (cause, detail, code) = match ended {
            Some(e) => e,
            None => self.without_an_ending(last.as_mut()).await,
        };
        // A flight that ended by itself without ever arming says so; one cut short by the
        // agent, the vehicle side or a signal keeps its own cause.
        let ended_by_itself = matches!(cause, EndCause::DurationReached | EndCause::PlatformStopped | EndCause::AgentFinished | EndCause::AgentFailed);
        let (cause, detail) = if !self.armed_ever && ended_by_itself {
            (EndCause::NeverArmed, format!("the vehicle never armed ({detail})"))
        } else {
            (cause, detail)
        };
        let flight_wall_s = self.flight.stop_clock();
        // The agent's whole group is ended (a hung or crashed agent's helpers too, and an
        // agent still running after the run's own end), and its console read to the end.
        if let Some(last) = last {
            last.end(&mut self.flight.profile).await;
        }
        self.agent.record_lines(&mut self.flight.log, t_ns)?;
        self.frames.counts.dropped = dropped;
        Ok(self.flight.report(cause, detail, code, &self.frames.counts, flight_wall_s))
    }

    /// How a flight that stopped without an ending of its own ended: by the duration, the
    /// platform's end, or the agent's exit (`last`, the agent flying at the end).
    async fn without_an_ending(&mut self, last: Option<&mut Exiting>) -> Ending {
        let duration_s = self.flight.setup.duration_s;
        // No agent at the end (a step stopped it, or never started it): the duration.
        let Some(Exiting { child, group, .. }) = last else {
            return (EndCause::DurationReached, format!("the duration of {duration_s} s was reached"), self.agent.stopped_exit.flatten());
        };
        let group = *group;
        // The duration is over (or the agent closed its stream): let it exit.
        match tokio::time::timeout(Duration::from_secs(5), child.wait()).await {
            Ok(Ok(status)) if self.platform_stopped => (EndCause::PlatformStopped, "the platform drove its whole path".into(), status.code()),
            Ok(Ok(status)) if self.flight.before_the_end() => agent_exit(status.code()),
            Ok(Ok(status)) => (EndCause::DurationReached, format!("the duration of {duration_s} s was reached"), status.code()),
            _ if self.platform_stopped => {
                group.stop(child, AGENT_STOP_GRACE).await;
                (EndCause::PlatformStopped, "the platform drove its whole path; the agent was stopped".into(), None)
            }
            _ => {
                group.stop(child, AGENT_STOP_GRACE).await;
                (EndCause::DurationReached, format!("the duration of {duration_s} s was reached; the agent was stopped"), None)
            }
        }
    }
}
