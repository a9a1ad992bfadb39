//! The vehicle side of a flight: what the agent flies, and where the world the camera
//! sees comes from. The flight loop (`lockstep`) steps it, hands it the agent's
//! MAVLink and sends on what it says; each backend of a scenario is one side.

use mavlink::dialects::common::MavMessage;
use mavlink::MavHeader;
use tokio_util::sync::CancellationToken;

use super::lockstep::{EndCause, Log, Wires, API_LINK, GCS_LINK};
use crate::config::SimConfig;
use crate::error::Result;
use crate::link::codec::{decode_with_ranges, Decoded, Encoder};
use crate::record::topics::Party;
use crate::vehicle::autopilot::COMPONENT_ID;
use crate::vehicle::telemetry::LinkProfile;
use crate::vehicle::BuiltinVehicle;
use crate::world::World;

/// How a flight ends from the vehicle's side, and why in words.
pub type SideEnd = (EndCause, String);

/// What a side says when the flight is over.
#[derive(Debug, Default)]
pub struct SideSummary {
    /// Words to add to how the run ended (a PX4 that exited by itself says how).
    pub note: Option<String>,
    /// The flight controller link's figures, for the run's end.
    pub link: Option<serde_json::Value>,
    /// CPU seconds of the flight controller process the side started (PX4 SITL).
    pub vehicle_cpu_s: Option<f64>,
}

