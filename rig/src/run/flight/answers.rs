//! Answers in: the lockstep wait for a frame's answer and the MAVLink it names.

use std::time::Duration;

use tokio_util::sync::CancellationToken;
use vision_contract::stream::FrameHeader;

use super::super::backend::VehicleSide;
use super::super::barrier::{FrameBarrier, Wait};
use super::super::end::{EndCause, Ending};
use super::super::log::Log;
use super::super::router::Router;
use super::agent::AGENT_STOP_GRACE;
use super::ANSWER_TIMEOUT;
use crate::error::Result;
use crate::process_group::ProcessGroup;
use crate::record::topics::CameraFrame;
use crate::record::Topic;

/// Waits, in lockstep, for a frame's answer and every MAVLink message it names, while
/// delivering what the agent sends; records the frame.
pub(super) struct Waiter<'a, 'b, V> {
    pub(super) frames: &'a mut vision_contract::stream_io::FrameLink,
    pub(super) router: &'a mut Router,
    pub(super) side: &'a mut V,
    pub(super) log: &'a mut Log<'b>,
    pub(super) child: &'a mut tokio::process::Child,
    pub(super) group: ProcessGroup,
    pub(super) cancel: &'a CancellationToken,
}

/// How a wait ends the flight: its cause and how the flight ends (None: the agent
/// closed its stream, the ordinary end of a finished agent).
pub(super) type WaitEnd = (EndCause, Option<Ending>);

impl<V: VehicleSide> Waiter<'_, '_, V> {
    /// None when the answer came; otherwise how the flight ends (the inner None: the
    /// agent closed its stream, the ordinary end of a finished agent).
    pub(super) async fn answer(&mut self, header: &FrameHeader, mut record: CameraFrame, t_ns: u64, detected: &mut u64) -> Result<Option<WaitEnd>> {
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
                    break Some((EndCause::Interrupted, Some((EndCause::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into(), None))));
                }
            }
        };
        self.log.rec.write(Topic::CameraFrames, t_ns, &record)?;
        Ok(outcome)
    }
}
