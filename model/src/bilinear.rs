//! Bilinear sampling of a map whose gradient is needed: PyTorch's `grid_sample(mode="bilinear",
//! padding_mode="zeros", align_corners=True)` at points given in the map's pixels.
//!
//! burn 0.21 samples with four gathers over the flattened map, and autodiff's gradient of a
//! gather is a scatter-add, which CubeCL runs serially along the gathered axis: one thread per
//! (sample, channel) walks every point. For the offset refinement's warp of a 640x192 batch of
//! 12 that is 12.8 ms per corner on an H200, 67 ms of a `paper` step. Here the points are cut
//! into up to 64 rows, each gathering from the map broadcast to it: the scatter then runs a
//! thread per (sample, channel, row), and the broadcast's gradient sums the rows in a fixed
//! order, so the result stays deterministic.

use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor};

/// Rows the points are cut into, at most: each row's gradient is a copy of the map's, so
/// more rows trade memory for parallel threads.
const CHUNKS: usize = 64;

/// `map` `[N, C, H, W]` sampled at the points `(x, y)` (each `[N, P]`, in pixels of `map`,
/// pixel centres at integers), zero outside: `[N, C, P]`.
pub fn sample_bilinear<B: Backend>(
    map: Tensor<B, 4>,
    x: Tensor<B, 2>,
    y: Tensor<B, 2>,
) -> Tensor<B, 3> {
    let [n, c, h, w] = map.dims();
    let [_, p] = x.dims();
    let rows = (0..=CHUNKS.ilog2())
        .rev()
        .map(|k| 1 << k)
        .find(|rows| p % rows == 0)
        .unwrap_or(1);
    let map = map.reshape([n, c, 1, h * w]).expand([n, c, rows, h * w]);
    let (x0, y0) = (x.clone().floor(), y.clone().floor());
    let (fx, fy) = (x - x0.clone(), y - y0.clone());
    let corner = |dx: f32, dy: f32, weight: Tensor<B, 2>| {
        let (cx, cy) = (x0.clone() + dx, y0.clone() + dy);
        let inside = cx
            .clone()
            .greater_equal_elem(0.0)
            .bool_and(cx.clone().lower_equal_elem((w - 1) as f32))
            .bool_and(cy.clone().greater_equal_elem(0.0))
            .bool_and(cy.clone().lower_equal_elem((h - 1) as f32));
        let index = cy.clamp(0.0, (h - 1) as f32) * w as f32 + cx.clamp(0.0, (w - 1) as f32);
        let index: Tensor<B, 4, Int> =
            index
                .int()
                .reshape([n, 1, rows, p / rows])
                .expand([n, c, rows, p / rows]);
        let weight = weight.mask_fill(inside.bool_not(), 0.0).reshape([n, 1, p]);
        map.clone().gather(3, index).reshape([n, c, p]) * weight
    };
    let (gx, gy) = (fx.clone().neg() + 1.0, fy.clone().neg() + 1.0);
    corner(0.0, 0.0, gx.clone() * gy.clone())
        + corner(1.0, 0.0, fx.clone() * gy)
        + corner(0.0, 1.0, gx * fy.clone())
        + corner(1.0, 1.0, fx * fy)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use burn::backend::Autodiff;
    use burn::tensor::ops::{GridSampleOptions, GridSamplePaddingMode, InterpolateMode};
    use burn::tensor::{Distribution, Tolerance};

    type A = Autodiff<Cpu>;

    /// Values and both gradients equal burn's `grid_sample_2d` (align_corners, zeros) on
    /// points inside, on the border and outside the map.
    #[test]
    fn sampling_equals_grid_sample() {
        let device = Default::default();
        let (n, c, h, w, p) = (2, 3, 5, 7, 24);
        let map = Tensor::<A, 4>::random([n, c, h, w], Distribution::Default, &device);
        let points = Tensor::<A, 3>::random([n, 2, p], Distribution::Uniform(-1.5, 8.0), &device);
        let weights = Tensor::<A, 3>::random([n, c, p], Distribution::Default, &device);
        // Each sampler on leaves of its own: the values, and the gradients of a weighted sum.
        let run = |sample: &dyn Fn(Tensor<A, 4>, Tensor<A, 2>, Tensor<A, 2>) -> Tensor<A, 3>| {
            let (map, points) = (map.clone().require_grad(), points.clone().require_grad());
            let coordinate = |i| points.clone().narrow(1, i, 1).reshape([n, p]);
            let out = sample(map.clone(), coordinate(0), coordinate(1));
            let grads = (out.clone() * weights.clone()).sum().backward();
            let grad_of = |t: Option<Tensor<Cpu, 4>>| t.expect("a gradient").into_data();
            (
                out.into_data(),
                grad_of(map.grad(&grads)),
                points.grad(&grads).expect("a gradient").into_data(),
            )
        };
        let ours = run(&|map, x, y| sample_bilinear(map, x, y));
        let theirs = run(&|map, x, y| {
            // The same points as a grid in [-1, 1] (align_corners: -1 and 1 are the corner
            // pixels).
            let grid = Tensor::stack::<3>(
                vec![
                    x * (2.0 / (w - 1) as f32) - 1.0,
                    y * (2.0 / (h - 1) as f32) - 1.0,
                ],
                2,
            )
            .reshape([n, 1, p, 2]);
            let options = GridSampleOptions::new(InterpolateMode::Bilinear)
                .with_padding_mode(GridSamplePaddingMode::Zeros)
                .with_align_corners(true);
            map.grid_sample_2d(grid, options).reshape([n, c, p])
        });
        let close = Tolerance::<f32>::absolute(1e-5);
        ours.0.assert_approx_eq::<f32>(&theirs.0, close);
        ours.1.assert_approx_eq::<f32>(&theirs.1, close);
        ours.2
            .assert_approx_eq::<f32>(&theirs.2, Tolerance::absolute(1e-4));
    }
}
