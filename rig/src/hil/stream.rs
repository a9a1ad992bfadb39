//! The simulator API over a byte stream: TCP for PX4 SITL (the rig listens on 4560 +
//! instance, PX4 connects), a serial port for a Pixhawk in HITL. A thin adapter
//! around `HilSimulator`: it reads PX4's frames, writes the simulator's, records both
//! and the truth, and paces the world in lockstep or by the wall clock.

use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavMessage, MavModeFlag};
use serde::Serialize;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio_util::sync::CancellationToken;

use super::{HilSimulator, HilStats, SENSOR_PERIOD_US};
use crate::error::Result;
use crate::link::codec::{Decoded, Encoder, StreamDecoder};
use crate::record::topics::{self, Party, RunEnd, TruthState};
use crate::record::{record_mavlink, Recorder, Topic};
use crate::vehicle::autopilot::Outgoing;
use crate::vehicle::modes::px4_mode_name;

#[derive(Debug, Clone)]
pub struct HilOptions {
    pub duration_s: f64,
    /// Pace the world by the wall clock (a Pixhawk in HITL); otherwise lockstep.
    pub paced: bool,
    /// In lockstep, PX4 silent this long counts as gone.
    pub reply_timeout: Duration,
    /// The serial link's capacity, bits per second, for the load figure (0: none).
    pub link_bits_per_s: u64,
    /// A Pixhawk must say it is in HITL mode (HEARTBEAT base_mode HIL_ENABLED).
    pub require_hitl: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "snake_case")]
pub enum HilEnd {
    DurationReached,
    /// PX4 closed the link (exited, or the serial port vanished).
    Px4Disconnected,
    /// PX4 stopped answering in lockstep.
    Px4Unresponsive,
    /// Nothing connected to the simulator port in time.
    Px4NeverConnected,
    /// The board is not in HITL mode.
    NotInHitlMode,
    LinkError,
    Interrupted,
}

#[derive(Debug, Clone, Serialize)]
pub struct HilReport {
    pub end: HilEnd,
    pub detail: String,
    pub sim_time_s: f64,
    pub wall_s: f64,
    pub stats: HilStats,
    pub bytes_out: u64,
    pub bytes_in: u64,
    /// Wall-clock pacing: periods that started late, and the worst lateness.
    pub overruns: u64,
    pub max_overrun_us: u64,
    /// Share of the serial link's capacity the stream used (paced runs over serial).
    pub link_load: Option<f64>,
}

const TRUTH_EVERY_PERIODS: u64 = 5;

/// Flies the simulator against PX4 on `stream` until the duration, PX4's end, or `cancel`.
pub async fn run<S: AsyncRead + AsyncWrite>(sim: &mut HilSimulator, stream: S, options: &HilOptions, rec: &mut Recorder, cancel: CancellationToken) -> Result<HilReport> {
    run_with_console(sim, stream, options, rec, None, cancel).await
}

/// What the link carried and how the pacing kept up, for the report.
#[derive(Debug, Clone, Copy, Default)]
struct LinkCounts {
    bytes_out: u64,
    bytes_in: u64,
    overruns: u64,
    max_overrun_us: u64,
}

/// The simulator's messages of one write, encoded into one buffer, each with its
/// sequence and where its frame lies in the buffer (recorded once written).
#[derive(Default)]
struct Encoded {
    bytes: Vec<u8>,
    messages: Vec<(MavMessage, u8, std::ops::Range<usize>)>,
}

impl Encoded {
    /// Encodes `messages` in place of what the buffer held.
    fn encode(&mut self, encoder: &mut Encoder, messages: Vec<MavMessage>) {
        self.bytes.clear();
        self.messages.clear();
        for message in messages {
            let start = self.bytes.len();
            let sequence = encoder.encode(&Outgoing { link: None, message: message.clone(), command_id_override: None }, &mut self.bytes);
            self.messages.push((message, sequence, start..self.bytes.len()));
        }
    }

    /// Records each message with its frame, at `t_ns`. Called after the write, so that
    /// in lockstep PX4 starts its step while the rig records (the record is the same).
    /// `offset`: where the frames start in `bytes` (bytes for PX4 from elsewhere go first).
    fn record(&mut self, rec: &mut Recorder, t_ns: u64, offset: usize) -> Result<()> {
        for (message, sequence, range) in self.messages.drain(..) {
            let header = mavlink::MavHeader { system_id: super::SYSTEM_ID as u32, component_id: super::COMPONENT_ID, sequence };
            record_mavlink(rec, t_ns, Party::Simulator, Party::Px4, &Decoded::Message(header, message), &self.bytes[range.start + offset..range.end + offset])?;
        }
        Ok(())
    }
}

