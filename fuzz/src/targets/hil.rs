//! MAVLink into the simulator API (what PX4 SITL or a Pixhawk in HITL sends the rig),
//! as the TCP or serial stream delivers it: bytes in pieces through the stream decoder,
//! then `HilSimulator::receive`, with sensor periods stepped when lockstep allows.

use mavlink::dialects::common::*;
use mavlink::Message as _;
use rand::Rng;
use rand_chacha::ChaCha8Rng;
use rig::config::SimConfig;
use rig::hil::{actuator_controls, HilSimulator};
use rig::link::codec::{Decoded, Encoder, StreamDecoder};
use rig::sensors::SensorConfig;

use super::mavlink_frames::{frame, typed_message};
use super::{interesting_f32, interesting_u64, ops, push_op, Target};

const OP_BYTES: u8 = 0;
const OP_STEP: u8 = 1;
/// Sensor periods (4 ms each) a case may step at most.
const MAX_PERIODS_PER_CASE: u32 = 150;

pub struct HilTarget {
    snapshots: Vec<HilSimulator>,
    out: Vec<u8>,
}

impl HilTarget {
    pub fn new() -> anyhow::Result<Self> {
        let fresh = HilSimulator::new(&SimConfig::default(), &SensorConfig::default())?;
        let mut sim = fresh.clone();
        sim.receive(&MavMessage::HEARTBEAT(Default::default()));
        for _ in 0..20 {
            sim.step();
        }
        let free_run = sim.clone();
        // Lockstep, armed, the rotors at hover: what a flying PX4 looks like.
        for _ in 0..500 {
            let t = sim.time_us();
            sim.receive(&actuator_controls(t, [0.55; 4], true));
            sim.step();
        }
        Ok(Self { snapshots: vec![fresh, free_run, sim], out: Vec::new() })
    }
}

fn hil_message(rng: &mut ChaCha8Rng, sim_time_us: u64) -> MavMessage {
    match rng.random_range(0..10) {
        0..=4 => {
            let mut controls = [0.0f32; 16];
            for c in &mut controls {
                *c = if rng.random_bool(0.7) { rng.random_range(-0.2..1.2) } else { interesting_f32(rng) };
            }
            // Mostly the time PX4 answers (the last HIL_SENSOR's), sometimes any.
            let time_usec = if rng.random_bool(0.7) { sim_time_us } else { interesting_u64(rng) };
            MavMessage::HIL_ACTUATOR_CONTROLS(HIL_ACTUATOR_CONTROLS_DATA {
                time_usec,
                flags: HilActuatorControlsFlags::from_bits_truncate(rng.random()),
                controls,
                mode: MavModeFlag::from_bits_truncate(rng.random()),
            })
        }
        5..=6 => MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL,
            param1: if rng.random_bool(0.7) { 115.0 } else { interesting_f32(rng) },
            param2: interesting_f32(rng),
            ..Default::default()
        }),
        7 => MavMessage::HEARTBEAT(Default::default()),
        _ => typed_message(rng, &[]),
    }
}

impl Target for HilTarget {
    fn generate(&mut self, rng: &mut ChaCha8Rng) -> Vec<u8> {
        let snapshot: u8 = rng.random();
        let mut input = vec![snapshot];
        // The sensor time the messages answer, as the snapshot would have it.
        let mut t = self.snapshots[snapshot as usize % self.snapshots.len()].time_us();
        let mut stream = Vec::new();
        for _ in 0..rng.random_range(1..16) {
            if rng.random_bool(0.3) {
                let n = rng.random_range(0..20u16);
                t += u64::from(n) * rig::hil::SENSOR_PERIOD_US;
                push_op(&mut input, OP_STEP, &n.to_le_bytes());
                continue;
            }
            stream.clear();
            for _ in 0..rng.random_range(1..4) {
                if rng.random_bool(0.05) {
                    stream.extend((0..rng.random_range(0..600)).map(|_| rng.random::<u8>()));
                }
                let message = hil_message(rng, t);
                stream.extend(frame(rng, &message));
            }
            // A stream splits anywhere.
            let mut rest = &stream[..];
            while !rest.is_empty() {
                let cut = if rng.random_bool(0.5) { rest.len() } else { rng.random_range(1..=rest.len()) };
                push_op(&mut input, OP_BYTES, &rest[..cut]);
                rest = &rest[cut..];
            }
        }
        input
    }

    fn run(&mut self, input: &[u8]) {
        let Some((&snapshot, input)) = input.split_first() else { return };
        let mut sim = self.snapshots[snapshot as usize % self.snapshots.len()].clone();
        let mut decoder = StreamDecoder::default();
        let mut encoder = Encoder::new(rig::hil::SYSTEM_ID, rig::hil::COMPONENT_ID);
        let mut budget = MAX_PERIODS_PER_CASE;
        let mut replies = Vec::new();
        for (kind, bytes) in ops(input) {
            if kind % 2 == OP_STEP {
                let n = (u32::from(bytes.first().copied().unwrap_or(0)) % 20).min(budget);
                budget -= n;
                for _ in 0..n {
                    if sim.ready_to_step() {
                        replies.extend(sim.step());
                    }
                }
            } else {
                for (decoded, raw) in decoder.push(bytes) {
                    assert!(raw.len() <= 280, "a frame of {} bytes", raw.len());
                    if let Decoded::Message(_, message) = decoded {
                        replies.extend(sim.receive(message));
                    }
                }
            }
            self.out.clear();
            for message in replies.drain(..) {
                let id = message.message_id();
                encoder.encode(&rig::vehicle::autopilot::Outgoing { link: None, message, command_id_override: None }, &mut self.out);
                assert!(!self.out.is_empty(), "message {id} encoded to nothing");
            }
        }
    }
}
