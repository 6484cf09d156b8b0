//! An epoch's step reports summed, for its line in `metrics.jsonl` and its checkpoint.

use std::collections::BTreeMap;

use proto::{Picture, StepReport};
use records::EpochSummary;

/// One step's wall time and how it splits into waiting for data, computing and all-reducing.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct StepTimes {
    pub step: f64,
    pub data: f64,
    pub compute: f64,
    pub allreduce: f64,
}

impl StepTimes {
    /// The times a worker reported for its step.
    pub fn of(report: &StepReport) -> Self {
        StepTimes {
            step: report.step_seconds,
            data: report.data_seconds,
            compute: report.compute_seconds,
            allreduce: report.allreduce_seconds,
        }
    }

    fn add(&mut self, other: StepTimes) {
        self.step += other.step;
        self.data += other.data;
        self.compute += other.compute;
        self.allreduce += other.allreduce;
    }

    fn divided_by(self, n: f64) -> StepTimes {
        StepTimes {
            step: self.step / n,
            data: self.data / n,
            compute: self.compute / n,
            allreduce: self.allreduce / n,
        }
    }
}

/// Sums over an epoch's step reports.
#[derive(Debug, Default)]
pub struct EpochTally {
    /// Reports that carry losses: a worker whose every micro-batch --skip-bad emptied
    /// trained on nothing and reports none.
    reports: u64,
    losses: BTreeMap<String, f64>,
    images: u64,
    /// Micro-batches --skip-bad emptied, so not trained on.
    skipped_batches: u64,
    /// Rank 0's times: every rank waits for the slowest in the all-reduce, so one rank's
    /// split tells where the step goes.
    rank0: StepTimes,
    rank0_steps: u64,
    /// The held-out split's figures at the epoch's end, as the workers summed them.
    validation: BTreeMap<String, f64>,
    /// Rank 0's pictures of a few validation frames, for TensorBoard (not the summary).
    pub pictures: Vec<Picture>,
}

impl EpochTally {
    /// Adds one worker's step.
    pub fn add(&mut self, report: &StepReport) {
        self.reports += u64::from(!report.losses.is_empty());
        for (name, value) in &report.losses {
            *self.losses.entry(name.clone()).or_default() += value;
        }
        self.images += u64::from(report.images);
        self.skipped_batches += u64::from(report.skipped_batches);
        if report.rank == 0 {
            self.rank0_steps += 1;
            self.rank0.add(StepTimes::of(report));
        }
    }

    /// The held-out split's figures of the epoch's weights, and pictures of a few of its
    /// frames.
    pub fn set_validation(
        &mut self,
        figures: &std::collections::HashMap<String, f64>,
        pictures: Vec<Picture>,
    ) {
        self.validation = figures.iter().map(|(k, v)| (k.clone(), *v)).collect();
        self.pictures = pictures;
    }

    /// Mean losses over the reports that have them, the micro-batches skipped, throughput, rank 0's mean time split and the
    /// validation figures, if any.
    pub fn summary(&self) -> EpochSummary {
        let n = self.reports.max(1) as f64;
        let total = self.rank0;
        let mean = total.divided_by(self.rank0_steps.max(1) as f64);
        EpochSummary {
            losses: self
                .losses
                .iter()
                .map(|(k, v)| (k.clone(), v / n))
                .collect(),
            images: self.images,
            skipped_batches: self.skipped_batches,
            images_per_second: if total.step > 0.0 {
                self.images as f64 / total.step
            } else {
                0.0
            },
            mean_step_seconds: mean.step,
            mean_data_seconds: mean.data,
            mean_compute_seconds: mean.compute,
            mean_allreduce_seconds: mean.allreduce,
            validation: self.validation.clone(),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(rank: u32, total: f64, step_seconds: f64) -> StepReport {
        StepReport {
            rank,
            images: 4,
            losses: [("total".to_string(), total)].into(),
            step_seconds,
            data_seconds: step_seconds / 4.0,
            compute_seconds: step_seconds / 2.0,
            allreduce_seconds: step_seconds / 4.0,
            ..StepReport::default()
        }
    }

    #[test]
    fn losses_average_over_every_report_and_times_over_rank_0() {
        let mut tally = EpochTally::default();
        tally.add(&report(0, 1.0, 2.0));
        tally.add(&report(1, 3.0, 100.0));
        tally.add(&report(0, 2.0, 4.0));
        let summary = tally.summary();
        assert_eq!(summary.losses["total"], 2.0);
        assert_eq!(summary.images, 12);
        // Rank 0 stepped 6 s in all for the 12 images every rank trained.
        assert_eq!(summary.images_per_second, 2.0);
        assert_eq!(summary.mean_step_seconds, 3.0);
        assert_eq!(summary.mean_data_seconds, 0.75);
        assert_eq!(summary.mean_compute_seconds, 1.5);
        assert_eq!(summary.mean_allreduce_seconds, 0.75);
        assert_eq!(summary.skipped_batches, 0);
    }

    #[test]
    fn a_step_that_skipped_every_batch_counts_but_weighs_on_no_loss() {
        let mut tally = EpochTally::default();
        tally.add(&report(0, 1.0, 2.0));
        tally.add(&StepReport {
            rank: 1,
            skipped_batches: 2,
            ..StepReport::default()
        });
        tally.add(&StepReport {
            skipped_batches: 1,
            ..report(0, 3.0, 2.0)
        });
        let summary = tally.summary();
        assert_eq!(summary.losses["total"], 2.0);
        assert_eq!(summary.skipped_batches, 3);
        assert_eq!(summary.images, 8);
    }

    #[test]
    fn an_empty_epoch_summarises_to_zeros() {
        let summary = EpochTally::default().summary();
        assert_eq!(summary.images_per_second, 0.0);
        assert_eq!(summary.mean_step_seconds, 0.0);
    }
}
