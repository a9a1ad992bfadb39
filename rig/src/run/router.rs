//! The router: every MAVLink leg of a flight in one place. The legs are agent <->
//! vehicle (the agent's API link, as a companion computer's to PX4), vehicle <-> GCS
//! (the vehicle's GCS link) and agent <-> GCS (a ground station sees the agent's
//! messages, as it would through a companion computer's router). Each message is
//! recorded once on each leg it travels, at the simulated time the router took it.
//!
//! Link faults act here, per leg and direction (`faults::link`): each frame's fate is
//! drawn when the router takes it and recorded with it (`/mavlink` `fault`); what is
//! delayed waits in the router until its simulated time comes (`release`). A
//! direction without faults is carried exactly as before faults existed.
//!
//! The agent's side is UDP on 127.0.0.1 (the agent connects with `udpout:`); what the
//! vehicle side sends goes out in datagrams of up to 1400 bytes. The sequence of the
//! vehicle's last message sent to the agent is the next frame's MAVLink barrier.

use std::collections::BTreeMap;
use std::net::SocketAddr;

use mavlink::dialects::common::MavMessage;
use mavlink::MavHeader;
use tokio::net::UdpSocket;
use vision_contract::vehicle::VehiclePick;

use super::faults::link::{flip, Fate, LinkModel};
use super::faults::{End, FaultSpec, Target};
use super::log::Log;
use crate::error::{Error, Result};
use crate::link::codec::{decode_with_ranges, Decoded};
use crate::record::topics::{LinkCounts, LinkFate, LinkOutcome, Party};

/// The agent's MAVLink identity (MAV_COMP_ID_ONBOARD_COMPUTER of system 1).
const AGENT_SYSTEM: u32 = 1;
const AGENT_COMPONENT: u8 = 191;
/// The vehicle side's links, as the built-in vehicle numbers them: its API link (to
/// the agent) and its GCS link.
pub(crate) const API_LINK: usize = 0;
pub(crate) const GCS_LINK: usize = 1;
/// Largest datagram the router sends.
const DATAGRAM_MAX: usize = 1400;

/// Who a frame that reached the vehicle side came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum From {
    Agent,
    Gcs,
}

/// The directions of the legs, as the router numbers them.
const DIRECTIONS: [(End, End); 6] = [(End::Agent, End::Vehicle), (End::Vehicle, End::Agent), (End::Gcs, End::Vehicle), (End::Vehicle, End::Gcs), (End::Agent, End::Gcs), (End::Gcs, End::Agent)];
const AGENT_TO_VEHICLE: usize = 0;
const VEHICLE_TO_AGENT: usize = 1;
const GCS_TO_VEHICLE: usize = 2;
const VEHICLE_TO_GCS: usize = 3;
const AGENT_TO_GCS: usize = 4;
const GCS_TO_AGENT: usize = 5;

/// A frame a fault delays, waiting for its time.
struct Pending {
    bytes: Vec<u8>,
    corrupted: bool,
    /// The vehicle's sequence, when it is the vehicle's autopilot's message to the
    /// agent (the next frame's barrier once it is out).
    vehicle_sequence: Option<u8>,
}

/// One direction of a leg: its faults, its counts and what waits on it.
struct Direction {
    model: LinkModel,
    counts: LinkCounts,
    /// By delivery time, then by the order taken.
    pending: BTreeMap<(u64, u64), Pending>,
}

/// Reusable room for splitting datagrams into MAVLink frames.
#[derive(Default)]
pub(crate) struct Frames {
    decoded: Vec<Decoded>,
    ranges: Vec<std::ops::Range<usize>>,
}

impl Frames {
    /// Splits `bytes` into frames, hands each with its raw bytes to `each`, and returns
    /// the header of the last.
    pub fn each(&mut self, bytes: &[u8], mut each: impl FnMut(&Decoded, &[u8]) -> Result<()>) -> Result<Option<MavHeader>> {
        self.decoded.clear();
        self.ranges.clear();
        decode_with_ranges(bytes, &mut self.decoded, &mut self.ranges);
        for (d, r) in self.decoded.iter().zip(&self.ranges) {
            each(d, &bytes[r.clone()])?;
        }
        Ok(self.decoded.last().map(|d| *d.header()))
    }
}

fn addr_err(e: std::io::Error) -> Error {
    Error::Address { address: "127.0.0.1:0".into(), message: e.to_string() }
}

