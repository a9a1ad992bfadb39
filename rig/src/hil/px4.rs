//! Starting and stopping PX4 SITL for the rig to simulate: the `px4` binary with the
//! `none_iris` model (PX4_SIM_MODEL, autostart 10016), its own working folder beside
//! the run's record, an instance number so that several run at once (PX4 connects to
//! the simulator port 4560 + instance), its console captured line by line.
//!
//! PX4 runs without its `pxh>` shell (`-d`), and with the rig's own `px4-rc.mavlink`
//! first in its PATH (rcS sources that file by name, and PX4 documents the PATH as the
//! place for an instance's own MAVLink links): only the API link starts. PX4's GCS
//! link (sending to 14550), payload link (14030 + i) and gimbal link (13280 + i) would
//! reach programs and other runs on this machine; nobody in a run reads them (the rig
//! forwards the API link to a GCS itself). The uXRCE-DDS client is pointed at a port
//! the rig holds (PX4_UXRCE_DDS_PORT) and stopped: it would talk to any DDS agent on
//! 8888, shared by every instance.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use tokio::sync::mpsc::UnboundedSender;

use crate::error::{Error, Result};

/// The highest PX4 instance: PX4 makes instance N MAVLink system N + 1, and its
/// MAV_SYS_ID stops at 250.
pub const MAX_INSTANCE: u16 = 249;

/// PX4 SITL's ports, each plus the instance: the simulator port it connects to, where
/// its offboard link sends and where it binds, where its GCS link binds.
pub const SIMULATOR_PORT: u16 = 4560;
pub const OFFBOARD_PEER_PORT: u16 = 14540;
pub const OFFBOARD_LOCAL_PORT: u16 = 14580;
pub const GCS_LOCAL_PORT: u16 = 18570;

pub fn localhost(port: u16) -> std::net::SocketAddr {
    std::net::SocketAddr::from(([127, 0, 0, 1], port))
}

pub struct Px4Process {
    pub child: tokio::process::Child,
    group: crate::process_group::ProcessGroup,
    console: Option<crate::console::Console>,
    pub working_dir: PathBuf,
    /// Where PX4's uXRCE-DDS client was told to send, held for PX4's lifetime so that
    /// no other program listens there.
    _dds_sink: std::net::UdpSocket,
}

/// The folder in PX4's working folder that goes first in its PATH.
const RC_OVERLAY_DIR: &str = "rig-rc";

/// The rig's `px4-rc.mavlink`: PX4 v1.16's API link, as PX4's own file starts it (for
/// every instance, where PX4's own sends to 14549 from instance 10 on), and nothing
/// else.
const RC_MAVLINK: &str = "#!/bin/sh
# Written by landing-rig for this run, in place of PX4's px4-rc.mavlink: the API link
# only. No GCS, payload or gimbal link (they send to ports shared with other runs and
# programs), and no uXRCE-DDS client.
# shellcheck disable=SC2154
mavlink start -x -u $((14580+px4_instance)) -r 4000000 -f -m onboard -o $((14540+px4_instance))
# The onboard mode's streams that nobody in a run reads (the agent reads HEARTBEAT,
# ATTITUDE, LOCAL_POSITION_NED, EXTENDED_SYS_STATE, PARAM_VALUE, COMMAND_ACK and
# STATUSTEXT; the scenario's steps GLOBAL_POSITION_INT; the low-rate rest stays for a
# ground station): about 180 messages a simulated second that PX4 need not build and
# send, nor the rig record and forward. MAV_CMD_SET_MESSAGE_INTERVAL turns any back on.
for stream in HIGHRES_IMU ATTITUDE_QUATERNION ODOMETRY ESC_INFO ESC_STATUS SERVO_OUTPUT_RAW_0 ATTITUDE_TARGET POSITION_TARGET_LOCAL_NED ALTITUDE DEBUG DEBUG_FLOAT_ARRAY DEBUG_VECT NAMED_VALUE_FLOAT
do
\tmavlink stream -r 0 -s $stream -u $((14580+px4_instance))
done
# In the background: the client is pinging its (absent) agent, and a stop waits for
# that to time out, about 6 s of PX4's time; in the foreground it held up the rest of
# rcS that long: the logger (the ULog missed the take-off) and PX4's answers to
# parameter requests (which wait for the script's end).
uxrce_dds_client stop &
";

