//! The JUnit XML report of evaluated runs (`--junit`), for CI dashboards: one test
//! suite, one test case per run, written with quick-junit (cargo-nextest's writer).
//!
//! - name: the scenario and its seed, `landing (seed 7)`; the record's file name is
//!   added where that is not unique (the same scenario and seed twice, or no seed);
//! - classname: `landing-rig.SCENARIO`, so a dashboard groups a scenario's seeds;
//! - time: the run's wall-clock seconds (`RunFacts::wall_s`), absent when the record
//!   has none (cut short before its end); timestamp: when the run started;
//! - the suite: hostname, timestamp (the first run's start, else the report's time)
//!   and the total time;
//! - status: `<error>` when the rig failed (`rig_error`) or the record was cut short
//!   (no `/run/end`): the run says nothing about the agent; `<failure>` for a failed
//!   verdict; nothing for a pass.
//!
//! A run with scripted steps adds one test case per step after its own: name `step N
//! ACTION` (N from 1), classname the run's; time: the step's simulated seconds;
//! `<failure>` with what was expected and the last value seen, `<skipped>` for a step
//! not run.

use std::collections::HashMap;
use std::time::{Duration, SystemTime};

use chrono::{DateTime, FixedOffset, Utc};
use quick_junit::{NonSuccessKind, Report, TestCase, TestCaseStatus, TestSuite};

use crate::error::{Error, Result};
use crate::eval::Evaluation;
use crate::record::topics::StepVerdict;

const SUITE: &str = "landing-rig";

/// How a run counts in JUnit.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Outcome {
    Passed,
    /// The verdict failed: a criterion, or a cause other than a normal end.
    Failed,
    /// No verdict on the agent: the rig failed, or the record was cut short.
    Error,
}

pub fn outcome(e: &Evaluation) -> Outcome {
    let m = &e.metrics;
    if !m.completed || m.cause.as_deref() == Some("rig_error") {
        Outcome::Error
    } else if e.verdict.passed {
        Outcome::Passed
    } else {
        Outcome::Failed
    }
}

/// Each run's test case name: the scenario and seed, plus the file where those repeat.
fn names(evaluations: &[Evaluation]) -> Vec<String> {
    let base: Vec<String> = evaluations
        .iter()
        .map(|e| match e.run.seed {
            Some(seed) => format!("{} (seed {seed})", e.scenario),
            None => e.scenario.clone(),
        })
        .collect();
    let mut count: HashMap<&str, usize> = HashMap::new();
    for name in &base {
        *count.entry(name).or_default() += 1;
    }
    let mut names: Vec<String> = evaluations
        .iter()
        .zip(&base)
        .map(|(e, name)| {
            let repeated = count[name.as_str()] > 1 || e.run.seed.is_none();
            let file = e.file.file_name().map_or_else(|| e.file.display().to_string(), |f| f.to_string_lossy().into_owned());
            if repeated {
                match e.run.seed {
                    Some(seed) => format!("{} (seed {seed}, {file})", e.scenario),
                    None => format!("{} ({file})", e.scenario),
                }
            } else {
                name.clone()
            }
        })
        .collect();
    // The same file named twice: its place in the list tells them apart.
    let mut seen: HashMap<String, usize> = HashMap::new();
    for name in &mut names {
        let n = seen.entry(name.clone()).or_default();
        *n += 1;
        if *n > 1 {
            *name = format!("{name} #{n}");
        }
    }
    names
}

fn started(e: &Evaluation) -> Option<DateTime<FixedOffset>> {
    e.run.started_utc.as_deref().and_then(|t| DateTime::parse_from_rfc3339(t).ok())
}

fn seconds(s: f64) -> Option<Duration> {
    (s.is_finite() && s >= 0.0).then(|| Duration::from_secs_f64(s))
}

/// The machine's name, as CI dashboards show where a suite ran.
fn hostname() -> String {
    nix::unistd::gethostname().ok().and_then(|h| h.into_string().ok()).filter(|h| !h.is_empty()).unwrap_or_else(|| "localhost".into())
}

