//! Validation after every epoch: each rank runs the student on its share of the held-out
//! split (every line once over all ranks, in split order), and the ranks sum their figures
//! over the ring, so the result is the whole split's whatever the number of workers.

use std::collections::HashMap;
use std::sync::Arc;

use anyhow::{Context, Result, ensure};
use burn::tensor::backend::Backend;
use config::TrainConfig;
use data::gt::{DepthMap, GroundTruthFile};
use data::kitti::read_split;
use data::loader::{Batch, DatasetOptions, EpochLoader, LoaderConfig, SampleOrder, TripletDataset};
use data::npy::Array;
use eval::metrics::DepthErrors;
use eval::{KittiProtocol, Scaling, disp_to_depth, evaluate_kitti};
use model::nets::Monodepth;
use model::validation::validate;

/// The held-out split and, when given, its ground truth.
pub struct Validator {
    dataset: Arc<TripletDataset>,
    loader: LoaderConfig,
    ground_truth: Option<GroundTruth>,
}

/// The ground-truth file of the split, and which of its maps each split line has.
struct GroundTruth {
    file: GroundTruthFile,
    /// Split line number (1-based) to the map's position: the lines in order.
    index_of_line: HashMap<usize, usize>,
}

/// Sums over samples, then figures, in this order: what the ring adds up. After the losses
/// come the samples validated, the frames skipped as bad (`--skip-bad`), the ranks whose
/// validation failed, then with ground truth the metrics' sums and the samples evaluated.
const LOSS_SUMS: [&str; 2] = ["photometric", "smoothness"];

impl Validator {
    /// This rank's validator of `config.val_split`, if the run validates.
    pub fn open(config: &TrainConfig, rank: usize, world: usize) -> Result<Option<Self>> {
        let Some(split) = &config.val_split else {
            return Ok(None);
        };
        let options = DatasetOptions {
            skip_missing: config.skip_missing,
            ..DatasetOptions::default()
        };
        let dataset = TripletDataset::open(&config.data, split, options)
            .with_context(|| format!("opening the validation split {}", split.display()))?;
        ensure!(
            !dataset.is_empty(),
            "the validation split {} has no usable lines",
            split.display()
        );
        let ground_truth = match &config.val_gt {
            Some(path) => Some(GroundTruth::open(path, split)?),
            None => None,
        };
        let loader = LoaderConfig {
            height: config.height,
            width: config.width,
            batch_size: config.batch_size,
            augment: false,
            seed: config.seed,
            rank,
            world_size: world,
            prefetch: 2,
            tie_break_draws: 0,
            order: SampleOrder::InOrder,
            // The training's policy for bad input holds for validation too.
            skip_bad: config.skip_bad,
            ..LoaderConfig::default()
        };
        Ok(Some(Validator {
            dataset: Arc::new(dataset),
            loader,
            ground_truth,
        }))
    }

    /// This rank's sums, laid out as [`figures`] reads them once the ring has averaged them,
    /// and its first batch (the frames shown in TensorBoard, on rank 0). A failure (a bad
    /// frame without --skip-bad) is logged and counted in the sums rather than returned: every
    /// rank still joins the ring, and the epoch's checkpoint is written without the figures.
    pub fn local_sums<B: Backend>(
        &mut self,
        networks: &Monodepth<B>,
        config: &TrainConfig,
        device: &B::Device,
    ) -> (Vec<f32>, Option<Batch>) {
        let mut sums = Sums::new(self.ground_truth.is_some());
        let mut first = None;
        if let Err(error) = self.accumulate(networks, config, device, &mut sums, &mut first) {
            tracing::error!(
                "rank {}: validation failed, its figures are left out of this checkpoint: \
                 {error:#}",
                self.loader.rank
            );
            sums = Sums::new(self.ground_truth.is_some());
            sums.failed = 1;
        }
        (sums.into_vec(), first)
    }

