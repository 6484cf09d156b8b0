//! Monodepth2's self-supervised loss: photometric reprojection with per-pixel minimum and
//! auto-masking, plus edge-aware smoothness, over four scales.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

use crate::geometry::{MAX_DEPTH, MIN_DEPTH, backproject, disp_to_depth, project, warp};
use crate::resize::resize_bilinear;
use crate::ssim::ssim_loss;

const SSIM_WEIGHT: f64 = 0.85;
/// Smoothness weight at scale 0; scale s uses `SMOOTHNESS_WEIGHT / 2^s`.
pub const SMOOTHNESS_WEIGHT: f64 = 1e-3;

/// `pe(pred, target)`: 0.85 SSIM + 0.15 L1, each averaged over channels, `[B, 1, H, W]`.
pub fn reprojection_loss<B: Backend>(pred: Tensor<B, 4>, target: Tensor<B, 4>) -> Tensor<B, 4> {
    let l1 = (target.clone() - pred.clone()).abs().mean_dim(1);
    let ssim = ssim_loss(pred, target).mean_dim(1);
    ssim * SSIM_WEIGHT + l1 * (1.0 - SSIM_WEIGHT)
}

/// Edge-aware smoothness of a (mean-normalised) disparity against its image.
pub fn smooth_loss<B: Backend>(disp: Tensor<B, 4>, image: Tensor<B, 4>) -> Tensor<B, 1> {
    let [_, _, h, w] = disp.dims();
    let dx = |t: Tensor<B, 4>| (t.clone().narrow(3, 0, w - 1) - t.narrow(3, 1, w - 1)).abs();
    let dy = |t: Tensor<B, 4>| (t.clone().narrow(2, 0, h - 1) - t.narrow(2, 1, h - 1)).abs();
    let weight_x = dx(image.clone()).mean_dim(1).neg().exp();
    let weight_y = dy(image).mean_dim(1).neg().exp();
    (dx(disp.clone()) * weight_x).mean() + (dy(disp) * weight_y).mean()
}

/// Disparity divided by its per-image mean, the quantity Monodepth2 smooths.
pub fn mean_normalised<B: Backend>(disp: Tensor<B, 4>) -> Tensor<B, 4> {
    let mean = disp.clone().mean_dim(3).mean_dim(2);
    disp / (mean + 1e-7)
}

/// Monodepth2's tie-break noise: standard normal draws scaled by this, added to the identity
/// terms so that a static pixel does not tie between warped and unwarped sources.
const TIE_BREAK_SCALE: f64 = 1e-5;

/// Per-pixel minimum over the warped sources and, as the auto-mask, the unwarped sources,
/// each `[B, sources, H, W]`. `identity_noise` (standard normal, one channel per source)
/// breaks ties as Monodepth2's.
pub fn min_reprojection<B: Backend>(
    warped_losses: Tensor<B, 4>,
    identity_losses: Tensor<B, 4>,
    identity_noise: Option<Tensor<B, 4>>,
) -> Tensor<B, 4> {
    let identity = match identity_noise {
        Some(noise) => identity_losses + noise * TIE_BREAK_SCALE,
        None => identity_losses,
    };
    Tensor::cat(vec![identity, warped_losses], 1).min_dim(1)
}

/// A target frame, its source frames with the poses that map target to source, and cameras.
pub struct LossInputs<B: Backend> {
    /// The target at scales 0..3 (scale 0 full resolution), un-jittered.
    pub target: Vec<Tensor<B, 4>>,
    /// Source frames at full resolution, un-jittered.
    pub sources: Vec<Tensor<B, 4>>,
    /// `T_target->source` per source `[B, 4, 4]`.
    pub poses: Vec<Tensor<B, 3>>,
    /// Intrinsics `[B, 4, 4]` at full resolution.
    pub k: Tensor<B, 3>,
    /// Their inverses `[B, 4, 4]`.
    pub inv_k: Tensor<B, 3>,
    /// Tie-break draws `[B, sources, H, W]`, standard normal; `None` for no noise.
    pub identity_noise: Option<Tensor<B, 4>>,
}