/// The JUnit XML of `evaluations`; `now` stamps a suite whose runs' starts are unknown.
pub fn report(evaluations: &[Evaluation], now: SystemTime) -> Result<String> {
    let mut suite = TestSuite::new(SUITE);
    let first_start = evaluations.iter().filter_map(started).min();
    suite.set_timestamp(first_start.unwrap_or_else(|| DateTime::<Utc>::from(now).fixed_offset()));
    suite.extra.insert("hostname".into(), hostname().into());
    let mut total = Duration::ZERO;
    for (e, name) in evaluations.iter().zip(names(evaluations)) {
        let message = e.verdict.failures.join("; ");
        let status = match outcome(e) {
            Outcome::Passed => TestCaseStatus::success(),
            kind => {
                let (kind, ty) = match kind {
                    Outcome::Error if !e.metrics.completed => (NonSuccessKind::Error, "cut_short"),
                    Outcome::Error => (NonSuccessKind::Error, "rig_error"),
                    _ => (NonSuccessKind::Failure, "verdict"),
                };
                let mut status = TestCaseStatus::non_success(kind);
                status.set_type(ty).set_message(message.clone()).set_description(e.verdict.failures.join("\n"));
                status
            }
        };
        let mut case = TestCase::new(name, status);
        case.set_classname(format!("{SUITE}.{}", e.scenario));
        if let Some(time) = e.run.wall_s.and_then(seconds) {
            case.set_time(time);
            total += time;
        }
        if let Some(t) = started(e) {
            case.set_timestamp(t);
        }
        case.set_system_out(format!("{}\n{}", e.file.display(), serde_json::to_string(&e.metrics).unwrap_or_default()));
        suite.add_test_case(case);
        for step in &e.metrics.steps {
            let status = match step.verdict {
                StepVerdict::Passed => TestCaseStatus::success(),
                StepVerdict::Failed => {
                    let mut status = TestCaseStatus::non_success(NonSuccessKind::Failure);
                    status.set_type("step").set_message(step.describe_failure());
                    status
                }
                StepVerdict::Skipped => {
                    let mut status = TestCaseStatus::skipped();
                    status.set_message(step.detail.clone());
                    status
                }
            };
            let mut case = TestCase::new(step.name(), status);
            case.set_classname(format!("{SUITE}.{}", e.scenario));
            if let Some(time) = seconds(step.end_s - step.start_s) {
                case.set_time(time);
            }
            case.set_system_out(format!("{}\n{}", e.file.display(), serde_json::to_string(step).unwrap_or_default()));
            suite.add_test_case(case);
        }
    }
    suite.set_time(total);
    let mut report = Report::new(SUITE);
    report.set_time(total);
    report.add_test_suite(suite);
    report.to_string().map_err(|e| Error::Junit(e.to_string()))
}

#[cfg(test)]
mod tests {
    use std::path::PathBuf;

    use super::*;
    use crate::eval::{Metrics, RunFacts, Verdict};

    fn run(scenario: &str, seed: Option<u64>, file: &str, completed: bool, cause: &str, failures: &[&str]) -> Evaluation {
        let metrics = Metrics { completed, cause: completed.then(|| cause.to_string()), ..Default::default() };
        let run = RunFacts { seed, started_utc: Some("2026-01-02T03:04:05Z".into()), wall_s: Some(1.25) };
        Evaluation { file: PathBuf::from(file), scenario: scenario.into(), metrics, verdict: Verdict { passed: failures.is_empty(), failures: failures.iter().map(|f| f.to_string()).collect() }, run }
    }

    #[test]
    fn names_are_unique_by_seed_then_by_file() {
        let runs = [
            run("land", Some(1), "logs/a.mcap", true, "agent_finished", &[]),
            run("land", Some(2), "logs/b.mcap", true, "agent_finished", &[]),
            run("land", Some(2), "logs/c.mcap", true, "agent_finished", &[]),
            run("crashy", None, "logs/d.mcap", false, "", &["cut short"]),
        ];
        assert_eq!(names(&runs), ["land (seed 1)", "land (seed 2, b.mcap)", "land (seed 2, c.mcap)", "crashy (d.mcap)"]);
    }

    #[test]
    fn rig_errors_and_cut_short_records_are_errors_failed_verdicts_failures() {
        let runs = [
            run("ok", Some(1), "a.mcap", true, "agent_finished", &[]),
            run("bad", Some(1), "b.mcap", true, "never_armed", &["run ended: never_armed"]),
            run("rig", Some(1), "c.mcap", true, "rig_error", &["run ended: rig_error: boom"]),
            run("short", Some(1), "d.mcap", false, "", &["the run was cut short"]),
        ];
        assert_eq!(runs.iter().map(outcome).collect::<Vec<_>>(), [Outcome::Passed, Outcome::Failed, Outcome::Error, Outcome::Error]);
        let xml = report(&runs, SystemTime::UNIX_EPOCH).expect("report");
        for attribute in [r#"tests="4""#, r#"failures="1""#, r#"errors="2""#, r#"<error message="run ended: rig_error: boom" type="rig_error">"#, r#"type="cut_short""#, r#"<failure message="run ended: never_armed" type="verdict">"#] {
            assert!(xml.contains(attribute), "{attribute} not in {xml}");
        }
        assert!(xml.contains(r#"timestamp="2026-01-02T03:04:05.000+00:00""#), "{xml}");
        assert!(xml.contains(r#"time="5.000""#) && xml.contains(r#"time="1.250""#), "{xml}");
        assert!(xml.contains(r#"hostname=""#), "{xml}");
    }
}
