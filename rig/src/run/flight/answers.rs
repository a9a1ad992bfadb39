//! Answers in: the lockstep wait for a frame's answer and the MAVLink it names.

use std::ops::ControlFlow;
use std::time::{Duration, Instant};

use tokio_util::sync::CancellationToken;
use vision_contract::stream::FrameHeader;

use super::super::backend::VehicleSide;
use super::super::barrier::{FrameBarrier, Wait};
use super::super::end::{EndCause, Ending};
use super::super::log::Log;
use super::super::router::Router;
use super::agent::{Agent, AGENT_STOP_GRACE};
use super::frames::FrameCounts;
use super::{Flight, Next, ANSWER_TIMEOUT, INTERRUPTED};
use crate::error::Result;
use crate::process_group::ProcessGroup;
use crate::record::topics::CameraFrame;
use crate::record::Topic;

/// Waits for the answer to the frame `header` while the flight goes on (`Waiter`): the
/// wait counts in the profile as the agent's.
pub(super) async fn await_answer<V: VehicleSide>(flight: &mut Flight<'_, V>, agent: &mut Agent, counts: &mut FrameCounts, header: &FrameHeader, record: CameraFrame, t_ns: u64) -> Result<Next> {
    let started = Instant::now();
    let next = wait_for_answer(flight, agent, counts, header, record, t_ns).await;
    flight.profile.agent_wait_s += started.elapsed().as_secs_f64();
    next
}

/// Waits for the answer to the frame `header` (`Waiter`), a hang counted among the
/// lockstep timeouts: Continue when it came, Break with how the flight ends otherwise.
async fn wait_for_answer<V: VehicleSide>(flight: &mut Flight<'_, V>, agent: &mut Agent, counts: &mut FrameCounts, header: &FrameHeader, record: CameraFrame, t_ns: u64) -> Result<Next> {
    let mut waiter = Waiter { frames: &mut agent.frames, router: &mut flight.router, side: &mut *flight.side, log: &mut flight.log, child: &mut agent.child, group: agent.group, cancel: &flight.cancel };
    match waiter.answer(header, record, t_ns, &mut counts.detected).await? {
        None => Ok(ControlFlow::Continue(())),
        Some((cause, ending)) => {
            if cause == EndCause::AgentHung {
                counts.timeouts += 1;
            }
            Ok(ControlFlow::Break(ending))
        }
    }
}

/// Waits, in lockstep, for a frame's answer and every MAVLink message it names, while
/// delivering what the agent sends; records the frame.
struct Waiter<'a, 'b, V> {
    frames: &'a mut vision_contract::stream_io::FrameLink,
    router: &'a mut Router,
    side: &'a mut V,
    log: &'a mut Log<'b>,
    child: &'a mut tokio::process::Child,
    group: ProcessGroup,
    cancel: &'a CancellationToken,
}

/// How a wait ends the flight: its cause and how the flight ends (None: the agent
/// closed its stream, the ordinary end of a finished agent).
type WaitEnd = (EndCause, Option<Ending>);

impl<V: VehicleSide> Waiter<'_, '_, V> {
    /// None when the answer came; otherwise how the flight ends (the inner None: the
    /// agent closed its stream, the ordinary end of a finished agent).
    async fn answer(&mut self, header: &FrameHeader, mut record: CameraFrame, t_ns: u64, detected: &mut u64) -> Result<Option<WaitEnd>> {
        // The barrier's clock is the wall clock from the start of this wait.
        let started = tokio::time::Instant::now();
        let mut barrier = FrameBarrier::new(header.sequence, Duration::ZERO, ANSWER_TIMEOUT);
        let outcome = loop {
            match barrier.poll(self.router.last_from_agent(), started.elapsed()) {
                // The agent's last answer ends the flight here, the same in every run.
                Wait::Released { last } => break last.then_some((EndCause::AgentFinished, None)),
                Wait::Waiting => {}
                Wait::TimedOut => {
                    let detail = format!("the agent did not answer frame {} within {:?}", header.sequence, ANSWER_TIMEOUT);
                    self.log.event(t_ns, 4, &detail)?;
                    self.group.stop(self.child, AGENT_STOP_GRACE).await;
                    break Some((EndCause::AgentHung, Some((EndCause::AgentHung, detail, None))));
                }
            }
            tokio::select! {
                answer = self.frames.next_answer(), if barrier.answered().is_none() => match answer {
                    Some(Ok(a)) => {
                        if barrier.answer(a) {
                            record.answered = true;
                            record.detected = a.detected;
                            if a.detected {
                                *detected += 1;
                            }
                        }
                    }
                    Some(Err(e)) => {
                        let detail = format!("frame stream: {e}");
                        self.log.event(t_ns, 4, &detail)?;
                        break Some((EndCause::FrameStreamError, Some((EndCause::FrameStreamError, detail, None))));
                    }
                    // The agent closed its stream without a last answer: this frame
                    // never reached it.
                    None => return Ok(Some((EndCause::AgentFinished, None))),
                },
                r = self.router.recv_agent() => if let Ok(n) = r {
                    let side = &mut *self.side;
                    self.router.from_agent(n, t_ns, self.log, &mut |from, bytes| side.receive(from, bytes))?;
                },
                _ = tokio::time::sleep_until(started + barrier.deadline()) => {}
                _ = self.cancel.cancelled() => {
                    break Some((EndCause::Interrupted, Some((EndCause::Interrupted, INTERRUPTED.into(), None))));
                }
            }
        };
        self.log.rec.write(Topic::CameraFrames, t_ns, &record)?;
        Ok(outcome)
    }
}
