//! The agent's lifecycle: its start (and its connection to the frame stream), its
//! stop by a step, its console lines on `/agent/log`, and its end with the run.

use std::time::Duration;

use tokio::sync::mpsc;
use vision_contract::stream::{End, EndReason};
use vision_contract::stream_io::FrameServer;

use super::super::end::{EndCause, Ending};
use super::super::log::Log;
use super::super::setup::FlightSetup;
use super::records::record_calibration;
use crate::error::{Error, Result};
use crate::process_group::ProcessGroup;
use crate::record::topics::{self, FlightProfile};
use crate::record::Topic;

/// An agent being ended gets this long after SIGTERM before its group is killed.
pub(super) const AGENT_STOP_GRACE: Duration = Duration::from_secs(2);
/// How long the agent's pipes may stay open after its group ended (a helper that left
/// the group) before its console is no longer read.
pub(super) const CONSOLE_DRAIN_TIMEOUT: Duration = Duration::from_secs(5);

/// The agent's process while it flies: its process group, its console's readers and
/// its frame stream.
pub(super) struct Agent {
    pub(super) child: tokio::process::Child,
    pub(super) group: ProcessGroup,
    pub(super) console: crate::console::Console,
    pub(super) frames: vision_contract::stream_io::FrameLink,
}

/// The agent's side of a flight: the frame server and the MAVLink port it is given, its
/// console's lines, and the agent flying now (a step may start it late, or stop it
/// mid-flight).
pub(super) struct AgentProcess {
    server: FrameServer,
    mavlink_port: u16,
    lines_tx: mpsc::UnboundedSender<String>,
    lines: mpsc::UnboundedReceiver<String>,
    pub(super) flying: Option<Agent>,
    /// Frames the stopped agents' links dropped, and the exit status of the last agent a
    /// step stopped.
    dropped_before: u64,
    pub(super) stopped_exit: Option<Option<i32>>,
}

/// The agent after its frame stream ended, still to exit or be ended.
pub(super) struct Exiting {
    pub(super) child: tokio::process::Child,
    pub(super) group: ProcessGroup,
    console: crate::console::Console,
}

impl Exiting {
    /// The agent's whole group is ended, its CPU seconds read first, and its console
    /// read to the end.
    pub(super) async fn end(self, profile: &mut FlightProfile) {
        let Exiting { mut child, group, console } = self;
        profile.agent_cpu_s = group.leader_cpu_s().or(profile.agent_cpu_s);
        group.stop(&mut child, AGENT_STOP_GRACE).await;
        console.drained(CONSOLE_DRAIN_TIMEOUT).await;
    }
}

impl AgentProcess {
    /// The frame server the agent will connect to; MAVLink to the router's `mavlink_port`.
    pub(super) async fn bind(mavlink_port: u16) -> Result<Self> {
        let server = FrameServer::bind(&"tcp://127.0.0.1:0".parse().map_err(Error::Render)?).await?;
        let (lines_tx, lines) = mpsc::unbounded_channel::<String>();
        Ok(AgentProcess { server, mavlink_port, lines_tx, lines, flying: None, dropped_before: 0, stopped_exit: None })
    }

    /// Starts the agent at `t_ns` (`start_agent`); how the flight ends when it does not
    /// fly.
    pub(super) async fn start(&mut self, setup: &FlightSetup, log: &mut Log<'_>, t_ns: u64) -> Result<Option<Ending>> {
        match start_agent(setup, &self.server, self.mavlink_port, &self.lines_tx, &mut self.lines, log, t_ns).await? {
            Ok(agent) => {
                self.flying = Some(agent);
                Ok(None)
            }
            Err(ending) => Ok(Some(ending)),
        }
    }

    /// Step `step` (from 0) stopped the agent: its frame link's drops counted, its CPU
    /// seconds read, it is ended, its last lines recorded, its exit kept for the run's
    /// end.
    pub(super) async fn stop_by_step(&mut self, stopped: Agent, step: usize, log: &mut Log<'_>, profile: &mut FlightProfile, t_ns: u64) -> Result<()> {
        let Agent { mut child, group, console, frames } = stopped;
        self.dropped_before += frames.dropped();
        profile.agent_cpu_s = group.leader_cpu_s().or(profile.agent_cpu_s);
        // Signalled, not told the run is over: it is stopped as a crash
        // or a kill would stop it, mid-flight.
        group.stop(&mut child, AGENT_STOP_GRACE).await;
        console.drained(CONSOLE_DRAIN_TIMEOUT).await;
        self.record_lines(log, t_ns)?;
        drop(frames);
        let code = child.try_wait().ok().flatten().and_then(|s| s.code());
        let how = code.map_or_else(|| "killed by a signal".to_string(), |c| format!("exit status {c}"));
        log.event(t_ns, 3, &format!("step {} stopped the agent ({how}); the run goes on with the steps", step + 1))?;
        self.stopped_exit = Some(code);
        Ok(())
    }

    /// The CPU seconds of the agent flying now.
    pub(super) fn cpu_s(&self) -> Option<f64> {
        self.flying.as_ref().and_then(|a| a.group.leader_cpu_s())
    }

