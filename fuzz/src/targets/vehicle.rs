//! MAVLink into the built-in vehicle, as its API and GCS links deliver datagrams,
//! with physics steps between them. Each case starts from a snapshot of a flight (just
//! booted, ready, in the air, in offboard), so commands meet every state.

use mavlink::dialects::common::*;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rig::config::SimConfig;
use rig::link::codec::{self, Encoder};
use rig::vehicle::telemetry::LinkProfile;
use rig::vehicle::BuiltinVehicle;

use super::mavlink_frames::{frame, frame_v2, typed_message};
use super::{ops, push_op, Target};

const OP_API: u8 = 0;
const OP_GCS: u8 = 1;
const OP_STEP: u8 = 2;
/// Physics steps (1 ms each) a case may take at most, so a case stays cheap.
const MAX_STEPS_PER_CASE: u32 = 600;

pub struct VehicleTarget {
    snapshots: Vec<BuiltinVehicle>,
    param_names: Vec<String>,
    out: Vec<u8>,
    decoded: Vec<codec::Decoded>,
}

fn send(vehicle: &mut BuiltinVehicle, message: MavMessage) {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    let mut payload = [0u8; 280];
    let n = mavlink::Message::ser(&message, mavlink::MavlinkVersion::V2, &mut payload);
    let bytes = frame_v2(&mut rng, 255, 190, mavlink::Message::message_id(&message), &payload[..n], false);
    vehicle.receive_bytes(0, &bytes);
}

fn command(vehicle: &mut BuiltinVehicle, command: MavCmd, params: [f32; 7]) {
    let [param1, param2, param3, param4, param5, param6, param7] = params;
    send(vehicle, MavMessage::COMMAND_LONG(COMMAND_LONG_DATA { param1, param2, param3, param4, param5, param6, param7, command, target_system: 1, target_component: 1, confirmation: 0 }));
}

fn steps(vehicle: &mut BuiltinVehicle, n: u32) {
    for _ in 0..n {
        vehicle.step();
        vehicle.drain_outbox().for_each(drop);
    }
}

fn setpoint(vehicle: &mut BuiltinVehicle) {
    send(
        vehicle,
        MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
            z: -3.0,
            type_mask: PositionTargetTypemask::from_bits_truncate(0b0000_1111_1111_1000),
            target_system: 1,
            target_component: 1,
            coordinate_frame: MavFrame::MAV_FRAME_LOCAL_NED,
            ..Default::default()
        }),
    );
}

impl VehicleTarget {
    pub fn new() -> anyhow::Result<Self> {
        let links = [LinkProfile::Onboard, LinkProfile::Normal];
        let mut vehicle = BuiltinVehicle::new(&SimConfig::default(), &links)?;
        let param_names = vehicle.autopilot.params.entries().iter().map(|e| e.name.to_string()).collect();
        let mut snapshots = vec![vehicle.clone()];
        steps(&mut vehicle, 2500);
        snapshots.push(vehicle.clone());
        command(&mut vehicle, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, [1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        command(&mut vehicle, MavCmd::MAV_CMD_NAV_TAKEOFF, [0.0, 0.0, 0.0, f32::NAN, f32::NAN, f32::NAN, f32::NAN]);
        steps(&mut vehicle, 300);
        snapshots.push(vehicle.clone());
        steps(&mut vehicle, 4000);
        snapshots.push(vehicle.clone());
        // Offboard: a setpoint stream first (PX4 refuses the switch without one).
        for _ in 0..20 {
            setpoint(&mut vehicle);
            steps(&mut vehicle, 50);
        }
        command(&mut vehicle, MavCmd::MAV_CMD_DO_SET_MODE, [1.0, 6.0, 0.0, 0.0, 0.0, 0.0, 0.0]);
        for _ in 0..20 {
            setpoint(&mut vehicle);
            steps(&mut vehicle, 50);
        }
        snapshots.push(vehicle.clone());
        command(&mut vehicle, MavCmd::MAV_CMD_NAV_LAND, [0.0; 7]);
        steps(&mut vehicle, 3000);
        snapshots.push(vehicle);
        Ok(Self { snapshots, param_names, out: Vec::new(), decoded: Vec::new() })
    }

    /// What the snapshots are (for the test that they cover a flight).
    #[cfg(test)]
    fn describe(&self) -> Vec<String> {
        self.snapshots.iter().map(|v| format!("t={:.1} s armed={} mode={} landed={:?}", v.time_us() as f64 * 1e-6, v.autopilot.armed, v.autopilot.mode.name(), v.autopilot.landed)).collect()
    }
}

impl Target for VehicleTarget {
    fn generate(&mut self, rng: &mut ChaCha8Rng) -> Vec<u8> {
        let mut input = vec![rng.random()];
        for _ in 0..rng.random_range(1..12) {
            if rng.random_bool(0.3) {
                push_op(&mut input, OP_STEP, &rng.random_range(0..200u16).to_le_bytes());
                continue;
            }
            let mut datagram = Vec::new();
            for _ in 0..rng.random_range(1..4) {
                if rng.random_bool(0.1) {
                    datagram.extend((0..rng.random_range(0..20)).map(|_| rng.random::<u8>()));
                }
                let message = typed_message(rng, &self.param_names);
                datagram.extend(frame(rng, &message));
            }
            push_op(&mut input, if rng.random_bool(0.8) { OP_API } else { OP_GCS }, &datagram);
        }
        input
    }

    fn run(&mut self, input: &[u8]) {
        let Some((&snapshot, input)) = input.split_first() else { return };
        let mut vehicle = self.snapshots[snapshot as usize % self.snapshots.len()].clone();
        let mut encoders = [Encoder::new(1, 1), Encoder::new(1, 1)];
        let mut budget = MAX_STEPS_PER_CASE;
        for (kind, bytes) in ops(input) {
            match kind % 3 {
                OP_STEP => {
                    let n = (u32::from(u16::from_le_bytes([bytes.first().copied().unwrap_or(0), bytes.get(1).copied().unwrap_or(0)])) % 200).min(budget);
                    budget -= n;
                    for _ in 0..n {
                        vehicle.step();
                        self.out.clear();
                        let mut sent = 0;
                        for out in vehicle.drain_outbox() {
                            let link = out.link.unwrap_or(0).min(1);
                            encoders[link].encode(&out, &mut self.out);
                            sent += 1;
                        }
                        // What the vehicle writes must read back whole.
                        self.decoded.clear();
                        let stats = codec::decode(&self.out, &mut self.decoded);
                        assert_eq!(stats.frames, sent, "the vehicle's own frames did not all decode");
                    }
                }
                link => {
                    vehicle.receive_bytes(link as usize, bytes);
                    self.out.clear();
                    for out in vehicle.drain_outbox() {
                        let link = out.link.unwrap_or(0).min(1);
                        encoders[link].encode(&out, &mut self.out);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_snapshots_reach_every_state_of_a_flight() {
        let target = VehicleTarget::new().unwrap();
        let states = target.describe().join("\n");
        assert!(target.snapshots.iter().any(|v| !v.autopilot.is_ready()), "{states}");
        assert!(target.snapshots.iter().any(|v| v.autopilot.armed && v.world.vehicle.state.pos_in_ned.z < -1.0), "none in the air:\n{states}");
        assert!(target.snapshots.iter().any(|v| v.autopilot.mode.name() == "OFFBOARD"), "none in offboard:\n{states}");
    }
}
