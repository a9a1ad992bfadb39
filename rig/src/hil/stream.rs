//! The simulator API over a byte stream: TCP for PX4 SITL (the rig listens on 4560 +
//! instance, PX4 connects), a serial port for a Pixhawk in HITL. A thin adapter
//! around `HilSimulator`: it reads PX4's frames, writes the simulator's, records both
//! and the truth, and paces the world in lockstep or by the wall clock.

use std::time::{Duration, Instant};

use mavlink::dialects::common::{MavMessage, MavModeFlag};
use serde::Serialize;
use serde_json::json;
use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt};
use tokio_util::sync::CancellationToken;

use super::{HilSimulator, HilStats, SENSOR_PERIOD_US};
use crate::error::Result;
use crate::link::codec::{Decoded, Encoder, StreamDecoder};
use crate::record::{record_mavlink, truth_state, Recorder, Topic};
use crate::vehicle::autopilot::Outgoing;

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
pub async fn run<S: AsyncRead + AsyncWrite + Unpin>(sim: &mut HilSimulator, stream: S, options: &HilOptions, rec: &mut Recorder, cancel: CancellationToken) -> Result<HilReport> {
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

/// Encodes the simulator's messages into `out` and records each with its frame.
fn encode_recorded(encoder: &mut Encoder, rec: &mut Recorder, t_ns: u64, messages: Vec<MavMessage>, out: &mut Vec<u8>) -> Result<()> {
    out.clear();
    for message in messages {
        let start = out.len();
        let sequence = encoder.encode(&Outgoing { link: None, message: message.clone(), command_id_override: None }, out);
        let header = mavlink::MavHeader { system_id: super::SYSTEM_ID as u32, component_id: super::COMPONENT_ID, sequence };
        record_mavlink(rec, t_ns, "simulator", "px4", &Decoded::Message(header, message), &out[start..])?;
    }
    Ok(())
}

const NOT_IN_HITL: &str = "the board is not in HITL mode: its HEARTBEAT lacks MAV_MODE_FLAG_HIL_ENABLED; set SYS_HITL = 1 and the airframe HIL Quadcopter X (SYS_AUTOSTART 1001), then reboot";

/// As `run`, recording the lines of PX4's console (`/px4/log`) as they come.
pub async fn run_with_console<S: AsyncRead + AsyncWrite + Unpin>(
    sim: &mut HilSimulator,
    stream: S,
    options: &HilOptions,
    rec: &mut Recorder,
    mut console: Option<&mut tokio::sync::mpsc::UnboundedReceiver<String>>,
    cancel: CancellationToken,
) -> Result<HilReport> {
    let (mut reader, mut writer) = tokio::io::split(stream);
    let mut encoder = Encoder::new(super::SYSTEM_ID, super::COMPONENT_ID);
    let end_us = (options.duration_s * 1e6) as u64;
    let started = Instant::now();
    let mut frames_in = StreamDecoder::default();
    let mut chunk = vec![0u8; 4096];
    let mut outbuf: Vec<u8> = Vec::with_capacity(1024);
    let mut counts = LinkCounts::default();
    let mut periods = 0u64;
    let mut hitl_checked = !options.require_hitl;
    // Wall-clock time of simulated time zero, set at the first step.
    let mut clock: Option<Instant> = None;
    // PX4 silent this long ends the run in any phase (a frozen boot included).
    let mut last_heard = Instant::now();
    let finish = |end: HilEnd, detail: String, sim: &HilSimulator, c: LinkCounts| {
        let wall_s = started.elapsed().as_secs_f64();
        let link_load = (options.link_bits_per_s > 0 && wall_s > 0.0).then(|| (c.bytes_out + c.bytes_in) as f64 * 10.0 / wall_s / options.link_bits_per_s as f64);
        Ok(HilReport { end, detail, sim_time_s: sim.time_us() as f64 * 1e-6, wall_s, stats: sim.stats, bytes_out: c.bytes_out, bytes_in: c.bytes_in, overruns: c.overruns, max_overrun_us: c.max_overrun_us, link_load })
    };
    loop {
        if cancel.is_cancelled() {
            return finish(HilEnd::Interrupted, "interrupted (Ctrl-C or SIGTERM)".into(), sim, counts);
        }
        if sim.time_us() >= end_us {
            return finish(HilEnd::DurationReached, format!("the duration of {} s was reached", options.duration_s), sim, counts);
        }
        // Paced by the wall clock: a Pixhawk always, PX4 SITL until its first reply
        // (sensors free-run in real time while its modules start).
        let paced = options.paced || sim.phase() == super::Phase::FreeRun;
        let can_step = if options.paced { sim.phase() != super::Phase::WaitingForPx4 } else { sim.ready_to_step() };
        if can_step {
            let origin = *clock.get_or_insert_with(|| Instant::now() - Duration::from_micros(sim.time_us()));
            if paced {
                let due = origin + Duration::from_micros(sim.time_us() + SENSOR_PERIOD_US);
                let now = Instant::now();
                if now > due + Duration::from_micros(SENSOR_PERIOD_US) {
                    counts.overruns += 1;
                    counts.max_overrun_us = counts.max_overrun_us.max((now - due).as_micros() as u64);
                } else if due > now {
                    tokio::time::sleep_until(due.into()).await;
                }
            }
            let out = sim.step();
            periods += 1;
            let t_ns = sim.time_us() * 1000;
            encode_recorded(&mut encoder, rec, t_ns, out, &mut outbuf)?;
            if let Some(lines) = console.as_deref_mut() {
                while let Ok(line) = lines.try_recv() {
                    record_console(rec, t_ns, &line)?;
                }
            }
            if periods % TRUTH_EVERY_PERIODS == 0 {
                rec.write(Topic::TruthState, t_ns, &truth_state(&sim.world, t_ns, sim.armed(), if sim.armed() { "ARMED" } else { "DISARMED" }))?;
            }
            match writer.write_all(&outbuf).await {
                Ok(()) => counts.bytes_out += outbuf.len() as u64,
                Err(e) => return finish(HilEnd::Px4Disconnected, format!("the link to PX4 closed: {e}"), sim, counts),
            }
        }
        // Read what PX4 sent: in lockstep wait for the answer; otherwise take what is
        // there (paced: until the next period is due).
        let wait = if sim.phase() == super::Phase::WaitingForPx4 {
            options.reply_timeout
        } else if paced {
            let origin = clock.unwrap_or(started);
            (origin + Duration::from_micros(sim.time_us() + SENSOR_PERIOD_US)).saturating_duration_since(Instant::now())
        } else if sim.ready_to_step() {
            Duration::ZERO
        } else {
            options.reply_timeout
        };
        let read = tokio::select! {
            r = reader.read(&mut chunk) => Some(r),
            _ = tokio::time::sleep(wait) => None,
            _ = cancel.cancelled() => continue,
        };
        match read {
            None if last_heard.elapsed() >= options.reply_timeout => {
                let what = if sim.phase() == super::Phase::Lockstep { "PX4 stopped answering" } else { "PX4 sent nothing" };
                return finish(HilEnd::Px4Unresponsive, format!("{what} for {:.1} s", options.reply_timeout.as_secs_f64()), sim, counts);
            }
            None => {}
            Some(Ok(0)) => return finish(HilEnd::Px4Disconnected, "PX4 closed the link".into(), sim, counts),
            Some(Err(e)) if matches!(e.kind(), std::io::ErrorKind::ConnectionReset | std::io::ErrorKind::BrokenPipe | std::io::ErrorKind::ConnectionAborted) => {
                return finish(HilEnd::Px4Disconnected, format!("PX4 closed the link: {e}"), sim, counts);
            }
            Some(Err(e)) => return finish(HilEnd::LinkError, format!("the link to PX4 failed: {e}"), sim, counts),
            Some(Ok(n)) => {
                last_heard = Instant::now();
                counts.bytes_in += n as u64;
                let t_ns = sim.time_us() * 1000;
                let mut replies = Vec::new();
                for (d, raw) in frames_in.push(&chunk[..n]) {
                    record_mavlink(rec, t_ns, "px4", "simulator", d, raw)?;
                    let Decoded::Message(h, m) = d else { continue };
                    if let (false, 1, MavMessage::HEARTBEAT(hb)) = (hitl_checked, h.component_id, m) {
                        hitl_checked = true;
                        if !hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_HIL_ENABLED) {
                            return finish(HilEnd::NotInHitlMode, NOT_IN_HITL.into(), sim, counts);
                        }
                    }
                    replies.extend(sim.receive(m));
                }
                encode_recorded(&mut encoder, rec, t_ns, replies, &mut outbuf)?;
                if !outbuf.is_empty() {
                    if writer.write_all(&outbuf).await.is_err() {
                        return finish(HilEnd::Px4Disconnected, "the link to PX4 closed".into(), sim, counts);
                    }
                    counts.bytes_out += outbuf.len() as u64;
                }
            }
        }
    }
}

