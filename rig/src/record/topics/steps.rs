//! `/steps`: each scripted step's outcome: when it ran, its verdict, what it expected
//! and what the rig last saw of each expectation, and when.

use std::collections::BTreeMap;

use schemars::JsonSchema;
use serde::{Deserialize, Serialize};

use super::Payload;

/// One of the scenario's `[[steps]]`, as it ended
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct StepResult {
    /// The step's place in the scenario's `[[steps]]` (from 0).
    pub index: usize,
    /// Its action (`arm`, `takeoff`, `param_set`...).
    pub action: String,
    /// Simulated seconds when it started and ended (a skipped step: when the run ended).
    pub start_s: f64,
    pub end_s: f64,
    pub verdict: StepVerdict,
    /// Each expectation by name, as the scenario gave it (`mode`: `AUTO.LAND`).
    pub expected: BTreeMap<String, String>,
    /// What the rig last saw of each expectation.
    pub seen: BTreeMap<String, SeenValue>,
    /// The expectations that did not hold when the step ended.
    #[serde(default)]
    pub unmet: Vec<String>,
    /// Why it failed, in words (empty when it passed).
    pub detail: String,
}

impl Payload for StepResult {
    const SCHEMA: &'static str = "rig.StepResult";
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, JsonSchema)]
#[serde(rename_all = "snake_case")]
pub enum StepVerdict {
    Passed,
    Failed,
    /// Not run: an earlier step failed, or the run ended first.
    Skipped,
}

/// The last value seen of an expectation, and when.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize, JsonSchema)]
pub struct SeenValue {
    /// In words (`AUTO.LOITER`, `3.92`, `nothing`).
    pub value: String,
    /// Simulated seconds when it was seen (none: never seen).
    pub time_s: Option<f64>,
}

impl StepResult {
    /// The JUnit name of the step: its number (from 1) and action.
    pub fn name(&self) -> String {
        format!("step {} {}", self.index + 1, self.action)
    }

    /// A failed step in words: what was expected, the last value seen and when.
    pub fn describe_failure(&self) -> String {
        let mut parts = Vec::new();
        // The expectations that failed it; all of them when none failed alone (too early,
        // or not held for long enough).
        let shown: Vec<(&String, &String)> = self.expected.iter().filter(|(k, _)| self.unmet.is_empty() || self.unmet.contains(k)).collect();
        for (name, want) in shown {
            match self.seen.get(name) {
                Some(SeenValue { value, time_s: Some(t) }) => parts.push(format!("{name}: expected {want}, last seen {value} at {t:.2} s")),
                Some(SeenValue { value, time_s: None }) => parts.push(format!("{name}: expected {want}, seen {value}")),
                None => parts.push(format!("{name}: expected {want}")),
            }
        }
        let what = if parts.is_empty() { String::new() } else { format!(": {}", parts.join("; ")) };
        format!("{} ({:.2}-{:.2} s) {}{}", self.name(), self.start_s, self.end_s, self.detail, what)
    }
}
