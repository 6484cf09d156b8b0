//! Reflection padding by one pixel (`nn.ReflectionPad2d(1)`), as one gather per axis.
//!
//! burn's `pad(.., PadMode::Reflect)` assembles the same result from flips, slices and
//! concatenations: some twenty GPU kernels a call forward and as many backward, against one
//! gather per axis and its scatter-add here. A training step pads some forty times (every
//! 3x3 convolution of the depth decoder, twice per SSIM).

use burn::tensor::backend::Backend;
use burn::tensor::{Int, Tensor, TensorData};

/// The gather indices for maps of one height and width, to pad several maps of that shape.
pub struct ReflectionPad<B: Backend> {
    rows: Tensor<B, 1, Int>,
    cols: Tensor<B, 1, Int>,
}

impl<B: Backend> ReflectionPad<B> {
    /// The indices for maps of `height` x `width`.
    pub fn new(height: usize, width: usize, device: &B::Device) -> Self {
        ReflectionPad {
            rows: reflected(height, device),
            cols: reflected(width, device),
        }
    }

    /// `x` (N x C x height x width) padded to N x C x (height + 2) x (width + 2).
    pub fn apply(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        x.select(2, self.rows.clone()).select(3, self.cols.clone())
    }
}

/// `x` padded by one reflected pixel on every side.
pub fn reflection_pad<B: Backend>(x: Tensor<B, 4>) -> Tensor<B, 4> {
    let [_, _, h, w] = x.dims();
    ReflectionPad::new(h, w, &x.device()).apply(x)
}

/// Along an axis of `n` pixels: `1, 0, 1, .., n - 1, n - 2`.
fn reflected<B: Backend>(n: usize, device: &B::Device) -> Tensor<B, 1, Int> {
    assert!(
        n >= 2,
        "reflection padding needs at least 2 pixels, got {n}"
    );
    let index: Vec<i32> = std::iter::once(1)
        .chain(0..n as i32)
        .chain(std::iter::once(n as i32 - 2))
        .collect();
    Tensor::from_data(TensorData::new(index, [n + 2]), device)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use burn::backend::Autodiff;
    use burn::tensor::ops::PadMode;

    #[test]
    fn gathers_equal_burns_reflection_pad() {
        let device = Default::default();
        for [h, w] in [[2, 2], [3, 5], [6, 4]] {
            let values: Vec<f32> = (0..2 * 3 * h * w).map(|i| (i * 7 % 13) as f32).collect();
            let x = Tensor::<Cpu, 4>::from_data(TensorData::new(values, [2, 3, h, w]), &device);
            let expected = x.clone().pad((1, 1, 1, 1), PadMode::Reflect);
            reflection_pad(x)
                .into_data()
                .assert_eq(&expected.into_data(), true);
        }
    }

    #[test]
    fn its_gradient_equals_that_of_burns_reflection_pad() {
        type A = Autodiff<Cpu>;
        let device = Default::default();
        let [h, w] = [3, 4];
        let tensor = |n: usize, shape: [usize; 4]| {
            let values: Vec<f32> = (0..n).map(|i| (i * 5 % 11) as f32 - 5.0).collect();
            Tensor::<A, 4>::from_data(TensorData::new(values, shape), &device)
        };
        // Small integers: every sum of the scatter-add is exact, whatever its order.
        let x = tensor(2 * h * w, [1, 2, h, w]).require_grad();
        let weights = tensor(2 * (h + 2) * (w + 2), [1, 2, h + 2, w + 2]);
        let gradient = |padded: Tensor<A, 4>| {
            let grads = (padded * weights.clone()).sum().backward();
            x.grad(&grads).expect("x requires a gradient").into_data()
        };
        let ours = gradient(reflection_pad(x.clone()));
        let burns = gradient(x.clone().pad((1, 1, 1, 1), PadMode::Reflect));
        ours.assert_eq(&burns, true);
    }
}