pub(crate) struct Router {
    api: UdpSocket,
    gcs: Option<(UdpSocket, SocketAddr)>,
    agent_peer: Option<SocketAddr>,
    last_from_agent: Option<u8>,
    last_sent: Option<u8>,
    /// The vehicle's autopilot, whose sequence numbers the frames' barriers name.
    vehicle: VehiclePick,
    /// The agent's last reported stage (its `stage` NAMED_VALUE_FLOAT).
    agent_stage: Option<f64>,
    /// What is queued for the agent and for the GCS.
    datagrams: [Vec<u8>; 2],
    buf: Vec<u8>,
    frames: Frames,
    directions: Vec<Direction>,
    /// Frames taken so far (orders what waits for the same time).
    taken: u64,
    /// The scenario's steps speak as a ground station: the vehicle serves its GCS
    /// link even without a GCS socket, and what it sends there is kept for them.
    steps: bool,
    /// The NAMED_VALUE_FLOATs towards the vehicle are recorded but not handed on.
    named_values_held: bool,
    /// The vehicle's messages on its GCS link since `take_watched`, with their
    /// simulated time (µs), as the vehicle sent them (before any link fault).
    watched: Vec<(u64, MavHeader, MavMessage)>,
}

/// Where a frame goes once its fate is known.
#[derive(Clone, Copy)]
enum Sink {
    /// A datagram towards the agent or the GCS (`API_LINK`, `GCS_LINK`).
    Link(usize),
    /// The vehicle side.
    Vehicle(From),
    /// Recorded and counted as delivered, but passed on to nobody: the agent's
    /// NAMED_VALUE_FLOATs to a vehicle side that leaves them out (`hold_named_values`).
    Recorded,
}

impl Router {
    /// The agent's UDP port on 127.0.0.1 and, with `gcs`, a socket towards the GCS;
    /// `vehicle_system`: the vehicle's system id when known beforehand.
    /// `faults`: the scenario's, of which the router takes the link faults, drawing
    /// from `seed`. With `steps`, the scenario's steps are a ground station of the
    /// vehicle's GCS link.
    pub(crate) async fn bind(gcs: Option<SocketAddr>, vehicle_system: Option<u8>, vehicle_party: Party, faults: &[FaultSpec], seed: u64, steps: bool) -> Result<Self> {
        let api = UdpSocket::bind("127.0.0.1:0").await.map_err(addr_err)?;
        let gcs = match gcs {
            Some(addr) => Some((UdpSocket::bind("127.0.0.1:0").await.map_err(addr_err)?, addr)),
            None => None,
        };
        Ok(Self {
            api,
            gcs,
            agent_peer: None,
            last_from_agent: None,
            last_sent: None,
            vehicle: VehiclePick::new(vehicle_system),
            agent_stage: None,
            datagrams: [Vec::with_capacity(2048), Vec::with_capacity(2048)],
            buf: vec![0u8; 65_536],
            frames: Frames::default(),
            directions: DIRECTIONS
                .iter()
                .map(|&(from, to)| {
                    let on_it = faults.iter().enumerate().filter(|(_, f)| Target::parse(&f.target).is_some_and(|t| t.covers(from, to)));
                    Direction {
                        model: LinkModel::new(seed, on_it),
                        counts: LinkCounts { source: Some(from.party(vehicle_party)), destination: Some(to.party(vehicle_party)), ..Default::default() },
                        pending: BTreeMap::new(),
                    }
                })
                .collect(),
            taken: 0,
            steps,
            named_values_held: false,
            watched: Vec::new(),
        })
    }

    /// From now on the NAMED_VALUE_FLOATs on the legs to the vehicle are recorded but
    /// not handed to the vehicle side (one that would only pass them on for nothing).
    pub(crate) fn hold_named_values(&mut self) {
        self.named_values_held = true;
    }

    /// Turns link fault `index` on or off on every direction it covers.
    pub(crate) fn set_fault_active(&mut self, index: usize, active: bool) {
        for d in &mut self.directions {
            d.model.set_active(index, active);
        }
    }

    /// What each direction carried (those that carried anything or have faults).
    pub(crate) fn counts(&self) -> Vec<LinkCounts> {
        self.directions.iter().filter(|d| d.counts.sent > 0 || !d.model.is_empty()).map(|d| d.counts.clone()).collect()
    }

