//! The recorder's side of a flight: every write of the flight loop, the router and
//! the backends goes through `Log`.

use crate::error::Result;
use crate::link::codec::Decoded;
use crate::record::topics::{self, LinkFate, Party};
use crate::record::{Recorder, Topic};

pub(crate) struct Log<'a> {
    pub(crate) rec: &'a mut Recorder,
}

impl Log<'_> {
    /// A line on `/events` (and the rig's own log).
    pub(crate) fn event(&mut self, t_ns: u64, level: u8, message: &str) -> Result<()> {
        tracing::info!(target: "run", "{message}");
        self.rec.write(Topic::Events, t_ns, &topics::Log::line(t_ns, level, "rig", message))
    }

    /// One MAVLink frame on `/mavlink`, as the router carried it, with what the link
    /// faults did to it.
    pub(crate) fn mavlink(&mut self, t_ns: u64, source: Party, destination: Party, decoded: &Decoded, raw: &[u8], fate: Option<LinkFate>) -> Result<()> {
        crate::record::record_mavlink_fate(self.rec, t_ns, source, destination, decoded, raw, fate)
    }
}