const NOT_IN_HITL: &str = "the board is not in HITL mode: its HEARTBEAT lacks MAV_MODE_FLAG_HIL_ENABLED; set SYS_HITL = 1 and the airframe HIL Quadcopter X (SYS_AUTOSTART 1001), then reboot";

/// The simulator's end of the link to PX4: reads PX4's frames, writes the simulator's,
/// records both, and paces the world in lockstep or by the wall clock, one sensor
/// period at a time (`period`), so that a scenario's flight can step it too.
pub struct HilLink<S> {
    reader: tokio::io::ReadHalf<S>,
    writer: tokio::io::WriteHalf<S>,
    options: HilOptions,
    encoder: Encoder,
    frames_in: StreamDecoder,
    chunk: Vec<u8>,
    outbuf: Encoded,
    counts: LinkCounts,
    hitl_checked: bool,
    started: Instant,
    /// Wall-clock time of simulated time zero, set at the first step.
    clock: Option<Instant>,
    /// PX4 silent this long ends the run in any phase (a frozen boot included).
    last_heard: Instant,
    /// PX4's frames that are not for the simulator (a Pixhawk's MAVLink on the one
    /// serial link), kept for the agent when forwarding is on.
    forwarded: Option<Vec<(Decoded, Vec<u8>)>>,
    /// Frames for PX4 from elsewhere (the agent), written before the next sensors.
    to_px4: Vec<u8>,
    /// The flight mode the autopilot's HEARTBEAT last gave, where the link carries
    /// one: a Pixhawk's serial link does; PX4 SITL's simulator link sends
    /// `custom_mode` 0 without MAV_MODE_FLAG_CUSTOM_MODE_ENABLED.
    mode: Option<String>,
}

/// How the link ended, and why in words.
pub type LinkEnd = (HilEnd, String);

impl<S: AsyncRead + AsyncWrite> HilLink<S> {
    pub fn new(stream: S, options: &HilOptions) -> Self {
        let (reader, writer) = tokio::io::split(stream);
        Self {
            reader,
            writer,
            options: options.clone(),
            encoder: Encoder::new(super::SYSTEM_ID, super::COMPONENT_ID),
            frames_in: StreamDecoder::default(),
            chunk: vec![0u8; 4096],
            outbuf: Encoded { bytes: Vec::with_capacity(1024), messages: Vec::with_capacity(4) },
            counts: LinkCounts::default(),
            hitl_checked: !options.require_hitl,
            started: Instant::now(),
            clock: None,
            last_heard: Instant::now(),
            forwarded: None,
            to_px4: Vec::new(),
            mode: None,
        }
    }

    /// Keep PX4's other MAVLink (telemetry, acknowledgements) for `take_forwarded`
    /// instead of recording it as the simulator's.
    pub fn forward_api(&mut self) {
        self.forwarded = Some(Vec::new());
    }

    pub fn take_forwarded(&mut self) -> Vec<(Decoded, Vec<u8>)> {
        self.forwarded.as_mut().map(std::mem::take).unwrap_or_default()
    }

    /// The flight mode PX4 last reported on this link, if it reports one here.
    pub fn mode(&self) -> Option<&str> {
        self.mode.as_deref()
    }

    /// MAVLink for PX4 from elsewhere, sent with the next sensors.
    pub fn queue_to_px4(&mut self, bytes: &[u8]) {
        self.to_px4.extend_from_slice(bytes);
    }

    /// Paced by the wall clock: a Pixhawk always, PX4 SITL until its first reply
    /// (sensors free-run in real time while its modules start).
    fn paced(&self, sim: &HilSimulator) -> bool {
        self.options.paced || sim.phase() == super::Phase::FreeRun
    }

    fn can_step(&self, sim: &HilSimulator) -> bool {
        if self.options.paced {
            sim.phase() != super::Phase::WaitingForPx4
        } else {
            sim.ready_to_step()
        }
    }

    /// The wall-clock time the next sensor period is due at (paced runs).
    fn next_due(&self, sim: &HilSimulator) -> Instant {
        self.clock.unwrap_or(self.started) + Duration::from_micros(sim.time_us() + SENSOR_PERIOD_US)
    }

