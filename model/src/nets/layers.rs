//! The small building blocks shared by the networks.

use burn::module::{Module, Param, RunningState};
use burn::nn::PaddingConfig2d;
use burn::nn::conv::{Conv2d, Conv2dConfig};
use burn::tensor::backend::Backend;
use burn::tensor::{Tensor, TensorData};

use crate::pad::reflection_pad;

/// A 2-D convolution with symmetric zero padding.
pub fn conv2d<B: Backend>(
    channels: [usize; 2],
    kernel: usize,
    stride: usize,
    padding: usize,
    bias: bool,
    device: &B::Device,
) -> Conv2d<B> {
    Conv2dConfig::new(channels, [kernel, kernel])
        .with_stride([stride, stride])
        .with_padding(PaddingConfig2d::Explicit(
            padding, padding, padding, padding,
        ))
        .with_bias(bias)
        .init(device)
}

/// BatchNorm over channels with PyTorch's semantics, which burn's `BatchNorm` does not share:
/// the running variance is updated with the *unbiased* batch variance, and parameters carry
/// PyTorch's names (`weight`, `bias`, `running_mean`, `running_var`) so state dicts load as-is.
///
/// As everywhere in burn, the mode follows the backend: batch statistics (and a running-stat
/// update) under autodiff, running statistics otherwise (the teacher, evaluation, prediction).
#[derive(Module, Debug)]
pub struct BatchNorm2d<B: Backend> {
    pub weight: Param<Tensor<B, 1>>,
    pub bias: Param<Tensor<B, 1>>,
    pub running_mean: RunningState<Tensor<B, 1>>,
    pub running_var: RunningState<Tensor<B, 1>>,
}

const BN_EPSILON: f64 = 1e-5;
const BN_MOMENTUM: f64 = 0.1;

impl<B: Backend> BatchNorm2d<B> {
    pub fn new(channels: usize, device: &B::Device) -> Self {
        Self {
            weight: Param::from_tensor(Tensor::ones([channels], device)),
            bias: Param::from_tensor(Tensor::zeros([channels], device)),
            running_mean: RunningState::new(Tensor::zeros([channels], device)),
            running_var: RunningState::new(Tensor::ones([channels], device)),
        }
    }

    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let [batch, channels, height, width] = x.dims();
        let (mean, var) = if B::ad_enabled(&x.device()) {
            let count = batch * height * width;
            let per_channel = x.clone().swap_dims(0, 1).reshape([channels, count]);
            let mean = per_channel.clone().mean_dim(1);
            let var = (per_channel - mean.clone()).square().mean_dim(1);
            let unbiased = var.clone().detach() * (count as f64 / (count.max(2) - 1) as f64);
            let mean_flat = mean.clone().detach().reshape([channels]);
            self.running_mean.update(
                self.running_mean.value_sync() * (1.0 - BN_MOMENTUM) + mean_flat * BN_MOMENTUM,
            );
            self.running_var.update(
                self.running_var.value_sync() * (1.0 - BN_MOMENTUM)
                    + unbiased.reshape([channels]) * BN_MOMENTUM,
            );
            (
                mean.reshape([1, channels, 1, 1]),
                var.reshape([1, channels, 1, 1]),
            )
        } else {
            (
                self.running_mean.value().reshape([1, channels, 1, 1]),
                self.running_var.value().reshape([1, channels, 1, 1]),
            )
        };
        let scale = self.weight.val().reshape([1, channels, 1, 1]) / (var + BN_EPSILON).sqrt();
        (x - mean) * scale + self.bias.val().reshape([1, channels, 1, 1])
    }
}

/// Monodepth2's `Conv3x3`: reflection padding by one pixel, then a 3x3 convolution.
#[derive(Module, Debug)]
pub struct Conv3x3<B: Backend> {
    pub conv: Conv2d<B>,
}

impl<B: Backend> Conv3x3<B> {
    pub fn new(channels: [usize; 2], bias: bool, device: &B::Device) -> Self {
        Self {
            conv: conv2d(channels, 3, 1, 0, bias, device),
        }
    }

    /// Zero weights (and bias): a head that starts out predicting nothing.
    pub fn zeroed(mut self) -> Self {
        let weight = self.conv.weight.val();
        self.conv.weight = Param::from_tensor(weight.zeros_like());
        self.conv.bias = self
            .conv
            .bias
            .map(|b| Param::from_tensor(b.val().zeros_like()));
        self
    }

    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        self.conv.forward(reflection_pad(x))
    }
}

/// Monodepth2's `ConvBlock`: `Conv3x3` then ELU.
#[derive(Module, Debug)]
pub struct ConvBlock<B: Backend> {
    pub conv: Conv3x3<B>,
}

impl<B: Backend> ConvBlock<B> {
    pub fn new(channels: [usize; 2], device: &B::Device) -> Self {
        Self {
            conv: Conv3x3::new(channels, true, device),
        }
    }

    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        elu(self.conv.forward(x))
    }
}

/// ELU with alpha 1, written so that its backward stays finite.
///
/// burn's `activation::elu` evaluates `exp(x)` everywhere and masks it afterwards: once a
/// pre-activation passes 88, `exp` overflows and its backward multiplies the masked-out zero
/// gradient by infinity, NaN. Exponentiating only the non-positive part avoids that.
pub fn elu<B: Backend, const D: usize>(x: Tensor<B, D>) -> Tensor<B, D> {
    let positive = x.clone().greater_elem(0.0);
    let exponential = x.clone().mask_fill(positive.clone(), 0.0).exp() - 1.0;
    exponential.mask_where(positive, x)
}

/// Nearest-neighbour upsampling by two, as `F.interpolate(scale_factor=2, mode="nearest")`.
/// Written as a broadcast so its backward exists on every backend.
pub fn upsample_nearest2<B: Backend>(x: Tensor<B, 4>) -> Tensor<B, 4> {
    let [b, c, h, w] = x.dims();
    x.reshape([b, c, h, 1, w, 1])
        .expand([b, c, h, 2, w, 2])
        .reshape([b, c, 2 * h, 2 * w])
}

/// A tensor of the given shape from host values, for tests and weight loading.
pub fn tensor_from<B: Backend, const D: usize>(
    values: Vec<f32>,
    shape: [usize; D],
    device: &B::Device,
) -> Tensor<B, D> {
    Tensor::from_data(TensorData::new(values, shape), device)
}
