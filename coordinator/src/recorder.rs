//! `OUT/metrics.jsonl` (one line per worker step and per epoch), the progress bar, and the
//! same figures as TensorBoard curves when asked for.

use std::collections::BTreeMap;
use std::fs::{File, OpenOptions};
use std::io::{BufWriter, Write};
use std::num::NonZeroU64;
use std::path::{Path, PathBuf};

use indicatif::{ProgressBar, ProgressStyle};
use proto::{Picture, StepReport};
use records::{CheckpointLine, EpochLine, EpochSummary, Line, RestartLine, StepLine};
use tokio::sync::mpsc;

use crate::mark::Mark;
use crate::run::Start;
use crate::tensorboard::EventWriter;

pub enum Event {
    /// The workers agreed on the epoch length.
    Plan {
        steps_per_epoch: u64,
    },
    Step(StepReport),
    /// A checkpoint is written: an epoch's end, or a point inside one.
    Checkpoint {
        /// Where the run goes on from it.
        mark: Mark,
        global_step: u64,
        hash: u64,
        checkpoint: PathBuf,
        summary: EpochSummary,
        /// Validation frames as pictures, for TensorBoard.
        pictures: Vec<Picture>,
    },
    /// The ring re-formed after a worker was lost (`--max-restarts`).
    Restart(RestartLine),
    /// The run is over: the files are completed. Not the channel's closing: a handler of a
    /// connection still open holds the run, and with it the sender, until its peer's
    /// keepalive gives up (30 s for a stopped worker).
    End,
}

pub struct Metrics {
    file: BufWriter<File>,
    bar: ProgressBar,
    epochs: usize,
    start: Start,
    tensorboard: Option<Curves>,
    /// Rank 0's steps between TensorBoard points and progress-line losses.
    log_frequency: NonZeroU64,
}

/// The TensorBoard side: rank 0's steps and every epoch, as scalars.
struct Curves {
    events: EventWriter,
    /// Every rank trains as many images a step as rank 0: the run's images/s is rank 0's
    /// times this.
    workers: usize,
}

impl Metrics {
    /// Appends to `path`. A resumed run continues the file after the lines of its checkpoint
    /// and before: what a stopped run recorded past it is trained again, so it goes.
    pub fn open(path: &Path, start: &Start, epochs: usize) -> std::io::Result<Self> {
        if start.resume && path.exists() {
            keep_until(path, start)?;
        }
        let file = OpenOptions::new().create(true).append(true).open(path)?;
        let bar = ProgressBar::new(0);
        bar.set_style(
            ProgressStyle::with_template(
                "{spinner} [{elapsed_precise}] {bar:30} {pos}/{len} steps ({eta} left) {msg}",
            )
            .expect("valid template"),
        );
        bar.set_message("waiting for workers");
        Ok(Metrics {
            file: BufWriter::new(file),
            bar,
            epochs,
            start: start.clone(),
            tensorboard: None,
            log_frequency: NonZeroU64::MIN,
        })
    }

    /// Puts rank 0's steps on TensorBoard and the progress line only every `n` (the first,
    /// then every n-th: Monodepth2's `--log_frequency`); `metrics.jsonl` keeps every step.
    pub fn with_log_frequency(mut self, n: NonZeroU64) -> Self {
        self.log_frequency = n;
        self
    }

    /// Also writes TensorBoard event files into `dir` for a run of `workers`.
    pub fn with_tensorboard(mut self, dir: &Path, workers: usize) -> std::io::Result<Self> {
        let mut events = EventWriter::create(dir)?;
        if self.start.resume {
            events.restart_at(self.start.at.global_step + 1)?;
        }
        self.tensorboard = Some(Curves { events, workers });
        Ok(self)
    }

    /// Consumes events until every sender is gone.
    pub async fn run(mut self, mut events: mpsc::UnboundedReceiver<Event>) -> std::io::Result<()> {
        while let Some(event) = events.recv().await {
            match event {
                Event::End => break,
                event => self.record(event)?,
            }
        }
        self.file.flush()?;
        if let Some(curves) = &mut self.tensorboard {
            curves.events.flush()?;
        }
        self.bar.finish_and_clear();
        Ok(())
    }