    /// One sensor period: waits until the world may step (PX4 heard from; in lockstep
    /// its answer to the last sensors), steps it, sends what is due, and takes PX4's
    /// replies until the next period may start. Some when the link is over.
    pub async fn period(&mut self, sim: &mut HilSimulator, rec: &mut Recorder, cancel: &CancellationToken) -> Result<Option<LinkEnd>> {
        while !self.can_step(sim) {
            if cancel.is_cancelled() {
                return Ok(Some((HilEnd::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into())));
            }
            if let Some(end) = self.read_once(sim, rec, self.options.reply_timeout, cancel).await? {
                return Ok(Some(end));
            }
        }
        let origin = *self.clock.get_or_insert_with(|| Instant::now() - Duration::from_micros(sim.time_us()));
        if self.paced(sim) {
            let due = origin + Duration::from_micros(sim.time_us() + SENSOR_PERIOD_US);
            let now = Instant::now();
            if now > due + Duration::from_micros(SENSOR_PERIOD_US) {
                self.counts.overruns += 1;
                self.counts.max_overrun_us = self.counts.max_overrun_us.max((now - due).as_micros() as u64);
            } else if due > now {
                tokio::time::sleep_until(due.into()).await;
            }
        }
        let out = sim.step();
        let t_ns = sim.time_us() * 1000;
        self.outbuf.encode(&mut self.encoder, out);
        let queued = self.to_px4.len();
        if queued > 0 {
            self.outbuf.bytes.splice(0..0, self.to_px4.drain(..));
        }
        let written = self.writer.write_all(&self.outbuf.bytes).await;
        // Recorded once sent: in lockstep PX4 computes its step meanwhile.
        self.outbuf.record(rec, t_ns, queued)?;
        match written {
            Ok(()) => self.counts.bytes_out += self.outbuf.bytes.len() as u64,
            // PX4 gone shows up here or in the next read, whichever comes first: the
            // same end either way.
            Err(e) if is_closed(&e) => return Ok(Some((HilEnd::Px4Disconnected, format!("PX4 closed the link: {e}")))),
            Err(e) => return Ok(Some((HilEnd::LinkError, format!("the link to PX4 failed: {e}")))),
        }
        // Read what PX4 sent: in lockstep wait for the answer; otherwise take what is
        // there (paced: until the next period is due).
        loop {
            if cancel.is_cancelled() {
                return Ok(Some((HilEnd::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into())));
            }
            let wait = if self.paced(sim) {
                self.next_due(sim).saturating_duration_since(Instant::now())
            } else if sim.ready_to_step() {
                Duration::ZERO
            } else {
                self.options.reply_timeout
            };
            if let Some(end) = self.read_once(sim, rec, wait, cancel).await? {
                return Ok(Some(end));
            }
            let done = if self.paced(sim) { Instant::now() >= self.next_due(sim) } else { sim.ready_to_step() };
            if done {
                return Ok(None);
            }
        }
    }

    /// Reads once (up to `wait`) and hands what PX4 sent to the simulator, answering it.
    async fn read_once(&mut self, sim: &mut HilSimulator, rec: &mut Recorder, wait: Duration, cancel: &CancellationToken) -> Result<Option<LinkEnd>> {
        let read = tokio::select! {
            r = self.reader.read(&mut self.chunk) => Some(r),
            _ = tokio::time::sleep(wait) => None,
            _ = cancel.cancelled() => return Ok(Some((HilEnd::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into()))),
        };
        let n = match read {
            None if self.last_heard.elapsed() >= self.options.reply_timeout => {
                let what = if sim.phase() == super::Phase::Lockstep { "PX4 stopped answering" } else { "PX4 sent nothing" };
                return Ok(Some((HilEnd::Px4Unresponsive, format!("{what} for {:.1} s", self.options.reply_timeout.as_secs_f64()))));
            }
            None => return Ok(None),
            Some(Ok(0)) => return Ok(Some((HilEnd::Px4Disconnected, "PX4 closed the link".into()))),
            Some(Err(e)) if is_closed(&e) => {
                return Ok(Some((HilEnd::Px4Disconnected, format!("PX4 closed the link: {e}"))));
            }
            Some(Err(e)) => return Ok(Some((HilEnd::LinkError, format!("the link to PX4 failed: {e}")))),
            Some(Ok(n)) => n,
        };
        self.last_heard = Instant::now();
        self.counts.bytes_in += n as u64;
        let t_ns = sim.time_us() * 1000;
        let mut replies = Vec::new();
        for (d, raw) in self.frames_in.push(&self.chunk[..n]) {
            let for_simulator = match d {
                Decoded::Message(_, MavMessage::HIL_ACTUATOR_CONTROLS(_)) => true,
                Decoded::Message(_, MavMessage::COMMAND_LONG(c)) => c.command == mavlink::dialects::common::MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL && c.param1 == super::HIL_STATE_QUATERNION_ID,
                _ => false,
            };
            match &mut self.forwarded {
                Some(kept) if !for_simulator => kept.push((d.clone(), raw.to_vec())),
                _ => record_mavlink(rec, t_ns, Party::Px4, Party::Simulator, d, raw)?,
            }
            let Decoded::Message(h, m) = d else { continue };
            if let (1, MavMessage::HEARTBEAT(hb)) = (h.component_id, m) {
                if !self.hitl_checked {
                    self.hitl_checked = true;
                    if !hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_HIL_ENABLED) {
                        return Ok(Some((HilEnd::NotInHitlMode, NOT_IN_HITL.into())));
                    }
                }
                if hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED) && hb.custom_mode != 0 {
                    self.mode = Some(px4_mode_name(hb.custom_mode));
                }
            }
            replies.extend(sim.receive(m));
        }
        self.outbuf.encode(&mut self.encoder, replies);
        if !self.outbuf.bytes.is_empty() {
            let written = self.writer.write_all(&self.outbuf.bytes).await;
            self.outbuf.record(rec, t_ns, 0)?;
            if written.is_err() {
                return Ok(Some((HilEnd::Px4Disconnected, "PX4 closed the link".into())));
            }
            self.counts.bytes_out += self.outbuf.bytes.len() as u64;
        }
        Ok(None)
    }

    /// The run's figures, as the link ended.
    pub fn report(&self, (end, detail): LinkEnd, sim: &HilSimulator) -> HilReport {
        let c = self.counts;
        let wall_s = self.started.elapsed().as_secs_f64();
        let link_load = (self.options.link_bits_per_s > 0 && wall_s > 0.0).then(|| (c.bytes_out + c.bytes_in) as f64 * 10.0 / wall_s / self.options.link_bits_per_s as f64);
        HilReport { end, detail, sim_time_s: sim.time_us() as f64 * 1e-6, wall_s, stats: sim.stats, bytes_out: c.bytes_out, bytes_in: c.bytes_in, overruns: c.overruns, max_overrun_us: c.max_overrun_us, link_load }
    }
}

