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

/// Per-pixel minimum over the warped sources and, as the auto-mask, the unwarped sources.
/// `identity_noise` (standard normal, one channel per source) breaks ties as Monodepth2's.
pub fn min_reprojection<B: Backend>(
    warped_losses: Vec<Tensor<B, 4>>,
    identity_losses: Vec<Tensor<B, 4>>,
    identity_noise: Option<Tensor<B, 4>>,
) -> Tensor<B, 4> {
    let mut identity = Tensor::cat(identity_losses, 1);
    if let Some(noise) = identity_noise {
        identity = identity + noise * TIE_BREAK_SCALE;
    }
    Tensor::cat(vec![identity, Tensor::cat(warped_losses, 1)], 1).min_dim(1)
}

/// A target frame, its source frames with the poses that map target to source, and cameras.
pub struct LossInputs<B: Backend> {
    /// The target at scales 0..3 (scale 0 full resolution), un-jittered.
    pub target: Vec<Tensor<B, 4>>,
    /// Source frames at full resolution, un-jittered.
    pub sources: Vec<Tensor<B, 4>>,
    /// `T_target->source` per source `[B, 4, 4]`.
    pub poses: Vec<Tensor<B, 3>>,
    pub k: Tensor<B, 3>,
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

/// Monodepth2's multi-scale loss for disparities at scales 0..3.
pub fn photometric_loss<B: Backend>(
    disps: &[Tensor<B, 4>],
    inputs: &LossInputs<B>,
) -> PhotometricLoss<B> {
    let target = inputs.target[0].clone();
    let [_, _, h, w] = target.dims();
    let identity: Vec<_> = inputs
        .sources
        .iter()
        .map(|source| reprojection_loss(source.clone(), target.clone()))
        .collect();
    let mut total = Tensor::zeros([1], &target.device());
    let mut depths = Vec::with_capacity(disps.len());
    for (scale, disp) in disps.iter().enumerate() {
        let depth = full_resolution_depth(disp.clone(), [h, w]);
        let points = backproject(depth.clone(), inputs.inv_k.clone());
        let warped: Vec<_> = inputs
            .sources
            .iter()
            .zip(&inputs.poses)
            .map(|(source, pose)| {
                let grid = project(points.clone(), inputs.k.clone(), pose.clone(), [h, w]);
                reprojection_loss(warp(source.clone(), grid), target.clone())
            })
            .collect();
        // One draw serves the four scales (Monodepth2 draws anew at each): every scale's
        // identity terms compare the same full-resolution frames, and four draws would
        // quadruple the loader's cost of the noise.
        let pe = min_reprojection(warped, identity.clone(), inputs.identity_noise.clone()).mean();
        let smooth = smooth_loss(mean_normalised(disp.clone()), inputs.target[scale].clone());
        total = total + pe + smooth * (SMOOTHNESS_WEIGHT / (1 << scale) as f64);
        depths.push(depth);
    }
    PhotometricLoss {
        total: total / disps.len() as f64,
        depths,
    }
}
