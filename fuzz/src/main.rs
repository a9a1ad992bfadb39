//! rig-fuzz: fuzzing of everything the rig reads from outside. Each target runs in
//! worker processes (an abort kills a worker, not the run), each case under
//! catch_unwind; a failure's input is written under `--findings`, and `replay` runs it
//! again. See docs/fuzzing.md.
//!
//! Exit status: 0 nothing found, 1 a panic, abort or hang found, 2 bad usage.

mod driver;
mod targets;

use std::path::{Path, PathBuf};
use std::process::ExitCode;
use std::time::Duration;

use clap::Parser;
use driver::{Figures, Source, Supervision};

#[derive(Parser, Debug)]
#[command(name = "rig-fuzz", about = "Fuzz the rig's inputs: MAVLink, the frame stream, its files, its records", after_help = "\
Commands:
  rig-fuzz TARGET|all [--cases N] [--seed S]   fuzz (generated cases, each in a worker process)
  rig-fuzz corpus [TARGET|all]                 run the kept inputs under fuzz/corpus/TARGET/
  rig-fuzz replay TARGET FILE...               run inputs in this process (a panic shows its backtrace)
  rig-fuzz generate TARGET --cases N --findings DIR   write generated inputs to DIR/TARGET/ (AFL++ seeds)
  rig-fuzz list                                the targets

Exit status: 0 nothing found, 1 a panic, abort or hang found, 2 bad usage.")]
struct Cli {
    /// A target, `all`, `corpus`, `replay`, `list` (or `worker`, used by the fuzzer itself).
    command: String,
    /// Targets (corpus), or a target and files (replay, worker --files).
    args: Vec<String>,
    /// Cases per target.
    #[arg(long, default_value_t = 10_000)]
    cases: u64,
    /// The seed: the same seed and case number give the same input.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// The first case number.
    #[arg(long, default_value_t = 0)]
    start: u64,
    /// Where failing inputs are written (TARGET/KIND-seedS-caseN, with a .txt note).
    #[arg(long, default_value = "fuzz-findings")]
    findings: PathBuf,
    /// The kept inputs, one folder per target.
    #[arg(long, default_value = concat!(env!("CARGO_MANIFEST_DIR"), "/corpus"))]
    corpus: PathBuf,
    /// A worker's address-space limit: a larger allocation fails, and that is a finding.
    #[arg(long, default_value_t = 4096)]
    memory_mb: u64,
    /// A worker silent for this long is hung (generous: the machine may be loaded).
    #[arg(long, default_value_t = 120)]
    hang_s: u64,
    /// A target stops after this many aborts.
    #[arg(long, default_value_t = 20)]
    max_aborts: u64,
    /// Writes every target's figures here as JSON.
    #[arg(long)]
    summary: Option<PathBuf>,
    /// No progress on stderr.
    #[arg(long)]
    quiet: bool,
    // Worker-only.
    #[arg(long, hide = true)]
    end: Option<u64>,
    #[arg(long, hide = true)]
    files: bool,
}

fn target_names(args: &[String]) -> Result<Vec<String>, String> {
    let known: Vec<&str> = targets::TARGETS.iter().map(|(n, _)| *n).collect();
    if args.is_empty() || args.iter().any(|a| a == "all") {
        return Ok(known.iter().map(|s| s.to_string()).collect());
    }
    for a in args {
        if !known.contains(&a.as_str()) && a != targets::SELFTEST {
            return Err(format!("unknown target {a:?}: expected all or one of {}", known.join(", ")));
        }
    }
    Ok(args.to_vec())
}

fn corpus_files(dir: &Path) -> Vec<PathBuf> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir).into_iter().flatten().filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file() && p.extension().is_none_or(|x| x != "txt" && x != "md")).collect();
    files.sort();
    files
}

fn print_figures(all: &[Figures]) {
    println!("{:<13} {:>9} {:>9} {:>9} {:>7} {:>7} {:>6}", "target", "cases", "seconds", "cases/s", "panics", "aborts", "hangs");
    for f in all {
        println!("{:<13} {:>9} {:>9.1} {:>9.0} {:>7} {:>7} {:>6}", f.target, f.cases, f.seconds, f.cases_per_s, f.panics, f.aborts, f.hangs);
    }
    for f in all {
        for failure in &f.failures {
            println!("{}: {failure}", f.target);
        }
    }
}

