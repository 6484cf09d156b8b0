//! Monodepth2's depth decoder, optionally with disparity offset refinement at scales 2, 1, 0.

use burn::config::Config;
use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::activation::sigmoid;
use burn::tensor::backend::Backend;
use config::architecture::NUM_SCALES;

use super::layers::{Conv3x3, ConvBlock, upsample_nearest2};
use super::offset::{OffsetHead, offset_heads, warp_by_offset};

/// Decoder channels at scales 0..4 (full resolution of the decoder's output down to 1/16).
pub const NUM_CH_DEC: [usize; 5] = [16, 32, 64, 128, 256];

/// The decoder's shape: the encoder's channels and whether offset refinement is on.
#[derive(Config, Debug, PartialEq)]
pub struct DepthDecoderConfig {
    /// Channels of the encoder's five feature maps
    /// ([`ResnetEncoderConfig::num_ch_enc`](super::resnet::ResnetEncoderConfig::num_ch_enc)).
    pub num_ch_enc: [usize; 5],
    /// The paper's disparity offset refinement (DA) for scales 2, 1, 0.
    #[config(default = false)]
    pub offset_refinement: bool,
}

impl DepthDecoderConfig {
    /// A decoder with fresh weights, its modules in Monodepth2's order.
    pub fn init<B: Backend>(&self, device: &B::Device) -> DepthDecoder<B> {
        let enc = self.num_ch_enc;
        // Monodepth2's ModuleList order: for i = 4..0, upconv(i, 0) then upconv(i, 1).
        let upconvs = (0..5)
            .rev()
            .flat_map(|i| {
                let in0 = if i == 4 { enc[4] } else { NUM_CH_DEC[i + 1] };
                let in1 = NUM_CH_DEC[i] + if i > 0 { enc[i - 1] } else { 0 };
                [
                    ConvBlock::new([in0, NUM_CH_DEC[i]], device),
                    ConvBlock::new([in1, NUM_CH_DEC[i]], device),
                ]
            })
            .collect();
        // With refinement the finer scales also see the warped coarser disparity.
        let dispconvs = (0..NUM_SCALES)
            .map(|s| {
                let extra = usize::from(self.offset_refinement && s < NUM_SCALES - 1);
                Conv3x3::new([NUM_CH_DEC[s] + extra, 1], true, device)
            })
            .collect();
        let offset_heads = if self.offset_refinement {
            offset_heads(NUM_CH_DEC, device)
        } else {
            Vec::new()
        };
        DepthDecoder {
            upconvs,
            dispconvs,
            offset_heads,
        }
    }
}

/// Monodepth2's disparity decoder: upsampling conv blocks with skip connections, a sigmoid
/// disparity head per scale.
#[derive(Module, Debug)]
pub struct DepthDecoder<B: Backend> {
    /// Two conv blocks per decoder scale i = 4..0: Monodepth2's `upconv(i, 0)`, `upconv(i, 1)`.
    pub upconvs: Vec<ConvBlock<B>>,
    /// The disparity heads of scales 0..3 (`dispconv(s)`).
    pub dispconvs: Vec<Conv3x3<B>>,
    /// Empty without offset refinement; else the heads of scales 0, 1, 2.
    pub offset_heads: Vec<OffsetHead<B>>,
}

/// Sigmoid disparities at scales 0..3 and, with refinement, the offsets of scales 0..2.
#[derive(Debug, Clone)]
pub struct DepthOutput<B: Backend> {
    /// Disparities `[B, 1, H >> s, W >> s]` in (0, 1), scale 0 first.
    pub disps: Vec<Tensor<B, 4>>,
    /// Offsets `[B, 2, H >> s, W >> s]` of scales 0..2, in pixels; empty without refinement.
    pub offsets: Vec<Tensor<B, 4>>,
}

impl<B: Backend> DepthDecoder<B> {
    /// Disparities (and offsets) from the encoder's five feature maps, finest first.
    pub fn forward(&self, features: Vec<Tensor<B, 4>>) -> DepthOutput<B> {
        let mut x = features[4].clone();
        // Decoder features by scale, finest first once complete.
        let mut decoded: Vec<Tensor<B, 4>> = Vec::with_capacity(5);
        for (step, i) in (0..5).rev().enumerate() {
            x = upsample_nearest2(self.upconvs[2 * step].forward(x));
            if i > 0 {
                x = Tensor::cat(vec![x, features[i - 1].clone()], 1);
            }
            x = self.upconvs[2 * step + 1].forward(x);
            decoded.push(x.clone());
        }
        decoded.reverse();

        let coarsest = NUM_SCALES - 1;
        let mut disps = vec![sigmoid(
            self.dispconvs[coarsest].forward(decoded[coarsest].clone()),
        )];
        let mut offsets = Vec::new();
        for s in (0..coarsest).rev() {
            let fine = decoded[s].clone();
            let head_input = match self.offset_heads.get(s) {
                Some(head) => {
                    let offset = head.forward(fine.clone(), decoded[s + 1].clone());
                    let warped = warp_by_offset(disps.last().unwrap().clone(), offset.clone());
                    offsets.push(offset);
                    Tensor::cat(vec![warped, fine], 1)
                }
                None => fine,
            };
            disps.push(sigmoid(self.dispconvs[s].forward(head_input)));
        }
        disps.reverse();
        offsets.reverse();
        DepthOutput { disps, offsets }
    }
}