    /// Takes one frame on direction `dir` at `t_ns`: records it with what the faults
    /// did, and sends it on to `sink` now or when its time comes. `vehicle_sequence`:
    /// the vehicle's sequence when the frame is its autopilot's message to the agent.
    #[allow(clippy::too_many_arguments)]
    fn carry(&mut self, dir: usize, t_ns: u64, decoded: &Decoded, raw: &[u8], sink: Sink, vehicle_sequence: Option<u8>, log: &mut Log, now: &mut Vec<u8>) -> Result<()> {
        let now_us = t_ns / 1000;
        let (source, destination) = {
            let c = &self.directions[dir].counts;
            (c.source.unwrap_or(Party::Agent), c.destination.unwrap_or(Party::Agent))
        };
        self.directions[dir].counts.sent += 1;
        let far_end_known = match sink {
            Sink::Link(API_LINK) => self.agent_peer.is_some(),
            _ => true,
        };
        let fate = if self.directions[dir].model.is_empty() { Fate::clean(now_us) } else { self.directions[dir].model.fate(now_us, raw) };
        let recorded = fate.touched().then(|| LinkFate { outcome: fate.outcome, faults: fate.faults.clone(), delivered_time_s: fate.deliveries_us.iter().map(|us| *us as f64 * 1e-6).collect() });
        log.mavlink(t_ns, source, destination, decoded, raw, recorded)?;
        let d = &mut self.directions[dir];
        if fate.outcome != LinkOutcome::Delivered {
            d.counts.dropped += 1;
        }
        if fate.outcome == LinkOutcome::Corrupted {
            d.counts.corrupted += 1;
        }
        if fate.deliveries_us.first().is_some_and(|at| *at > now_us) {
            d.counts.delayed += 1;
        }
        if fate.outcome == LinkOutcome::Delivered {
            d.counts.duplicated += fate.deliveries_us.len().saturating_sub(1) as u64;
        }
        let corrupted = fate.flip_bit.is_some();
        if let Sink::Recorded = sink {
            if !corrupted {
                d.counts.delivered += fate.deliveries_us.len() as u64;
            }
            return Ok(());
        }
        let mut sent_at_once = false;
        for at in fate.deliveries_us {
            if at <= now_us && !corrupted {
                // At once, as without faults.
                sent_at_once = true;
                if far_end_known {
                    d.counts.delivered += 1;
                    now.extend_from_slice(raw);
                } else {
                    d.counts.before_peer += 1;
                }
                continue;
            }
            let mut bytes = raw.to_vec();
            if let Some(bit) = fate.flip_bit {
                flip(&mut bytes, bit);
            }
            self.taken += 1;
            d.pending.insert((at, self.taken), Pending { bytes, corrupted, vehicle_sequence });
        }
        // The barrier names the last message sent towards the agent (before the agent
        // is heard too, as the router always did: it names none until then).
        if sent_at_once && vehicle_sequence.is_some() {
            self.last_sent = vehicle_sequence;
        }
        Ok(())
    }

    /// Sends on what the faults held back and whose time has come (`now_us`), in the
    /// order of its delivery times.
    pub(crate) fn release(&mut self, now_us: u64, deliver: &mut dyn FnMut(From, &[u8])) {
        for dir in 0..self.directions.len() {
            while let Some(entry) = self.directions[dir].pending.first_entry() {
                if entry.key().0 > now_us {
                    break;
                }
                let p = entry.remove();
                let sink = sink_of(dir);
                let far_end_known = match sink {
                    Sink::Link(API_LINK) => self.agent_peer.is_some(),
                    _ => true,
                };
                if let (Some(s), false) = (p.vehicle_sequence, p.corrupted) {
                    self.last_sent = Some(s);
                }
                let counts = &mut self.directions[dir].counts;
                if !far_end_known {
                    counts.before_peer += 1;
                    continue;
                }
                if !p.corrupted {
                    counts.delivered += 1;
                }
                match sink {
                    Sink::Link(link) => {
                        if p.corrupted {
                            // In a datagram of its own: the receiver refuses it alone.
                            self.flush_link(link);
                            self.datagrams[link].extend_from_slice(&p.bytes);
                            self.flush_link(link);
                        } else {
                            self.queue(link, &p.bytes);
                        }
                    }
                    Sink::Vehicle(from) => deliver(from, &p.bytes),
                    Sink::Recorded => {}
                }
            }
        }
    }

    /// The port the agent sends its MAVLink to.
    pub(crate) fn agent_port(&self) -> Result<u16> {
        Ok(self.api.local_addr().map_err(addr_err)?.port())
    }