/// Per-scale terms of the total loss.
pub struct PhotometricLoss<B: Backend> {
    /// Mean over the four scales of `L_pe + 1e-3 L_s / 2^s`.
    pub total: Tensor<B, 1>,
    /// Depth at full resolution for each scale (for distillation), `[B, 1, H, W]`.
    pub depths: Vec<Tensor<B, 4>>,
}

/// Full-resolution depth from a disparity at any scale, as the loss and the teacher use it.
pub fn full_resolution_depth<B: Backend>(disp: Tensor<B, 4>, size: [usize; 2]) -> Tensor<B, 4> {
    disp_to_depth(resize_bilinear(disp, size, false), MIN_DEPTH, MAX_DEPTH).1
}

/// `n` copies of `t`, one after another along the batch. Not `repeat_dim`: burn 0.21's
/// gradient of `repeat_dim` sums neighbouring elements instead of the copies whenever the
/// repeated dimension is longer than one.
pub(crate) fn tile<B: Backend, const D: usize>(t: Tensor<B, D>, n: usize) -> Tensor<B, D> {
    Tensor::cat(vec![t; n], 0)
}

/// Monodepth2's multi-scale loss for disparities at scales 0..3.
pub fn photometric_loss<B: Backend>(
    disps: &[Tensor<B, 4>],
    inputs: &LossInputs<B>,
) -> PhotometricLoss<B> {
    let target = inputs.target[0].clone();
    let [_, _, h, w] = target.dims();
    let (scales, n) = (disps.len(), inputs.sources.len());
    // Per-pixel losses of a batch ordered source first, `[n * rest, 1, H, W]`, as
    // `[rest, n, H, W]`: one channel per source.
    let by_source = |loss: Tensor<B, 4>| {
        let [batch, _, _, _] = loss.dims();
        loss.reshape([n, batch / n, h, w]).swap_dims(0, 1)
    };
    let identity = by_source(reprojection_loss(
        Tensor::cat(inputs.sources.clone(), 0),
        tile(target.clone(), n),
    ));
    // Every scale's disparity is compared at full resolution, so all scales and sources go
    // through the projection, the warp and the SSIM as one batch (source, then scale, then
    // image): each of their kernels runs once a step rather than once per scale and source.
    let depths: Vec<_> = disps
        .iter()
        .map(|disp| full_resolution_depth(disp.clone(), [h, w]))
        .collect();
    let points = backproject(
        Tensor::cat(depths.clone(), 0),
        tile(inputs.inv_k.clone(), scales),
    );
    // Each source and its pose once per scale.
    let sources = inputs.sources.iter().map(|s| tile(s.clone(), scales));
    let poses = inputs.poses.iter().map(|p| tile(p.clone(), scales));
    let grid = project(
        tile(points, n),
        tile(inputs.k.clone(), n * scales),
        Tensor::cat(poses.collect(), 0),
        [h, w],
    );
    let warped = warp(Tensor::cat(sources.collect(), 0), grid);
    let warped = by_source(reprojection_loss(warped, tile(target, n * scales)));
    // One draw serves the four scales (Monodepth2 draws anew at each): every scale's identity
    // terms compare the same full-resolution frames, and four draws would quadruple the
    // loader's cost of the noise.
    let noise = inputs
        .identity_noise
        .clone()
        .map(|noise| tile(noise, scales));
    // All scales have the same number of pixels: the mean over them all is the mean of the
    // per-scale means.
    let photometric = min_reprojection(warped, tile(identity, scales), noise).mean();
    let smoothness = disps
        .iter()
        .zip(&inputs.target)
        .enumerate()
        .map(|(scale, (disp, image))| {
            smooth_loss(mean_normalised(disp.clone()), image.clone())
                * (SMOOTHNESS_WEIGHT / (1 << scale) as f64)
        })
        .reduce(|a, b| a + b)
        .expect("at least one scale");
    PhotometricLoss {
        total: photometric + smoothness / scales as f64,
        depths,
    }
}
