//! PX4 over the simulator API (`crate::hil`) as the vehicle side, shared by the
//! `px4_sitl` and `pixhawk` backends: PX4 flies the rig's world, one sensor period per
//! step, and the agent talks to PX4 through the router, which records both directions.
//!
//! PX4 SITL: the simulator link is TCP (4560 + instance) and PX4's offboard link is
//! UDP: PX4 sends to 14540 + instance, where the rig listens, and the rig forwards the
//! agent's messages to where PX4 sends from (it binds 14580 + instance). A Pixhawk:
//! one serial link carries both, and the rig separates them.

use std::net::SocketAddr;
use std::path::Path;

use mavlink::dialects::common::{MavCmd, MavMessage, MavModeFlag, COMMAND_LONG_DATA};
use mavlink::MavHeader;
use tokio::io::{AsyncRead, AsyncWrite};
use tokio::net::UdpSocket;
use tokio::sync::mpsc::UnboundedReceiver;
use tokio_util::sync::CancellationToken;

use super::{px4_sitl::px4_system_id, SideEnd, SideSummary, VehicleClock, VehicleSide};
use crate::config::SimConfig;
use crate::error::Result;
use crate::hil::px4::{localhost, Px4Process, OFFBOARD_LOCAL_PORT};
use crate::hil::stream::{record_console, HilEnd, HilLink, HilOptions, LinkEnd};
use crate::hil::HilSimulator;
use crate::link::codec::{Decoded, Encoder};
use crate::record::record_mavlink;
use crate::run::faults::vehicle::VehicleFaults;
use crate::vehicle::autopilot::Outgoing;
use crate::vehicle::script::GCS_HEADER;
use crate::record::topics::Party;
use crate::record::Recorder;
use crate::run::end::{record_run_end, EndCause, FlightReport};
use crate::run::log::Log;
use crate::run::router::{Frames, From, Router, API_LINK, GCS_LINK};
use crate::sensors::SensorConfig;
use crate::vehicle::modes::px4_mode_name;
use crate::world::wind::WindSample;
use crate::world::World;

/// A serial link loaded beyond this share of its capacity is warned about.
const LINK_LOAD_WARNING: f64 = 0.8;

/// PX4 as the vehicle side, over a simulator link `S`.
pub struct HilSide<S> {
    name: &'static str,
    sim: HilSimulator,
    link: HilLink<S>,
    /// PX4 SITL's offboard link; None for a Pixhawk (its MAVLink is on `link`).
    offboard: Option<UdpSocket>,
    /// Where PX4's offboard link sends from (learned; 14580 + instance at first).
    px4_peer: SocketAddr,
    /// PX4 SITL's system id (instance + 1); None for a Pixhawk (its first heartbeat).
    system: Option<u8>,
    px4: Option<Px4Process>,
    console: Option<UnboundedReceiver<String>>,
    armed: bool,
    mode: String,
    /// A Pixhawk's own clock (PX4 SITL runs on the rig's: None).
    clock: Option<VehicleClock>,
    ended: Option<LinkEnd>,
    buf: Vec<u8>,
    frames: Frames,
    /// Encodes what the rig sends PX4 as a ground station (failure injection).
    injector: Encoder,
}

impl<S: AsyncRead + AsyncWrite> HilSide<S> {
    /// PX4 SITL connected on `stream`, its offboard link on `offboard`.
    pub fn sitl(sim: HilSimulator, stream: S, options: &HilOptions, offboard: UdpSocket, instance: u16, px4: Option<Px4Process>, console: UnboundedReceiver<String>) -> Self {
        let mut side = Self::new("px4-sitl", sim, HilLink::new(stream, options));
        side.offboard = Some(offboard);
        side.px4_peer = localhost(OFFBOARD_LOCAL_PORT + instance);
        side.system = Some(px4_system_id(instance));
        side.px4 = px4;
        side.console = Some(console);
        side
    }

    /// A Pixhawk on `stream` (a serial port): its MAVLink shares the link.
    pub fn pixhawk(sim: HilSimulator, stream: S, options: &HilOptions) -> Self {
        let mut link = HilLink::new(stream, options);
        link.forward_api();
        let mut side = Self::new("pixhawk", sim, link);
        side.clock = Some(VehicleClock::default());
        side
    }

    fn new(name: &'static str, sim: HilSimulator, link: HilLink<S>) -> Self {
        Self {
            name,
            sim,
            link,
            offboard: None,
            px4_peer: localhost(OFFBOARD_LOCAL_PORT),
            system: None,
            px4: None,
            console: None,
            armed: false,
            mode: "BOOT".into(),
            clock: None,
            ended: None,
            buf: vec![0u8; 65_536],
            frames: Frames::default(),
            injector: Encoder::new(GCS_HEADER.system_id as u8, GCS_HEADER.component_id),
        }
    }