    /// Whether the agent flying now has exited.
    pub(super) fn exited(&mut self) -> bool {
        self.flying.as_mut().is_some_and(|a| a.child.try_wait().ok().flatten().is_some())
    }

    /// The agent flying at the end hears that the run is over. The frames its link and
    /// the stopped agents' links dropped (`gone_at_end`: the frame offered when it had
    /// closed its side, which never existed for it, is not one), and what is left of it.
    pub(super) async fn tell_the_run_is_over(&mut self, gone_at_end: bool) -> (u64, Option<Exiting>) {
        let mut dropped = self.dropped_before;
        let mut last = None;
        if let Some(Agent { child, group, console, frames }) = self.flying.take() {
            dropped += frames.dropped() - gone_at_end as u64;
            frames.end(&End { reason: EndReason::Finished, message: "the run is over".into() }).await;
            last = Some(Exiting { child, group, console });
        }
        (dropped, last)
    }

    /// The agent's console lines so far, on `/agent/log`.
    pub(super) fn record_lines(&mut self, log: &mut Log, t_ns: u64) -> Result<()> {
        record_lines(log, &mut self.lines, t_ns)
    }
}

/// The agent's console lines so far, on `/agent/log`.
fn record_lines(log: &mut Log, lines: &mut mpsc::UnboundedReceiver<String>, t_ns: u64) -> Result<()> {
    while let Ok(line) = lines.try_recv() {
        let line = crate::console::strip_ansi(&line);
        log.rec.write(Topic::AgentLog, t_ns, &topics::Log::line(t_ns, log_level(&line), "agent", line))?;
    }
    Ok(())
}

/// Starts the agent at `t_ns` and waits for it to connect to the frame stream; how the
/// flight ends when it does not (it could not start, exited first, or never connected).
async fn start_agent(setup: &FlightSetup, server: &FrameServer, mavlink_port: u16, lines_tx: &mpsc::UnboundedSender<String>, lines: &mut mpsc::UnboundedReceiver<String>, log: &mut Log<'_>, t_ns: u64) -> Result<std::result::Result<Agent, Ending>> {
    let (program, args) = setup.agent_command.split_first().ok_or_else(|| Error::Render("no agent command".into()))?;
    let mut command = tokio::process::Command::new(program);
    command
        .args(args)
        .arg("--mavlink")
        .arg(format!("udpout:127.0.0.1:{mavlink_port}"))
        .arg("--camera")
        .arg(server.endpoint.to_string())
        .arg("--pad")
        .arg(&setup.layout_path)
        .arg("--camera-model")
        .arg(&setup.camera_path)
        .env("NO_COLOR", "1")
        .stdin(std::process::Stdio::null())
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped())
        // Its own process group: ending the agent ends the helpers it started too.
        .process_group(0)
        .kill_on_drop(true);
    if let Some(config) = &setup.agent_config {
        command.arg("--config").arg(config);
    }
    log.event(t_ns, 2, &format!("starting the agent: {}", setup.agent_command.iter().map(|a| a.to_string_lossy()).collect::<Vec<_>>().join(" ")))?;
    let mut child = match command.spawn() {
        Ok(c) => c,
        Err(e) => {
            let detail = format!("the agent could not start: {}: {e}", program.to_string_lossy());
            log.event(t_ns, 4, &detail)?;
            return Ok(Err((EndCause::AgentCrashed, detail, None)));
        }
    };
    let group = ProcessGroup::of(&child);
    let console = crate::console::forward_lines(&mut child, lines_tx.clone());
    let frames = tokio::select! {
        r = tokio::time::timeout(Duration::from_secs(10), server.accept()) => match r {
            Ok(Ok(link)) => link,
            Ok(Err(e)) => {
                group.stop(&mut child, AGENT_STOP_GRACE).await;
                console.drained(CONSOLE_DRAIN_TIMEOUT).await;
                return Err(e.into());
            }
            Err(_) => {
                group.stop(&mut child, AGENT_STOP_GRACE).await;
                console.drained(CONSOLE_DRAIN_TIMEOUT).await;
                record_lines(log, lines, t_ns)?;
                let detail = "the agent never connected to the frame stream within 10 s".to_string();
                log.event(t_ns, 4, &detail)?;
                return Ok(Err((EndCause::AgentHung, detail, None)));
            }
        },
        status = child.wait() => {
            group.stop(&mut child, AGENT_STOP_GRACE).await;
            console.drained(CONSOLE_DRAIN_TIMEOUT).await;
            record_lines(log, lines, t_ns)?;
            let code = status.ok().and_then(|s| s.code());
            let detail = format!("the agent exited before connecting (status {code:?})");
            log.event(t_ns, 4, &detail)?;
            let cause = if code.is_some() { EndCause::AgentFailed } else { EndCause::AgentCrashed };
            return Ok(Err((cause, detail, code)));
        }
    };
    log.event(t_ns, 2, "the agent connected to the frame stream")?;
    record_calibration(log, t_ns, &setup.camera)?;
    Ok(Ok(Agent { child, group, console, frames }))
}

fn log_level(line: &str) -> u8 {
    if line.contains("ERROR") || line.contains("panicked") {
        4
    } else if line.contains("WARN") {
        3
    } else if line.contains("DEBUG") || line.contains("TRACE") {
        1
    } else {
        2
    }
}
