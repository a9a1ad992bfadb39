//! The vehicle backends: what the agent flies, and where the world the camera sees
//! comes from. The flight loop (`flight`) steps one, hands it the agent's MAVLink
//! through the router and sends on what it says; each `backend` of a scenario is one
//! `VehicleSide`: `builtin`, `px4_sitl` and `pixhawk` (PX4 over the simulator API,
//! `hil`), `attach`.

pub mod attach;
pub mod builtin;
pub mod hil;
pub mod pixhawk;
pub mod px4_sitl;

use mavlink::dialects::common::MavMessage;
use tokio_util::sync::CancellationToken;

use super::end::EndCause;
use super::faults::vehicle::VehicleFaults;
use super::log::Log;
use super::router::{From, Router};
use crate::error::Result;
use crate::record::topics::Party;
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
    /// The vehicle's time of what a frame exposed at the rig's `rig_time_us` shows: the
    /// time its telemetry of that moment carries, so the agent can look that up.
    fn capture_time_us(&self, rig_time_us: u64) -> u64 {
        rig_time_us.saturating_add_signed(self.clock_offset_us())
    }
    /// The vehicle's MAVLink system id when the side knows it beforehand (the built-in
    /// vehicle's MAV_SYS_ID, PX4 SITL's instance + 1); None: the first autopilot whose
    /// HEARTBEAT comes (a Pixhawk, an attached vehicle).
    fn vehicle_system(&self) -> Option<u8> {
        None
    }
    /// Advances the world one step; what the vehicle says goes to the `router`. Some
    /// when the vehicle is gone.
    async fn step(&mut self, router: &mut Router, log: &mut Log<'_>, cancel: &CancellationToken) -> Result<Option<SideEnd>>;
    /// Whether the agent's NAMED_VALUE_FLOATs go on to the vehicle (the router
    /// records them either way).
    fn takes_named_values(&self) -> bool {
        true
    }
    /// MAVLink bytes from the agent (or a GCS), as the router delivers them.
    fn receive(&mut self, from: From, bytes: &[u8]);
    /// What the active sensor and vehicle faults do, from now on. A scenario's check
    /// (`faults::validate`) lets through only the faults a backend can inject, so a
    /// side that injects none (attach) keeps this default.
    fn set_vehicle_faults(&mut self, _faults: &VehicleFaults) {}
    /// PX4's own failure injection for a `px4_failure` fault starting or ending
    /// (px4-sitl only, as checked beforehand).
    fn inject_px4_failure(&mut self, _params: [f32; 3], _t_ns: u64, _log: &mut Log<'_>) -> Result<()> {
        Ok(())
    }
    /// The flight is over: stop what the side started.
    async fn finish(&mut self, t_ns: u64, log: &mut Log<'_>) -> Result<SideSummary>;
}

/// The vehicle's time (ms of its boot) a pose message carries; None for the rest.
pub(crate) fn pose_stamp_ms(message: &MavMessage) -> Option<u32> {
    match message {
        MavMessage::ATTITUDE(a) => Some(a.time_boot_ms),
        MavMessage::ATTITUDE_QUATERNION(a) => Some(a.time_boot_ms),
        MavMessage::LOCAL_POSITION_NED(p) => Some(p.time_boot_ms),
        _ => None,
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
        let Some(stamp_ms) = pose_stamp_ms(message) else { return };
        let offset = i64::from(stamp_ms) * 1000 - rig_time_us as i64;
        self.offset_us = Some(self.offset_us.map_or(offset, |o| o.max(offset)));
    }

    /// The vehicle's clock minus the rig's (0 before any pose).
    pub fn offset_us(&self) -> i64 {
        self.offset_us.unwrap_or(0)
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use mavlink::dialects::common::ATTITUDE_DATA;

    /// A pose message stamped with the vehicle's `time_boot_ms`.
    pub(crate) fn attitude(time_boot_ms: u32) -> MavMessage {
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

/// A backend made ready to fly, or a flight that ended before it began (PX4 never
/// connected, the serial port would not open): its end is recorded already.
pub(crate) enum Start<S> {
    Ready(S),
    Ended(super::end::FlightReport),
}