    fn record(&mut self, event: Event) -> std::io::Result<()> {
        match event {
            Event::Plan { steps_per_epoch } => {
                let epochs = (self.epochs - self.start.at.epoch) as u64;
                self.bar
                    .set_length(steps_per_epoch * epochs - self.start.at.step);
                self.bar.set_message("training");
                Ok(())
            }
            Event::Step(report) => self.record_step(&report),
            Event::Checkpoint {
                mark,
                global_step,
                hash,
                checkpoint,
                summary,
                pictures,
            } => {
                let written = Written {
                    global_step,
                    hash,
                    checkpoint: &checkpoint,
                };
                match mark.step {
                    0 => {
                        let epoch = mark.epoch as u32;
                        self.record_epoch(epoch, &written, &summary, &pictures)
                    }
                    _ => self.record_inside(mark, &written),
                }
            }
            Event::Restart(restart) => {
                let RestartLine {
                    generation,
                    restarts,
                    global_step,
                    donor,
                } = restart;
                self.write(Line::Restart(restart))?;
                self.bar.suspend(|| {
                    tracing::warn!(
                        "ring re-formed (generation {generation}, {restarts} workers replaced): \
                         on after step {global_step}, from rank {donor}'s state"
                    )
                });
                Ok(())
            }
            Event::End => Ok(()),
        }
    }

    /// A line per worker step; rank 0's steps move the bar.
    fn record_step(&mut self, r: &StepReport) -> std::io::Result<()> {
        self.write(Line::Step(step_line(r)))?;
        if r.rank == 0 {
            self.bar.inc(1);
            if !logged(r.global_step, self.log_frequency) {
                return Ok(());
            }
            if let Some(curves) = &mut self.tensorboard {
                let scalars = step_scalars(r, curves.workers);
                curves.events.scalars(r.global_step, scalars)?;
                curves.events.flush()?;
            }
            let loss = r.losses.get("total").copied().unwrap_or(f64::NAN);
            let share = |t: f64| 100.0 * t / r.step_seconds.max(1e-9);
            self.bar.set_message(format!(
                "epoch {}/{} loss {loss:.4} | step {:.2} s: data {:.0}% compute {:.0}% all-reduce {:.0}%",
                r.epoch + 1,
                self.epochs,
                r.step_seconds,
                share(r.data_seconds),
                share(r.compute_seconds),
                share(r.allreduce_seconds),
            ));
        }
        Ok(())
    }

    /// The line of `epoch` (counted from 1, as the logs and checkpoint folders count),
    /// written through to disk with the checkpoint it names.
    fn record_epoch(
        &mut self,
        epoch: u32,
        written: &Written,
        summary: &EpochSummary,
        pictures: &[Picture],
    ) -> std::io::Result<()> {
        self.write(Line::Epoch(EpochLine {
            epoch,
            global_step: written.global_step,
            weights_hash: written.weights_hash(),
            checkpoint: written.checkpoint.to_path_buf(),
            summary: summary.clone(),
        }))?;
        if let Some(curves) = &mut self.tensorboard {
            let step = u64::from(epoch);
            curves.events.scalars(step, epoch_scalars(summary))?;
            curves.events.pictures(step, pictures)?;
            curves.events.flush()?;
        }
        self.bar.suspend(|| {
            tracing::info!(
                "epoch {}/{}: loss {:.4}{}, {:.2} images/s, checkpoint {}",
                epoch,
                self.epochs,
                summary.losses.get("total").copied().unwrap_or(f64::NAN),
                validation_line(&summary.validation),
                summary.images_per_second,
                written.checkpoint.display()
            )
        });
        Ok(())
    }
}

impl Metrics {
    /// Appends `line`, flushed: a crash loses no line, and `tail -f` shows the run as it goes.
    fn write(&mut self, line: Line) -> std::io::Result<()> {
        writeln!(self.file, "{line}")?;
        self.file.flush()
    }
}

/// A worker's step as its line records it (epochs counted from 1).
fn step_line(r: &StepReport) -> StepLine {
    StepLine {
        rank: r.rank,
        epoch: r.epoch + 1,
        step: r.step,
        global_step: r.global_step,
        losses: r.losses.iter().map(|(k, v)| (k.clone(), *v)).collect(),
        learning_rate: r.learning_rate,
        images: r.images,
        skipped_batches: r.skipped_batches,
        images_per_second: f64::from(r.images) / r.step_seconds.max(1e-9),
        step_seconds: r.step_seconds,
        data_seconds: r.data_seconds,
        compute_seconds: r.compute_seconds,
        allreduce_seconds: r.allreduce_seconds,
    }
}

/// A checkpoint as its line names it.
struct Written<'a> {
    global_step: u64,
    hash: u64,
    checkpoint: &'a Path,
}

impl Written<'_> {
    /// The weights hash as the lines spell it: 16 hex digits.
    fn weights_hash(&self) -> String {
        format!("{:016x}", self.hash)
    }
}

