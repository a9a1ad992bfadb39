//! Runs a target's cases: in-process (a worker) with each case under catch_unwind, and
//! supervised from a parent that restarts the worker after an abort (which no
//! catch_unwind can stop) and names the case that died.

use std::io::{BufRead, BufReader, Read, Write};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::mpsc;
use std::sync::Mutex;
use std::time::{Duration, Instant};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::targets::{self, Target};

/// Where the cases come from: generated from a seed, or files (the corpus, or inputs to
/// reproduce).
#[derive(Debug, Clone)]
pub enum Source {
    Generated { seed: u64, start: u64, end: u64 },
    Files(Vec<PathBuf>),
}

impl Source {
    pub fn len(&self) -> u64 {
        match self {
            Source::Generated { start, end, .. } => end - start,
            Source::Files(files) => files.len() as u64,
        }
    }

    /// The input of case `index` (an absolute case number for generated cases, a
    /// position in the list for files).
    pub fn input(&self, target: &mut dyn Target, index: u64) -> std::io::Result<Vec<u8>> {
        match self {
            Source::Generated { seed, .. } => Ok(target.generate(&mut case_rng(*seed, index))),
            Source::Files(files) => std::fs::read(&files[index as usize]),
        }
    }

    fn indices(&self) -> std::ops::Range<u64> {
        match self {
            Source::Generated { start, end, .. } => *start..*end,
            Source::Files(files) => 0..files.len() as u64,
        }
    }

    fn describe(&self, index: u64) -> String {
        match self {
            Source::Generated { seed, .. } => format!("seed {seed} case {index}"),
            Source::Files(files) => files[index as usize].display().to_string(),
        }
    }
}

/// Every case has its own generator, so case N is the same whatever ran before it.
pub fn case_rng(seed: u64, index: u64) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&index.to_le_bytes());
    ChaCha8Rng::from_seed(key)
}

/// The case being run, for the abort handler.
static CURRENT_CASE: AtomicU64 = AtomicU64::new(u64::MAX);
/// The last panic's message and place, kept by the hook (the default hook would print
/// every caught panic).
static LAST_PANIC: Mutex<Option<String>> = Mutex::new(None);

const DIED_PREFIX: &str = "rig-fuzz: died in case ";

extern "C" fn on_fatal_signal(signal: libc::c_int) {
    // Only async-signal-safe calls: format the number by hand and write(2) it.
    let mut buf = [0u8; 64];
    let prefix = DIED_PREFIX.as_bytes();
    buf[..prefix.len()].copy_from_slice(prefix);
    let mut n = prefix.len();
    let case = CURRENT_CASE.load(Ordering::SeqCst);
    let mut digits = [0u8; 20];
    let mut d = 0;
    let mut v = case;
    loop {
        digits[d] = b'0' + (v % 10) as u8;
        d += 1;
        v /= 10;
        if v == 0 {
            break;
        }
    }
    while d > 0 {
        d -= 1;
        buf[n] = digits[d];
        n += 1;
    }
    buf[n] = b'\n';
    n += 1;
    unsafe {
        libc::write(2, buf.as_ptr().cast(), n);
        // SA_RESETHAND restored the default action: die of the same signal.
        libc::raise(signal);
    }
}

fn install_abort_handler() {
    // SIGSEGV is left to Rust's own handler (it reports a stack overflow, then aborts,
    // which lands here).
    for signal in [libc::SIGABRT, libc::SIGBUS, libc::SIGILL, libc::SIGFPE] {
        unsafe {
            let mut action: libc::sigaction = std::mem::zeroed();
            action.sa_sigaction = on_fatal_signal as *const () as usize;
            action.sa_flags = libc::SA_RESETHAND;
            libc::sigemptyset(&mut action.sa_mask);
            libc::sigaction(signal, &action, std::ptr::null_mut());
        }
    }
}

/// Caps the worker's address space, so a huge allocation fails (an abort we see)
/// instead of swapping a shared machine to a halt.
pub fn limit_memory(mb: u64) {
    let bytes = mb << 20;
    let limit = libc::rlimit { rlim_cur: bytes, rlim_max: bytes };
    unsafe {
        libc::setrlimit(libc::RLIMIT_AS, &limit);
    }
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    payload.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| payload.downcast_ref::<String>().cloned()).unwrap_or_else(|| "a panic without a message".into())
}

fn finding_path(findings: &Path, target: &str, kind: &str, source: &Source, index: u64) -> PathBuf {
    let name = match source {
        Source::Generated { seed, .. } => format!("{kind}-seed{seed}-case{index}"),
        Source::Files(files) => format!("{kind}-{}", files[index as usize].file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default()),
    };
    findings.join(target).join(name)
}

