//! Bilinear resizing as two matrix products, differentiable on every backend.
//!
//! burn's CubeCL backends have no backward for bilinear `interpolate`. Bilinear resizing is
//! separable and linear, so `out = A_h x A_w^T` with fixed interpolation matrices is exact
//! (PyTorch's `F.interpolate(mode="bilinear")` without antialiasing) and its backward is two
//! more matrix products.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

use crate::nets::layers::tensor_from;

/// The `[n_out, n_in]` matrix that resamples a line of `n_in` values to `n_out` with linear
/// interpolation, using PyTorch's coordinate convention for `align_corners`.
pub fn interpolation_matrix(n_in: usize, n_out: usize, align_corners: bool) -> Vec<f32> {
    let mut m = vec![0f32; n_out * n_in];
    for dst in 0..n_out {
        let src = if align_corners {
            if n_out > 1 {
                dst as f64 * (n_in - 1) as f64 / (n_out - 1) as f64
            } else {
                0.0
            }
        } else {
            ((dst as f64 + 0.5) * n_in as f64 / n_out as f64 - 0.5).max(0.0)
        };
        let i0 = (src.floor() as usize).min(n_in - 1);
        let i1 = (i0 + 1).min(n_in - 1);
        let lambda = (src - i0 as f64) as f32;
        m[dst * n_in + i0] += 1.0 - lambda;
        m[dst * n_in + i1] += lambda;
    }
    m
}

/// Resize `[B, C, H, W]` to `[B, C, height, width]` bilinearly.
pub fn resize_bilinear<B: Backend>(
    x: Tensor<B, 4>,
    [height, width]: [usize; 2],
    align_corners: bool,
) -> Tensor<B, 4> {
    let [b, c, h, w] = x.dims();
    if (h, w) == (height, width) {
        return x;
    }
    let device = x.device();
    // Along the width: [B*C*H, W] x [W, width].
    let a_w = tensor_from::<B, 2>(
        interpolation_matrix(w, width, align_corners),
        [width, w],
        &device,
    );
    let x = x.reshape([b * c * h, w]).matmul(a_w.transpose());
    // Along the height, on the transposed image: [B*C*width, H] x [H, height].
    let a_h = tensor_from::<B, 2>(
        interpolation_matrix(h, height, align_corners),
        [height, h],
        &device,
    );
    let x = x
        .reshape([b * c, h, width])
        .swap_dims(1, 2)
        .reshape([b * c * width, h]);
    x.matmul(a_h.transpose())
        .reshape([b * c, width, height])
        .swap_dims(1, 2)
        .reshape([b, c, height, width])
}
