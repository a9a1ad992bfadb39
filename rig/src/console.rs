//! The consoles of the processes the rig starts (the agent, PX4 SITL): stdout and
//! stderr, line by line, into one channel the flight loop drains at its own pace.

use tokio::io::AsyncBufReadExt;
use tokio::sync::mpsc::UnboundedSender;

/// Takes the child's piped stdout and stderr and sends their lines to `lines` until
/// both close.
pub fn forward_lines(child: &mut tokio::process::Child, lines: UnboundedSender<String>) {
    let streams = [child.stdout.take().map(|s| Box::new(s) as Box<dyn tokio::io::AsyncRead + Send + Unpin>), child.stderr.take().map(|s| Box::new(s) as Box<dyn tokio::io::AsyncRead + Send + Unpin>)];
    for stream in streams.into_iter().flatten() {
        let tx = lines.clone();
        tokio::spawn(async move {
            let mut reader = tokio::io::BufReader::new(stream).lines();
            while let Ok(Some(line)) = reader.next_line().await {
                if tx.send(line).is_err() {
                    return;
                }
            }
        });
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