fn save_finding(path: &Path, input: &[u8], note: &str) {
    if let Some(dir) = path.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    let _ = std::fs::write(path, input);
    let _ = std::fs::write(path.with_extension("txt"), note);
}

/// The worker: runs the cases in this process and reports on stdout, one line each:
/// `progress N` now and then, `panic N MESSAGE` for each panic, `done N` at the end.
pub fn work(target_name: &str, source: &Source, findings: &Path, memory_mb: u64) -> anyhow::Result<()> {
    install_abort_handler();
    limit_memory(memory_mb);
    std::panic::set_hook(Box::new(|info| {
        let place = info.location().map(|l| format!(" at {}:{}", l.file(), l.line())).unwrap_or_default();
        let message = panic_message(info.payload());
        if let Ok(mut last) = LAST_PANIC.lock() {
            *last = Some(format!("{message}{place}"));
        }
    }));
    let mut target = targets::make(target_name)?;
    let stdout = std::io::stdout();
    let mut out = stdout.lock();
    let mut last_report = Instant::now();
    for index in source.indices() {
        let input = match source.input(target.as_mut(), index) {
            Ok(input) => input,
            Err(e) => anyhow::bail!("{}: {e}", source.describe(index)),
        };
        CURRENT_CASE.store(index, Ordering::SeqCst);
        if let Err(payload) = catch_unwind(AssertUnwindSafe(|| target.run(&input))) {
            let message = LAST_PANIC.lock().ok().and_then(|mut m| m.take()).unwrap_or_else(|| panic_message(payload.as_ref()));
            let message = message.replace('\n', " ");
            let path = finding_path(findings, target_name, "panic", source, index);
            save_finding(&path, &input, &format!("{}: panicked: {message}\n", source.describe(index)));
            writeln!(out, "panic {index} {message} (input: {})", path.display())?;
            out.flush()?;
        }
        if last_report.elapsed() > Duration::from_millis(500) {
            writeln!(out, "progress {index}")?;
            out.flush()?;
            last_report = Instant::now();
        }
    }
    writeln!(out, "done {}", source.len())?;
    out.flush()?;
    Ok(())
}

#[derive(Debug, Clone, Default, serde::Serialize)]
pub struct Figures {
    pub target: String,
    pub cases: u64,
    pub seconds: f64,
    pub cases_per_s: f64,
    pub panics: u64,
    pub aborts: u64,
    pub hangs: u64,
    /// Every failure: what died or panicked, and where its input was written.
    pub failures: Vec<String>,
}

impl Figures {
    pub fn clean(&self) -> bool {
        self.panics == 0 && self.aborts == 0 && self.hangs == 0
    }
}

pub struct Supervision {
    pub findings: PathBuf,
    pub memory_mb: u64,
    /// A worker silent for this long is hung.
    pub hang_after: Duration,
    /// After this many aborts a target stops (each one costs a new process).
    pub max_aborts: u64,
    pub quiet: bool,
}

enum Line {
    Out(String),
    Closed,
}