    /// Whether the vehicle side serves its GCS link: a ground station's socket, or the
    /// scenario's steps.
    pub(crate) fn has_gcs(&self) -> bool {
        self.gcs.is_some() || self.steps
    }

    /// The vehicle's messages on its GCS link since the last call (for the steps).
    pub(crate) fn take_watched(&mut self) -> Vec<(u64, MavHeader, MavMessage)> {
        std::mem::take(&mut self.watched)
    }

    /// MAVLink frames of the scenario's steps, carried as a ground station's: on the
    /// GCS -> vehicle leg (its faults included), recorded, and handed to the vehicle
    /// side through `deliver`.
    pub(crate) fn from_steps(&mut self, frames: &[u8], t_ns: u64, log: &mut Log, deliver: &mut dyn FnMut(From, &[u8])) -> Result<()> {
        self.route(From::Gcs, frames, t_ns, log, deliver)
    }

    /// Whether a message from `header` is the vehicle's autopilot's (known from its
    /// first HEARTBEAT through `send`).
    pub(crate) fn is_vehicle(&self, header: &MavHeader) -> bool {
        self.vehicle.is_vehicle(header.system_id, header.component_id)
    }

    /// Whether the vehicle's autopilot has been heard (or was known beforehand).
    pub(crate) fn vehicle_known(&self) -> bool {
        self.vehicle.picked().is_some()
    }

    /// The agent's last reported stage code.
    pub(crate) fn agent_stage(&self) -> Option<f64> {
        self.agent_stage
    }

    /// The sequence of the agent's last message the router took.
    pub(crate) fn last_from_agent(&self) -> Option<u8> {
        self.last_from_agent
    }

    /// The MAVLink barrier of the next frame: the vehicle's last message sent to the
    /// agent (None before the agent has been heard: nothing reached it).
    pub(crate) fn frame_barrier(&self) -> Option<u8> {
        if self.agent_peer.is_some() {
            self.last_sent
        } else {
            None
        }
    }

    /// One MAVLink frame from the vehicle side for the agent (`API_LINK`) or the GCS,
    /// recorded as sent by `source`.
    /// The record names the sender `source` (the side's speaker: `vehicle`, `px4`).
    pub(crate) fn send(&mut self, link: usize, t_ns: u64, source: Party, decoded: &Decoded, raw: &[u8], log: &mut Log) -> Result<()> {
        let h = decoded.header();
        if let Decoded::Message(_, MavMessage::HEARTBEAT(hb)) = decoded {
            if self.vehicle.heartbeat(h.system_id as u8, h.component_id, hb.autopilot as u8) {
                log.event(t_ns, 2, &format!("the vehicle is MAVLink system {} component {} ({:?})", h.system_id, h.component_id, hb.autopilot))?;
            }
        }
        let vehicle_sequence = (link == API_LINK && self.is_vehicle(h)).then_some(h.sequence);
        if let (true, GCS_LINK, Decoded::Message(_, m)) = (self.steps, link, decoded) {
            if self.is_vehicle(h) {
                self.watched.push((t_ns / 1000, *h, m.clone()));
            }
        }
        let dir = if link == API_LINK { VEHICLE_TO_AGENT } else { VEHICLE_TO_GCS };
        debug_assert_eq!(self.directions[dir].counts.source, Some(source));
        let mut now = Vec::new();
        self.carry(dir, t_ns, decoded, raw, Sink::Link(link), vehicle_sequence, log, &mut now)?;
        if !now.is_empty() {
            self.queue(link, &now);
        }
        Ok(())
    }

    fn queue(&mut self, link: usize, raw: &[u8]) {
        if self.datagrams[link].len() + raw.len() > DATAGRAM_MAX {
            self.flush_link(link);
        }
        self.datagrams[link].extend_from_slice(raw);
    }

    fn flush_link(&mut self, link: usize) {
        let d = &mut self.datagrams[link];
        if d.is_empty() {
            return;
        }
        match link {
            API_LINK => {
                if let Some(peer) = self.agent_peer {
                    let _ = self.api.try_send_to(d, peer);
                }
            }
            _ => {
                if let Some((s, addr)) = &self.gcs {
                    let _ = s.try_send_to(d, *addr);
                }
            }
        }
        d.clear();
    }

    /// Sends what is queued.
    pub(crate) fn flush(&mut self) {
        self.flush_link(API_LINK);
        self.flush_link(GCS_LINK);
    }