    fn accumulate<B: Backend>(
        &mut self,
        networks: &Monodepth<B>,
        config: &TrainConfig,
        device: &B::Device,
        sums: &mut Sums,
        first: &mut Option<Batch>,
    ) -> Result<()> {
        let mut loader = EpochLoader::new(Arc::clone(&self.dataset), self.loader.clone(), 0)?;
        for batch in loader.by_ref() {
            let batch = batch.context(
                "loading a validation batch (--skip-bad skips frames that cannot be read)",
            )?;
            if batch.is_empty() {
                continue;
            }
            let out = validate(networks, &batch, config, device);
            let n = batch.len();
            sums.losses[0] += f64::from(out.photometric) * n as f64;
            sums.losses[1] += f64::from(out.smoothness) * n as f64;
            sums.samples += n;
            if let Some(gt) = &mut self.ground_truth {
                let scaled = scaled_disparities(&out.disparities, config);
                let errors = gt.errors(&batch, scaled, &self.dataset)?;
                for (sum, mean) in sums.metrics.iter_mut().flatten().zip(errors) {
                    *sum += mean * n as f64;
                }
                sums.evaluated += n;
            }
            first.get_or_insert(batch);
        }
        sums.skipped = loader.skipped_bad();
        if sums.skipped > 0 {
            tracing::warn!(
                "rank {}: validation skipped {} bad frame(s) (--skip-bad)",
                self.loader.rank,
                sums.skipped
            );
        }
        Ok(())
    }
}

/// One rank's validation sums, before the ring adds them up.
struct Sums {
    losses: [f64; LOSS_SUMS.len()],
    samples: usize,
    skipped: usize,
    failed: usize,
    /// With ground truth: the metrics' sums and how many samples they are of.
    metrics: Option<[f64; DepthErrors::NAMES.len()]>,
    evaluated: usize,
}

impl Sums {
    fn new(with_ground_truth: bool) -> Self {
        Sums {
            losses: [0.0; LOSS_SUMS.len()],
            samples: 0,
            skipped: 0,
            failed: 0,
            metrics: with_ground_truth.then_some([0.0; DepthErrors::NAMES.len()]),
            evaluated: 0,
        }
    }

    /// The layout LOSS_SUMS describes.
    fn into_vec(self) -> Vec<f32> {
        let mut sums: Vec<f32> = self.losses.iter().map(|&v| v as f32).collect();
        sums.extend([self.samples, self.skipped, self.failed].map(|n| n as f32));
        if let Some(metrics) = self.metrics {
            sums.extend(metrics.iter().map(|&v| v as f32));
            sums.push(self.evaluated as f32);
        }
        sums
    }
}

/// The split's figures from the ranks' sums (summed, or all scaled alike by averaging): the
/// losses and metrics as means over the samples, `skipped_bad` as the share of frames skipped,
/// and only `failed_ranks` (the share of ranks whose validation failed) when one did.
pub fn figures(sums: &[f32]) -> HashMap<String, f64> {
    let mean_of = |values: &[f32], count: f32| -> Vec<f64> {
        values
            .iter()
            .map(|&v| f64::from(v) / f64::from(count.max(f32::MIN_POSITIVE)))
            .collect()
    };
    let (losses, rest) = sums.split_at(LOSS_SUMS.len());
    let [samples, skipped, failed] = [rest[0], rest[1], rest[2]].map(f64::from);
    // Each rank adds 0 or 1, and the ring's mean divides by the ranks.
    if failed > 0.0 {
        return HashMap::from([("failed_ranks".into(), failed)]);
    }
    let mut figures: HashMap<String, f64> = LOSS_SUMS
        .iter()
        .map(|name| name.to_string())
        .zip(mean_of(losses, rest[0]))
        .collect();
    figures.insert(
        "loss".into(),
        figures["photometric"] + figures["smoothness"],
    );
    figures.insert(
        "skipped_bad".into(),
        skipped / (samples + skipped).max(1e-30),
    );
    if let Some((&count, metrics)) = rest[3..].split_last() {
        let names = DepthErrors::NAMES.iter().map(|name| name.to_string());
        figures.extend(names.zip(mean_of(metrics, count)));
    }
    figures
}

