//! The SSIM loss map of Monodepth2: 3x3 average pooling over a reflection-padded input.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;
use burn::tensor::module::avg_pool2d;

use crate::pad::ReflectionPad;

const C1: f64 = 0.01 * 0.01;
const C2: f64 = 0.03 * 0.03;

/// `(1 - SSIM(x, y)) / 2` per pixel and channel, clamped to [0, 1].
pub fn ssim_loss<B: Backend>(x: Tensor<B, 4>, y: Tensor<B, 4>) -> Tensor<B, 4> {
    // Padding commutes with the elementwise products, so x and y are padded once and the
    // squares and the cross term are taken of the padded maps: the same values as padding
    // each of the five pooled maps, for two pads instead of five.
    let [_, _, h, w] = x.dims();
    let pad = ReflectionPad::new(h, w, &x.device());
    let (x, y) = (pad.apply(x), pad.apply(y));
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
