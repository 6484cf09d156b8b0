//! The SSIM loss map of Monodepth2: 3x3 average pooling over a reflection-padded input.

use burn::tensor::backend::Backend;
use burn::tensor::module::avg_pool2d;
use burn::tensor::{Int, Tensor, TensorData};

const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// `(1 - SSIM(x, y)) / 2` per pixel and channel, clamped to [0, 1].
pub fn ssim_loss<B: Backend>(x: Tensor<B, 4>, y: Tensor<B, 4>) -> Tensor<B, 4> {
    // Padding commutes with the elementwise products, so x and y are padded once and the
    // squares and the cross term are taken of the padded maps: the same values as padding
    // each of the five pooled maps, for two pads instead of five. Both share one shape, so
    // they share the gather indices too.
    let [_, _, h, w] = x.dims();
    let device = x.device();
    let (rows, cols) = (reflected(h, &device), reflected(w, &device));
    let pad = |t: Tensor<B, 4>| t.select(2, rows.clone()).select(3, cols.clone());
    let (x, y) = (pad(x), pad(y));
    let pool = |t: Tensor<B, 4>| avg_pool2d(t, [3, 3], [1, 1], [0, 0], true, false);
    let mu_x = pool(x.clone());
    let mu_y = pool(y.clone());
    let sigma_x = pool(x.clone().square()) - mu_x.clone().square();
    let sigma_y = pool(y.clone().square()) - mu_y.clone().square();
    let sigma_xy = pool(x * y) - mu_x.clone() * mu_y.clone();
    let numerator = (mu_x.clone() * mu_y.clone() * 2.0 + C1) * (sigma_xy * 2.0 + C2);
    let denominator = (mu_x.square() + mu_y.square() + C1) * (sigma_x + sigma_y + C2);
    ((numerator / denominator).neg() + 1.0)
        .div_scalar(2.0)
        .clamp(0.0, 1.0)
}

/// The gather indices of reflection padding by one pixel (`nn.ReflectionPad2d(1)`) along an
/// axis of `n` pixels: `1, 0, 1, .., n - 1, n - 2`. burn's `pad(.., PadMode::Reflect)`
/// assembles the same result from flips, slices and concatenations: some twenty GPU kernels
/// a call forward and as many backward, against one gather per axis and its scatter-add here
/// (a training step computes ten SSIMs, two pads each).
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
    use burn::tensor::ops::PadMode;

    #[test]
    fn reflected_gathers_equal_burns_reflection_pad() {
        let device = Default::default();
        for [h, w] in [[2, 2], [3, 5], [6, 4]] {
            let values: Vec<f32> = (0..2 * 3 * h * w).map(|i| (i * 7 % 13) as f32).collect();
            let x = Tensor::<Cpu, 4>::from_data(TensorData::new(values, [2, 3, h, w]), &device);
            let expected = x.clone().pad((1, 1, 1, 1), PadMode::Reflect);
            x.select(2, reflected(h, &device))
                .select(3, reflected(w, &device))
                .into_data()
                .assert_eq(&expected.into_data(), true);
        }
    }
}
