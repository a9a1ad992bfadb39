//! Ending a process the rig started together with whatever it started: the child is
//! spawned as the leader of its own process group (`process_group(0)`), and the group
//! is signalled, so helpers it forked are not left behind.

use std::time::Duration;

use nix::sys::signal::{killpg, Signal};
use nix::unistd::Pid;

/// The process group of a child spawned with `process_group(0)`, taken at spawn: the
/// child's pid is gone from `Child` once it is reaped, its helpers may not be.
#[derive(Debug, Clone, Copy)]
pub struct ProcessGroup(Option<Pid>);

impl ProcessGroup {
    pub fn of(child: &tokio::process::Child) -> Self {
        Self(child.id().and_then(|p| i32::try_from(p).ok()).map(Pid::from_raw))
    }

    fn signal(self, signal: Signal) {
        if let Some(pgid) = self.0 {
            // ESRCH (the whole group is gone already) is the outcome wanted.
            let _ = killpg(pgid, signal);
        }
    }

    /// SIGTERM to the group; SIGKILL to it after `grace` if the leader has not exited
    /// by then; then a last SIGKILL for members that outlived their leader. The leader
    /// is reaped.
    pub async fn stop(self, leader: &mut tokio::process::Child, grace: Duration) {
        self.signal(Signal::SIGTERM);
        if tokio::time::timeout(grace, leader.wait()).await.is_err() {
            self.signal(Signal::SIGKILL);
            let _ = leader.wait().await;
        }
        self.signal(Signal::SIGKILL);
    }
}