    /// One frame of PX4's for the agent (and a GCS): noted, recorded, sent on.
    fn forward(&mut self, router: &mut Router, log: &mut Log, t_ns: u64, d: &Decoded, raw: &[u8]) -> Result<()> {
        // Sent first: a first HEARTBEAT there tells whose this one is.
        router.send(API_LINK, t_ns, Party::Px4, d, raw, log)?;
        if router.has_gcs() {
            router.send(GCS_LINK, t_ns, Party::Px4, d, raw, log)?;
        }
        if let Decoded::Message(h, m) = d {
            if router.is_vehicle(h) {
                if let MavMessage::HEARTBEAT(hb) = m {
                    self.armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                    self.mode = px4_mode_name(hb.custom_mode);
                }
                if let Some(clock) = self.clock.as_mut() {
                    clock.observe(m, self.sim.time_us());
                }
            }
        }
        Ok(())
    }

    fn record_console(&mut self, log: &mut Log, t_ns: u64) -> Result<()> {
        if let Some(lines) = self.console.as_mut() {
            while let Ok(line) = lines.try_recv() {
                record_console(log.rec, t_ns, &line)?;
            }
        }
        Ok(())
    }
}

/// The `px4` metadata record: PX4's working folder and the ULog its logger wrote
/// there (paths relative to the record's folder), its system id.
fn record_px4_metadata(log: &mut Log, t_ns: u64, working_dir: &Path, system: Option<u8>) -> Result<()> {
    let base = log.rec.path().parent().map(Path::to_path_buf).unwrap_or_default();
    let relative = |p: &Path| p.strip_prefix(&base).unwrap_or(p).to_string_lossy().into_owned();
    let mut metadata = std::collections::BTreeMap::from([("working_dir".to_string(), relative(working_dir))]);
    if let Some(system) = system {
        metadata.insert("system_id".into(), system.to_string());
    }
    match crate::hil::px4::find_ulog(working_dir) {
        Some(ulog) => {
            log.event(t_ns, 2, &format!("PX4's log: {}", ulog.display()))?;
            metadata.insert("ulog".into(), relative(&ulog));
        }
        None => log.event(t_ns, 3, &format!("PX4 wrote no ULog under {}", working_dir.join("log").display()))?,
    }
    log.rec.write_metadata("px4", metadata)
}