    /// Waits for a datagram from the agent; its length (in the router's buffer, for
    /// `from_agent`).
    pub(crate) async fn recv_agent(&mut self) -> std::io::Result<usize> {
        let (n, from) = self.api.recv_from(&mut self.buf).await?;
        self.agent_peer = Some(from);
        Ok(n)
    }

    /// The agent's datagram of `n` bytes (from `recv_agent`): recorded on its legs,
    /// handed to the vehicle side through `deliver`, and on to the GCS.
    pub(crate) fn from_agent(&mut self, n: usize, t_ns: u64, log: &mut Log, deliver: &mut dyn FnMut(From, &[u8])) -> Result<()> {
        let datagram = std::mem::take(&mut self.buf);
        let result = self.route(From::Agent, &datagram[..n], t_ns, log, deliver);
        self.buf = datagram;
        result
    }

    /// What a ground station sent since the last step. The agent's messages are taken
    /// only at frame barriers (the flight loop's wait), so that they land at the same
    /// simulated time in every run.
    pub(crate) fn poll_gcs(&mut self, t_ns: u64, log: &mut Log, deliver: &mut dyn FnMut(From, &[u8])) -> Result<()> {
        while let Some(Ok((n, _))) = self.gcs.as_ref().map(|(s, _)| s.try_recv_from(&mut self.buf)) {
            let datagram = std::mem::take(&mut self.buf);
            let result = self.route(From::Gcs, &datagram[..n], t_ns, log, deliver);
            self.buf = datagram;
            result?;
        }
        Ok(())
    }

    /// What the agent sent since the last step, taken as it comes (once no frame
    /// barrier orders it: the camera died).
    pub(crate) fn poll_agent(&mut self, t_ns: u64, log: &mut Log, deliver: &mut dyn FnMut(From, &[u8])) -> Result<()> {
        while let Ok((n, from)) = self.api.try_recv_from(&mut self.buf) {
            self.agent_peer = Some(from);
            self.from_agent(n, t_ns, log, deliver)?;
        }
        Ok(())
    }

    /// Everything left at the end of the flight.
    pub(crate) fn drain(&mut self, t_ns: u64, log: &mut Log, deliver: &mut dyn FnMut(From, &[u8])) -> Result<()> {
        while let Ok((n, from)) = self.api.try_recv_from(&mut self.buf) {
            self.agent_peer = Some(from);
            self.from_agent(n, t_ns, log, deliver)?;
        }
        self.poll_gcs(t_ns, log, deliver)
    }

    /// One datagram from the agent or the GCS: each frame carried on the leg to the
    /// vehicle side and on the other leg (agent -> GCS, GCS -> agent). Without faults
    /// on the way to the vehicle, the datagram is handed to it whole, as it came.
    fn route(&mut self, from: From, datagram: &[u8], t_ns: u64, log: &mut Log, deliver: &mut dyn FnMut(From, &[u8])) -> Result<()> {
        let (to_vehicle, to_other, other_link) = match from {
            From::Agent => (AGENT_TO_VEHICLE, AGENT_TO_GCS, self.gcs.is_some().then_some(GCS_LINK)),
            From::Gcs => (GCS_TO_VEHICLE, GCS_TO_AGENT, self.agent_peer.is_some().then_some(API_LINK)),
        };
        let mut frames = std::mem::take(&mut self.frames);
        let mut stage = None;
        let (mut to_vehicle_now, mut to_other_now) = (Vec::new(), Vec::new());
        let mut held = false;
        let last = frames.each(datagram, |d, raw| {
            let named_value = matches!(d, Decoded::Message(_, MavMessage::NAMED_VALUE_FLOAT(_)));
            let sink = if self.named_values_held && named_value { Sink::Recorded } else { Sink::Vehicle(from) };
            held |= matches!(sink, Sink::Recorded);
            self.carry(to_vehicle, t_ns, d, raw, sink, None, log, &mut to_vehicle_now)?;
            if let (From::Agent, Decoded::Message(_, MavMessage::NAMED_VALUE_FLOAT(v))) = (from, d) {
                if v.name.to_str().is_ok_and(|n| n.trim_end_matches('\0') == vision_contract::telemetry::STAGE_VALUE) {
                    stage = Some(f64::from(v.value));
                }
            }
            if let Some(link) = other_link {
                self.carry(to_other, t_ns, d, raw, Sink::Link(link), None, log, &mut to_other_now)?;
            }
            Ok(())
        });
        self.frames = frames;
        let last = last?;
        if self.directions[to_vehicle].model.is_empty() && !held {
            // Carried as it came (what `carry` gathered is the same frames).
            deliver(from, datagram);
        } else if !to_vehicle_now.is_empty() {
            deliver(from, &to_vehicle_now);
        }
        if let Some(link) = other_link {
            if !to_other_now.is_empty() {
                self.queue(link, &to_other_now);
            }
            self.flush_link(link);
        }
        if stage.is_some() {
            self.agent_stage = stage;
        }
        if let (From::Agent, Some(h)) = (from, last) {
            if h.system_id == AGENT_SYSTEM && h.component_id == AGENT_COMPONENT {
                self.last_from_agent = Some(h.sequence);
            }
        }
        Ok(())
    }
}

