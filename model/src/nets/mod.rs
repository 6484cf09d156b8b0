//! The networks: a depth network (ResNet encoder + disparity decoder) and a pose network
//! (ResNet on two stacked frames + pose decoder).

pub mod depth_decoder;
pub mod hr_decoder;
pub mod hr_layers;
pub mod layers;
pub mod mpvit;
pub mod mpvit_layers;
pub mod offset;
pub mod pose_decoder;
pub mod resnet;
pub mod swin;
pub mod swin_layers;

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
    /// Both networks, freshly initialised (random weights; ImageNet ones load afterwards).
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

/// The depth network: images to disparities at four scales.
#[derive(Module, Debug)]
pub struct DepthNet<B: Backend> {
    /// ResNet on one image.
    pub encoder: ResnetEncoder<B>,
    /// Monodepth2's disparity decoder, optionally with offset refinement.
    pub decoder: DepthDecoder<B>,
}

impl<B: Backend> DepthNet<B> {
    /// Disparities in (0, 1) at scales 0..3 for images `[B, 3, H, W]` in [0, 1].
    pub fn forward(&self, images: Tensor<B, 4>) -> DepthOutput<B> {
        self.decoder.forward(self.encoder.forward(images, 1))
    }
}

/// The pose network: a pair of frames to their relative motion.
#[derive(Module, Debug)]
pub struct PoseNet<B: Backend> {
    /// ResNet on two frames stacked along channels.
    pub encoder: ResnetEncoder<B>,
    /// Features to axis-angle and translation.
    pub decoder: PoseDecoder<B>,
}

impl<B: Backend> PoseNet<B> {
    /// Axis-angle and translation `[B, 2, 1, 3]` for a pair stacked in temporal order
    /// `[B, 6, H, W]`: `groups` batches of pairs stacked, each with BatchNorm statistics of its
    /// own in training, as if each ran alone.
    pub fn forward(&self, pairs: Tensor<B, 4>, groups: usize) -> (Tensor<B, 4>, Tensor<B, 4>) {
        let features = self.encoder.forward(pairs, groups);
        self.decoder.forward(features[4].clone())
    }
}

/// Depth and pose networks: the student that trains, and (a frozen copy) the teacher.
#[derive(Module, Debug)]
pub struct Monodepth<B: Backend> {
    /// Images to disparities.
    pub depth: DepthNet<B>,
    /// Frame pairs to relative poses.
    pub pose: PoseNet<B>,
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use crate::params::{Select, flatten};
    use crate::train::to_host;
    use crate::weights::{apply_named, named_tensors};
    use burn::backend::Autodiff;
    use burn::module::AutodiffModule;
    use burn::tensor::Distribution;

    /// Two batches of pairs in one training pass give what two passes give: the same poses,
    /// the same gradients and the same running statistics (updated in the same order).
    #[test]
    fn pose_pairs_in_one_pass_equal_one_pass_each() {
        type A = Autodiff<Cpu>;
        let device = Default::default();
        let config = ResnetEncoderConfig::new().with_num_input_images(2);
        let init = || PoseNet::<A> {
            encoder: config.init(&device),
            decoder: PoseDecoder::new(config.num_ch_enc()[4], &device),
        };
        // Two nets with equal weights and statistics of their own (a clone would share its
        // running statistics, and parameters initialise lazily, on first use).
        let weights = named_tensors(&init());
        let nets = [0, 1].map(|_| {
            let mut net = init();
            apply_named(&mut net, weights.clone()).unwrap();
            net
        });
        let pairs: Vec<Tensor<A, 4>> = (0..2)
            .map(|_| Tensor::random([2, 6, 64, 96], Distribution::Uniform(0.0, 1.0), &device))
            .collect();
        let run = |net: &PoseNet<A>, stacked: bool| {
            let (axisangle, translation) = if stacked {
                net.forward(Tensor::cat(pairs.clone(), 0), 2)
            } else {
                let outputs: Vec<_> = pairs.iter().map(|p| net.forward(p.clone(), 1)).collect();
                let (a, t): (Vec<_>, Vec<_>) = outputs.into_iter().unzip();
                (Tensor::cat(a, 0), Tensor::cat(t, 0))
            };
            let poses = Tensor::cat(vec![axisangle, translation], 3);
            let grads = (poses.clone() * poses.clone()).sum().backward();
            let grad = net.encoder.conv1.weight.grad(&grads).unwrap();
            let n = grad.shape().num_elements();
            (
                to_host(poses.inner().flatten(0, 3)),
                to_host(grad.reshape([n])),
                to_host(flatten(&net.valid(), Select::RunningStats)),
            )
        };
        let (one, each) = (run(&nets[0], true), run(&nets[1], false));
        for (what, a, b) in [
            ("poses", &one.0, &each.0),
            ("conv1 gradient", &one.1, &each.1),
            ("running statistics", &one.2, &each.2),
        ] {
            let scale = b.iter().fold(0f32, |m, v| m.max(v.abs()));
            let error = a.iter().zip(b).fold(0f32, |m, (x, y)| m.max((x - y).abs()));
            assert!(
                error <= 1e-5 * scale,
                "{what}: max error {error} of {scale}"
            );
        }
    }
}