fn main() -> ExitCode {
    let cli = match Cli::try_parse() {
        Ok(cli) => cli,
        Err(e) => {
            let _ = e.print();
            return if e.use_stderr() { ExitCode::from(2) } else { ExitCode::SUCCESS };
        }
    };
    match run(cli) {
        Ok(code) => code,
        Err(e) => {
            eprintln!("rig-fuzz: {e:#}");
            ExitCode::from(2)
        }
    }
}

fn run(cli: Cli) -> anyhow::Result<ExitCode> {
    let how = Supervision { findings: cli.findings.clone(), memory_mb: cli.memory_mb, hang_after: Duration::from_secs(cli.hang_s), max_aborts: cli.max_aborts, quiet: cli.quiet };
    let usage = |m: String| -> anyhow::Result<ExitCode> {
        eprintln!("rig-fuzz: {m}");
        Ok(ExitCode::from(2))
    };
    let runs: Vec<(String, Source)> = match cli.command.as_str() {
        "list" => {
            for (name, what) in targets::TARGETS {
                println!("{name:<13} {what}");
            }
            return Ok(ExitCode::SUCCESS);
        }
        "worker" => {
            let Some(target) = cli.args.first() else { return usage("worker: a target".into()) };
            let source = if cli.files {
                Source::Files(cli.args[1..].iter().map(PathBuf::from).collect())
            } else {
                Source::Generated { seed: cli.seed, start: cli.start, end: cli.end.unwrap_or(cli.start + cli.cases) }
            };
            driver::work(target, &source, &cli.findings, cli.memory_mb)?;
            return Ok(ExitCode::SUCCESS);
        }
        "generate" => {
            // Inputs as files (seeds for AFL++, or to look at): DIR/TARGET/seedS-caseN.
            let Some(target) = cli.args.first() else { return usage("generate: a target".into()) };
            if let Err(m) = target_names(std::slice::from_ref(target)) {
                return usage(m);
            }
            let mut t = targets::make(target)?;
            let dir = cli.findings.join(target);
            std::fs::create_dir_all(&dir)?;
            for case in cli.start..cli.start + cli.cases {
                let input = t.generate(&mut driver::case_rng(cli.seed, case));
                std::fs::write(dir.join(format!("seed{}-case{case}", cli.seed)), input)?;
            }
            println!("{} inputs in {}", cli.cases, dir.display());
            return Ok(ExitCode::SUCCESS);
        }
        "replay" => {
            let Some((target, files)) = cli.args.split_first() else { return usage("replay: a target and its input files".into()) };
            if files.is_empty() {
                return usage("replay: the input files to run".into());
            }
            if let Err(m) = target_names(std::slice::from_ref(target)) {
                return usage(m);
            }
            let mut t = targets::make(target)?;
            // The workers' limit, so that an allocation that aborted there aborts here.
            driver::limit_memory(cli.memory_mb);
            for f in files {
                let input = std::fs::read(f).map_err(|e| anyhow::anyhow!("{f}: {e}"))?;
                t.run(&input);
                println!("{f}: ran without a panic");
            }
            return Ok(ExitCode::SUCCESS);
        }
        "corpus" => {
            let names = match target_names(&cli.args) {
                Ok(n) => n,
                Err(m) => return usage(m),
            };
            names.into_iter().map(|n| (n.clone(), Source::Files(corpus_files(&cli.corpus.join(&n))))).filter(|(_, s)| s.len() > 0).collect()
        }
        _ => {
            let mut asked = vec![cli.command.clone()];
            asked.extend(cli.args.iter().cloned());
            let names = match target_names(&asked) {
                Ok(n) => n,
                Err(m) => return usage(m),
            };
            names.into_iter().map(|n| (n, Source::Generated { seed: cli.seed, start: cli.start, end: cli.start + cli.cases })).collect()
        }
    };
    let mut all = Vec::new();
    for (name, source) in &runs {
        all.push(driver::supervise(name, source, &how)?);
    }
    print_figures(&all);
    if let Some(path) = &cli.summary {
        std::fs::write(path, serde_json::to_string_pretty(&all)?)?;
    }
    Ok(if all.iter().all(Figures::clean) { ExitCode::SUCCESS } else { ExitCode::from(1) })
}
