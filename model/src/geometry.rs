//! Camera geometry, as Monodepth2's `layers.py`: disparity to depth, poses from axis-angle and
//! translation, back-projection, projection and warping.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;
use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};

use crate::nets::layers::tensor_from;

/// `a [B, M, K] x b [B, K, N]` for small `K` (3 or 4), as a broadcast product summed over `K`.
///
/// The camera maths goes through here rather than `matmul`: CubeCL runs f32 matmuls on TF32
/// tensor cores (10-bit mantissa), which moves a pixel coordinate of 600 by a pixel's tenth.
/// This form is exact f32 on every backend. It is one product and one reduction forward and
/// two reductions backward (the broadcast gradients), where `K` slices and multiply-adds
/// would cost a zero-fill and a slice-assign per slice in the backward pass.
pub fn small_matmul<B: Backend>(a: Tensor<B, 3>, b: Tensor<B, 3>) -> Tensor<B, 3> {
    let ([batch_a, m, k], [batch_b, _, n]) = (a.dims(), b.dims());
    (a.reshape([batch_a, m, k, 1]) * b.reshape([batch_b, 1, k, n]))
        .sum_dim(2)
        .reshape([batch_a.max(batch_b), m, n])
}

/// Sigmoid disparity to (scaled disparity, depth) with depth in [min_depth, max_depth].
pub fn disp_to_depth<B: Backend, const D: usize>(
    disp: Tensor<B, D>,
    min_depth: f64,
    max_depth: f64,
) -> (Tensor<B, D>, Tensor<B, D>) {
    let (min_disp, max_disp) = (1.0 / max_depth, 1.0 / min_depth);
    let scaled = disp * (max_disp - min_disp) + min_disp;
    (scaled.clone(), scaled.recip())
}

/// Rotation matrices `[B, 4, 4]` from axis-angle vectors `[B, 1, 3]` (Rodrigues' formula).
pub fn rot_from_axisangle<B: Backend>(vec: Tensor<B, 3>) -> Tensor<B, 3> {
    let [b, _, _] = vec.dims();
    let angle = vec.clone().square().sum_dim(2).sqrt(); // [B, 1, 1]
    let axis = vec / (angle.clone() + 1e-7);
    let (ca, sa) = (angle.clone().cos(), angle.sin());
    let c = ca.clone().neg() + 1.0;
    let comp = |i| axis.clone().narrow(2, i, 1);
    let (x, y, z) = (comp(0), comp(1), comp(2));
    let (xs, ys, zs) = (
        x.clone() * sa.clone(),
        y.clone() * sa.clone(),
        z.clone() * sa,
    );
    let (xc, yc, zc) = (x.clone() * c.clone(), y.clone() * c.clone(), z.clone() * c);
    let (xyc, yzc, zxc) = (
        x.clone() * yc.clone(),
        y.clone() * zc.clone(),
        z.clone() * xc.clone(),
    );
    let zero = ca.zeros_like();
    let one = zero.clone() + 1.0;
    let entries = vec![
        x * xc + ca.clone(),
        xyc.clone() - zs.clone(),
        zxc.clone() + ys.clone(),
        zero.clone(),
        xyc + zs,
        y * yc + ca.clone(),
        yzc.clone() - xs.clone(),
        zero.clone(),
        zxc - ys,
        yzc + xs,
        z * zc + ca,
        zero.clone(),
        zero.clone(),
        zero.clone(),
        zero,
        one,
    ];
    Tensor::cat(entries, 2).reshape([b, 4, 4])
}

/// Translation matrices `[B, 4, 4]` from translations `[B, 1, 3]`.
pub fn translation_matrix<B: Backend>(translation: Tensor<B, 3>) -> Tensor<B, 3> {
    let [b, _, _] = translation.dims();
    let device = translation.device();
    let t = translation.reshape([b, 3, 1]);
    let top = Tensor::cat(
        vec![
            Tensor::<B, 2>::eye(3, &device)
                .unsqueeze::<3>()
                .repeat_dim(0, b),
            t,
        ],
        2,
    );
    let bottom = tensor_from::<B, 3>(vec![0.0, 0.0, 0.0, 1.0], [1, 1, 4], &device).repeat_dim(0, b);
    Tensor::cat(vec![top, bottom], 1)
}

/// The 4x4 transform from the pose network's outputs `[B, 1, 3]`; `invert` gives the inverse
/// motion (used for the previous frame, whose pair is stacked in temporal order).
pub fn transformation_from_parameters<B: Backend>(
    axisangle: Tensor<B, 3>,
    translation: Tensor<B, 3>,
    invert: bool,
) -> Tensor<B, 3> {
    let r = rot_from_axisangle(axisangle);
    if invert {
        let r = r.swap_dims(1, 2);
        small_matmul(r, translation_matrix(translation.neg()))
    } else {
        small_matmul(translation_matrix(translation), r)
    }
}

/// Homogeneous camera points `[B, 4, H*W]` from depth `[B, 1, H, W]` and `K^-1` `[B, 4, 4]`.
pub fn backproject<B: Backend>(depth: Tensor<B, 4>, inv_k: Tensor<B, 3>) -> Tensor<B, 3> {
    let [b, _, h, w] = depth.dims();
    let device = depth.device();
    let pixels = pixel_grid::<B>(h, w, &device).repeat_dim(0, b);
    let rays = small_matmul(inv_k.narrow(1, 0, 3).narrow(2, 0, 3), pixels);
    let points = rays * depth.reshape([b, 1, h * w]);
    Tensor::cat(vec![points, Tensor::ones([b, 1, h * w], &device)], 1)
}

