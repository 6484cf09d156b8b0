//! Depth evaluation, as Monodepth2's `evaluate_depth.py`.
//!
//! KITTI (`eigen`, `eigen_benchmark`): each predicted disparity is resized to its ground truth
//! with OpenCV's bilinear `resize`, inverted to depth, masked (Eigen: 1e-3 < gt < 80 inside
//! Garg's crop; benchmark: gt > 0), median-scaled per image, clamped to [1e-3, 80], and the
//! seven metrics are averaged over images. Make3D follows Monodepth2's issue #89 (see
//! [`make3d`]).

pub mod colormap;
pub mod make3d;
pub mod metrics;
mod opencv_resize;
pub mod picture;
pub mod predict;

use std::fmt::Write as _;

use rayon::prelude::*;

pub use opencv_resize::{resize_linear, resize_nearest};

use crate::metrics::{DepthErrors, compute_depth_errors};
use data::gt::DepthMap;
use data::npy::Array;

/// Lower end of Monodepth2's evaluation depth range, in metres.
pub const MIN_DEPTH: f32 = 1e-3;
/// Upper end of Monodepth2's evaluation depth range, in metres.
pub const MAX_DEPTH: f32 = 80.0;

/// Why an evaluation could not run.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The predictions are not an `[N, H, W]` array with one map per ground-truth image.
    #[error(
        "predictions must be an N x H x W array with one disparity map per ground truth ({expected}), got shape {shape:?}"
    )]
    PredictionShape {
        /// Shape of the predictions.
        shape: Vec<usize>,
        /// Number of ground-truth images (the `N` expected).
        expected: usize,
    },
    /// No pixel of an image's ground truth passes the protocol's mask.
    #[error("image {index} (split line {line}) has no valid ground-truth pixels")]
    NoValidPixels {
        /// Index of the image, from 0.
        index: usize,
        /// Its line in the split file (or test file list), from 1.
        line: usize,
    },
    /// Reading ground truth or predictions failed.
    #[error(transparent)]
    Data(#[from] data::DataError),
}

/// The KITTI evaluation splits.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum KittiProtocol {
    /// Projected velodyne ground truth, depth in (1e-3, 80) inside Garg's crop.
    Eigen,
    /// KITTI's improved ground truth, every pixel with gt > 0.
    EigenBenchmark,
}

impl KittiProtocol {
    /// The split's name, as Monodepth2 spells it (`eigen`, `eigen_benchmark`).
    pub fn name(self) -> &'static str {
        match self {
            KittiProtocol::Eigen => "eigen",
            KittiProtocol::EigenBenchmark => "eigen_benchmark",
        }
    }
}

/// How predicted depth is brought to metric scale before the metrics.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Scaling {
    /// Multiply by median(gt) / median(pred) per image (monocular models).
    pub median: bool,
    /// Multiply predictions by this first (Monodepth2's `--pred_depth_scale_factor`; 5.4 for
    /// its stereo models).
    pub factor: f32,
}

impl Default for Scaling {
    fn default() -> Self {
        Scaling {
            median: true,
            factor: 1.0,
        }
    }
}

/// The median of the per-image scale ratios, and the standard deviation of ratio / median.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RatioStats {
    /// Median of the per-image ratios median(gt) / median(pred).
    pub median: f64,
    /// Standard deviation of ratio / median (population, as NumPy's `std`).
    pub std: f64,
}