impl Metrics {
    /// The line of a checkpoint inside an epoch (`--save-every-steps`).
    fn record_inside(&mut self, mark: Mark, written: &Written) -> std::io::Result<()> {
        self.write(Line::Checkpoint(CheckpointLine {
            epoch: mark.epoch as u32 + 1,
            step: mark.step,
            global_step: written.global_step,
            weights_hash: written.weights_hash(),
            checkpoint: written.checkpoint.to_path_buf(),
        }))?;
        self.bar.suspend(|| {
            tracing::info!(
                "step {} of epoch {}: checkpoint {}",
                mark.step,
                mark.epoch + 1,
                written.checkpoint.display()
            )
        });
        Ok(())
    }
}

/// Rewrites `path` with the lines of the run up to where `start` resumes it: those up to
/// its global step (a line a crash cut short goes too). Atomically: a crash leaves the old
/// file or the new one.
fn keep_until(path: &Path, start: &Start) -> std::io::Result<()> {
    let text = std::fs::read_to_string(path)?;
    let kept =
        |line: &str| Line::parse(line).is_some_and(|l| l.global_step() <= start.at.global_step);
    let mut kept_text = String::new();
    for line in text.lines().filter(|line| kept(line)) {
        kept_text.push_str(line);
        kept_text.push('\n');
    }
    let temp = path.with_extension("jsonl.tmp");
    std::fs::write(&temp, kept_text)?;
    std::fs::rename(&temp, path)
}

/// Whether the step of 1-based `global_step` is one of those logged every `n`: the run's
/// first and every n-th after it, as Monodepth2 logs its 0-based steps that are multiples of
/// its `--log_frequency`.
fn logged(global_step: u64, n: NonZeroU64) -> bool {
    global_step.saturating_sub(1).is_multiple_of(n.get())
}

/// The validation figures of an epoch's line: its loss and, with ground truth, abs_rel and
/// a1, the share of frames skipped as bad; that it failed, when it did on a rank; nothing
/// when the run does not validate.
fn validation_line(validation: &BTreeMap<String, f64>) -> String {
    let figure = |name: &str| validation.get(name).copied();
    if let Some(failed) = figure("failed_ranks") {
        return format!(
            ", validation failed on {:.0}% of the ranks (their logs say why)",
            failed * 100.0
        );
    }
    let mut line = String::new();
    if let Some(loss) = figure("loss") {
        line += &format!(", validation loss {loss:.4}");
    }
    if let (Some(abs_rel), Some(a1)) = (figure("abs_rel"), figure("a1")) {
        line += &format!(" (abs_rel {abs_rel:.3}, a1 {a1:.3})");
    }
    if let Some(skipped) = figure("skipped_bad").filter(|&s| s > 0.0) {
        line += &format!(", {:.1}% of its frames skipped as bad", skipped * 100.0);
    }
    line
}

/// A step's curves: its losses, the multiview mask's kept share, the learning rate, the
/// run's throughput and where the step's time went.
fn step_scalars(r: &StepReport, workers: usize) -> Vec<(String, f64)> {
    let step = r.step_seconds.max(1e-9);
    let mut scalars: Vec<(String, f64)> = r
        .losses
        .iter()
        .map(|(name, value)| match name.as_str() {
            "mask_kept" => ("multiview/mask_kept".to_string(), *value),
            _ => (format!("loss/{name}"), *value),
        })
        .collect();
    // The map's order is arbitrary; tags in a fixed order keep the files reproducible.
    scalars.sort_by(|a, b| a.0.cmp(&b.0));
    let images_per_second = f64::from(r.images) * workers as f64 / step;
    scalars.extend([
        ("learning_rate".to_string(), r.learning_rate),
        (
            "throughput/images_per_second".to_string(),
            images_per_second,
        ),
        ("time/step_seconds".to_string(), r.step_seconds),
        ("time/data_share".to_string(), r.data_seconds / step),
        ("time/compute_share".to_string(), r.compute_seconds / step),
        (
            "time/allreduce_share".to_string(),
            r.allreduce_seconds / step,
        ),
    ]);
    scalars
}