pub(crate) trait VehicleSide {
    /// The backend's name (`builtin`, `px4-sitl`, `pixhawk`, `attach`).
    fn name(&self) -> &'static str;
    /// Who speaks MAVLink on this side, as the record names it (`vehicle`, `px4`).
    fn speaker(&self) -> Party;
    /// Simulated time (the flight controller's clock).
    fn time_us(&self) -> u64;
    /// The world the camera sees and the truth is recorded from.
    fn world(&self) -> &World;
    /// The same, for the flight loop's events (the platform's start).
    fn world_mut(&mut self) -> &mut World;
    fn armed(&self) -> bool;
    fn mode_name(&self) -> String;
    /// The vehicle's clock minus the rig's, µs: frames are stamped on the vehicle's
    /// clock, which its telemetry's timestamps use (zero unless attached to a vehicle
    /// that booted before the run).
    fn clock_offset_us(&self) -> i64 {
        0
    }
    /// The vehicle's MAVLink system id when the side knows it beforehand (the built-in
    /// vehicle's MAV_SYS_ID, PX4 SITL's instance + 1); None: the first autopilot whose
    /// HEARTBEAT comes (a Pixhawk, an attached vehicle).
    fn vehicle_system(&self) -> Option<u8> {
        None
    }
    /// Advances the world one step; what the vehicle says goes to `wires`. Some when
    /// the vehicle is gone.
    async fn step(&mut self, wires: &mut Wires, log: &mut Log<'_>, cancel: &CancellationToken) -> Result<Option<SideEnd>>;
    /// MAVLink bytes from the agent (or a GCS), each frame shown to `seen` first; the
    /// header of the last frame.
    fn receive(&mut self, from_gcs: bool, bytes: &[u8], seen: &mut dyn FnMut(&Decoded, &[u8])) -> Option<MavHeader>;
    /// The flight is over: stop what the side started.
    async fn finish(&mut self, t_ns: u64, log: &mut Log<'_>) -> Result<SideSummary>;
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

    /// As `each`, for `VehicleSide::receive`: every frame shown to `seen`.
    pub fn show(&mut self, bytes: &[u8], seen: &mut dyn FnMut(&Decoded, &[u8])) -> Option<MavHeader> {
        self.each(bytes, |d, raw| {
            seen(d, raw);
            Ok(())
        })
        .unwrap_or(None)
    }
}

/// The clock of a vehicle that keeps its own (a Pixhawk in HITL counts from its power-on,
/// an attached vehicle from its boot): its pose messages' time_boot_ms against the rig's
/// time of the step that uses them, so that frames carry the vehicle's time. Delivery
/// only ever delays a message, so the largest difference seen is the offset; keeping
/// the largest also keeps frame times free of the delivery's jitter.
#[derive(Debug, Default)]
pub(crate) struct VehicleClock {
    offset_us: Option<i64>,
}

impl VehicleClock {
    /// A message from the vehicle, taken at the rig's `rig_time_us`.
    pub fn observe(&mut self, message: &MavMessage, rig_time_us: u64) {
        let stamp_ms = match message {
            MavMessage::ATTITUDE(a) => a.time_boot_ms,
            MavMessage::ATTITUDE_QUATERNION(a) => a.time_boot_ms,
            MavMessage::LOCAL_POSITION_NED(p) => p.time_boot_ms,
            _ => return,
        };
        let offset = i64::from(stamp_ms) * 1000 - rig_time_us as i64;
        self.offset_us = Some(self.offset_us.map_or(offset, |o| o.max(offset)));
    }

    /// The vehicle's clock minus the rig's (0 before any pose).
    pub fn offset_us(&self) -> i64 {
        self.offset_us.unwrap_or(0)
    }
}

/// The built-in vehicle: the rig's world flown by its own PX4-like flight stack.
pub(crate) struct BuiltinSide {
    pub vehicle: BuiltinVehicle,
    encoders: [Encoder; 2],
    frame: Vec<u8>,
}

impl BuiltinSide {
    /// With a GCS link besides the API link when `with_gcs`.
    pub fn new(sim: &SimConfig, wind_series: Vec<crate::world::wind::WindSample>, with_gcs: bool) -> Result<Self> {
        let links: &[LinkProfile] = if with_gcs { &[LinkProfile::Onboard, LinkProfile::Normal] } else { &[LinkProfile::Onboard] };
        let vehicle = BuiltinVehicle::with_wind_series(sim, wind_series, links)?;
        let system = vehicle.autopilot.system_id();
        Ok(Self { vehicle, encoders: [Encoder::new(system, COMPONENT_ID), Encoder::new(system, COMPONENT_ID)], frame: Vec::with_capacity(300) })
    }
}

impl VehicleSide for BuiltinSide {
    fn name(&self) -> &'static str {
        "builtin"
    }

    fn speaker(&self) -> Party {
        Party::Vehicle
    }

    fn time_us(&self) -> u64 {
        self.vehicle.time_us()
    }

    fn world(&self) -> &World {
        &self.vehicle.world
    }

    fn world_mut(&mut self) -> &mut World {
        &mut self.vehicle.world
    }

    fn armed(&self) -> bool {
        self.vehicle.autopilot.armed
    }

    fn vehicle_system(&self) -> Option<u8> {
        Some(self.vehicle.autopilot.system_id())
    }

    fn mode_name(&self) -> String {
        self.vehicle.autopilot.mode.name().to_string()
    }

    async fn step(&mut self, wires: &mut Wires, log: &mut Log<'_>, _cancel: &CancellationToken) -> Result<Option<SideEnd>> {
        self.vehicle.step();
        let t_ns = self.vehicle.time_us() * 1000;
        let with_gcs = wires.has_gcs();
        let system = u32::from(self.vehicle.autopilot.system_id());
        for out in self.vehicle.autopilot.drain_outbox() {
            let targets: &[usize] = match out.link {
                Some(API_LINK) => &[API_LINK],
                Some(_) => &[GCS_LINK],
                None if with_gcs => &[API_LINK, GCS_LINK],
                None => &[API_LINK],
            };
            for &link in targets {
                if link == GCS_LINK && !with_gcs {
                    continue;
                }
                self.frame.clear();
                let sequence = self.encoders[link].encode(&out, &mut self.frame);
                let header = MavHeader { system_id: system, component_id: COMPONENT_ID, sequence };
                wires.send(link, t_ns, Party::Vehicle, &Decoded::Message(header, out.message.clone()), &self.frame, log)?;
            }
        }
        Ok(None)
    }

    fn receive(&mut self, from_gcs: bool, bytes: &[u8], seen: &mut dyn FnMut(&Decoded, &[u8])) -> Option<MavHeader> {
        self.vehicle.receive_bytes_seen(if from_gcs { GCS_LINK } else { API_LINK }, bytes, seen)
    }

    async fn finish(&mut self, _t_ns: u64, _log: &mut Log<'_>) -> Result<SideSummary> {
        Ok(SideSummary::default())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use mavlink::dialects::common::ATTITUDE_DATA;

    fn attitude(time_boot_ms: u32) -> MavMessage {
        MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms, ..Default::default() })
    }

    #[test]
    fn a_vehicles_clock_is_its_least_delayed_pose() {
        let mut clock = VehicleClock::default();
        assert_eq!(clock.offset_us(), 0, "nothing heard yet");
        // Booted 60 s before the rig; its messages arrive 1-7 ms late.
        clock.observe(&attitude(60_100), 100_000 + 7_000);
        clock.observe(&attitude(60_110), 110_000 + 1_000);
        clock.observe(&attitude(60_120), 120_000 + 4_000);
        clock.observe(&MavMessage::HEARTBEAT(Default::default()), 0);
        assert_eq!(clock.offset_us(), 60_000_000 - 1_000);
    }
}