/// The result of one evaluation: mean metrics over images, and the scale ratios if median scaling
/// was on.
#[derive(Clone, Debug, PartialEq)]
pub struct EvalReport {
    /// `eigen`, `eigen_benchmark`, `make3d` or `make3d_authors`.
    pub protocol: &'static str,
    /// Number of images evaluated.
    pub images: usize,
    /// Metric names and their means over images, in Monodepth2's column order.
    pub metrics: Vec<(&'static str, f64)>,
    /// Statistics of the median-scaling ratios; `None` without median scaling.
    pub ratios: Option<RatioStats>,
}

impl EvalReport {
    fn new(
        protocol: &'static str,
        names: &[&'static str],
        per_image: &[Vec<f64>],
        ratios: &[f32],
    ) -> Self {
        let n = per_image.len() as f64;
        let metrics = names
            .iter()
            .enumerate()
            .map(|(m, &name)| (name, per_image.iter().map(|e| e[m]).sum::<f64>() / n))
            .collect();
        EvalReport {
            protocol,
            images: per_image.len(),
            metrics,
            ratios: (!ratios.is_empty()).then(|| ratio_stats(ratios)),
        }
    }

    /// The mean of metric `name` (as in [`metrics`](Self::metrics)), if it was computed.
    pub fn metric(&self, name: &str) -> Option<f64> {
        self.metrics
            .iter()
            .find(|(n, _)| *n == name)
            .map(|(_, v)| *v)
    }

    /// The summary Monodepth2 prints: scale ratios, then a header and a LaTeX-ready row.
    pub fn table(&self) -> String {
        let mut out = String::new();
        if let Some(r) = self.ratios {
            let _ = writeln!(
                out,
                " Scaling ratios | med: {:0.3} | std: {:0.3}",
                r.median, r.std
            );
        }
        out.push_str("\n  ");
        for (name, _) in &self.metrics {
            let _ = write!(out, "{name:>8} | ");
        }
        out.push('\n');
        for (_, value) in &self.metrics {
            let _ = write!(out, "&{value:8.3}  ");
        }
        out.push_str("\\\\\n");
        out
    }

    /// The report as a JSON object: protocol, images, metrics by name, and the scale ratio median
    /// and std (null without median scaling).
    pub fn to_json(&self) -> serde_json::Value {
        let metrics: serde_json::Map<String, serde_json::Value> = self
            .metrics
            .iter()
            .map(|(name, value)| (name.to_string(), serde_json::json!(value)))
            .collect();
        serde_json::json!({
            "protocol": self.protocol,
            "images": self.images,
            "metrics": metrics,
            "scale_ratio_median": self.ratios.map(|r| r.median),
            "scale_ratio_std": self.ratios.map(|r| r.std),
        })
    }
}

/// NumPy's median of f32 values (the mean of the two middle values for even counts).
pub(crate) fn median(values: &[f32]) -> f32 {
    let mut v = values.to_vec();
    let mid = v.len() / 2;
    let (lower, upper, _) = v.select_nth_unstable_by(mid, f32::total_cmp);
    let upper = *upper;
    if values.len() % 2 == 1 {
        upper
    } else {
        let below = lower.iter().copied().fold(f32::NEG_INFINITY, f32::max);
        (below + upper) / 2.0
    }
}

fn ratio_stats(ratios: &[f32]) -> RatioStats {
    let med = median(ratios);
    let normalised: Vec<f64> = ratios.iter().map(|&r| f64::from(r / med)).collect();
    let mean = normalised.iter().sum::<f64>() / normalised.len() as f64;
    let var = normalised.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / normalised.len() as f64;
    RatioStats {
        median: f64::from(med),
        std: var.sqrt(),
    }
}

/// Garg's crop as Monodepth2 computes it: rows `[r0, r1)`, columns `[c0, c1)`.
pub fn garg_crop(height: usize, width: usize) -> (usize, usize, usize, usize) {
    let (h, w) = (height as f64, width as f64);
    (
        (0.408_108_11 * h) as usize,
        (0.991_891_89 * h) as usize,
        (0.035_947_71 * w) as usize,
        (0.964_052_29 * w) as usize,
    )
}

/// Applies scaling (factor, optional median ratio) and Monodepth2's clamp to one image's
/// masked predictions; returns the ratio used.
fn scale_and_clamp(
    gt: &[f32],
    pred: &mut [f32],
    scaling: Scaling,
    clamp: (f32, f32),
) -> Option<f32> {
    for p in pred.iter_mut() {
        *p *= scaling.factor;
    }
    let ratio = scaling.median.then(|| median(gt) / median(pred));
    if let Some(r) = ratio {
        for p in pred.iter_mut() {
            *p *= r;
        }
    }
    for p in pred.iter_mut() {
        *p = p.clamp(clamp.0, clamp.1);
    }
    ratio
}

/// Evaluates `pred_disps` (`[N, h, w]`, in split order) against KITTI ground truth.
/// `lines` gives each image's split-file line, for error messages.
pub fn evaluate_kitti(
    gt: &[DepthMap],
    pred_disps: &Array,
    lines: &[usize],
    protocol: KittiProtocol,
    scaling: Scaling,
) -> Result<EvalReport, EvalError> {
    let [n, h, w] = pred_disps.shape[..] else {
        return Err(EvalError::PredictionShape {
            shape: pred_disps.shape.clone(),
            expected: gt.len(),
        });
    };
    if n != gt.len() {
        return Err(EvalError::PredictionShape {
            shape: pred_disps.shape.clone(),
            expected: gt.len(),
        });
    }
    let results: Vec<(DepthErrors, Option<f32>)> = gt
        .par_iter()
        .enumerate()
        .map(|(i, gt)| {
            let disp = resize_linear(
                &pred_disps.data[i * h * w..(i + 1) * h * w],
                h,
                w,
                gt.height,
                gt.width,
            );
            let (r0, r1, c0, c1) = garg_crop(gt.height, gt.width);
            let (mut gt_valid, mut pred_valid) = (Vec::new(), Vec::new());
            for (p, (&g, &d)) in gt.data.iter().zip(&disp).enumerate() {
                let (row, col) = (p / gt.width, p % gt.width);
                let valid = match protocol {
                    KittiProtocol::Eigen => {
                        g > MIN_DEPTH
                            && g < MAX_DEPTH
                            && (r0..r1).contains(&row)
                            && (c0..c1).contains(&col)
                    }
                    KittiProtocol::EigenBenchmark => g > 0.0,
                };
                if valid {
                    gt_valid.push(g);
                    pred_valid.push(1.0 / d);
                }
            }
            if gt_valid.is_empty() {
                return Err(EvalError::NoValidPixels {
                    index: i,
                    line: lines.get(i).copied().unwrap_or(i + 1),
                });
            }
            let ratio =
                scale_and_clamp(&gt_valid, &mut pred_valid, scaling, (MIN_DEPTH, MAX_DEPTH));
            Ok((compute_depth_errors(&gt_valid, &pred_valid), ratio))
        })
        .collect::<Result<_, _>>()?;
    let per_image: Vec<Vec<f64>> = results.iter().map(|(e, _)| e.values().to_vec()).collect();
    let ratios: Vec<f32> = results.iter().filter_map(|(_, r)| *r).collect();
    Ok(EvalReport::new(
        protocol.name(),
        &DepthErrors::NAMES,
        &per_image,
        &ratios,
    ))
}

/// Monodepth2's `disp_to_depth`: a sigmoid output in [0, 1] to the scaled disparity in
/// [1 / max_depth, 1 / min_depth] (what gets evaluated and saved) and its depth.
pub fn disp_to_depth(disp: f32, min_depth: f32, max_depth: f32) -> (f32, f32) {
    let min_disp = 1.0 / max_depth;
    let max_disp = 1.0 / min_depth;
    let scaled = min_disp + (max_disp - min_disp) * disp;
    (scaled, 1.0 / scaled)
}

/// Monodepth(1)'s post-processing as Monodepth2's `batch_post_process_disparity`, for one
/// `h x w` map: `left` is the prediction, `right` the prediction of the flipped image flipped
/// back; each side's outer 5% comes from the prediction that saw it un-occluded, the middle is
/// their mean.
pub fn post_process_disparity(left: &[f32], right: &[f32], h: usize, w: usize) -> Vec<f32> {
    let l_mask: Vec<f64> = (0..w)
        .map(|x| {
            let l = if w > 1 {
                x as f64 / (w - 1) as f64
            } else {
                0.0
            };
            1.0 - (20.0 * (l - 0.05)).clamp(0.0, 1.0)
        })
        .collect();
    (0..h * w)
        .map(|p| {
            let x = p % w;
            let (lm, rm) = (l_mask[x], l_mask[w - 1 - x]);
            let (l, r) = (f64::from(left[p]), f64::from(right[p]));
            (rm * l + lm * r + (1.0 - lm - rm) * 0.5 * (l + r)) as f32
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn numpy_median() {
        assert_eq!(median(&[3.0, 1.0, 2.0]), 2.0);
        assert_eq!(median(&[4.0, 1.0, 3.0, 2.0]), 2.5);
        assert_eq!(median(&[5.0]), 5.0);
    }

    #[test]
    fn garg_crop_of_kitti() {
        // Monodepth2's crop on 375 x 1242: rows 153..371, columns 44..1197.
        assert_eq!(garg_crop(375, 1242), (153, 371, 44, 1197));
    }

    #[test]
    fn perfect_and_scaled_predictions() {
        let (h, w) = (20, 30);
        let gt = DepthMap {
            height: h,
            width: w,
            data: (0..h * w).map(|p| 2.0 + (p % 37) as f32).collect(),
        };
        for factor in [1.0, 3.0] {
            let disps = Array::new(vec![1, h, w], gt.data.iter().map(|d| factor / d).collect());
            for protocol in [KittiProtocol::Eigen, KittiProtocol::EigenBenchmark] {
                let report = evaluate_kitti(
                    std::slice::from_ref(&gt),
                    &disps,
                    &[1],
                    protocol,
                    Scaling::default(),
                )
                .unwrap();
                assert!(report.metric("abs_rel").unwrap() < 1e-6, "{report:?}");
                assert_eq!(report.metric("a1"), Some(1.0));
                let ratio = report.ratios.unwrap().median;
                assert!((ratio - factor as f64).abs() < 1e-5);
            }
        }
    }

    #[test]
    fn empty_mask_is_an_error_naming_the_line() {
        let gt = DepthMap::zeros(4, 4);
        let disps = Array::new(vec![1, 4, 4], vec![1.0; 16]);
        let err = evaluate_kitti(
            &[gt],
            &disps,
            &[7],
            KittiProtocol::EigenBenchmark,
            Scaling::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("line 7"), "{err}");
    }

    #[test]
    fn post_processing_takes_edges_from_the_unoccluded_side() {
        let (h, w) = (1, 41);
        let left = vec![1.0; w];
        let right = vec![3.0; w];
        let out = post_process_disparity(&left, &right, h, w);
        assert_eq!(out[0], 3.0, "left edge from the flipped prediction");
        assert_eq!(out[w - 1], 1.0, "right edge from the plain prediction");
        assert_eq!(out[w / 2], 2.0);
    }
}
