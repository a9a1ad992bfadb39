//! The steps in a flight: the runner fed what the vehicle says on its GCS link, its
//! messages sent through the router as a ground station's, and each step's outcome on
//! `/steps` and `/events`.

use super::runner::StepRunner;
use super::StepSpec;
use crate::error::Result;
use crate::link::codec::Encoder;
use crate::record::topics::{StepResult, StepVerdict};
use crate::record::Topic;
use crate::run::log::Log;
use crate::run::router::{From, Router};
use crate::vehicle::autopilot::Outgoing;

/// The steps' MAVLink identity: a ground station's (QGroundControl's system 255,
/// MAV_COMP_ID_MISSIONPLANNER).
pub const STEPS_SYSTEM: u8 = 255;
pub const STEPS_COMPONENT: u8 = 190;

pub(crate) struct StepDriver {
    runner: StepRunner,
    encoder: Encoder,
    frames: Vec<u8>,
    /// For each step, the index of the fault it starts (`steps::fault_plan`).
    fault_of_step: Vec<Option<usize>>,
    /// When the record's metrics were last handed to the runner.
    metrics_at_us: Option<u64>,
}

/// How often a step expecting a metric gets the record's metrics again.
const METRICS_EVERY_US: u64 = 100_000;

impl StepDriver {
    pub fn new(specs: &[StepSpec], fault_of_step: &[Option<usize>]) -> Self {
        Self { runner: StepRunner::new(specs), encoder: Encoder::new(STEPS_SYSTEM, STEPS_COMPONENT), frames: Vec::with_capacity(512), fault_of_step: fault_of_step.to_vec(), metrics_at_us: None }
    }

    /// The faults the `fault` steps started since the last call: (fault index, step
    /// index), for the flight's schedule.
    pub fn take_fault_starts(&mut self) -> Vec<(usize, usize)> {
        self.runner.take_fault_starts().into_iter().filter_map(|step| self.fault_of_step.get(step).copied().flatten().map(|fault| (fault, step))).collect()
    }

    /// The `start_agent` (true) and `stop_agent` (false) steps started since the last
    /// call, by step index, for the flight to act on.
    pub fn take_agent_actions(&mut self) -> Vec<(usize, bool)> {
        self.runner.take_agent_actions()
    }

    pub fn is_done(&self) -> bool {
        self.runner.is_done()
    }

    pub fn failed(&self) -> bool {
        self.runner.failed()
    }

    /// One step of the flight at `now_us`: what the vehicle said goes to the runner,
    /// what the runner sends goes to the vehicle through `deliver`.
    pub fn drive(&mut self, router: &mut Router, log: &mut Log, now_us: u64, deliver: &mut dyn FnMut(From, &[u8])) -> Result<()> {
        for (t_us, header, message) in router.take_watched() {
            self.runner.observe(t_us, &header, &message);
        }
        // A step's metric expectation reads the record so far (kept from its start,
        // `run::run_scenario_to`), as rig eval would read it; computed every
        // METRICS_EVERY_US of simulated time, since it reads it whole.
        if self.runner.wants_metrics() && self.metrics_at_us.is_none_or(|t| now_us >= t + METRICS_EVERY_US) {
            if let Some(metrics) = log.rec.metrics_so_far() {
                self.runner.observe_metrics(now_us, metrics);
                self.metrics_at_us = Some(now_us);
            }
        }
        let out = self.runner.poll(now_us);
        let t_ns = now_us * 1000;
        if !out.is_empty() {
            self.frames.clear();
            for message in out {
                self.encoder.encode(&Outgoing { link: None, message, command_id_override: None }, &mut self.frames);
            }
            router.from_steps(&self.frames, t_ns, log, deliver)?;
        }
        for result in self.runner.take_results() {
            record(log, t_ns, &result)?;
        }
        Ok(())
    }

    /// The flight is over at `now_us`: the step still running fails, the rest are
    /// skipped; all recorded.
    pub fn finish(&mut self, log: &mut Log, now_us: u64) -> Result<()> {
        for result in self.runner.finish(now_us) {
            record(log, now_us * 1000, &result)?;
        }
        Ok(())
    }
}

fn record(log: &mut Log, t_ns: u64, result: &StepResult) -> Result<()> {
    log.rec.write(Topic::Steps, t_ns, result)?;
    match result.verdict {
        StepVerdict::Passed => log.event(t_ns, 2, &format!("{} passed ({:.2}-{:.2} s)", result.name(), result.start_s, result.end_s)),
        StepVerdict::Failed => log.event(t_ns, 4, &format!("failed: {}", result.describe_failure())),
        StepVerdict::Skipped => log.event(t_ns, 3, &format!("{} skipped: {}", result.name(), result.detail)),
    }
}
