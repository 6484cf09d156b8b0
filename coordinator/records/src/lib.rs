//! The lines of a run's `metrics.jsonl`, one JSON object a line tagged by `"kind"`: the
//! coordinator writes them, a resumed run reads them back, and so may anyone's scripts and
//! the tests. One enum, so writer and readers cannot disagree on a key.

use std::collections::BTreeMap;
use std::path::PathBuf;

use serde::{Deserialize, Serialize};

/// One line of `metrics.jsonl`.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case")]
pub enum Line {
    /// `"kind": "step"`.
    Step(StepLine),
    /// `"kind": "epoch"`.
    Epoch(EpochLine),
    /// `"kind": "checkpoint"`.
    Checkpoint(CheckpointLine),
    /// `"kind": "restart"`.
    Restart(RestartLine),
}

/// One worker's step.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct StepLine {
    /// The worker's rank.
    pub rank: u32,
    /// Counted from 1, as the logs and checkpoint folders count.
    pub epoch: u32,
    /// Within the epoch, from 0.
    pub step: u64,
    /// Steps since the run began.
    pub global_step: u64,
    /// This worker's loss terms (mean over its micro-batches), by name.
    pub losses: BTreeMap<String, f64>,
    /// The optimiser's learning rate in the step.
    pub learning_rate: f64,
    /// Images this worker trained on in the step.
    pub images: u32,
    /// Micro-batches `--skip-bad` emptied.
    pub skipped_batches: u32,
    /// This worker's images over its step's wall time.
    pub images_per_second: f64,
    /// The step's wall time ...
    pub step_seconds: f64,
    /// ... of it waiting for data,
    pub data_seconds: f64,
    /// forward and backward,
    pub compute_seconds: f64,
    /// and the all-reduce (the rest is the optimiser update).
    pub allreduce_seconds: f64,
}

/// An epoch's end, written with its checkpoint.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct EpochLine {
    /// Counted from 1.
    pub epoch: u32,
    /// Steps since the run began.
    pub global_step: u64,
    /// The agreed weights' digest, 16 hex digits.
    pub weights_hash: String,
    /// The checkpoint's folder.
    pub checkpoint: PathBuf,
    /// The epoch's figures.
    pub summary: EpochSummary,
}

/// A checkpoint inside an epoch (`--save-every-steps`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct CheckpointLine {
    /// Counted from 1.
    pub epoch: u32,
    /// Steps of the epoch done.
    pub step: u64,
    /// Steps since the run began.
    pub global_step: u64,
    /// The agreed weights' digest, 16 hex digits.
    pub weights_hash: String,
    /// The checkpoint's folder.
    pub checkpoint: PathBuf,
}

/// The ring re-formed after a worker was lost (`--max-restarts`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RestartLine {
    /// The ring's generation: one more at each re-forming.
    pub generation: u32,
    /// Lost workers replaced so far.
    pub restarts: u32,
    /// The run goes on after this step ...
    pub global_step: u64,
    /// ... from this rank's state.
    pub donor: usize,
}

/// An epoch's figures (its steps so far, for a checkpoint inside it): in its line of
/// `metrics.jsonl` and in the checkpoint's `metrics.json`.
#[derive(Clone, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EpochSummary {
    /// Mean over the step reports that carry losses.
    pub losses: BTreeMap<String, f64>,
    /// Images the workers trained on.
    pub images: u64,
    /// Micro-batches `--skip-bad` emptied, so not trained on.
    pub skipped_batches: u64,
    /// The run's images over rank 0's stepping time.
    pub images_per_second: f64,
    /// Rank 0's mean step and its split: every rank waits for the slowest in the
    /// all-reduce, so one rank's split tells where the step goes.
    pub mean_step_seconds: f64,
    /// Of it, waiting for data.
    pub mean_data_seconds: f64,
    /// Of it, forward and backward.
    pub mean_compute_seconds: f64,
    /// Of it, the all-reduce.
    pub mean_allreduce_seconds: f64,
    /// The held-out split's figures at the epoch's end, if it was validated.
    #[serde(default, skip_serializing_if = "BTreeMap::is_empty")]
    pub validation: BTreeMap<String, f64>,
}

impl Line {
    /// The line of one line of text: None for a line a crash cut short, or one of another
    /// version's format.
    pub fn parse(text: &str) -> Option<Line> {
        serde_json::from_str(text).ok()
    }

    /// The steps since the run began at this line.
    pub fn global_step(&self) -> u64 {
        match self {
            Line::Step(l) => l.global_step,
            Line::Epoch(l) => l.global_step,
            Line::Checkpoint(l) => l.global_step,
            Line::Restart(l) => l.global_step,
        }
    }
}

impl std::fmt::Display for Line {
    /// The line as written: compact JSON, no newline.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let text = serde_json::to_string(self).map_err(|_| std::fmt::Error)?;
        f.write_str(&text)
    }
}

/// Every line of a `metrics.jsonl` text that parses, in order.
pub fn lines(text: &str) -> Vec<Line> {
    text.lines().filter_map(Line::parse).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_line_carries_its_kind_and_reads_back_as_written() {
        let line = Line::Restart(RestartLine {
            generation: 2,
            restarts: 1,
            global_step: 7,
            donor: 0,
        });
        let text = line.to_string();
        assert!(
            text.starts_with(r#"{"kind":"restart","generation":2"#),
            "{text}"
        );
        assert_eq!(Line::parse(&text), Some(line));
    }

    #[test]
    fn a_summary_without_validation_has_no_validation_key() {
        let text = serde_json::to_string(&EpochSummary::default()).unwrap();
        assert!(!text.contains("validation"), "{text}");
        let mut summary = EpochSummary::default();
        summary.validation.insert("abs_rel".into(), 0.1);
        let text = serde_json::to_string(&summary).unwrap();
        assert!(text.contains(r#""validation":{"abs_rel":0.1}"#), "{text}");
    }

    #[test]
    fn a_cut_line_is_no_line() {
        let text = Line::Restart(RestartLine {
            generation: 1,
            restarts: 1,
            global_step: 3,
            donor: 1,
        })
        .to_string();
        assert_eq!(Line::parse(&text[..text.len() - 3]), None);
        assert_eq!(lines(&format!("{text}\n{}", &text[..5])).len(), 1);
    }
}
