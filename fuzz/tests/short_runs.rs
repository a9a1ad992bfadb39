//! The fuzzer in CI: every target for a short fixed-seed run (deterministic: the same
//! cases every time), and every kept input under fuzz/corpus. Each runs the real
//! `rig-fuzz` binary, so a panic, an abort or a hang in any case fails here with the
//! case's number and the file its input was written to.

use std::path::Path;
use std::process::Command;

/// Cases per target: enough to pass the first checks of every format, small enough
/// for a loaded 2-core machine (about 8 s in all on an idle one, 25 s at a load of 14).
const SHORT_RUNS: &[(&str, u64)] = &[("vehicle", 3_000), ("hil", 10_000), ("frame-stream", 20_000), ("scenario", 10_000), ("world", 10_000), ("pad", 3_000), ("camera", 10_000), ("sweep", 3_000)];

fn rig_fuzz(args: &[&str], findings: &Path) -> (bool, String) {
    let out = Command::new(env!("CARGO_BIN_EXE_rig-fuzz")).args(args).arg("--quiet").arg("--findings").arg(findings).output().expect("rig-fuzz runs");
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    (out.status.success(), text)
}

fn short_run(target: &str, cases: u64) {
    let findings = tempfile::tempdir().unwrap();
    let (ok, text) = rig_fuzz(&[target, "--cases", &cases.to_string(), "--seed", "1"], findings.path());
    assert!(ok, "rig-fuzz {target} --cases {cases} --seed 1 found something (rerun one case with `rig-fuzz replay {target} FILE`):\n{text}");
    assert!(text.contains(&format!("{target} ")) && text.contains(&format!(" {cases} ")), "no figures for {cases} cases:\n{text}");
}

#[test]
fn every_target_but_mcap_survives_a_short_run() {
    for &(target, cases) in SHORT_RUNS {
        short_run(target, cases);
    }
}

#[test]
fn the_mcap_readers_survive_a_short_run() {
    short_run("mcap", 20_000);
}

#[test]
fn the_kept_inputs_run_clean() {
    let findings = tempfile::tempdir().unwrap();
    let targets = ["vehicle", "hil", "frame-stream", "scenario", "world", "pad", "camera", "sweep"];
    let mut args = vec!["corpus"];
    args.extend(targets);
    let (ok, text) = rig_fuzz(&args, findings.path());
    assert!(ok, "a kept input under fuzz/corpus fails again:\n{text}");
}

#[test]
fn the_kept_mcap_inputs_run_clean() {
    let findings = tempfile::tempdir().unwrap();
    let (ok, text) = rig_fuzz(&["corpus", "mcap"], findings.path());
    assert!(ok, "a kept MCAP input under fuzz/corpus/mcap crashes a reader (the .txt beside it says what it did before):\n{text}");
}

#[test]
fn panics_and_aborts_are_found_and_their_inputs_kept() {
    // The selftest target panics on input 0, aborts on 1 and over-allocates on 2.
    let findings = tempfile::tempdir().unwrap();
    let (ok, text) = rig_fuzz(&["selftest", "--cases", "1000", "--seed", "5", "--max-aborts", "1000"], findings.path());
    assert!(!ok, "found nothing:\n{text}");
    let mut expected = [0u64; 3];
    for case in 0..1000u64 {
        let key = {
            let mut k = [0u8; 32];
            k[..8].copy_from_slice(&5u64.to_le_bytes());
            k[8..16].copy_from_slice(&case.to_le_bytes());
            k
        };
        use rand::{Rng, SeedableRng};
        let byte: u8 = rand_chacha::ChaCha8Rng::from_seed(key).random_range(0..200);
        if byte < 3 {
            expected[byte as usize] += 1;
        }
    }
    let line = text.lines().find(|l| l.starts_with("selftest ")).unwrap_or_else(|| panic!("no figures:\n{text}"));
    let figures: Vec<&str> = line.split_whitespace().collect();
    assert_eq!(figures[1], "1000", "every case ran, through the deaths: {line}");
    assert_eq!(figures[4], expected[0].to_string(), "panics: {line}\n{text}");
    assert_eq!(figures[5], (expected[1] + expected[2]).to_string(), "aborts: {line}\n{text}");
    let kept: Vec<_> = std::fs::read_dir(findings.path().join("selftest")).unwrap().map(|e| e.unwrap().file_name().into_string().unwrap()).collect();
    let inputs = kept.iter().filter(|n| !n.ends_with(".txt")).count() as u64;
    assert_eq!(inputs, expected.iter().sum::<u64>(), "one input kept per failure: {kept:?}");
    assert!(text.contains("memory allocation of"), "the allocation failure is named:\n{text}");
    // A kept input replays to the same panic.
    let panic_file = kept.iter().find(|n| n.starts_with("panic-") && !n.ends_with(".txt")).expect("a panic kept");
    let out = Command::new(env!("CARGO_BIN_EXE_rig-fuzz")).args(["replay", "selftest"]).arg(findings.path().join("selftest").join(panic_file)).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("selftest: a panic"), "{out:?}");
}

#[test]
fn an_aborted_workers_scratch_folder_is_removed() {
    // The selftest target makes a scratch folder before it aborts (no destructor runs),
    // as a real target's worker does; the parent makes every worker's folder inside
    // RIG_FUZZ_SCRATCH (here a tempdir of this test's own) and must remove it.
    let scratch = tempfile::tempdir().unwrap();
    let findings = tempfile::tempdir().unwrap();
    let out = Command::new(env!("CARGO_BIN_EXE_rig-fuzz"))
        .args(["selftest", "--cases", "300", "--seed", "5", "--max-aborts", "1000", "--quiet"])
        .arg("--findings")
        .arg(findings.path())
        .env("RIG_FUZZ_SCRATCH", scratch.path())
        .output()
        .unwrap();
    let text = format!("{}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let line = text.lines().find(|l| l.starts_with("selftest ")).unwrap_or_else(|| panic!("no figures:\n{text}"));
    let aborts: u64 = line.split_whitespace().nth(5).unwrap().parse().unwrap();
    assert!(aborts > 0, "no worker aborted, so nothing was tested: {line}");
    let left: Vec<_> = std::fs::read_dir(scratch.path()).unwrap().map(|e| e.unwrap().path()).collect();
    assert!(left.is_empty(), "{aborts} aborted workers left their scratch folders behind: {left:?}");
}
