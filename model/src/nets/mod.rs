//! The networks: a depth network (ResNet encoder + disparity decoder) and a pose network
//! (ResNet on two stacked frames + pose decoder).

pub mod depth_decoder;
pub mod layers;
pub mod offset;
pub mod pose_decoder;
pub mod resnet;

use burn::config::Config;
use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

use depth_decoder::{DepthDecoder, DepthDecoderConfig, DepthOutput};
use pose_decoder::PoseDecoder;
use resnet::{ResnetEncoder, ResnetEncoderConfig};

/// The architecture: everything needed to build networks whose weights then load by name.
#[derive(Config, Debug, PartialEq)]
pub struct MonodepthConfig {
    /// ResNet depth for the depth encoder (18 or 50).
    #[config(default = 18)]
    pub depth_layers: usize,
    /// ResNet depth for the pose encoder (Monodepth2 uses 18).
    #[config(default = 18)]
    pub pose_layers: usize,
    /// The paper's disparity offset refinement in the depth decoder.
    #[config(default = false)]
    pub offset_refinement: bool,
}

impl MonodepthConfig {
    pub fn init<B: Backend>(&self, device: &B::Device) -> Monodepth<B> {
        let depth_encoder = ResnetEncoderConfig::new().with_layers(self.depth_layers);
        let pose_encoder = ResnetEncoderConfig::new()
            .with_layers(self.pose_layers)
            .with_num_input_images(2);
        Monodepth {
            depth: DepthNet {
                encoder: depth_encoder.init(device),
                decoder: DepthDecoderConfig::new(depth_encoder.num_ch_enc())
                    .with_offset_refinement(self.offset_refinement)
                    .init(device),
            },
            pose: PoseNet {
                encoder: pose_encoder.init(device),
                decoder: PoseDecoder::new(pose_encoder.num_ch_enc()[4], device),
            },
        }
    }
}

#[derive(Module, Debug)]
pub struct DepthNet<B: Backend> {
    pub encoder: ResnetEncoder<B>,
    pub decoder: DepthDecoder<B>,
}

impl<B: Backend> DepthNet<B> {
    /// Disparities in (0, 1) at scales 0..3 for images `[B, 3, H, W]` in [0, 1].
    pub fn forward(&self, images: Tensor<B, 4>) -> DepthOutput<B> {
        self.decoder.forward(self.encoder.forward(images))
    }
}

#[derive(Module, Debug)]
pub struct PoseNet<B: Backend> {
    pub encoder: ResnetEncoder<B>,
    pub decoder: PoseDecoder<B>,
}

impl<B: Backend> PoseNet<B> {
    /// Axis-angle and translation `[B, 2, 1, 3]` for a pair stacked in temporal order
    /// `[B, 6, H, W]`.
    pub fn forward(&self, pair: Tensor<B, 4>) -> (Tensor<B, 4>, Tensor<B, 4>) {
        let features = self.encoder.forward(pair);
        self.decoder.forward(features[4].clone())
    }
}

/// Depth and pose networks: the student that trains, and (a frozen copy) the teacher.
#[derive(Module, Debug)]
pub struct Monodepth<B: Backend> {
    pub depth: DepthNet<B>,
    pub pose: PoseNet<B>,
}
