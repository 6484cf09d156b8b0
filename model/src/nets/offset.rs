//! Disparity offset refinement (the paper's DA): a per-pixel offset field tells where to read
//! the coarser disparity when upsampling it, so that depth edges stay sharp.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

use super::layers::{BatchNorm2d, Conv3x3, conv2d, elu};
use crate::bilinear::sample_bilinear;
use crate::geometry::pixel_grid;
use crate::precision::{in_dtype, in_f32};
use crate::resize::resize_bilinear;

/// `OC_s`: 1x1 conv -> BatchNorm -> ELU -> reflection-padded 3x3 conv to (dx, dy).
#[derive(Module, Debug)]
pub struct OffsetHead<B: Backend> {
    /// 1x1 convolution halving the fine and upsampled coarse features' channels.
    pub squeeze: Conv2d<B>,
    /// BatchNorm after the squeeze.
    pub bn: BatchNorm2d<B>,
    /// The 3x3 convolution to (dx, dy), zero-initialised.
    pub offset: Conv3x3<B>,
}

impl<B: Backend> OffsetHead<B> {
    /// `channels` is the fine feature's, `coarse_channels` the next coarser scale's.
    pub fn new(channels: usize, coarse_channels: usize, device: &B::Device) -> Self {
        let inputs = channels + coarse_channels;
        Self {
            squeeze: conv2d([inputs, inputs / 2], 1, 1, 0, false, device),
            bn: BatchNorm2d::new(inputs / 2, device),
            // Zero-initialised: training starts from plain upsampling.
            offset: Conv3x3::new([inputs / 2, 2], false, device).zeroed(),
        }
    }

    /// Offsets `[B, 2, H_s, W_s]` in pixels of the fine scale, from the fine features and the
    /// coarser ones.
    pub fn forward(&self, fine: Tensor<B, 4>, coarse: Tensor<B, 4>) -> Tensor<B, 4> {
        let [_, _, h, w] = fine.dims();
        let up = resize_bilinear(coarse, [h, w], true);
        let x = Tensor::cat(vec![up, fine], 1);
        self.offset
            .forward(elu(self.bn.forward(self.squeeze.forward(x), 1)))
    }
}

/// `Warp(O_s, d_{s+1})`: sample the coarser disparity at the pixel grid of the fine scale moved
/// by the offsets (bilinear, align_corners=true, zeros outside), with a gradient that reaches
/// the coarser disparity in parallel ([`sample_bilinear`]).
/// Computed in f32 whatever the network's format: in f16 a pixel coordinate near 1000 moves in
/// steps of half a pixel.
pub fn warp_by_offset<B: Backend>(coarse_disp: Tensor<B, 4>, offset: Tensor<B, 4>) -> Tensor<B, 4> {
    let dtype = coarse_disp.dtype();
    let (coarse_disp, offset) = (in_f32(coarse_disp), in_f32(offset));
    let [b, _, h, w] = offset.dims();
    let [_, channels, coarse_h, coarse_w] = coarse_disp.dims();
    let device = offset.device();
    let pixels = pixel_grid::<B>(h, w, &device).narrow(1, 0, 2);
    let moved = pixels + offset.reshape([b, 2, h * w]);
    // With align_corners the corner pixels of both scales coincide: a fine pixel is
    // (size_coarse - 1) / (size_fine - 1) coarse ones.
    let axis = |i: usize, coarse: usize, fine: usize| {
        moved.clone().narrow(1, i, 1).reshape([b, h * w])
            * ((coarse - 1) as f32 / (fine.max(2) - 1) as f32)
    };
    let (x, y) = (axis(0, coarse_w, w), axis(1, coarse_h, h));
    in_dtype(
        sample_bilinear(coarse_disp, x, y).reshape([b, channels, h, w]),
        dtype,
    )
}

/// Build the offset heads and the fusion convolutions' input width for the three finest scales.
pub fn offset_heads<B: Backend>(num_ch_dec: [usize; 5], device: &B::Device) -> Vec<OffsetHead<B>> {
    (0..3)
        .map(|s| OffsetHead::new(num_ch_dec[s], num_ch_dec[s + 1], device))
        .collect()
}
