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

    /// CPU seconds (user and system, all its threads) the group's leader has used so
    /// far; None once it is reaped, or where /proc is not there.
    pub fn leader_cpu_s(self) -> Option<f64> {
        cpu_s(&format!("/proc/{}/stat", self.0?))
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

/// CPU seconds (user and system, all threads) this process has used so far.
pub fn own_cpu_s() -> Option<f64> {
    cpu_s("/proc/self/stat")
}

/// CPU seconds (user and system) of this process's children that have exited and been
/// waited for, so far.
pub fn waited_children_cpu_s() -> Option<f64> {
    stat_seconds("/proc/self/stat", 13)
}

/// utime + stime of a /proc/PID/stat file, in seconds.
fn cpu_s(stat_path: &str) -> Option<f64> {
    stat_seconds(stat_path, 11)
}

/// Two clock-tick fields of a /proc/PID/stat file from `first` on (counted after the
/// command name: 11 utime, 12 stime, 13 cutime, 14 cstime), summed, in seconds.
fn stat_seconds(stat_path: &str, first: usize) -> Option<f64> {
    let stat = std::fs::read_to_string(stat_path).ok()?;
    // The fields after the command name, which is in parentheses and may hold spaces.
    let fields: Vec<&str> = stat.get(stat.rfind(')')? + 2..)?.split_whitespace().collect();
    let ticks: u64 = fields.get(first)?.parse::<u64>().ok()? + fields.get(first + 1)?.parse::<u64>().ok()?;
    let per_s = nix::unistd::sysconf(nix::unistd::SysconfVar::CLK_TCK).ok()??;
    Some(ticks as f64 / per_s as f64)
}

#[cfg(test)]
mod tests {
    #[test]
    fn own_cpu_time_counts_the_work_done() {
        // Busy until /proc says a tenth of a second more was used (however loaded the
        // machine is), within a generous wall-clock bound.
        let before = super::own_cpu_s().expect("/proc/self/stat");
        let deadline = std::time::Instant::now() + std::time::Duration::from_secs(60);
        let mut x = 0u64;
        let mut now = before;
        while now < before + 0.1 && std::time::Instant::now() < deadline {
            for _ in 0..100_000 {
                x = x.wrapping_mul(6364136223846793005).wrapping_add(1);
            }
            now = super::own_cpu_s().expect("/proc/self/stat");
        }
        std::hint::black_box(x);
        assert!(now >= before + 0.1, "CPU time {before} s -> {now} s after a minute of work");
    }
}