/// Homogeneous pixel coordinates `[1, 3, H*W]`: x along the width, pixel centres at integers.
pub fn pixel_grid<B: Backend>(h: usize, w: usize, device: &B::Device) -> Tensor<B, 3> {
    let xs = (0..h).flat_map(|_| (0..w).map(|x| x as f32));
    let ys = (0..h).flat_map(|y| (0..w).map(move |_| y as f32));
    let values = xs
        .chain(ys)
        .chain(std::iter::repeat_n(1.0, h * w))
        .collect();
    tensor_from(values, [1, 3, h * w], device)
}

/// Sampling grid `[B, H, W, 2]` in [-1, 1] where points `[B, 4, H*W]` land under `T` and `K`.
pub fn project<B: Backend>(
    points: Tensor<B, 3>,
    k: Tensor<B, 3>,
    t: Tensor<B, 3>,
    [h, w]: [usize; 2],
) -> Tensor<B, 4> {
    let p = small_matmul(k, t).narrow(1, 0, 3);
    let cam = small_matmul(p, points);
    let pix = cam.clone().narrow(1, 0, 2) / (cam.narrow(1, 2, 1) + 1e-7);
    let device = pix.device();
    let norm = tensor_from::<B, 3>(
        vec![1.0 / (w - 1) as f32, 1.0 / (h - 1) as f32],
        [1, 2, 1],
        &device,
    );
    sampling_grid((pix * norm - 0.5) * 2.0, [h, w])
}

/// A `grid_sample` grid `[B, H, W, 2]` from normalised coordinates `[B, 2, H*W]` (x then y),
/// materialised by a concatenation rather than a permuted view: burn-cubecl 0.21's kernel reads
/// y at x's address plus one whatever the grid's strides, so a permuted grid samples the wrong
/// place on CUDA and wgpu.
pub fn sampling_grid<B: Backend>(xy: Tensor<B, 3>, [h, w]: [usize; 2]) -> Tensor<B, 4> {
    let [b, _, _] = xy.dims();
    let coordinate = |i| xy.clone().narrow(1, i, 1).reshape([b, h, w, 1]);
    Tensor::cat(vec![coordinate(0), coordinate(1)], 3)
}

/// Sample `image` at `grid` (bilinear, border padding), as the loss does: with pixel centres at
/// half-pixel offsets from the corners as Monodepth2 under PyTorch >= 1.3, or with
/// `align_corners` at the corners as the SRD authors' trainer.
pub fn warp<B: Backend>(
    image: Tensor<B, 4>,
    grid: Tensor<B, 4>,
    align_corners: bool,
) -> Tensor<B, 4> {
    let options = GridSampleOptions::new(InterpolateMode::Bilinear)
        .with_padding_mode(GridSamplePaddingMode::Border)
        .with_align_corners(align_corners);
    image.grid_sample_2d(grid, options)
}

pub use data::calib::inverse_intrinsics;

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use burn::backend::Autodiff;

    /// Values and both gradients equal burn's `matmul` (exact f32 on the CPU backend), with
    /// a batch of one broadcast against a batch of two.
    #[test]
    fn small_matmul_equals_matmul_with_gradients() {
        type A = Autodiff<Cpu>;
        let device = Default::default();
        let values = |n: usize, seed: usize| -> Vec<f32> {
            (0..n)
                .map(|i| ((i * 7 + seed) % 11) as f32 * 0.25 - 1.0)
                .collect()
        };
        let a = tensor_from::<A, 3>(values(2 * 3 * 4, 1), [2, 3, 4], &device).require_grad();
        let b = tensor_from::<A, 3>(values(4 * 5, 2), [1, 4, 5], &device).require_grad();
        let weights = tensor_from::<A, 3>(values(2 * 3 * 5, 3), [2, 3, 5], &device);
        let run = |product: fn(Tensor<A, 3>, Tensor<A, 3>) -> Tensor<A, 3>| {
            let out = product(a.clone(), b.clone());
            let grads = (out.clone() * weights.clone()).sum().backward();
            let data = |t: Tensor<Cpu, 3>| t.into_data().to_vec::<f32>().unwrap();
            (
                data(out.inner()),
                data(a.grad(&grads).unwrap()),
                data(b.grad(&grads).unwrap()),
            )
        };
        let ours = run(small_matmul);
        let reference = run(|a, b| a.matmul(b));
        let close = |x: &[f32], y: &[f32]| x.iter().zip(y).all(|(x, y)| (x - y).abs() < 1e-5);
        for (what, ours, reference) in [
            ("product", &ours.0, &reference.0),
            ("gradient of a", &ours.1, &reference.1),
            ("gradient of b", &ours.2, &reference.2),
        ] {
            assert!(close(ours, reference), "{what}: {ours:?} vs {reference:?}");
        }
    }

    /// The grid holds (x, y) of every pixel in row-major order, as the permuted view did.
    #[test]
    fn sampling_grid_is_the_row_major_interleaving_of_x_and_y() {
        let device = Default::default();
        let (b, h, w) = (2, 3, 4);
        let values: Vec<f32> = (0..b * 2 * h * w).map(|i| i as f32).collect();
        let xy = tensor_from::<Cpu, 3>(values, [b, 2, h * w], &device);
        let permuted = xy.clone().reshape([b, 2, h, w]).permute([0, 2, 3, 1]);
        let grid = sampling_grid(xy, [h, w]);
        assert_eq!(grid.dims(), [b, h, w, 2]);
        let as_vec = |t: Tensor<Cpu, 4>| t.into_data().to_vec::<f32>().unwrap();
        let grid = as_vec(grid);
        assert_eq!(grid, as_vec(permuted));
        // Pixel (row 1, column 2) of image 1: x at index 1*2*12 + 1*4 + 2, y 12 further.
        let at = ((h + 1) * w + 2) * 2;
        assert_eq!(&grid[at..at + 2], &[30.0, 42.0]);
    }
}
