//! Link faults on one direction of a MAVLink leg, without I/O: the router asks what
//! happens to each frame it takes (`LinkModel::fate`) and delivers it as told, on
//! simulated time. The link is modelled as the sender's queue (a bandwidth cap), then
//! the air (outages, loss, bit flips), then the delay (latency with jitter, in order;
//! reordering; duplicates).

use rand::Rng;
use rand_chacha::ChaCha8Rng;

use super::{rng_for, FaultKind, FaultSpec};
use crate::record::topics::LinkOutcome;

/// What happens to one frame.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Fate {
    pub outcome: LinkOutcome,
    /// The faults (scenario indexes) that acted on it.
    pub faults: Vec<usize>,
    /// When each copy reaches the receiver, µs of simulated time (none when dropped).
    pub deliveries_us: Vec<u64>,
    /// Corrupted: which bit of the frame to flip.
    pub flip_bit: Option<usize>,
}

impl Fate {
    /// Delivered at `now_us`, untouched.
    pub fn clean(now_us: u64) -> Self {
        Self { outcome: LinkOutcome::Delivered, faults: Vec::new(), deliveries_us: vec![now_us], flip_bit: None }
    }

    /// Whether any fault acted on the frame.
    pub fn touched(&self) -> bool {
        !self.faults.is_empty()
    }
}

struct LinkFault {
    index: usize,
    kind: FaultKind,
    spec: FaultSpec,
    rng: ChaCha8Rng,
    active: bool,
}

/// One direction of a leg and the faults on it.
#[derive(Default)]
pub struct LinkModel {
    faults: Vec<LinkFault>,
    /// The bandwidth cap's queue: when its last byte is out.
    busy_until_us: u64,
    /// The latest delivery so far (messages keep their order unless reordered).
    last_delivery_us: u64,
}

impl LinkModel {
    /// The faults among `specs` (with their indexes) on this direction, drawing from
    /// the run's `seed`.
    pub fn new<'a>(seed: u64, specs: impl IntoIterator<Item = (usize, &'a FaultSpec)>) -> Self {
        let faults = specs.into_iter().map(|(index, spec)| LinkFault { index, kind: spec.kind, spec: spec.clone(), rng: rng_for(seed, index), active: false }).collect();
        Self { faults, ..Default::default() }
    }

    /// Whether any fault is configured on this direction (none: the router's plain
    /// path, exactly as without faults).
    pub fn is_empty(&self) -> bool {
        self.faults.is_empty()
    }

    /// Turns fault `index` on or off (the schedule's say); false when it is not here.
    pub fn set_active(&mut self, index: usize, active: bool) -> bool {
        let mut found = false;
        for f in self.faults.iter_mut().filter(|f| f.index == index) {
            f.active = active;
            found = true;
        }
        found
    }

    /// What happens to a frame of `frame` bytes taken at `now_us`. Every active fault
    /// draws the same number of times for every frame, whatever the others did, so
    /// that a fault's draws never depend on another's.
    pub fn fate(&mut self, now_us: u64, frame: &[u8]) -> Fate {
        if !self.faults.iter().any(|f| f.active) {
            self.last_delivery_us = self.last_delivery_us.max(now_us);
            return Fate::clean(now_us);
        }
        let mut acted = Vec::new();
        let mut dropped = false;
        let mut flip_bit = None;
        // The sender's queue first: the time the frame is out of it.
        let mut out_us = now_us;
        for f in self.faults.iter().filter(|f| f.active && f.kind == FaultKind::Bandwidth) {
            let rate = f.spec.params.bytes_per_s.unwrap_or(f64::INFINITY);
            let queue = f.spec.params.queue_bytes.unwrap_or(u64::MAX) as f64;
            let start = self.busy_until_us.max(now_us);
            let backlog_bytes = (start - now_us) as f64 * 1e-6 * rate;
            if backlog_bytes + frame.len() as f64 > queue {
                dropped = true;
            } else {
                self.busy_until_us = start + (frame.len() as f64 / rate * 1e6).round() as u64;
                out_us = self.busy_until_us;
            }
            acted.push(f.index);
        }
        let mut delay_us = 0u64;
        let mut reordered = false;
        let mut copies = 1;
        for f in self.faults.iter_mut().filter(|f| f.active && f.kind != FaultKind::Bandwidth) {
            let p = f.spec.params.probability.unwrap_or(0.0);
            match f.kind {
                FaultKind::Outage => {
                    dropped = true;
                    acted.push(f.index);
                }
                FaultKind::Loss => {
                    if f.rng.random::<f64>() < p {
                        dropped = true;
                        acted.push(f.index);
                    }
                }
                FaultKind::Corrupt => {
                    let hit = f.rng.random::<f64>() < p;
                    let bit = f.rng.random::<u32>() as usize;
                    if hit {
                        flip_bit = checked_region(frame).map(|(start, len)| start * 8 + bit % (len * 8));
                        acted.push(f.index);
                    }
                }
                FaultKind::Latency => {
                    let jitter_ms = f.spec.params.jitter_ms.unwrap_or(0.0);
                    let extra = f.rng.random::<f64>() * jitter_ms;
                    delay_us += ((f.spec.params.latency_ms.unwrap_or(0.0) + extra) * 1e3).round() as u64;
                    acted.push(f.index);
                }
                FaultKind::Reorder => {
                    if f.rng.random::<f64>() < p {
                        delay_us += (f.spec.params.delay_ms.unwrap_or(0.0) * 1e3).round() as u64;
                        reordered = true;
                        acted.push(f.index);
                    }
                }
                FaultKind::Duplicate => {
                    if f.rng.random::<f64>() < p {
                        copies += 1;
                        acted.push(f.index);
                    }
                }
                _ => {}
            }
        }
        acted.sort_unstable();
        acted.dedup();
        if dropped {
            return Fate { outcome: LinkOutcome::Dropped, faults: acted, deliveries_us: Vec::new(), flip_bit: None };
        }
        let mut at = out_us + delay_us;
        if !reordered {
            // In order: never before the message ahead of it (jitter delays, it does
            // not reorder); a reordered one skips the line and later ones pass it.
            at = at.max(self.last_delivery_us);
            self.last_delivery_us = at;
        }
        let outcome = if flip_bit.is_some() { LinkOutcome::Corrupted } else { LinkOutcome::Delivered };
        Fate { outcome, faults: acted, deliveries_us: vec![at; copies], flip_bit }
    }
}