impl<S: AsyncRead + AsyncWrite> VehicleSide for HilSide<S> {
    fn name(&self) -> &'static str {
        self.name
    }

    fn speaker(&self) -> Party {
        Party::Px4
    }

    fn time_us(&self) -> u64 {
        self.sim.time_us()
    }

    fn world(&self) -> &World {
        &self.sim.world
    }

    fn world_mut(&mut self) -> &mut World {
        &mut self.sim.world
    }

    fn armed(&self) -> bool {
        self.armed || self.sim.armed()
    }

    fn mode_name(&self) -> String {
        self.mode.clone()
    }

    fn clock_offset_us(&self) -> i64 {
        self.clock.as_ref().map_or(0, VehicleClock::offset_us)
    }

    fn vehicle_system(&self) -> Option<u8> {
        self.system
    }

    async fn step(&mut self, router: &mut Router, log: &mut Log<'_>, cancel: &CancellationToken) -> Result<Option<SideEnd>> {
        if let Some(end) = self.link.period(&mut self.sim, log.rec, cancel).await? {
            self.ended = Some(end.clone());
            return Ok(Some((EndCause::from(end.0), end.1)));
        }
        let t_ns = self.sim.time_us() * 1000;
        for (d, raw) in self.link.take_forwarded() {
            self.forward(router, log, t_ns, &d, &raw)?;
        }
        if let Some(offboard) = self.offboard.take() {
            // What PX4's offboard link sent while it ran this period.
            let mut frames = std::mem::take(&mut self.frames);
            while let Ok((n, from)) = offboard.try_recv_from(&mut self.buf) {
                self.px4_peer = from;
                let datagram = self.buf[..n].to_vec();
                frames.each(&datagram, |d, raw| self.forward(router, log, t_ns, d, raw))?;
            }
            (self.frames, self.offboard) = (frames, Some(offboard));
        }
        self.record_console(log, t_ns)?;
        Ok(None)
    }

    /// The agent sends its debug values (about 340 a simulated second, each in a
    /// datagram of its own); PX4 v1.16 only turns them into its `debug_key_value`
    /// topic, which no module reads and its logger leaves out (the debug profile,
    /// SDLOG_PROFILE bit 5, is off), so passing them on cost the rig a send and PX4 a
    /// receive each, for nothing. The record keeps them.
    fn takes_named_values(&self) -> bool {
        false
    }

    fn receive(&mut self, _from: From, bytes: &[u8]) {
        // On to PX4 as they came: its offboard port, or the Pixhawk's serial link.
        match &self.offboard {
            Some(socket) => {
                let _ = socket.try_send_to(bytes, self.px4_peer);
            }
            None => self.link.queue_to_px4(bytes),
        }
    }

    fn set_vehicle_faults(&mut self, faults: &VehicleFaults) {
        self.sim.set_sensor_faults(faults.sensors);
        self.sim.world.vehicle.rotor_health = faults.rotor_health;
    }

    fn inject_px4_failure(&mut self, params: [f32; 3], t_ns: u64, log: &mut Log<'_>) -> Result<()> {
        // As a ground station sends it (PX4 answers the GCS's system id).
        let command = MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
            command: MavCmd::MAV_CMD_INJECT_FAILURE,
            param1: params[0],
            param2: params[1],
            param3: params[2],
            target_system: self.system.unwrap_or(1),
            target_component: 1,
            ..Default::default()
        });
        let mut frame = Vec::new();
        let sequence = self.injector.encode(&Outgoing { link: None, message: command.clone(), command_id_override: None }, &mut frame);
        let header = MavHeader { sequence, ..GCS_HEADER };
        record_mavlink(log.rec, t_ns, Party::Gcs, Party::Px4, &Decoded::Message(header, command), &frame)?;
        self.receive(From::Gcs, &frame);
        Ok(())
    }

    async fn finish(&mut self, t_ns: u64, log: &mut Log<'_>) -> Result<SideSummary> {
        let mut note = None;
        let vehicle_cpu_s = self.px4.as_ref().and_then(Px4Process::cpu_s);
        if let Some(px4) = self.px4.as_mut() {
            // PX4 gone by itself says how; otherwise it is stopped now, the run over.
            // PX4 that closed the link is given time to exit: the close can come first.
            let grace = if matches!(self.ended, Some((HilEnd::Px4Disconnected, _))) { crate::hil::px4::EXIT_AFTER_CLOSE_GRACE } else { std::time::Duration::ZERO };
            if let Some(status) = px4.exit_status_within(grace).await {
                note = Some(format!("PX4 {status}"));
            }
            px4.stop().await;
            tokio::time::sleep(std::time::Duration::from_millis(50)).await;
            record_px4_metadata(log, t_ns, &px4.working_dir, self.system)?;
        }
        self.record_console(log, t_ns)?;
        // The link's figures; how it ended only when the link ended the run.
        let report = self.link.report(self.ended.clone().unwrap_or((HilEnd::DurationReached, String::new())), &self.sim);
        let load = report.link_load.map_or(String::new(), |l| format!(", link load {:.1}%", l * 100.0));
        log.event(
            t_ns,
            if report.overruns > 0 { 3 } else { 2 },
            &format!(
                "simulator link: {} HIL_SENSOR, {} HIL_GPS sent, {} HIL_ACTUATOR_CONTROLS received ({} out of step), {} overruns (worst {:.1} ms){load}",
                report.stats.sensors_sent,
                report.stats.gps_sent,
                report.stats.actuators_received,
                report.stats.actuators_out_of_step,
                report.overruns,
                report.max_overrun_us as f64 * 1e-3
            ),
        )?;
        if let Some(load) = report.link_load.filter(|l| *l > LINK_LOAD_WARNING) {
            let warning = format!("the serial link ran at {:.0}% of its capacity: a real cable at this baud drops messages; raise the baud or lower the board's MAVLink rates", load * 100.0);
            tracing::warn!("{warning}");
            log.event(t_ns, 3, &warning)?;
        }
        let mut figures = serde_json::to_value(&report).unwrap_or_default();
        if let (None, Some(fields)) = (&self.ended, figures.as_object_mut()) {
            fields.remove("end");
            fields.remove("detail");
        }
        Ok(SideSummary { note, link: Some(figures), vehicle_cpu_s })
    }
}

pub(crate) fn hil_options(reply_timeout_s: f64, paced: bool, link_bits_per_s: u64, require_hitl: bool) -> HilOptions {
    // The flight loop owns the duration; the link only paces and watches PX4.
    HilOptions { duration_s: f64::INFINITY, paced, reply_timeout: std::time::Duration::from_secs_f64(reply_timeout_s), link_bits_per_s, require_hitl }
}

/// A flight that ended before it began (PX4 never connected): its end recorded.
pub(crate) fn never_flown(sim: &SimConfig, wind_series: &[WindSample], rec: &mut Recorder, backend: &'static str, cause: EndCause, detail: String) -> Result<FlightReport> {
    let world = HilSimulator::with_wind_series(sim, wind_series.to_vec(), &SensorConfig::default())?.world;
    let report = FlightReport::from_world(&world, &[], 0, cause, detail, backend);
    Log { rec }.event(0, 4, &report.detail)?;
    record_run_end(rec, &report)?;
    Ok(report)
}
