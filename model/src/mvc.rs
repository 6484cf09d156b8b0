//! The multiview check: which teacher depths agree with the other views.
//!
//! Every target pixel is lifted with the teacher's depth, moved into a source view, re-lifted
//! there with the source's teacher depth and brought back. Where the round trip misses the
//! pixel (reprojection error) or the depth (geometric error) by much more than the image's
//! typical error, the teacher is not trusted. Batched tensor ops, once per step, no gradient.

use burn::tensor::backend::Backend;
use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
use burn::tensor::{Bool, Int, Tensor};
use config::{CheckTest, DepthSampling, MaskKind, MethodConfig};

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
    /// `|Z0' - Z0| / Z0` at every pixel, invalid ones included (where a point outside the
    /// source reads the sampling's border value).
    pub e_geo_everywhere: Tensor<B, 4>,
    /// `r = (Zs - Z1) / Z1`: the source's depth sampled where the target point lands, `Zs`,
    /// against that point's depth seen from the source, `Z1` (the round trip's own ratio).
    pub depth_ratio: Tensor<B, 4>,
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
    sampling: DepthSampling,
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

    let zs = match sampling {
        DepthSampling::Bilinear => bilinear_at(source_depth, p1),
        DepthSampling::Remap32 => remap32_at(source_depth, p1),
    };

    let ratio = (zs - z1.clone()) / z1;
    let rotation_t = pose.narrow(1, 0, 3).narrow(2, 0, 3).swap_dims(1, 2);
    let displacement = small_matmul(k3, small_matmul(rotation_t, p1_cam) * ratio.clone()); // K (P0' - P0)
    let dz = displacement.clone().narrow(1, 2, 1);
    let z0_back = z0.clone() + dz.clone();
    let valid = inside.bool_and(z0_back.clone().greater_elem(0.0)).float();

    let p0 = pixel_grid::<B>(h, w, &device).narrow(1, 0, 2);
    let pixel_shift = (displacement.narrow(1, 0, 2) - p0 * dz.clone()) / z0_back;
    let e_reproj = pixel_shift.square().sum_dim(1).sqrt() * valid.clone();
    let e_geo_everywhere = dz.abs() / z0;
    let e_geo = e_geo_everywhere.clone() * valid.clone();
    let shape = [b, 1, h, w];
    ViewCheck {
        depth_ratio: ratio.reshape(shape),
        valid: valid.reshape(shape),
        e_reproj: e_reproj.reshape(shape),
        e_geo: e_geo.reshape(shape),
        e_geo_everywhere: e_geo_everywhere.reshape(shape),
    }
}

/// `image [B, 1, H, W]` at pixel positions `points [B, 2, N]` (x then y), bilinear with pixel
/// centres at integers (align_corners=true) and the border outside: `[B, 1, N]`.
fn bilinear_at<B: Backend>(image: Tensor<B, 4>, points: Tensor<B, 3>) -> Tensor<B, 3> {
    let [b, _, h, w] = image.dims();
    let n = points.dims()[2];
    let norm = Tensor::<B, 3>::from_data(
        [[[2.0 / (w - 1).max(1) as f32], [2.0 / (h - 1).max(1) as f32]]],
        &image.device(),
    );
    let grid = sampling_grid(points * norm - 1.0, [1, n]);
    let options = GridSampleOptions::new(InterpolateMode::Bilinear)
        .with_padding_mode(GridSamplePaddingMode::Border)
        .with_align_corners(true);
    image.grid_sample_2d(grid, options).reshape([b, 1, n])
}

/// Sub-pixel positions per pixel in OpenCV's remap tables (`INTER_TAB_SIZE`).
const REMAP_STEPS: f64 = 32.0;

/// `image [B, 1, H, W]` at pixel positions `points [B, 2, N]` as OpenCV 4.5.5's `cv2.remap`
/// with `INTER_LINEAR` and `BORDER_CONSTANT` 0 computes it (`imgwarp.cpp`): each position is
/// rounded (half to even) to a 1/32 pixel, split into its cell (a floor) and a fraction, and
/// the four neighbours are weighted `(1-fx)(1-fy), fx(1-fy), (1-fx)fy, fx fy`, summed in that
/// order; a neighbour outside the image reads 0. `[B, 1, N]`.
pub fn remap32_at<B: Backend>(image: Tensor<B, 4>, points: Tensor<B, 3>) -> Tensor<B, 3> {
    let [b, _, h, w] = image.dims();
    let n = points.dims()[2];
    // Far outside is outside: the bound keeps the integer arithmetic exact in f32.
    let bound = 1e5 * REMAP_STEPS;
    let steps = (points * REMAP_STEPS).clamp(-bound, bound).round();
    let cell = (steps.clone() / REMAP_STEPS).floor();
    let fraction = (steps - cell.clone() * REMAP_STEPS) / REMAP_STEPS;
    let axis = |t: &Tensor<B, 3>, i| t.clone().narrow(1, i, 1);
    let (x0, y0) = (axis(&cell, 0), axis(&cell, 1));
    let (fx, fy) = (axis(&fraction, 0), axis(&fraction, 1));
    let flat = image.reshape([b, h * w]);
    let at = |dx: f64, dy: f64| {
        let (x, y) = (x0.clone() + dx, y0.clone() + dy);
        let inside = x
            .clone()
            .greater_equal_elem(0.0)
            .bool_and(x.clone().lower_elem(w as f64))
            .bool_and(y.clone().greater_equal_elem(0.0))
            .bool_and(y.clone().lower_elem(h as f64));
        let index = y.clamp(0.0, (h - 1) as f64) * w as f64 + x.clamp(0.0, (w - 1) as f64);
        let index: Tensor<B, 2, Int> = index.reshape([b, n]).int();
        flat.clone()
            .gather(1, index)
            .reshape([b, 1, n])
            .mask_fill(inside.bool_not(), 0.0)
    };
    let (gx, gy) = (fx.clone().neg() + 1.0, fy.clone().neg() + 1.0);
    at(0.0, 0.0) * (gx.clone() * gy.clone())
        + at(1.0, 0.0) * (fx.clone() * gy)
        + at(0.0, 1.0) * (gx * fy.clone())
        + at(1.0, 1.0) * (fx * fy)
}