/// A read or write error that means PX4 closed its end.
fn is_closed(e: &std::io::Error) -> bool {
    matches!(e.kind(), std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::ConnectionAborted)
}

/// As `run`, recording the lines of PX4's console (`/px4/log`) as they come.
pub async fn run_with_console<S: AsyncRead + AsyncWrite>(
    sim: &mut HilSimulator,
    stream: S,
    options: &HilOptions,
    rec: &mut Recorder,
    mut console: Option<&mut tokio::sync::mpsc::UnboundedReceiver<String>>,
    cancel: CancellationToken,
) -> Result<HilReport> {
    let mut link = HilLink::new(stream, options);
    let end_us = (options.duration_s * 1e6) as u64;
    let mut periods = 0u64;
    loop {
        if sim.time_us() >= end_us {
            return Ok(link.report((HilEnd::DurationReached, format!("the duration of {} s was reached", options.duration_s)), sim));
        }
        if let Some(end) = link.period(sim, rec, &cancel).await? {
            return Ok(link.report(end, sim));
        }
        periods += 1;
        let t_ns = sim.time_us() * 1000;
        if let Some(lines) = console.as_deref_mut() {
            while let Ok(line) = lines.try_recv() {
                record_console(rec, t_ns, &line)?;
            }
        }
        if periods % TRUTH_EVERY_PERIODS == 0 {
            // Without a mode on the link, what the actuator controls say.
            let mode = link.mode().unwrap_or(if sim.armed() { "ARMED" } else { "DISARMED" });
            rec.write(Topic::TruthState, t_ns, &TruthState::of(&sim.world, t_ns, sim.armed(), mode))?;
        }
    }
}

/// One line of PX4's console on `/px4/log`, at PX4's level, without terminal escapes
/// (an empty line or a bare prompt is not recorded).
pub fn record_console(rec: &mut Recorder, t_ns: u64, line: &str) -> Result<()> {
    let Some((level, text)) = super::px4::console_line(line) else { return Ok(()) };
    rec.write(Topic::Px4Log, t_ns, &topics::Log::line(t_ns, level, "px4", &text))
}

/// The run's end as the record's last message.
pub fn record_end(rec: &mut Recorder, report: &HilReport) -> Result<()> {
    // Whole microseconds of simulated time (f64 seconds times 1e9 can round below
    // the last message), and never before what is already written.
    let t_ns = (((report.sim_time_s * 1e6).round() as u64) * 1000).max(rec.last_time_ns());
    rec.write(Topic::Events, t_ns, &topics::Log::line(t_ns, if report.end == HilEnd::DurationReached { 2 } else { 4 }, "rig hil", report.detail.as_str()))?;
    let end = RunEnd {
        time_s: report.sim_time_s,
        cause: report.end.into(),
        detail: report.detail.clone(),
        agent_exit_code: None,
        frames_sent: 0,
        frames_dropped: 0,
        lockstep_timeouts: 0,
        flight_wall_s: Some(report.wall_s),
        wall_s: Some(rec.wall_s()),
        backend: None,
        // No agent lands here: nothing is judged.
        landing_rule: None,
        hil: serde_json::to_value(report).ok(),
        flight_profile: None,
        links: Vec::new(),
    };
    rec.write(Topic::RunEnd, t_ns, &end)
}

