//! Starting and stopping PX4 SITL for the rig to simulate: the `px4` binary with the
//! `none_iris` model (PX4_SIM_MODEL, autostart 10016), its own working folder beside
//! the run's record, an instance number so that several run at once (PX4 connects to
//! the simulator port 4560 + instance), its console captured line by line.

use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::time::Duration;

use tokio::sync::mpsc::UnboundedSender;

use crate::error::{Error, Result};

pub struct Px4Process {
    pub child: tokio::process::Child,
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
        .kill_on_drop(true);
    let mut child = command.spawn().map_err(|e| Error::io(bin, e))?;
    crate::console::forward_lines(&mut child, console);
    Ok(Px4Process { child, working_dir: working_dir.to_path_buf() })
}

impl Px4Process {
    /// SIGTERM, then SIGKILL after 3 s.
    pub async fn stop(&mut self) {
        if let Ok(Some(_)) = self.child.try_wait() {
            return;
        }
        if let Some(pid) = self.child.id() {
            let _ = std::process::Command::new("kill").arg("-TERM").arg(pid.to_string()).status();
        }
        if tokio::time::timeout(Duration::from_secs(3), self.child.wait()).await.is_err() {
            let _ = self.child.kill().await;
        }
    }
}