/// An epoch's curves, at step epoch + 1: its mean losses, its validation figures and
/// throughput.
fn epoch_scalars(summary: &EpochSummary) -> Vec<(String, f64)> {
    let losses = summary
        .losses
        .iter()
        .map(|(name, &value)| match name.as_str() {
            "mask_kept" => ("epoch/mask_kept".to_string(), value),
            _ => (format!("epoch/loss_{name}"), value),
        });
    let validation = (summary.validation.iter()).map(|(name, &v)| (format!("val/{name}"), v));
    losses
        .chain(validation)
        .chain([(
            "epoch/images_per_second".to_string(),
            summary.images_per_second,
        )])
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::mark::Point;

    /// The checkpoint event of the end of 0-based `epoch`, after `global_step` steps.
    fn epoch_end(epoch: usize, global_step: u64, summary: EpochSummary) -> Event {
        Event::Checkpoint {
            mark: Mark::epoch_start(epoch + 1),
            global_step,
            hash: 0xab,
            checkpoint: format!("epoch-{}", epoch + 1).into(),
            summary,
            pictures: Vec::new(),
        }
    }

    fn lines(path: &Path) -> Vec<Line> {
        let text = std::fs::read_to_string(path).unwrap();
        let lines = records::lines(&text);
        assert_eq!(lines.len(), text.lines().count(), "every line parses");
        lines
    }

    /// A summary of a mean total loss of 0.5 at 4 images/s.
    fn summary() -> EpochSummary {
        EpochSummary {
            losses: [("total".to_string(), 0.5)].into(),
            images_per_second: 4.0,
            ..EpochSummary::default()
        }
    }

    #[test]
    fn steps_and_epochs_become_json_lines_appended_across_runs() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let mut metrics = Metrics::open(&path, &Start::fresh(), 2).unwrap();
        let report = StepReport {
            rank: 1,
            global_step: 3,
            images: 8,
            step_seconds: 2.0,
            losses: [("total".to_string(), 0.5)].into(),
            ..StepReport::default()
        };
        metrics.record(Event::Plan { steps_per_epoch: 4 }).unwrap();
        metrics.record(Event::Step(report)).unwrap();
        metrics.record(epoch_end(0, 3, summary())).unwrap();
        drop(metrics);
        // A resumed run appends to the same file.
        let start = Start {
            at: Point {
                epoch: 1,
                step: 0,
                global_step: 3,
            },
            resume: true,
        };
        let mut resumed = Metrics::open(&path, &start, 2).unwrap();
        resumed.record(Event::Step(StepReport::default())).unwrap();
        resumed.file.flush().unwrap();
        let [Line::Step(step), Line::Epoch(epoch), Line::Step(_)] = &lines(&path)[..] else {
            panic!("a step, an epoch, a step")
        };
        assert_eq!((step.rank, step.global_step), (1, 3));
        assert_eq!(step.images_per_second, 4.0);
        assert_eq!(step.losses["total"], 0.5);
        assert_eq!(epoch.weights_hash, "00000000000000ab");
        assert_eq!(epoch.summary, summary());
        // Epochs count from 1, as the logs and checkpoint folders do.
        assert_eq!((step.epoch, epoch.epoch), (1, 1));
    }

    #[test]
    fn rank_0_steps_and_epochs_become_tensorboard_scalars() {
        let dir = tempfile::tempdir().unwrap();
        let metrics = Metrics::open(&dir.path().join("metrics.jsonl"), &Start::fresh(), 1).unwrap();
        let mut metrics = metrics.with_tensorboard(&dir.path().join("tb"), 2).unwrap();
        let report = |rank| StepReport {
            rank,
            global_step: 1,
            images: 4,
            step_seconds: 2.0,
            allreduce_seconds: 0.5,
            losses: [("total".to_string(), 0.5), ("mask_kept".to_string(), 0.9)].into(),
            ..StepReport::default()
        };
        let scalars = step_scalars(&report(0), 2);
        let get = |tag: &str| scalars.iter().find(|(t, _)| t == tag).map(|(_, v)| *v);
        assert_eq!(get("loss/total"), Some(0.5));
        assert_eq!(get("multiview/mask_kept"), Some(0.9));
        // Two workers of 4 images in 2 s.
        assert_eq!(get("throughput/images_per_second"), Some(4.0));
        assert_eq!(get("time/allreduce_share"), Some(0.25));
        metrics.record(Event::Step(report(0))).unwrap();
        metrics.record(Event::Step(report(1))).unwrap();
        metrics.record(epoch_end(0, 1, summary())).unwrap();
        assert_eq!(
            epoch_scalars(&summary()),
            [
                ("epoch/loss_total".to_string(), 0.5),
                ("epoch/images_per_second".to_string(), 4.0)
            ]
        );
        // The version, rank 0's step (not rank 1's) and the epoch: three records.
        assert_eq!(records(&dir.path().join("tb")), 3);
    }

    /// The records of the one event file in `dir`.
    fn records(dir: &Path) -> usize {
        let events = std::fs::read_dir(dir).unwrap().next().unwrap();
        let bytes = std::fs::read(events.unwrap().path()).unwrap();
        let mut records = 0;
        let mut rest = &bytes[..];
        while !rest.is_empty() {
            let n = u64::from_le_bytes(rest[..8].try_into().unwrap()) as usize;
            rest = &rest[12 + n + 4..];
            records += 1;
        }
        records
    }

    /// Every third step of rank 0 (the first, the fourth, ...) reaches TensorBoard and the
    /// progress line; metrics.jsonl and the bar's position take every step.
    #[test]
    fn log_frequency_thins_tensorboard_and_the_progress_line_not_the_record() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let every_third = NonZeroU64::new(3).unwrap();
        let mut metrics = Metrics::open(&path, &Start::fresh(), 1)
            .unwrap()
            .with_tensorboard(&dir.path().join("tb"), 1)
            .unwrap()
            .with_log_frequency(every_third);
        let mut messages = Vec::new();
        for global_step in 1..=7 {
            let report = StepReport {
                global_step,
                step_seconds: 1.0,
                losses: [("total".to_string(), global_step as f64)].into(),
                ..StepReport::default()
            };
            metrics.record(Event::Step(report)).unwrap();
            messages.push(metrics.bar.message());
        }
        metrics
            .tensorboard
            .as_mut()
            .unwrap()
            .events
            .flush()
            .unwrap();
        assert_eq!(lines(&path).len(), 7);
        assert_eq!(metrics.bar.position(), 7);
        // The version and steps 1, 4 and 7.
        assert_eq!(records(&dir.path().join("tb")), 4);
        let loss_at = |i: usize| messages[i].split(" | ").next().unwrap().to_string();
        assert_eq!(loss_at(0), "epoch 1/1 loss 1.0000");
        assert_eq!(loss_at(2), loss_at(0), "step 3 is not shown");
        assert_eq!(loss_at(3), "epoch 1/1 loss 4.0000");
        let logged_steps: Vec<u64> = (1..=10).filter(|&s| logged(s, every_third)).collect();
        assert_eq!(logged_steps, [1, 4, 7, 10]);
        assert!((1..=10).all(|s| logged(s, NonZeroU64::MIN)));
    }

    /// A run stopped after step 5 and resumed from its checkpoint after step 4 (inside
    /// epoch 2) records steps 5 on once: the stopped run's lines past step 4 go, a cut line
    /// too.
    #[test]
    fn a_resume_drops_the_lines_past_its_checkpoint() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("metrics.jsonl");
        let mut metrics = Metrics::open(&path, &Start::fresh(), 3).unwrap();
        let step = |global_step| {
            Event::Step(StepReport {
                global_step,
                ..StepReport::default()
            })
        };
        for global_step in 1..=2 {
            metrics.record(step(global_step)).unwrap();
        }
        metrics
            .record(epoch_end(0, 2, EpochSummary::default()))
            .unwrap();
        metrics.record(step(3)).unwrap();
        metrics.record(step(4)).unwrap();
        let inside = Event::Checkpoint {
            mark: Mark { epoch: 1, step: 2 },
            global_step: 4,
            hash: 1,
            checkpoint: "epoch-0002-step-000002".into(),
            summary: EpochSummary::default(),
            pictures: Vec::new(),
        };
        metrics.record(inside).unwrap();
        metrics.record(step(5)).unwrap();
        drop(metrics);
        std::fs::OpenOptions::new()
            .append(true)
            .open(&path)
            .unwrap()
            .write_all(b"{\"kind\": \"st")
            .unwrap();
        let start = Start {
            at: Point {
                epoch: 1,
                step: 2,
                global_step: 4,
            },
            resume: true,
        };
        let mut resumed = Metrics::open(&path, &start, 3).unwrap();
        resumed.record(step(5)).unwrap();
        resumed.file.flush().unwrap();
        let kinds: Vec<(String, u64)> = lines(&path)
            .iter()
            .map(|l| {
                let kind = match l {
                    Line::Step(_) => "step",
                    Line::Epoch(_) => "epoch",
                    Line::Checkpoint(_) => "checkpoint",
                    Line::Restart(_) => "restart",
                };
                (kind.to_string(), l.global_step())
            })
            .collect();
        let expected = [
            ("step", 1),
            ("step", 2),
            ("epoch", 2),
            ("step", 3),
            ("step", 4),
            ("checkpoint", 4),
            ("step", 5),
        ];
        let expected: Vec<(String, u64)> =
            expected.iter().map(|(k, s)| (k.to_string(), *s)).collect();
        assert_eq!(kinds, expected);
    }
}
