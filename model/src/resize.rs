//! Bilinear resizing, differentiable on every backend and exact in f32.
//!
//! burn's CubeCL backends have no backward for bilinear `interpolate`, and expressing the
//! resize as matrix products would run on TF32 tensor cores there. Bilinear resizing is
//! separable: along each axis every output is `(1 - l) x[i0] + l x[i1]`, two `select`s and a
//! blend, whose backward (scatter-add) exists everywhere. The order of operations is
//! PyTorch's (`F.interpolate(mode="bilinear")`, no antialiasing): width first, then height.

use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor, TensorData};

/// The two source taps and the weight of the second, for each of `n_out` outputs, using
/// PyTorch's coordinate convention for `align_corners`.
pub fn interpolation_taps(
    n_in: usize,
    n_out: usize,
    align_corners: bool,
) -> (Vec<i32>, Vec<i32>, Vec<f32>) {
    (0..n_out)
        .map(|dst| {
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
            (i0 as i32, i1 as i32, (src - i0 as f64) as f32)
        })
        .fold(
            (Vec::new(), Vec::new(), Vec::new()),
            |(mut a, mut b, mut l), (i0, i1, w)| {
                a.push(i0);
                b.push(i1);
                l.push(w);
                (a, b, l)
            },
        )
}

/// Resample dimension `dim` (2 = height, 3 = width) of `[B, C, H, W]` to `n_out`.
fn resize_axis<B: Backend>(
    x: Tensor<B, 4>,
    dim: usize,
    n_out: usize,
    align_corners: bool,
) -> Tensor<B, 4> {
    let n_in = x.dims()[dim];
    if n_in == n_out {
        return x;
    }
    let device = x.device();
    let (i0, i1, lambda) = interpolation_taps(n_in, n_out, align_corners);
    let index = |i: Vec<i32>| Tensor::<B, 1, Int>::from_data(TensorData::new(i, [n_out]), &device);
    let mut shape = [1; 4];
    shape[dim] = n_out;
    // The weights in the format of `x` (a teacher in f16 resizes in f16).
    let l1 = Tensor::<B, 4>::from_data(TensorData::new(lambda, shape), (&device, x.dtype()));
    let l0 = l1.clone().neg() + 1.0;
    x.clone().select(dim, index(i0)) * l0 + x.select(dim, index(i1)) * l1
}

/// Resize `[B, C, H, W]` to `[B, C, height, width]` bilinearly.
pub fn resize_bilinear<B: Backend>(
    x: Tensor<B, 4>,
    [height, width]: [usize; 2],
    align_corners: bool,
) -> Tensor<B, 4> {
    resize_axis(
        resize_axis(x, 3, width, align_corners),
        2,
        height,
        align_corners,
    )
}
