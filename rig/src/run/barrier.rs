//! The lockstep barrier as a type without I/O: the wait for one frame's reaction (the
//! agent's answer, then every MAVLink message the answer names), fed answers, the
//! router's last sequence from the agent and the time, so that a test drives it on
//! simulated time.

use std::time::Duration;

/// Whether the 8-bit MAVLink sequence `seen` has reached `wanted`: sequences wrap, so
/// they are compared within half the window (a later one is at most 127 ahead).
pub fn seq_reached(seen: Option<u8>, wanted: u8) -> bool {
    seen.is_some_and(|s| (s.wrapping_sub(wanted) as i8) >= 0)
}

/// The agent's answer to a frame, as the frame stream's contract carries it.
pub use vision_contract::stream::Answer;

/// Where the wait for one frame stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Wait {
    /// Still waiting for the answer, or for the MAVLink it names.
    Waiting,
    /// The world may step on; `last`: the agent said this was its last answer.
    Released { last: bool },
    /// The deadline passed first (the agent counts as hung).
    TimedOut,
}

/// The wait for frame `sequence`'s reaction, started at `started` on some clock (the
/// flight's wall clock; a test's simulated one) with `timeout` to go.
#[derive(Debug, Clone)]
pub struct FrameBarrier {
    sequence: u64,
    deadline: Duration,
    answer: Option<Answer>,
}

impl FrameBarrier {
    pub fn new(sequence: u64, started: Duration, timeout: Duration) -> Self {
        Self { sequence, deadline: started + timeout, answer: None }
    }

    /// When the wait times out, on the clock it was started on.
    pub fn deadline(&self) -> Duration {
        self.deadline
    }

    /// Whether the answer has come (then only the MAVLink it names is awaited).
    pub fn answered(&self) -> Option<&Answer> {
        self.answer.as_ref()
    }

    /// An answer from the agent; true when it is this frame's (answers to other
    /// frames, late ones, are ignored).
    pub fn answer(&mut self, answer: Answer) -> bool {
        if answer.sequence != self.sequence || self.answer.is_some() {
            return false;
        }
        self.answer = Some(answer);
        true
    }

    /// Where the wait stands at `now`, the router having had `last_from_agent` last
    /// from the agent.
    pub fn poll(&self, last_from_agent: Option<u8>, now: Duration) -> Wait {
        if let Some(a) = &self.answer {
            if a.last_mavlink_sequence.is_none_or(|w| seq_reached(last_from_agent, w)) {
                return Wait::Released { last: a.last };
            }
        }
        if now >= self.deadline {
            Wait::TimedOut
        } else {
            Wait::Waiting
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const TIMEOUT: Duration = Duration::from_secs(5);

    fn answer(sequence: u64, last_mavlink_sequence: Option<u8>) -> Answer {
        Answer { sequence, last_mavlink_sequence, detected: false, last: false, processing_us: 0 }
    }

    #[test]
    fn sequences_are_compared_across_the_wrap() {
        assert!(seq_reached(Some(5), 5));
        assert!(seq_reached(Some(6), 5));
        assert!(!seq_reached(Some(4), 5));
        assert!(seq_reached(Some(2), 250), "2 is 8 after 250");
        assert!(!seq_reached(Some(250), 2));
        assert!(!seq_reached(None, 0), "nothing heard reaches nothing");
    }

    #[test]
    fn the_world_waits_for_the_answer_and_the_mavlink_it_names() {
        let t0 = Duration::from_millis(1000);
        let mut b = FrameBarrier::new(7, t0, TIMEOUT);
        assert_eq!(b.poll(Some(40), t0), Wait::Waiting, "no answer yet");
        assert!(!b.answer(answer(6, Some(1))), "another frame's answer");
        assert!(b.answer(answer(7, Some(42))));
        assert!(!b.answer(answer(7, Some(43))), "the first answer counts");
        assert_eq!(b.poll(Some(41), t0 + Duration::from_millis(3)), Wait::Waiting, "message 42 not here yet");
        assert_eq!(b.poll(Some(42), t0 + Duration::from_millis(4)), Wait::Released { last: false });
    }

    #[test]
    fn an_answer_naming_no_message_releases_at_once() {
        let mut b = FrameBarrier::new(0, Duration::ZERO, TIMEOUT);
        b.answer(Answer { last: true, ..answer(0, None) });
        assert_eq!(b.poll(None, Duration::ZERO), Wait::Released { last: true });
    }

    #[test]
    fn the_deadline_is_on_the_clock_given() {
        let t0 = Duration::from_secs(100);
        let mut b = FrameBarrier::new(3, t0, TIMEOUT);
        assert_eq!(b.deadline(), t0 + TIMEOUT);
        assert_eq!(b.poll(None, t0 + TIMEOUT - Duration::from_nanos(1)), Wait::Waiting);
        assert_eq!(b.poll(None, t0 + TIMEOUT), Wait::TimedOut);
        // The answer came but the message it names never did: still a timeout.
        b.answer(answer(3, Some(9)));
        assert_eq!(b.poll(Some(8), t0 + TIMEOUT), Wait::TimedOut);
        // A release wins over the deadline once the message is there.
        assert_eq!(b.poll(Some(9), t0 + TIMEOUT), Wait::Released { last: false });
    }
}