/// One line of PX4's console on `/px4/log`.
pub fn record_console(rec: &mut Recorder, t_ns: u64, line: &str) -> Result<()> {
    let level = if line.contains("ERROR") { 4 } else if line.contains("WARN") { 3 } else { 2 };
    rec.write(Topic::Px4Log, t_ns, &json!({ "timestamp": crate::record::stamp(t_ns), "level": level, "message": line, "name": "px4", "file": "", "line": 0 }))
}

/// The run's end as the record's last message.
pub fn record_end(rec: &mut Recorder, report: &HilReport) -> Result<()> {
    let t_ns = (report.sim_time_s * 1e9) as u64;
    rec.write(Topic::Events, t_ns, &json!({ "timestamp": crate::record::stamp(t_ns), "level": if report.end == HilEnd::DurationReached { 2 } else { 4 }, "message": report.detail, "name": "rig hil", "file": "", "line": 0 }))?;
    let cause = serde_json::to_value(report.end).unwrap_or_default();
    rec.write(Topic::RunEnd, t_ns, &json!({ "time_s": report.sim_time_s, "cause": cause, "detail": report.detail, "agent_exit_code": null, "frames_sent": 0, "frames_dropped": 0, "lockstep_timeouts": 0, "flight_wall_s": report.wall_s, "hil": report }))
}