/// Sigmoid disparities `[n, h, w]` as the scaled disparities evaluation compares.
fn scaled_disparities(disparities: &[f32], config: &TrainConfig) -> Array {
    let (min, max) = (config.loss.min_depth as f32, config.loss.max_depth as f32);
    let scaled = disparities
        .iter()
        .map(|&d| disp_to_depth(d, min, max).0)
        .collect();
    let n = disparities.len() / (config.height * config.width);
    Array::new(vec![n, config.height, config.width], scaled)
}

impl GroundTruth {
    fn open(path: &std::path::Path, split: &std::path::Path) -> Result<Self> {
        let file = GroundTruthFile::open(path)
            .with_context(|| format!("opening the validation ground truth {}", path.display()))?;
        let entries = read_split(split)?;
        ensure!(
            file.len() == entries.len(),
            "the validation ground truth {} has {} maps for the {} lines of {}: export it \
             from that split (`monodist export-gt`)",
            path.display(),
            file.len(),
            entries.len(),
            split.display()
        );
        let index_of_line = entries
            .iter()
            .enumerate()
            .map(|(i, e)| (e.line, i))
            .collect();
        Ok(GroundTruth {
            file,
            index_of_line,
        })
    }

    /// The Eigen metrics' means over `batch`, with median scaling as for a monocular model.
    fn errors(
        &mut self,
        batch: &Batch,
        scaled: Array,
        dataset: &TripletDataset,
    ) -> Result<Vec<f64>> {
        let lines: Vec<usize> = batch
            .indices
            .iter()
            .map(|&i| dataset.triplets[i].entry.line)
            .collect();
        let maps: Vec<DepthMap> = lines
            .iter()
            .map(|line| self.file.depth(self.index_of_line[line]))
            .collect::<Result<_, _>>()?;
        let report = evaluate_kitti(
            &maps,
            &scaled,
            &lines,
            KittiProtocol::Eigen,
            Scaling::default(),
        )?;
        Ok(report.metrics.iter().map(|(_, mean)| *mean).collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn figures_are_the_means_of_the_summed_figures() {
        // Two samples, one of them evaluated against ground truth; two frames skipped.
        let mut sums = vec![0.4, 0.02, 2.0, 2.0, 0.0];
        sums.extend((1..=7).map(|v| v as f32 * 0.5));
        sums.push(1.0);
        let got = figures(&sums);
        assert!((got["photometric"] - 0.2).abs() < 1e-7);
        assert!((got["loss"] - 0.21).abs() < 1e-7);
        assert_eq!(got["abs_rel"], 0.5);
        assert_eq!(got["a3"], 3.5);
        assert_eq!(got["skipped_bad"], 0.5);
        // Scaling every sum alike (the ring's mean over ranks) changes nothing.
        let halved: Vec<f32> = sums.iter().map(|v| v / 2.0).collect();
        assert_eq!(figures(&halved)["abs_rel"], 0.5);
        assert_eq!(figures(&halved)["skipped_bad"], 0.5);
        assert!(!figures(&[0.4, 0.02, 2.0, 0.0, 0.0]).contains_key("abs_rel"));
    }

    #[test]
    fn a_failed_rank_leaves_only_the_share_that_failed() {
        // One rank of two failed: its sums are zeros and 1 failure; the ring's mean halves.
        let one_ok = Sums {
            samples: 4,
            ..Sums::new(false)
        };
        let failed = Sums {
            failed: 1,
            ..Sums::new(false)
        };
        let mean: Vec<f32> = one_ok
            .into_vec()
            .iter()
            .zip(failed.into_vec())
            .map(|(a, b)| (a + b) / 2.0)
            .collect();
        let got = figures(&mean);
        assert_eq!(got, HashMap::from([("failed_ranks".to_string(), 0.5)]));
    }
}
