//! The multiview check: which teacher depths agree with the other views.
//!
//! Every target pixel is lifted with the teacher's depth, moved into a source view, re-lifted
//! there with the source's teacher depth and brought back. Where the round trip misses the
//! pixel (reprojection error) or the depth (geometric error) by much more than the image's
//! typical error, the teacher is not trusted. Batched tensor ops, once per step, no gradient.

use burn::tensor::backend::Backend;
use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
use burn::tensor::{Bool, Tensor};
use config::MaskKind;

use crate::geometry::{backproject, pixel_grid, sampling_grid, small_matmul};

/// Round-trip errors of a batch of (target, source) pairs, each `[B, 1, H, W]`, zero where
/// invalid. Several source views of one target batch are checked in one pass by stacking
/// them along the batch, view after view.
#[derive(Clone, Debug)]
pub struct ViewCheck<B: Backend> {
    /// 1 where the target pixel lands in the source image in front of the camera and comes
    /// back in front of the target camera.
    pub valid: Tensor<B, 4>,
    /// `||p0' - p0||` in pixels.
    pub e_reproj: Tensor<B, 4>,
    /// `|Z0' - Z0| / Z0`.
    pub e_geo: Tensor<B, 4>,
}

/// Pixel coordinates `[B, 2, N]` and camera depth `[B, 1, N]` of points `[B, 4, N]`.
fn to_pixels<B: Backend>(k: Tensor<B, 3>, points: Tensor<B, 3>) -> (Tensor<B, 3>, Tensor<B, 3>) {
    let cam = small_matmul(k.narrow(1, 0, 3), points);
    let z = cam.clone().narrow(1, 2, 1);
    (cam.narrow(1, 0, 2) / z.clone(), z)
}

/// Round trip target -> source -> target for each pair of the batch, with poses
/// `T_target->source`.
///
/// Written in the round trip's displacement rather than its end point, which f32 cannot hold
/// precisely enough: with `K^-1 [p1, 1] = P1 / Z1`, the re-lifted point is `P1' = (Zs / Z1) P1`,
/// so `P0' = P0 + r R^T P1` with `r = (Zs - Z1) / Z1`, and the errors follow from `K (P0' - P0)`
/// without ever subtracting two nearly equal pixel coordinates.
pub fn check_views<B: Backend>(
    target_depth: Tensor<B, 4>,
    source_depth: Tensor<B, 4>,
    pose: Tensor<B, 3>,
    k: Tensor<B, 3>,
    inv_k: Tensor<B, 3>,
) -> ViewCheck<B> {
    let [b, _, h, w] = target_depth.dims();
    let device = target_depth.device();
    let n = h * w;
    let z0 = target_depth.clone().reshape([b, 1, n]);

    let p1_cam = small_matmul(pose.clone(), backproject(target_depth, inv_k)).narrow(1, 0, 3);
    let k3 = k.narrow(1, 0, 3).narrow(2, 0, 3);
    let (p1, z1) = to_pixels(k3.clone(), p1_cam.clone());
    let (x1, y1) = (p1.clone().narrow(1, 0, 1), p1.clone().narrow(1, 1, 1));
    let inside = x1
        .clone()
        .greater_equal_elem(0.0)
        .bool_and(x1.lower_equal_elem((w - 1) as f64))
        .bool_and(y1.clone().greater_equal_elem(0.0))
        .bool_and(y1.lower_equal_elem((h - 1) as f64))
        .bool_and(z1.clone().greater_elem(0.0));

    // Source depth at p1, bilinear with pixel centres at integers (align_corners=true).
    let norm = Tensor::<B, 3>::from_data(
        [[[2.0 / (w - 1).max(1) as f32], [2.0 / (h - 1).max(1) as f32]]],
        &device,
    );
    let grid = sampling_grid(p1 * norm - 1.0, [h, w]);
    let options = GridSampleOptions::new(InterpolateMode::Bilinear)
        .with_padding_mode(GridSamplePaddingMode::Border)
        .with_align_corners(true);
    let zs = source_depth
        .grid_sample_2d(grid, options)
        .reshape([b, 1, n]);

    let ratio = (zs - z1.clone()) / z1;
    let rotation_t = pose.narrow(1, 0, 3).narrow(2, 0, 3).swap_dims(1, 2);
    let displacement = small_matmul(k3, small_matmul(rotation_t, p1_cam) * ratio); // K (P0' - P0)
    let dz = displacement.clone().narrow(1, 2, 1);
    let z0_back = z0.clone() + dz.clone();
    let valid = inside.bool_and(z0_back.clone().greater_elem(0.0)).float();

    let p0 = pixel_grid::<B>(h, w, &device).narrow(1, 0, 2);
    let pixel_shift = (displacement.narrow(1, 0, 2) - p0 * dz.clone()) / z0_back;
    let e_reproj = pixel_shift.square().sum_dim(1).sqrt() * valid.clone();
    let e_geo = dz.abs() / z0 * valid.clone();
    let shape = [b, 1, h, w];
    ViewCheck {
        valid: valid.reshape(shape),
        e_reproj: e_reproj.reshape(shape),
        e_geo: e_geo.reshape(shape),
    }
}

/// Per-image mean of `values` over `valid` pixels, `[B, 1, 1, 1]`.
fn masked_mean<B: Backend>(values: Tensor<B, 4>, valid: Tensor<B, 4>) -> Tensor<B, 4> {
    let sum = |t: Tensor<B, 4>| t.sum_dim(3).sum_dim(2);
    sum(values * valid.clone()) / sum(valid).clamp_min(1.0)
}

/// The pixels each check keeps under the threshold rule, against its own image's means.
fn keep_hard<B: Backend>(view: &ViewCheck<B>, alpha: f64, beta: f64) -> Tensor<B, 4, Bool> {
    let mean_r = masked_mean(view.e_reproj.clone(), view.valid.clone());
    let mean_g = masked_mean(view.e_geo.clone(), view.valid.clone());
    view.valid
        .clone()
        .greater_elem(0.5)
        .bool_and(view.e_reproj.clone().lower(mean_r * alpha))
        .bool_and(view.e_geo.clone().lower(mean_g * beta))
}

/// The distillation mask `[B, 1, H, W]` from the checks of `views` source views stacked
/// along the batch (view, image): a pixel is kept where every view keeps it.
pub fn distillation_mask<B: Backend>(
    checks: &ViewCheck<B>,
    views: usize,
    kind: MaskKind,
    alpha: f64,
    beta: f64,
) -> Tensor<B, 4> {
    let [stacked, _, h, w] = checks.valid.dims();
    let batch = stacked / views;
    assert_eq!(batch * views, stacked, "{stacked} checks of {views} views");
    let over_views = |t: Tensor<B, 4>| {
        t.reshape([views, batch, h, w])
            .min_dim(0)
            .reshape([batch, 1, h, w])
    };
    match kind {
        MaskKind::None => Tensor::ones([batch, 1, h, w], &checks.valid.device()),
        MaskKind::Hard => over_views(keep_hard(checks, alpha, beta).float()),
        // The fuzzy intersection of the per-view soft masks.
        MaskKind::Soft => {
            over_views((checks.e_geo.clone().neg() + 1.0).clamp(0.0, 1.0) * checks.valid.clone())
        }
    }
}
