//! The `builtin` backend: the rig's world flown by its own PX4-like flight stack.

use mavlink::MavHeader;
use tokio_util::sync::CancellationToken;

use super::{SideEnd, SideSummary, VehicleSide};
use crate::config::SimConfig;
use crate::error::Result;
use crate::link::codec::{Decoded, Encoder};
use crate::record::topics::Party;
use crate::run::log::Log;
use crate::run::router::{From, Router, API_LINK, GCS_LINK};
use crate::vehicle::autopilot::COMPONENT_ID;
use crate::vehicle::telemetry::LinkProfile;
use crate::vehicle::BuiltinVehicle;
use crate::world::World;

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

    async fn step(&mut self, router: &mut Router, log: &mut Log<'_>, _cancel: &CancellationToken) -> Result<Option<SideEnd>> {
        self.vehicle.step();
        let t_ns = self.vehicle.time_us() * 1000;
        let with_gcs = router.has_gcs();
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
                router.send(link, t_ns, Party::Vehicle, &Decoded::Message(header, out.message.clone()), &self.frame, log)?;
            }
        }
        Ok(None)
    }

    fn receive(&mut self, from: From, bytes: &[u8]) {
        self.vehicle.receive_bytes_seen(if from == From::Gcs { GCS_LINK } else { API_LINK }, bytes, |_, _| {});
    }

    async fn finish(&mut self, _t_ns: u64, _log: &mut Log<'_>) -> Result<SideSummary> {
        Ok(SideSummary::default())
    }
}