/// Writes the rig's rc overlay into `working_dir`, setting `params` (name, value)
/// before the link starts; the folder to put first in PATH.
fn write_rc_overlay(working_dir: &Path, params: &[(&str, &str)]) -> Result<PathBuf> {
    let dir = working_dir.join(RC_OVERLAY_DIR);
    std::fs::create_dir_all(&dir).map_err(|e| Error::io(&dir, e))?;
    let file = dir.join("px4-rc.mavlink");
    let sets: String = params.iter().map(|(name, value)| format!("param set {name} {value}\n")).collect();
    let rc = RC_MAVLINK.replacen("mavlink start", &format!("{sets}mavlink start"), 1);
    std::fs::write(&file, rc).map_err(|e| Error::io(&file, e))?;
    Ok(dir)
}

/// PX4's working folder for a run recorded at `record`: `NAME-px4/` beside it.
pub fn working_dir(record: &Path) -> PathBuf {
    let stem = record.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
    record.with_file_name(format!("{stem}-px4"))
}

/// The ULog PX4's logger wrote in `working_dir` (`log/DATE/TIME.ulg`), the newest
/// when there are several (a folder reused by a rerun keeps its earlier logs).
pub fn find_ulog(working_dir: &Path) -> Option<PathBuf> {
    let days = std::fs::read_dir(working_dir.join("log")).ok()?;
    days.flatten()
        .filter_map(|day| std::fs::read_dir(day.path()).ok())
        .flat_map(|files| files.flatten().map(|f| f.path()))
        .filter(|p| p.extension().is_some_and(|e| e == "ulg"))
        // DATE/TIME names sort as the times they name.
        .max_by(|a, b| a.parent().cmp(&b.parent()).then(a.file_name().cmp(&b.file_name())))
}

/// The `etc` folder of a PX4 build tree (`build/px4_sitl_default/bin/px4` next to
/// `build/px4_sitl_default/etc`), when there is one.
fn etc_of(bin: &Path) -> Option<PathBuf> {
    let etc = bin.parent()?.parent()?.join("etc");
    etc.is_dir().then_some(etc)
}

/// Starts PX4 SITL, with `params` (name, value) set for this run.
pub fn start(bin: &Path, instance: u16, working_dir: &Path, params: &[(&str, &str)], console: UnboundedSender<String>) -> Result<Px4Process> {
    std::fs::create_dir_all(working_dir).map_err(|e| Error::io(working_dir, e))?;
    let overlay = write_rc_overlay(working_dir, params)?;
    let path = std::env::join_paths(std::iter::once(overlay).chain(std::env::var_os("PATH").map(|p| std::env::split_paths(&p).collect::<Vec<_>>()).unwrap_or_default()))
        .map_err(|e| Error::io(working_dir, std::io::Error::other(e)))?;
    let dds_sink = std::net::UdpSocket::bind(localhost(0)).map_err(|e| Error::io(working_dir, e))?;
    let dds_port = dds_sink.local_addr().map_err(|e| Error::io(working_dir, e))?.port();
    let mut command = tokio::process::Command::new(bin);
    // Daemon mode: no pxh> shell on the console.
    command.arg("-d").arg("-i").arg(instance.to_string());
    if let Some(etc) = etc_of(bin) {
        command.arg(etc);
    }
    command
        .current_dir(working_dir)
        .env("PX4_SIM_MODEL", "none_iris")
        .env("PX4_SYS_AUTOSTART", "10016")
        .env("PATH", path)
        .env("PX4_UXRCE_DDS_PORT", dds_port.to_string())
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        // Its own process group, so that stopping it ends what it started too.
        .process_group(0)
        .kill_on_drop(true);
    let mut child = command.spawn().map_err(|e| Error::io(bin, e))?;
    let console = Some(crate::console::forward_lines(&mut child, console));
    let group = crate::process_group::ProcessGroup::of(&child);
    Ok(Px4Process { child, group, console, working_dir: working_dir.to_path_buf(), _dds_sink: dds_sink })
}

/// How long PX4 that closed the link has to exit before the run's end is written
/// without its exit status: the socket's close and the process's exit race.
pub const EXIT_AFTER_CLOSE_GRACE: Duration = Duration::from_secs(5);
/// How long PX4 has to exit by itself once the rig closed the link (`rig hil` at its
/// duration) before it is stopped: a stand-in that ends with the link says its last
/// words; real PX4 SITL keeps running and is stopped after this.
pub const EXIT_AFTER_RIG_CLOSE_GRACE: Duration = Duration::from_secs(2);