/// Runs `source`'s cases of `target_name` in worker processes, restarting after each
/// death, and adds up what they found.
pub fn supervise(target_name: &str, source: &Source, how: &Supervision) -> anyhow::Result<Figures> {
    let exe = std::env::current_exe()?;
    let started = Instant::now();
    let mut figures = Figures { target: target_name.to_string(), ..Default::default() };
    let mut regenerate: Option<Box<dyn Target>> = None;
    let (first, last) = match source {
        Source::Generated { start, end, .. } => (*start, *end),
        Source::Files(files) => (0, files.len() as u64),
    };
    let mut next = first;
    let mut last_seen = first;
    while next < last {
        let mut cmd = Command::new(&exe);
        cmd.arg("worker").arg(target_name).arg("--findings").arg(&how.findings).arg("--memory-mb").arg(how.memory_mb.to_string());
        match source {
            Source::Generated { seed, .. } => {
                cmd.arg("--seed").arg(seed.to_string()).arg("--start").arg(next.to_string()).arg("--end").arg(last.to_string());
            }
            Source::Files(files) => {
                cmd.arg("--files");
                cmd.args(&files[next as usize..]);
            }
        }
        // The worker's files go in a folder of its own, removed (when `scratch` drops)
        // after the worker exits, even if it aborted.
        let scratch = targets::scratch_dir()?;
        cmd.env(targets::SCRATCH_ENV, scratch.path());
        let mut child = cmd.stdin(Stdio::null()).stdout(Stdio::piped()).stderr(Stdio::piped()).spawn()?;
        let (tx, rx) = mpsc::channel();
        let stdout = child.stdout.take().expect("piped");
        let reader = std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines() {
                let Ok(line) = line else { break };
                if tx.send(Line::Out(line)).is_err() {
                    break;
                }
            }
            let _ = tx.send(Line::Closed);
        });
        let mut stderr = child.stderr.take().expect("piped");
        let stderr_reader = std::thread::spawn(move || {
            let mut text = Vec::new();
            let _ = stderr.read_to_end(&mut text);
            String::from_utf8_lossy(&text).into_owned()
        });
        let mut done = false;
        let mut hung = false;
        last_seen = next;
        loop {
            match rx.recv_timeout(how.hang_after) {
                Ok(Line::Out(line)) => {
                    let (word, rest) = line.split_once(' ').unwrap_or((line.as_str(), ""));
                    match word {
                        "progress" => {
                            last_seen = rest.parse().unwrap_or(last_seen);
                            if !how.quiet {
                                eprint!("\r{target_name}: {} of {} cases", last_seen + 1 - first, last - first);
                            }
                        }
                        "panic" => {
                            figures.panics += 1;
                            if !how.quiet {
                                eprintln!("\r{target_name}: PANIC in case {rest}");
                            }
                            figures.failures.push(format!("panic in case {rest}"));
                        }
                        "done" => done = true,
                        _ => {}
                    }
                }
                Ok(Line::Closed) => break,
                Err(_) => {
                    hung = true;
                    let _ = child.kill();
                    break;
                }
            }
        }
        let status = child.wait()?;
        drop(scratch);
        let _ = reader.join();
        let stderr_text = stderr_reader.join().unwrap_or_default();
        if done && status.success() {
            break;
        }
        if hung {
            figures.hangs += 1;
            let note = format!("no progress for {:?} after case {last_seen}: a hang (or a machine far too loaded) in the cases after it", how.hang_after);
            if !how.quiet {
                eprintln!("\r{target_name}: HANG: {note}");
            }
            figures.failures.push(note);
            break;
        }
        // The worker died: the abort handler named the case.
        let died_at = stderr_text.lines().rev().find_map(|l| l.strip_prefix(DIED_PREFIX)).and_then(|n| n.trim().parse::<u64>().ok());
        let tail: String = stderr_text.lines().rev().take(40).collect::<Vec<_>>().into_iter().rev().collect::<Vec<_>>().join("\n");
        // The line that says why: an allocation, a stack overflow, a panic in a panic.
        let cause = stderr_text
            .lines()
            .find(|l| ["memory allocation", "overflowed its stack", "panicked", "fatal runtime error", "abort"].iter().any(|m| l.contains(m)) && !l.starts_with(DIED_PREFIX))
            .unwrap_or("no message")
            .to_string();
        let Some(index) = died_at else {
            anyhow::bail!("{target_name}: the worker ended ({status}) after case {last_seen} without naming a case:\n{tail}");
        };
        figures.aborts += 1;
        let target = match &mut regenerate {
            Some(t) => t,
            None => regenerate.insert(targets::make(target_name)?),
        };
        let (case, position) = match source {
            Source::Generated { .. } => (index, index),
            // The worker numbered the files from where it started.
            Source::Files(_) => (next + index, next + index),
        };
        let input = source.input(target.as_mut(), position)?;
        let path = finding_path(&how.findings, target_name, "abort", source, case);
        let note = format!("{}: the process died ({status}):\n{tail}\n", source.describe(position));
        save_finding(&path, &input, &note);
        let summary = format!("abort in {} ({status}; input: {}): {cause}", source.describe(position), path.display());
        if !how.quiet {
            eprintln!("\r{target_name}: ABORT: {summary}");
        }
        figures.failures.push(summary);
        next = case + 1;
        if figures.aborts >= how.max_aborts {
            figures.failures.push(format!("stopped after {} aborts at case {case}", figures.aborts));
            figures.cases = next - first;
            figures.seconds = started.elapsed().as_secs_f64();
            figures.cases_per_s = figures.cases as f64 / figures.seconds.max(1e-9);
            return Ok(figures);
        }
    }
    if !how.quiet {
        eprintln!();
    }
    figures.cases = if figures.hangs > 0 { last_seen + 1 - first } else { last - first };
    figures.seconds = started.elapsed().as_secs_f64();
    figures.cases_per_s = figures.cases as f64 / figures.seconds.max(1e-9);
    Ok(figures)
}