/// The bytes of a frame its CRC covers and a flip there is sure to break: the
/// payload and the checksum (offset, length). Not the start byte or the length, so
/// that the receiver's parser still finds the frame's end and refuses only it.
pub fn checked_region(frame: &[u8]) -> Option<(usize, usize)> {
    let header = match frame.first()? {
        0xFD => 10,
        0xFE => 6,
        _ => return None,
    };
    let payload = usize::from(*frame.get(1)?);
    let len = payload + 2;
    (frame.len() >= header + len).then_some((header, len))
}

/// Flips bit `bit` of `frame` (counted from the first byte's lowest bit).
pub fn flip(frame: &mut [u8], bit: usize) {
    if let Some(b) = frame.get_mut(bit / 8) {
        *b ^= 1 << (bit % 8);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::codec::{decode, Encoder};
    use crate::run::faults::FaultParams;
    use crate::vehicle::autopilot::Outgoing;
    use mavlink::dialects::common::{MavMessage, HEARTBEAT_DATA};

    fn spec(kind: FaultKind, params: FaultParams) -> FaultSpec {
        FaultSpec { kind, target: "agent->vehicle".into(), at_s: None, duration_s: None, trigger: None, params }
    }

    fn model(seed: u64, specs: &[FaultSpec]) -> LinkModel {
        let mut m = LinkModel::new(seed, specs.iter().enumerate());
        for i in 0..specs.len() {
            m.set_active(i, true);
        }
        m
    }

    fn heartbeat() -> Vec<u8> {
        let mut buf = Vec::new();
        Encoder::new(1, 1).encode(&Outgoing { link: None, message: MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()), command_id_override: None }, &mut buf);
        buf
    }

    #[test]
    fn without_an_active_fault_a_frame_goes_at_once_untouched() {
        let mut m = LinkModel::new(1, [(0, &spec(FaultKind::Outage, FaultParams::default()))]);
        assert!(!m.is_empty());
        assert_eq!(m.fate(500, &heartbeat()), Fate::clean(500));
        m.set_active(0, true);
        assert_eq!(m.fate(600, &heartbeat()).outcome, LinkOutcome::Dropped);
        m.set_active(0, false);
        assert_eq!(m.fate(700, &heartbeat()), Fate::clean(700));
    }

    #[test]
    fn loss_drops_about_its_share_and_the_same_seed_drops_the_same() {
        let loss = spec(FaultKind::Loss, FaultParams { probability: Some(0.3), ..Default::default() });
        let run = |seed| -> Vec<bool> { let mut m = model(seed, std::slice::from_ref(&loss)); (0..2000).map(|i| m.fate(i * 1000, &heartbeat()).outcome == LinkOutcome::Dropped).collect() };
        let a = run(5);
        let share = a.iter().filter(|d| **d).count() as f64 / a.len() as f64;
        assert!((0.25..0.35).contains(&share), "{share}");
        assert_eq!(a, run(5));
        assert_ne!(a, run(6));
    }

    #[test]
    fn adding_a_fault_does_not_shift_the_draws_of_another() {
        let loss = spec(FaultKind::Loss, FaultParams { probability: Some(0.5), ..Default::default() });
        let dup = spec(FaultKind::Duplicate, FaultParams { probability: Some(0.5), ..Default::default() });
        let dropped = |m: &mut LinkModel| -> Vec<bool> { (0..200).map(|i| m.fate(i * 1000, &heartbeat()).outcome == LinkOutcome::Dropped).collect() };
        // The loss is fault 0 in both runs; a duplicate fault 1 joins in the second.
        let alone = dropped(&mut model(9, std::slice::from_ref(&loss)));
        let with_other = dropped(&mut model(9, &[loss, dup]));
        assert_eq!(alone, with_other);
    }

    #[test]
    fn latency_and_jitter_delay_in_order_on_simulated_time() {
        let latency = spec(FaultKind::Latency, FaultParams { latency_ms: Some(200.0), jitter_ms: Some(50.0), ..Default::default() });
        let mut m = model(3, &[latency]);
        let mut last = 0;
        for i in 0..500u64 {
            let now = i * 4000;
            let fate = m.fate(now, &heartbeat());
            let at = fate.deliveries_us[0];
            assert!(at >= now + 200_000, "at least the latency");
            assert!(at >= last, "in order");
            last = at;
            assert_eq!(fate.faults, vec![0]);
        }
        // Jitter alone never delivers later than latency + jitter after the latest
        // send when sends are spaced wider than the jitter.
        let mut m = model(3, &[spec(FaultKind::Latency, FaultParams { latency_ms: Some(200.0), jitter_ms: Some(50.0), ..Default::default() })]);
        for i in 0..100u64 {
            let now = i * 100_000;
            let at = m.fate(now, &heartbeat()).deliveries_us[0];
            assert!(at <= now + 250_000, "{at} {now}");
        }
    }

    #[test]
    fn reordered_messages_are_overtaken_and_duplicates_come_twice() {
        let reorder = spec(FaultKind::Reorder, FaultParams { probability: Some(0.5), delay_ms: Some(30.0), ..Default::default() });
        let mut m = model(4, &[reorder]);
        let times: Vec<u64> = (0..200u64).map(|i| m.fate(i * 4000, &heartbeat()).deliveries_us[0]).collect();
        assert!(times.windows(2).any(|w| w[1] < w[0]), "some later message arrives first");
        let dup = spec(FaultKind::Duplicate, FaultParams { probability: Some(1.0), ..Default::default() });
        let fate = model(4, &[dup]).fate(1000, &heartbeat());
        assert_eq!(fate.deliveries_us, vec![1000, 1000]);
    }

    #[test]
    fn a_corrupted_frame_fails_the_receivers_crc() {
        let corrupt = spec(FaultKind::Corrupt, FaultParams { probability: Some(1.0), ..Default::default() });
        let mut m = model(11, &[corrupt]);
        let mut decoded = Vec::new();
        for i in 0..300u64 {
            let mut frame = heartbeat();
            let fate = m.fate(i, &frame);
            assert_eq!(fate.outcome, LinkOutcome::Corrupted);
            flip(&mut frame, fate.flip_bit.unwrap());
            decoded.clear();
            decode(&frame, &mut decoded);
            assert!(decoded.is_empty(), "bit {} flipped and still accepted", fate.flip_bit.unwrap());
            // Followed by a clean frame in the same datagram: that one still gets through.
            frame.extend_from_slice(&heartbeat());
            decoded.clear();
            decode(&frame, &mut decoded);
            assert_eq!(decoded.len(), 1);
        }
    }

    #[test]
    fn a_bandwidth_cap_queues_and_drops_what_does_not_fit() {
        // 57600 baud: 5760 bytes/s; a 1000-byte queue.
        let cap = spec(FaultKind::Bandwidth, FaultParams { bytes_per_s: Some(5760.0), queue_bytes: Some(1000), ..Default::default() });
        let mut m = model(1, &[cap]);
        let frame = heartbeat();
        let per_frame_us = (frame.len() as f64 / 5760.0 * 1e6).round() as u64;
        let first = m.fate(0, &frame);
        assert_eq!(first.deliveries_us, vec![per_frame_us]);
        // A burst at the same instant fills the queue, then is dropped.
        let burst: Vec<Fate> = (0..100).map(|_| m.fate(0, &frame)).collect();
        let kept = burst.iter().filter(|f| f.outcome == LinkOutcome::Delivered).count();
        assert!(kept > 5 && kept < 100, "{kept}");
        let holds = 1000 / frame.len();
        assert!((holds - 2..=holds).contains(&kept), "as many as the queue holds: {kept} of {holds}");
        let last = burst.iter().rev().find(|f| f.outcome == LinkOutcome::Delivered).unwrap();
        assert_eq!(last.deliveries_us[0], per_frame_us * (kept as u64 + 1), "one after another at the cap's rate");
        // Once drained, the link takes frames again.
        assert_eq!(m.fate(10_000_000, &frame).outcome, LinkOutcome::Delivered);
    }
}