/// Per-image mean of `values` over `valid` pixels, `[B, 1, 1, 1]`.
fn masked_mean<B: Backend>(values: Tensor<B, 4>, valid: Tensor<B, 4>) -> Tensor<B, 4> {
    let sum = |t: Tensor<B, 4>| t.sum_dim(3).sum_dim(2);
    sum(values * valid.clone()) / sum(valid).clamp_min(1.0)
}

/// The pixels each check keeps under the threshold rule, against its own image's means.
fn keep_hard<B: Backend>(
    view: &ViewCheck<B>,
    test: CheckTest,
    alpha: f64,
    beta: f64,
) -> Tensor<B, 4, Bool> {
    match test {
        CheckTest::BothErrorsOverValid => {
            let mean_r = masked_mean(view.e_reproj.clone(), view.valid.clone());
            let mean_g = masked_mean(view.e_geo.clone(), view.valid.clone());
            view.valid
                .clone()
                .greater_elem(0.5)
                .bool_and(view.e_reproj.clone().lower(mean_r * alpha))
                .bool_and(view.e_geo.clone().lower(mean_g * beta))
        }
        CheckTest::GeometricOverAll => {
            let e_geo = view.e_geo_everywhere.clone();
            let mean = e_geo.clone().mean_dim(3).mean_dim(2);
            e_geo.lower(mean * beta)
        }
    }
}

/// The distillation mask `[B, 1, H, W]` from the checks of `views` source views stacked
/// along the batch (view, image): a pixel is kept where every view keeps it. The method gives
/// the kind of mask, the hard test and its thresholds.
pub fn distillation_mask<B: Backend>(
    checks: &ViewCheck<B>,
    views: usize,
    method: &MethodConfig,
) -> Tensor<B, 4> {
    let over_views = |t| every_view(t, views);
    match method.mask {
        // The auto-mask is the loss's, which the step takes instead of this one; the
        // self-discovered mask weights the photometric loss instead.
        MaskKind::None | MaskKind::Auto | MaskKind::SelfDiscovered => {
            let [stacked, _, h, w] = checks.valid.dims();
            Tensor::ones([stacked / views, 1, h, w], &checks.valid.device())
        }
        MaskKind::Hard => {
            let test = method.rules().check_test;
            over_views(keep_hard(checks, test, method.alpha, method.beta).float())
        }
        // The fuzzy intersection of the per-view soft masks.
        MaskKind::Soft => {
            over_views((checks.e_geo.clone().neg() + 1.0).clamp(0.0, 1.0) * checks.valid.clone())
        }
    }
}

/// Bian et al.'s self-discovered mask `[B, 1, H, W]` from the checks of `views` source views
/// stacked along the batch: `1 - |Zs - Z1| / (Zs + Z1)`, which is `1 - |r| / (2 + r)` in the
/// check's ratio, where the view is valid, 0 where not, and like the soft mask the fuzzy
/// intersection of the views. Computed here, not in every check: only this mask needs it.
pub fn self_discovered_mask<B: Backend>(checks: &ViewCheck<B>, views: usize) -> Tensor<B, 4> {
    let r = checks.depth_ratio.clone();
    let inconsistency = (r.clone().abs() / (r + 2.0)).clamp(0.0, 1.0);
    every_view((inconsistency.neg() + 1.0) * checks.valid.clone(), views)
}