impl Px4Process {
    /// CPU seconds PX4 (all its threads) has used since it started; None once reaped.
    pub fn cpu_s(&self) -> Option<f64> {
        self.group.leader_cpu_s()
    }

    /// Its exit status if it has exited, waiting up to `grace` for it to.
    pub async fn exit_status_within(&mut self, grace: Duration) -> Option<std::process::ExitStatus> {
        match self.child.try_wait() {
            Ok(Some(status)) => Some(status),
            Ok(None) if !grace.is_zero() => tokio::time::timeout(grace, self.child.wait()).await.ok().and_then(std::result::Result::ok),
            _ => None,
        }
    }

    /// Its process group: SIGTERM, then SIGKILL after 3 s; its console read to the end.
    pub async fn stop(&mut self) {
        self.group.stop(&mut self.child, Duration::from_secs(3)).await;
        if let Some(console) = self.console.take() {
            console.drained(Duration::from_secs(2)).await;
        }
    }
}

/// PX4 started and connected to the simulator port, or why not.
pub enum Started {
    Connected { process: Px4Process, stream: tokio::net::TcpStream },
    /// PX4 could not start, exited, or did not connect in time; or `cancel` fired.
    Failed { detail: String, interrupted: bool },
}

/// Starts PX4 and waits for it to connect to `listener` (within `timeout`, while it
/// runs, until `cancel`). PX4 that does not connect is stopped again.
#[allow(clippy::too_many_arguments)]
pub async fn start_connected(bin: &Path, instance: u16, working_dir: &Path, params: &[(&str, &str)], listener: &tokio::net::TcpListener, timeout: Duration, console: UnboundedSender<String>, cancel: &tokio_util::sync::CancellationToken) -> Started {
    let mut process = match start(bin, instance, working_dir, params, console) {
        Ok(p) => p,
        Err(e) => return Started::Failed { detail: format!("PX4 could not start: {e}"), interrupted: false },
    };
    let failed = tokio::select! {
        a = listener.accept() => match a {
            Ok((stream, _)) => {
                let _ = stream.set_nodelay(true);
                return Started::Connected { process, stream };
            }
            Err(e) => format!("the simulator port: {e}"),
        },
        status = process.child.wait() => format!("PX4 exited before it connected ({})", status.map_or("status unknown".into(), |s| s.to_string())),
        _ = tokio::time::sleep(timeout) => format!("PX4 did not connect to {} within {} s", listener.local_addr().map_or("the simulator port".into(), |a| a.to_string()), timeout.as_secs_f64()),
        _ = cancel.cancelled() => "interrupted (Ctrl-C or SIGTERM) before PX4 connected".into(),
    };
    process.stop().await;
    // Its last words reach the console channel.
    tokio::time::sleep(Duration::from_millis(50)).await;
    Started::Failed { detail: failed, interrupted: cancel.is_cancelled() }
}

