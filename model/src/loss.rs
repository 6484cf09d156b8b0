//! Monodepth2's self-supervised loss: photometric reprojection with per-pixel minimum and
//! auto-masking, plus edge-aware smoothness, over four scales.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;
use config::LossConfig;

use crate::geometry::{backproject, disp_to_depth, project, warp};
use crate::resize::resize_bilinear;
use crate::ssim::ssim_loss;

const SSIM_WEIGHT: f64 = 0.85;

/// `pe(pred, target)`, `[B, 1, H, W]`: 0.85 SSIM + 0.15 L1, each averaged over channels, or
/// without `ssim` the L1 alone (Monodepth2's `--no_ssim`).
pub fn reprojection_loss<B: Backend>(
    pred: Tensor<B, 4>,
    target: Tensor<B, 4>,
    ssim: bool,
) -> Tensor<B, 4> {
    let l1 = (target.clone() - pred.clone()).abs().mean_dim(1);
    if !ssim {
        return l1;
    }
    ssim_loss(pred, target).mean_dim(1) * SSIM_WEIGHT + l1 * (1.0 - SSIM_WEIGHT)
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

/// The error each pixel contributes, `[B, 1, H, W]`, from the errors of the warped sources
/// and, for the auto-mask, of the unwarped ones, each `[B, sources, H, W]`: the minimum over
/// them all, as Monodepth2; with `average`, each group's mean over its sources first.
/// `identity_noise` (standard normal, one channel per source) breaks ties between a warped
/// and an unwarped source; averaged identity terms take its first channel.
pub fn per_pixel_error<B: Backend>(
    warped_losses: Tensor<B, 4>,
    identity_losses: Option<Tensor<B, 4>>,
    identity_noise: Option<Tensor<B, 4>>,
    average: bool,
) -> Tensor<B, 4> {
    let reduce = |losses: Tensor<B, 4>| {
        if average { losses.mean_dim(1) } else { losses }
    };
    let warped = reduce(warped_losses);
    let combined = match identity_losses.map(reduce) {
        None => warped,
        Some(identity) => Tensor::cat(vec![with_tie_break(identity, identity_noise), warped], 1),
    };
    // One channel is its own minimum; the reduction would be a kernel for nothing.
    if combined.dims()[1] == 1 {
        combined
    } else {
        combined.min_dim(1)
    }
}

/// The unwarped sources' errors with Monodepth2's tie-break noise added, where there is one.
fn with_tie_break<B: Backend>(identity: Tensor<B, 4>, noise: Option<Tensor<B, 4>>) -> Tensor<B, 4> {
    match noise {
        Some(noise) => {
            let channels = identity.dims()[1];
            identity + noise.narrow(1, 0, channels) * TIE_BREAK_SCALE
        }
        None => identity,
    }
}

/// Monodepth2's auto-mask `[N, 1, H, W]`, 1 where a warped source explains the target better
/// than every unwarped one (its `identity_selection`: a tie goes to the unwarped, as its
/// argmin does). The errors as [`per_pixel_error`] takes them.
pub fn auto_mask<B: Backend>(
    warped_losses: Tensor<B, 4>,
    identity_losses: Tensor<B, 4>,
    identity_noise: Option<Tensor<B, 4>>,
    average: bool,
) -> Tensor<B, 4> {
    let reduce = |losses: Tensor<B, 4>| {
        if average { losses.mean_dim(1) } else { losses }
    };
    let identity = with_tie_break(reduce(identity_losses), identity_noise);
    (reduce(warped_losses).min_dim(1))
        .lower(identity.min_dim(1))
        .float()
        .detach()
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
    /// Tie-break draws, standard normal: `[B, sources, H, W]` for one draw that serves every
    /// scale, or `[scales * B, sources, H, W]` (scale after scale) for one draw per scale;
    /// `None` for no noise.
    pub identity_noise: Option<Tensor<B, 4>>,
    /// The warp's `grid_sample` convention ([`warp`]'s `align_corners`).
    pub warp_align_corners: bool,
    /// Also give the auto-mask of every scale ([`PhotometricLoss::auto_masks`]).
    pub want_auto_masks: bool,
    /// Weights of each pixel's error `[B, 1, H, W]` (no gradient), one for every scale or one
    /// per loss scale: the self-discovered mask. `None` weighs every pixel 1.
    pub pixel_weights: Option<Vec<Tensor<B, 4>>>,
}

/// Monodepth2's loss and its two parts.
pub struct PhotometricLoss<B: Backend> {
    /// `reprojection + smoothness`.
    pub total: Tensor<B, 1>,
    /// The per-pixel error's mean over the pixels of every scale used.
    pub reprojection: Tensor<B, 1>,
    /// `mean over the scales s used of w L_s / 2^s`, `w` the smoothness weight.
    pub smoothness: Tensor<B, 1>,
    /// Depth at full resolution for each scale used (for distillation), `[B, 1, H, W]`.
    pub depths: Vec<Tensor<B, 4>>,
    /// Each scale's auto-mask `[B, 1, H, W]` ([`auto_mask`]), no gradient, where asked for
    /// and the loss auto-masks.
    pub auto_masks: Option<Vec<Tensor<B, 4>>>,
}

/// Full-resolution depth from a disparity at any scale, as the loss and the teacher use it.
pub fn full_resolution_depth<B: Backend>(
    disp: Tensor<B, 4>,
    size: [usize; 2],
    options: &LossConfig,
) -> Tensor<B, 4> {
    let disp = resize_bilinear(disp, size, false);
    disp_to_depth(disp, options.min_depth, options.max_depth).1
}

/// `n` copies of `t`, one after another along the batch. Not `repeat_dim`: burn 0.21's
/// gradient of `repeat_dim` sums neighbouring elements instead of the copies whenever the
/// repeated dimension is longer than one.
pub(crate) fn tile<B: Backend, const D: usize>(t: Tensor<B, D>, n: usize) -> Tensor<B, D> {
    Tensor::cat(vec![t; n], 0)
}

/// Monodepth2's multi-scale loss, over the decoder's disparities at scales 0..3 of which it
/// uses `options.scales`.
pub fn photometric_loss<B: Backend>(
    disps: &[Tensor<B, 4>],
    inputs: &LossInputs<B>,
    options: &LossConfig,
) -> PhotometricLoss<B> {
    let target = inputs.target[0].clone();
    let [batch, _, h, w] = target.dims();
    let (scales, n) = (options.scales.len(), inputs.sources.len());
    let pe = |pred, target| reprojection_loss(pred, target, options.ssim);
    // Per-pixel losses of a batch ordered source first, `[n * rest, 1, H, W]`, as
    // `[rest, n, H, W]`: one channel per source.
    let by_source = |loss: Tensor<B, 4>| {
        let [batch, _, _, _] = loss.dims();
        loss.reshape([n, batch / n, h, w]).swap_dims(0, 1)
    };
    let identity = options.automasking.then(|| {
        let identity = pe(
            Tensor::cat(inputs.sources.clone(), 0),
            tile(target.clone(), n),
        );
        tile(by_source(identity), scales)
    });
    // Every scale's disparity is compared at full resolution, so all scales and sources go
    // through the projection, the warp and the SSIM as one batch (source, then scale, then
    // image): each of their kernels runs once a step rather than once per scale and source.
    let depths: Vec<_> = options
        .scales
        .iter()
        .map(|&s| full_resolution_depth(disps[s].clone(), [h, w], options))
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
    let warped = warp(
        Tensor::cat(sources.collect(), 0),
        grid,
        inputs.warp_align_corners,
    );
    let warped = by_source(pe(warped, tile(target, n * scales)));
    // One draw may serve every scale (Monodepth2 draws anew at each): every scale's identity
    // terms compare the same full-resolution frames, and a draw per scale multiplies the
    // loader's cost of the noise.
    let noise = inputs.identity_noise.clone().map(|noise| {
        if noise.dims()[0] == batch {
            tile(noise, scales)
        } else {
            noise
        }
    });
    // All scales have the same number of pixels: the mean over them all is the mean of the
    // per-scale means.
    let auto_masks = identity
        .clone()
        .filter(|_| inputs.want_auto_masks)
        .map(|identity| {
            let masks = auto_mask(
                warped.clone(),
                identity,
                noise.clone(),
                options.avg_reprojection,
            );
            masks.chunk(scales, 0)
        });
    let errors = per_pixel_error(warped, identity, noise, options.avg_reprojection);
    let reprojection = match &inputs.pixel_weights {
        None => errors.mean(),
        Some(weights) if weights.len() == 1 => (errors * tile(weights[0].clone(), scales)).mean(),
        Some(weights) => (errors * Tensor::cat(weights.clone(), 0)).mean(),
    };
    let smoothness = options
        .scales
        .iter()
        .map(|&s| {
            smooth_loss(mean_normalised(disps[s].clone()), inputs.target[s].clone())
                * (options.disparity_smoothness / (1 << s) as f64)
        })
        .reduce(|a, b| a + b)
        .expect("at least one scale")
        / scales as f64;
    PhotometricLoss {
        total: reprojection.clone() + smoothness.clone(),
        reprojection,
        smoothness,
        depths,
        auto_masks,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;

    /// Three pixels, two sources: kept where the warped minimum is below the unwarped one,
    /// not on a tie; with averaging, the means compare.
    #[test]
    fn the_auto_mask_keeps_pixels_a_warp_explains_better() {
        let device = Default::default();
        let errors = |rows: [[f32; 3]; 2]| {
            Tensor::<Cpu, 2>::from_floats(rows, &device).reshape([1, 2, 1, 3])
        };
        let warped = errors([[0.1, 0.5, 0.3], [0.2, 0.4, 0.6]]);
        let identity = errors([[0.2, 0.3, 0.3], [0.5, 0.1, 0.4]]);
        let mask = |average| -> Vec<f32> {
            let mask = auto_mask(warped.clone(), identity.clone(), None, average);
            mask.into_data().to_vec().unwrap()
        };
        assert_eq!(mask(false), [1.0, 0.0, 0.0]);
        // Means: warped 0.15, 0.45, 0.45 against 0.35, 0.2, 0.35.
        assert_eq!(mask(true), [1.0, 0.0, 0.0]);
    }
}