/// The per-pixel minimum over `views` masks stacked along the batch (view, image): what every
/// view keeps.
fn every_view<B: Backend>(masks: Tensor<B, 4>, views: usize) -> Tensor<B, 4> {
    let [stacked, _, h, w] = masks.dims();
    let batch = stacked / views;
    assert_eq!(batch * views, stacked, "{stacked} checks of {views} views");
    masks
        .reshape([views, batch, h, w])
        .min_dim(0)
        .reshape([batch, 1, h, w])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use config::Variant;

    fn values<const D: usize>(t: Tensor<Cpu, D>) -> Vec<f32> {
        t.into_data().to_vec().unwrap()
    }

    /// Positions on a 3x2 image whose result a reader checks by hand: halfway between two
    /// pixels, a 1/64 pixel tie rounded to the even 1/32, cells reaching past the border
    /// (whose outside neighbour reads 0), and a point far outside.
    #[test]
    fn remap_snaps_to_a_32nd_of_a_pixel_and_reads_zero_outside() {
        let device = Default::default();
        let image =
            Tensor::<Cpu, 4>::from_floats([[[[1.0, 2.0, 4.0], [8.0, 16.0, 32.0]]]], &device);
        let xs = [0.5, 1.0 + 1.0 / 64.0, 1.0 + 3.0 / 64.0, -0.5, 2.5, 1.0, 9.0];
        let ys = [0.0, 0.0, 0.0, 0.0, 0.0, 0.5, 9.0];
        let points = Tensor::<Cpu, 1>::from_floats(
            xs.iter()
                .chain(&ys)
                .copied()
                .collect::<Vec<f32>>()
                .as_slice(),
            &device,
        )
        .reshape([1, 2, xs.len()]);
        let expected = [
            1.5,                    // (1 + 2) / 2
            2.0,                    // 32.5 steps round to 32: pixel 1
            2.0 + 2.0 * 2.0 / 32.0, // 33.5 steps round to 34: 2/32 of the way to 4
            0.5,                    // half of pixel 0, half of the outside's 0
            2.0,                    // half of pixel 2 (4), half outside
            9.0,                    // (2 + 16) / 2
            0.0,                    // outside
        ];
        assert_eq!(values(remap32_at(image, points)), expected);
    }

    /// The authors' test keeps the pixels whose geometric error is below its mean over every
    /// pixel, the invalid ones included; the paper's averages over the valid ones and also
    /// tests the reprojection error.
    #[test]
    fn each_hard_test_averages_over_its_own_pixels() {
        let device = Default::default();
        let map = |v: [f32; 4]| Tensor::<Cpu, 1>::from_floats(v, &device).reshape([1, 1, 1, 4]);
        let check = ViewCheck {
            valid: map([1.0, 1.0, 1.0, 0.0]),
            e_reproj: map([0.1, 0.1, 0.1, 0.0]),
            e_geo: map([0.1, 0.2, 0.6, 0.0]),
            e_geo_everywhere: map([0.1, 0.2, 0.6, 1.1]),
            depth_ratio: map([0.0; 4]),
        };
        let mut method = MethodConfig::default();
        (method.alpha, method.beta) = (2.0, 1.0);
        // Mean over the valid pixels 0.3: the 0.6 goes.
        assert_eq!(
            values(distillation_mask(&check, 1, &method)),
            [1.0, 1.0, 0.0, 0.0]
        );
        method.set_variant(Variant::Authors);
        // Mean over all four 0.5: the invalid pixel goes for its error, not its validity.
        assert_eq!(
            values(distillation_mask(&check, 1, &method)),
            [1.0, 1.0, 0.0, 0.0]
        );
        method.beta = 2.0;
        assert_eq!(
            values(distillation_mask(&check, 1, &method)),
            [1.0, 1.0, 1.0, 0.0]
        );
        method.beta = 2.5;
        assert_eq!(
            values(distillation_mask(&check, 1, &method)),
            [1.0, 1.0, 1.0, 1.0]
        );
    }

    /// Two views under the identity pose and intrinsics: each target pixel lands on itself and
    /// reads the source's depth there. Target depth 2 against a source's 3 is
    /// `|3 - 2| / (3 + 2) = 0.2` inconsistent, against 8 it is 0.6; a pixel keeps what its
    /// worse view gives.
    #[test]
    fn the_self_discovered_mask_is_one_minus_the_depth_inconsistency() {
        let device = Default::default();
        let depth = |v: [f32; 4]| Tensor::<Cpu, 1>::from_floats(v, &device).reshape([1, 1, 2, 2]);
        let eye = || {
            Tensor::<Cpu, 2>::eye(4, &device)
                .reshape([1, 4, 4])
                .repeat_dim(0, 2)
        };
        let checks = check_views(
            Tensor::cat(vec![depth([2.0; 4]), depth([2.0; 4])], 0),
            Tensor::cat(
                vec![depth([2.0, 3.0, 2.0, 2.0]), depth([2.0, 2.0, 2.0, 8.0])],
                0,
            ),
            eye(),
            eye(),
            eye(),
            DepthSampling::Bilinear,
        );
        let mask = values(self_discovered_mask(&checks, 2));
        let expected = [1.0, 0.8, 1.0, 0.4];
        assert!(
            mask.iter().zip(expected).all(|(m, e)| (m - e).abs() < 1e-6),
            "{mask:?} against {expected:?}"
        );
    }
}