/// Where what direction `dir` carries goes.
fn sink_of(dir: usize) -> Sink {
    match dir {
        AGENT_TO_VEHICLE => Sink::Vehicle(From::Agent),
        GCS_TO_VEHICLE => Sink::Vehicle(From::Gcs),
        VEHICLE_TO_AGENT | GCS_TO_AGENT => Sink::Link(API_LINK),
        _ => Sink::Link(GCS_LINK),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::link::codec::Encoder;
    use crate::vehicle::autopilot::Outgoing;
    use mavlink::dialects::common::{HEARTBEAT_DATA, NAMED_VALUE_FLOAT_DATA, SET_POSITION_TARGET_LOCAL_NED_DATA};

    fn frame(encoder: &mut Encoder, message: MavMessage) -> Vec<u8> {
        let mut bytes = Vec::new();
        encoder.encode(&Outgoing { link: None, message, command_id_override: None }, &mut bytes);
        bytes
    }

    #[tokio::test]
    async fn held_named_values_are_recorded_but_not_handed_to_the_vehicle_and_the_rest_goes_as_it_came() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("router.mcap");
        let mut rec = crate::record::Recorder::create(&path, BTreeMap::new()).unwrap();
        let mut router = Router::bind(None, Some(1), Party::Px4, &[], 1, false).await.unwrap();
        router.hold_named_values();
        let mut agent = Encoder::new(AGENT_SYSTEM as u8, AGENT_COMPONENT);
        let value = frame(&mut agent, MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA { time_boot_ms: 5, value: 1.5, name: "stage".into() }));
        let setpoint = frame(&mut agent, MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA { vx: 1.0, ..Default::default() }));
        let heartbeat = frame(&mut agent, MavMessage::HEARTBEAT(HEARTBEAT_DATA::default()));
        let mixed = [setpoint.clone(), value.clone(), heartbeat.clone()].concat();
        let mut handed = Vec::new();
        {
            let mut log = Log { rec: &mut rec };
            for datagram in [&value, &setpoint, &mixed] {
                router.route(From::Agent, datagram, 1_000, &mut log, &mut |_, bytes| handed.push(bytes.to_vec())).unwrap();
            }
        }
        assert_eq!(handed, vec![setpoint.clone(), [setpoint.clone(), heartbeat.clone()].concat()], "a datagram of a value alone is not handed on; the others in their order");
        assert_eq!(router.agent_stage, Some(1.5), "the stage is still read from them");
        let counts = &router.directions[AGENT_TO_VEHICLE].counts;
        assert_eq!((counts.sent, counts.delivered), (5, 5), "held back is not lost: the leg's counts are as before");
        rec.finish().unwrap();
        let recorded = crate::record::read::read_file(&path).unwrap().messages.iter().filter(|m| &*m.topic == "/mavlink").count();
        assert_eq!(recorded, 5, "every frame is in the record");
    }

    #[tokio::test]
    async fn named_values_go_on_unless_held() {
        let dir = tempfile::tempdir().unwrap();
        let mut rec = crate::record::Recorder::create(&dir.path().join("router.mcap"), BTreeMap::new()).unwrap();
        let mut router = Router::bind(None, Some(1), Party::Vehicle, &[], 1, false).await.unwrap();
        let mut agent = Encoder::new(AGENT_SYSTEM as u8, AGENT_COMPONENT);
        let value = frame(&mut agent, MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA { time_boot_ms: 5, value: 2.0, name: "stage".into() }));
        let mut handed = Vec::new();
        router.route(From::Agent, &value, 1_000, &mut Log { rec: &mut rec }, &mut |_, bytes| handed.push(bytes.to_vec())).unwrap();
        assert_eq!(handed, vec![value]);
    }
}