/// A line of PX4's console as the record keeps it: the foxglove.Log level of PX4's
/// prefix (DEBUG 1, INFO 2, WARN 3, ERROR 4, PANIC 5; a line without one is INFO) and
/// the text without terminal escapes or `pxh>` prompts; None for a line with nothing
/// left.
pub fn console_line(raw: &str) -> Option<(u8, String)> {
    let clean = crate::console::strip_ansi(raw);
    let mut text = clean.trim_end();
    while let Some(rest) = text.trim_start().strip_prefix("pxh>") {
        text = rest;
    }
    let text = text.trim_start();
    if text.is_empty() {
        return None;
    }
    let word = text.split_whitespace().next().unwrap_or("");
    let level = match word {
        "DEBUG" => 1,
        "WARN" => 3,
        "ERROR" => 4,
        "PANIC" => 5,
        // rcS's own complaints ("Error: no autostart file found").
        _ if word.eq_ignore_ascii_case("error:") => 4,
        _ => 2,
    };
    Some((level, text.to_string()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn console_lines_keep_px4s_levels_and_lose_the_terminal() {
        // As PX4 v1.16.2 SITL writes them (colours, the prompt's line erase).
        let cases = [
            ("INFO  [commander] Ready for takeoff!", Some((2, "INFO  [commander] Ready for takeoff!"))),
            ("\u{1b}[0mINFO  [px4] startup script: /bin/sh etc/init.d-posix/rcS 1\u{1b}[0m", Some((2, "INFO  [px4] startup script: /bin/sh etc/init.d-posix/rcS 1"))),
            ("\u{1b}[33mWARN  [health_and_arming_checks] Preflight Fail: ekf2 missing data\u{1b}[0m", Some((3, "WARN  [health_and_arming_checks] Preflight Fail: ekf2 missing data"))),
            ("\u{1b}[31mERROR [simulator_mavlink] poll timeout 0, 111\u{1b}[0m", Some((4, "ERROR [simulator_mavlink] poll timeout 0, 111"))),
            ("\u{1b}[2K\u{1b}[0mpxh> \u{1b}[2K\u{1b}[0mINFO  [commander] Disarmed by landing", Some((2, "INFO  [commander] Disarmed by landing"))),
            ("PANIC [px4] out of memory", Some((5, "PANIC [px4] out of memory"))),
            ("DEBUG [mavlink] partner IP: 127.0.0.1", Some((1, "DEBUG [mavlink] partner IP: 127.0.0.1"))),
            ("Error: no autostart file found (etc/init.d-posix/airframes/1_*)", Some((4, "Error: no autostart file found (etc/init.d-posix/airframes/1_*)"))),
            ("env SYS_AUTOSTART: 10016\r", Some((2, "env SYS_AUTOSTART: 10016"))),
            ("pxh> ", None),
            ("\u{1b}[2K", None),
            ("", None),
        ];
        for (raw, want) in cases {
            let got = console_line(raw);
            assert_eq!(got.as_ref().map(|(l, t)| (*l, t.as_str())), want, "{raw:?}");
            if let Some((_, text)) = got {
                assert!(!text.contains('\u{1b}') && !text.contains("pxh>"), "{text:?}");
            }
        }
    }

    #[test]
    fn the_newest_ulog_of_the_working_folder_is_found() {
        let dir = tempfile::tempdir().expect("tempdir");
        assert_eq!(find_ulog(dir.path()), None, "no log folder");
        for file in ["log/2026-12-14/23_59_01.ulg", "log/2026-12-15/09_00_00.ulg", "log/2026-12-15/10_30_00.ulg", "log/2026-12-15/11_00_00.txt"] {
            let path = dir.path().join(file);
            std::fs::create_dir_all(path.parent().expect("parent")).expect("mkdir");
            std::fs::write(&path, b"ULog").expect("write");
        }
        assert_eq!(find_ulog(dir.path()), Some(dir.path().join("log/2026-12-15/10_30_00.ulg")));
    }

    #[test]
    fn the_rc_overlay_starts_only_the_api_link() {
        let dir = tempfile::tempdir().expect("tempdir");
        let overlay = write_rc_overlay(dir.path(), &[]).expect("written");
        let rc = std::fs::read_to_string(overlay.join("px4-rc.mavlink")).expect("read back");
        assert!(!rc.contains("param set"), "{rc}");
        let with = std::fs::read_to_string(write_rc_overlay(dir.path(), &[("SYS_FAILURE_EN", "1")]).expect("written").join("px4-rc.mavlink")).expect("read back");
        assert!(with.contains("param set SYS_FAILURE_EN 1\nmavlink start"), "{with}");
        let starts: Vec<&str> = rc.lines().filter(|l| l.starts_with("mavlink start")).collect();
        assert_eq!(starts.len(), 1, "{rc}");
        assert!(starts[0].contains("-u $((14580+px4_instance))") && starts[0].contains("-o $((14540+px4_instance))") && starts[0].contains("-m onboard"), "{rc}");
        assert!(!rc.contains("18570") && !rc.contains("14280") && !rc.contains("13030"), "{rc}");
        assert!(rc.contains("uxrce_dds_client stop &"), "{rc}");
        // The unread streams are off on the API link, those the agent and the steps
        // read are left alone.
        let off: Vec<&str> = rc.lines().find(|l| l.starts_with("for stream in")).expect("the streams turned off").split_whitespace().skip(3).collect();
        assert!(off.contains(&"HIGHRES_IMU") && off.contains(&"ODOMETRY"), "{rc}");
        for read in ["ATTITUDE", "LOCAL_POSITION_NED", "GLOBAL_POSITION_INT", "EXTENDED_SYS_STATE", "HEARTBEAT", "SYS_STATUS", "GPS_RAW_INT"] {
            assert!(!off.contains(&read), "{read} is read: {rc}");
        }
        assert!(rc.contains("mavlink stream -r 0 -s $stream -u $((14580+px4_instance))"), "{rc}");
    }
}
