//! Starting and stopping PX4 SITL for the rig to simulate: the `px4` binary with the
//! `none_iris` model (PX4_SIM_MODEL, autostart 10016), its own working folder beside
//! the run's record, an instance number so that several run at once (PX4 connects to
//! the simulator port 4560 + instance), its console captured line by line.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use tokio::sync::mpsc::UnboundedSender;

use crate::error::{Error, Result};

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
}

/// PX4's working folder for a run recorded at `record`: `NAME-px4/` beside it.
pub fn working_dir(record: &Path) -> PathBuf {
    let stem = record.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_else(|| "run".into());
    record.with_file_name(format!("{stem}-px4"))
}

/// The `etc` folder of a PX4 build tree (`build/px4_sitl_default/bin/px4` next to
/// `build/px4_sitl_default/etc`), when there is one.
fn etc_of(bin: &Path) -> Option<PathBuf> {
    let etc = bin.parent()?.parent()?.join("etc");
    etc.is_dir().then_some(etc)
}

pub fn start(bin: &Path, instance: u16, working_dir: &Path, console: UnboundedSender<String>) -> Result<Px4Process> {
    std::fs::create_dir_all(working_dir).map_err(|e| Error::io(working_dir, e))?;
    let mut command = tokio::process::Command::new(bin);
    command.arg("-i").arg(instance.to_string());
    if let Some(etc) = etc_of(bin) {
        command.arg(etc);
    }
    command
        .current_dir(working_dir)
        .env("PX4_SIM_MODEL", "none_iris")
        .env("PX4_SYS_AUTOSTART", "10016")
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        // Its own process group, so that stopping it ends what it started too.
        .process_group(0)
        .kill_on_drop(true);
    let mut child = command.spawn().map_err(|e| Error::io(bin, e))?;
    let console = Some(crate::console::forward_lines(&mut child, console));
    let group = crate::process_group::ProcessGroup::of(&child);
    Ok(Px4Process { child, group, console, working_dir: working_dir.to_path_buf() })
}

/// How long PX4 that closed the link has to exit before the run's end is written
/// without its exit status: the socket's close and the process's exit race.
pub const EXIT_AFTER_CLOSE_GRACE: Duration = Duration::from_secs(5);
/// How long PX4 has to exit by itself once the rig closed the link (`rig hil` at its
/// duration) before it is stopped: a stand-in that ends with the link says its last
/// words; real PX4 SITL keeps running and is stopped after this.
pub const EXIT_AFTER_RIG_CLOSE_GRACE: Duration = Duration::from_secs(2);

impl Px4Process {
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
pub async fn start_connected(bin: &Path, instance: u16, working_dir: &Path, listener: &tokio::net::TcpListener, timeout: Duration, console: UnboundedSender<String>, cancel: &tokio_util::sync::CancellationToken) -> Started {
    let mut process = match start(bin, instance, working_dir, console) {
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
