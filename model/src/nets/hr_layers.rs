//! The attention blocks of HR-Depth's decoder (the authors' `hr_layers.py`): channel
//! attention, the encoder-feature fusion (`Attention_Module`) and the nested nodes' fSE block
//! (`fSEModule`). The plain convolutions are Monodepth2's, in [`super::layers`].

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::nn::{Linear, LinearConfig};
use burn::tensor::Tensor;
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::backend::Backend;

use super::layers::conv2d;

/// The squeeze-and-excite channel reduction of both attention blocks.
pub const SE_REDUCTION: usize = 16;

/// Channel attention (`ChannelAttention`, and the squeeze-excite inside `fSEModule`): global
/// **average** pooling only, Linear C -> C/16 and back (no biases), sigmoid, and a per-channel
/// scale of the input.
///
/// The weights are burn's `[in, out]`; PyTorch's `fc.0` / `fc.2` are `[out, in]`, so loading
/// transposes them ([`super::hr_decoder::load_hr_decoder`]).
#[derive(Module, Debug)]
pub struct ChannelAttention<B: Backend> {
    /// C -> C/16, the authors' `fc.0`.
    pub squeeze: Linear<B>,
    /// C/16 -> C, the authors' `fc.2`.
    pub excite: Linear<B>,
}

impl<B: Backend> ChannelAttention<B> {
    /// Attention over `channels` channels (at least [`SE_REDUCTION`]), with fresh weights.
    pub fn new(channels: usize, device: &B::Device) -> Self {
        let reduced = channels / SE_REDUCTION;
        assert!(
            reduced > 0,
            "channel attention needs at least {SE_REDUCTION} channels, got {channels}"
        );
        let linear = |d_in, d_out| LinearConfig::new(d_in, d_out).with_bias(false).init(device);
        Self {
            squeeze: linear(channels, reduced),
            excite: linear(reduced, channels),
        }
    }

    /// `x` scaled per sample and channel by the sigmoid weights; keeps the shape.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        let [b, c, h, w] = x.dims();
        let pooled = x.clone().reshape([b, c, h * w]).mean_dim(2).reshape([b, c]);
        let weights = sigmoid(self.excite.forward(relu(self.squeeze.forward(pooled))));
        x * weights.reshape([b, c, 1, 1])
    }
}

/// The authors' `Attention_Module`, which fuses an encoder feature into the decoder's width:
/// channel attention, then a 3x3 convolution with **zero** padding and bias, then ReLU.
#[derive(Module, Debug)]
pub struct AttentionModule<B: Backend> {
    /// Attention over the encoder's channels (`ca`).
    pub ca: ChannelAttention<B>,
    /// The 3x3 convolution to the decoder's width (`conv_se`).
    pub conv: Conv2d<B>,
}

impl<B: Backend> AttentionModule<B> {
    /// Fusion from `channels[0]` encoder channels to `channels[1]`, with fresh weights.
    pub fn new(channels: [usize; 2], device: &B::Device) -> Self {
        Self {
            ca: ChannelAttention::new(channels[0], device),
            conv: conv2d(channels, 3, 1, 1, true, device),
        }
    }

    /// Attention, convolution, ReLU; keeps H and W.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        relu(self.conv.forward(self.ca.forward(x)))
    }
}

/// The authors' `fSEModule` after its concatenation: channel attention over the concatenated
/// features, then a 1x1 convolution with bias, then ReLU.
///
/// The authors upsample and concatenate inside the module; here the nested node does that
/// for every node alike ([`super::hr_decoder::NestNode`]), which computes the same.
#[derive(Module, Debug)]
pub struct FseModule<B: Backend> {
    /// Attention over the concatenation (the authors' `fc.0`, `fc.2` at the module's top level).
    pub se: ChannelAttention<B>,
    /// The 1x1 convolution to the node's width (`conv_se`).
    pub conv: Conv2d<B>,
}

impl<B: Backend> FseModule<B> {
    /// From `channels[0]` concatenated channels to `channels[1]`, with fresh weights.
    pub fn new(channels: [usize; 2], device: &B::Device) -> Self {
        Self {
            se: ChannelAttention::new(channels[0], device),
            conv: conv2d(channels, 1, 1, 0, true, device),
        }
    }

    /// Attention, 1x1 convolution, ReLU; keeps H and W.
    pub fn forward(&self, x: Tensor<B, 4>) -> Tensor<B, 4> {
        relu(self.conv.forward(self.se.forward(x)))
    }
}
