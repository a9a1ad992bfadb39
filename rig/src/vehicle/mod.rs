//! The built-in vehicle: the world's multicopter flown by a PX4-compatible flight stack
//! that speaks MAVLink as PX4 SITL does.

pub mod autopilot;
pub mod control;
pub mod modes;
pub mod navigation;
pub mod params;
pub mod script;
pub mod telemetry;

use autopilot::{Autopilot, LinkId, Outgoing, VehicleTruth};
use telemetry::LinkProfile;

use crate::config::SimConfig;
use crate::error::Result;
use crate::link::codec::{self, Decoded, DecodeStats};
use crate::world::multicopter::Airframe;
use crate::world::wind::{read_wind_csv, Wind, WindSample};
use crate::world::World;

#[derive(Clone)]
pub struct BuiltinVehicle {
    pub world: World,
    pub autopilot: Autopilot,
    decoded: Vec<Decoded>,
    ranges: Vec<std::ops::Range<usize>>,
    pub decode_stats: DecodeStats,
}

impl BuiltinVehicle {
    /// Builds the world and flight stack from a configuration whose paths are already
    /// resolved; one MAVLink link per entry of `links`.
    pub fn new(config: &SimConfig, links: &[LinkProfile]) -> Result<Self> {
        let series = match &config.wind.csv {
            Some(path) => read_wind_csv(path)?,
            None => Vec::new(),
        };
        Self::with_wind_series(config, series, links)
    }

    /// As `new`, with `[wind] csv` already read and checked (a prepared run's).
    pub fn with_wind_series(config: &SimConfig, series: Vec<WindSample>, links: &[LinkProfile]) -> Result<Self> {
        let airframe = Airframe::iris();
        let wind = Wind::new(&config.wind, series);
        let world = World::new(airframe.clone(), wind, &config.platform, config.seed);
        let params = config.vehicle.param_store()?;
        let mut autopilot = Autopilot::new(&airframe, params, config.vehicle.home, links);
        autopilot.set_origin(world.vehicle.state.pos_in_ned);
        Ok(Self { world, autopilot, decoded: Vec::new(), ranges: Vec::new(), decode_stats: DecodeStats::default() })
    }

    pub fn time_us(&self) -> u64 {
        self.world.time_us()
    }

    pub fn truth(&self) -> VehicleTruth {
        let s = &self.world.vehicle.state;
        VehicleTruth {
            pos_in_ned: s.pos_in_ned,
            vel_in_ned: s.vel_in_ned,
            ned_from_body: s.ned_from_body,
            rate_in_body: s.rate_in_body,
            specific_force_in_body: self.world.vehicle.specific_force_in_body,
        }
    }

    /// One physics step, with the flight stack run first on the current state.
    pub fn step(&mut self) {
        let truth = self.truth();
        let motors = self.autopilot.update(self.world.time_us(), &truth);
        self.world.step(&motors);
    }

    /// Feeds MAVLink bytes that arrived on `link` to the flight stack; returns the
    /// header of the last frame among them (lockstep watches the sender's sequence).
    pub fn receive_bytes(&mut self, link: LinkId, bytes: &[u8]) -> Option<mavlink::MavHeader> {
        self.receive_bytes_seen(link, bytes, |_, _| {})
    }

    /// As `receive_bytes`, showing each decoded message and its raw frame to `seen`
    /// (the recorder) before the flight stack handles it.
    pub fn receive_bytes_seen(&mut self, link: LinkId, bytes: &[u8], mut seen: impl FnMut(&Decoded, &[u8])) -> Option<mavlink::MavHeader> {
        let mut last = None;
        self.decoded.clear();
        self.ranges.clear();
        let stats = codec::decode_with_ranges(bytes, &mut self.decoded, &mut self.ranges);
        for (item, range) in self.decoded.iter().zip(&self.ranges) {
            seen(item, &bytes[range.clone()]);
        }
        self.decode_stats.frames += stats.frames;
        self.decode_stats.unparsed += stats.unparsed;
        for item in self.decoded.drain(..) {
            match item {
                Decoded::Message(header, message) => {
                    self.autopilot.handle_message(link, &header, &message);
                    last = Some(header);
                }
                Decoded::UnknownCommand { header, command_id, target_system, target_component } => {
                    self.autopilot.handle_unknown_command(link, &header, command_id, target_system, target_component);
                    last = Some(header);
                }
            }
        }
        last
    }

    pub fn drain_outbox(&mut self) -> std::vec::Drain<'_, Outgoing> {
        self.autopilot.drain_outbox()
    }
}
