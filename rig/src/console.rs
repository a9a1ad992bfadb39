//! The consoles of the processes the rig starts (the agent, PX4 SITL): stdout and
//! stderr, line by line, into one channel the flight loop drains at its own pace.
//!
//! The pipes are read as bytes: a process may write anything, and invalid UTF-8 is
//! replaced (U+FFFD) rather than ending the read. A pipe is read to its end whatever
//! it carries, even once nobody takes the lines any more: a pipe closed early turns
//! the process's next write into EPIPE (a Rust program panics on it, exit 101).

use std::time::Duration;

use tokio::io::{AsyncBufReadExt, AsyncRead};
use tokio::sync::mpsc::UnboundedSender;
use tokio::task::JoinHandle;

/// A line longer than this is cut into pieces of this size: a process that writes
/// without newlines does not grow the rig's memory without bound.
pub const MAX_LINE_BYTES: usize = 64 * 1024;

/// The tasks reading a child's stdout and stderr; they end at the pipes' ends.
#[must_use = "await `drained` so that the last lines are read and the tasks end"]
pub struct Console {
    readers: Vec<JoinHandle<()>>,
}

/// Takes the child's piped stdout and stderr and sends their lines to `lines` until
/// both close.
pub fn forward_lines(child: &mut tokio::process::Child, lines: UnboundedSender<String>) -> Console {
    let stdout = child.stdout.take().map(|s| Box::new(s) as Box<dyn AsyncRead + Send + Unpin>);
    let stderr = child.stderr.take().map(|s| Box::new(s) as Box<dyn AsyncRead + Send + Unpin>);
    let readers = [stdout, stderr].into_iter().flatten().map(|stream| tokio::spawn(read_lines(stream, lines.clone()))).collect();
    Console { readers }
}

impl Console {
    /// Waits up to `timeout` for both pipes to reach their end (every process holding
    /// them has exited), so the process's last lines are in the channel; a pipe still
    /// held open after that (a helper that left the process group) is abandoned.
    pub async fn drained(self, timeout: Duration) {
        let deadline = tokio::time::Instant::now() + timeout;
        for reader in self.readers {
            let abort = reader.abort_handle();
            if tokio::time::timeout_at(deadline, reader).await.is_err() {
                abort.abort();
            }
        }
    }
}

async fn read_lines(stream: Box<dyn AsyncRead + Send + Unpin>, lines: UnboundedSender<String>) {
    let mut reader = tokio::io::BufReader::new(stream);
    let mut line = Vec::new();
    loop {
        let chunk = match reader.fill_buf().await {
            Ok([]) => break,
            Ok(chunk) => chunk,
            Err(e) if e.kind() == std::io::ErrorKind::Interrupted => continue,
            Err(_) => break,
        };
        let room = MAX_LINE_BYTES - line.len();
        let (taken, complete) = match chunk.iter().take(room).position(|&b| b == b'\n') {
            Some(newline) => (newline + 1, true),
            None => (chunk.len().min(room), line.len() + chunk.len() >= MAX_LINE_BYTES),
        };
        line.extend_from_slice(&chunk[..taken]);
        reader.consume(taken);
        if complete {
            send(&lines, &mut line);
        }
    }
    if !line.is_empty() {
        send(&lines, &mut line);
    }
}

/// One line without its line ending, invalid UTF-8 replaced. Nobody listening any
/// more is no reason to stop reading (see the module's note).
fn send(lines: &UnboundedSender<String>, line: &mut Vec<u8>) {
    let text = line.strip_suffix(b"\n").unwrap_or(line);
    let text = text.strip_suffix(b"\r").unwrap_or(text);
    let _ = lines.send(String::from_utf8_lossy(text).into_owned());
    line.clear();
}

#[cfg(test)]
mod tests {
    use super::*;

    async fn lines_of(script: &str) -> Vec<String> {
        let mut child = tokio::process::Command::new("sh").arg("-c").arg(script).stdout(std::process::Stdio::piped()).stderr(std::process::Stdio::null()).spawn().expect("sh");
        let (tx, mut rx) = tokio::sync::mpsc::unbounded_channel();
        let console = forward_lines(&mut child, tx);
        child.wait().await.expect("wait");
        console.drained(Duration::from_secs(30)).await;
        std::iter::from_fn(|| rx.try_recv().ok()).collect()
    }

    #[tokio::test]
    async fn invalid_utf8_is_replaced_and_the_lines_after_it_still_come() {
        let lines = lines_of(r"printf 'ok\nbad \377\376 byte\r\nafter\nno newline at the end'").await;
        assert_eq!(lines, ["ok", "bad \u{fffd}\u{fffd} byte", "after", "no newline at the end"]);
    }

    #[tokio::test]
    async fn a_long_line_comes_in_pieces() {
        let lines = lines_of(&format!("head -c {} /dev/zero | tr '\\0' x; echo; echo next", MAX_LINE_BYTES + 10)).await;
        assert_eq!(lines.iter().map(String::len).collect::<Vec<_>>(), [MAX_LINE_BYTES, 10, 4]);
        assert_eq!(lines[2], "next");
    }

    #[tokio::test]
    async fn the_pipe_is_read_to_its_end_when_nobody_takes_the_lines() {
        let mut child = tokio::process::Command::new("sh")
            .arg("-c")
            .arg("printf 'bad \\377\\n'; i=0; while [ $i -lt 30000 ]; do echo line $i; i=$((i+1)); done; echo done")
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("sh");
        let (tx, rx) = tokio::sync::mpsc::unbounded_channel();
        drop(rx);
        let console = forward_lines(&mut child, tx);
        // Exit 0: no write failed. 300 kB is more than a pipe holds, so sh writes while
        // the rig reads; a pipe closed early would kill it with SIGPIPE.
        assert!(child.wait().await.expect("wait").success());
        console.drained(Duration::from_secs(30)).await;
    }
}

/// Drops terminal escape sequences (colours, `ESC[2K` line erases) and carriage
/// returns from a console line.
pub fn strip_ansi(line: &str) -> String {
    let mut out = String::with_capacity(line.len());
    let mut chars = line.chars();
    while let Some(c) = chars.next() {
        if c == '\u{1b}' {
            for d in chars.by_ref() {
                if d.is_ascii_alphabetic() {
                    break;
                }
            }
        } else if c != '\r' {
            out.push(c);
        }
    }
    out
}
