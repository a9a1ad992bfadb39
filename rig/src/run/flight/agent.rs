//! The agent's lifecycle: its start (and its connection to the frame stream), its
//! console lines on `/agent/log`.

use std::time::Duration;

use tokio::sync::mpsc;
use vision_contract::stream_io::FrameServer;

use super::super::end::{EndCause, Ending};
use super::super::log::Log;
use super::super::setup::FlightSetup;
use super::records::record_calibration;
use crate::error::{Error, Result};
use crate::process_group::ProcessGroup;
use crate::record::topics;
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

/// The agent's console lines so far, on `/agent/log`.
pub(super) fn record_lines(log: &mut Log, lines: &mut mpsc::UnboundedReceiver<String>, t_ns: u64) -> Result<()> {
    while let Ok(line) = lines.try_recv() {
        let line = crate::console::strip_ansi(&line);
        log.rec.write(Topic::AgentLog, t_ns, &topics::Log::line(t_ns, log_level(&line), "agent", line))?;
    }
    Ok(())
}

/// Starts the agent at `t_ns` and waits for it to connect to the frame stream; how the
/// flight ends when it does not (it could not start, exited first, or never connected).
pub(super) async fn start_agent(setup: &FlightSetup, server: &FrameServer, mavlink_port: u16, lines_tx: &mpsc::UnboundedSender<String>, lines: &mut mpsc::UnboundedReceiver<String>, log: &mut Log<'_>, t_ns: u64) -> Result<std::result::Result<Agent, Ending>> {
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
