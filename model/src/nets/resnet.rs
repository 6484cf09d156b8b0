//! ResNet encoders in torchvision's layout, as Monodepth2's `ResnetEncoder` uses them.
//!
//! Parameter paths follow torchvision (`conv1`, `bn1`, `layer1.0.conv1`, ...) so that ImageNet
//! and Monodepth2 weights load by name; only `downsample.0/1` become `downsample.conv/bn`.

use burn::config::Config;
use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;
use burn::tensor::activation::relu;
use burn::tensor::backend::Backend;
use burn::tensor::module::max_pool2d;

use super::authors_keys::{self, AuthorsWeightsError, KeyReport, Layout};
use super::layers::{BatchNorm2d, conv2d};
use crate::weights::NamedTensors;

/// Which ResNet, and how many RGB images are stacked on its input (2 for the pose network).
#[derive(Config, Debug, PartialEq)]
pub struct ResnetEncoderConfig {
    /// 18 or 50.
    #[config(default = 18)]
    pub layers: usize,
    /// RGB images stacked along the input channels.
    #[config(default = 1)]
    pub num_input_images: usize,
}

impl ResnetEncoderConfig {
    /// Channels of the five feature maps (1/2 .. 1/32 of the input).
    pub fn num_ch_enc(&self) -> [usize; 5] {
        if self.layers > 34 {
            [64, 256, 512, 1024, 2048]
        } else {
            [64, 64, 128, 256, 512]
        }
    }

    /// Blocks per stage and whether they are bottlenecks, as torchvision defines them.
    fn stages(&self) -> ([usize; 4], bool) {
        match self.layers {
            18 => ([2, 2, 2, 2], false),
            34 => ([3, 4, 6, 3], false),
            50 => ([3, 4, 6, 3], true),
            101 => ([3, 4, 23, 3], true),
            152 => ([3, 8, 36, 3], true),
            n => panic!("ResNet{n} does not exist: choose 18, 34, 50, 101 or 152"),
        }
    }

    /// An encoder with fresh weights; panics for a ResNet depth torchvision does not define.
    pub fn init<B: Backend>(&self, device: &B::Device) -> ResnetEncoder<B> {
        let (blocks, bottleneck) = self.stages();
        let expansion = if bottleneck { 4 } else { 1 };
        let mut in_channels = 64;
        let mut stage = |index: usize| {
            let width = 64 << index;
            let stride = if index == 0 { 1 } else { 2 };
            (0..blocks[index])
                .map(|i| {
                    let block = Block::new(
                        in_channels,
                        width,
                        if i == 0 { stride } else { 1 },
                        bottleneck,
                        device,
                    );
                    in_channels = width * expansion;
                    block
                })
                .collect::<Vec<_>>()
        };
        let (layer1, layer2, layer3, layer4) = (stage(0), stage(1), stage(2), stage(3));
        ResnetEncoder {
            conv1: conv2d([3 * self.num_input_images, 64], 7, 2, 3, false, device),
            bn1: BatchNorm2d::new(64, device),
            layer1,
            layer2,
            layer3,
            layer4,
        }
    }
}

/// A ResNet without its classifier, returning the five feature maps Monodepth2 decodes.
#[derive(Module, Debug)]
pub struct ResnetEncoder<B: Backend> {
    /// The 7x7 stride-2 stem convolution.
    pub conv1: Conv2d<B>,
    /// BatchNorm of the stem.
    pub bn1: BatchNorm2d<B>,
    /// Stage 1 (1/4 of the input, after the max pool).
    pub layer1: Vec<Block<B>>,
    /// Stage 2 (1/8).
    pub layer2: Vec<Block<B>>,
    /// Stage 3 (1/16).
    pub layer3: Vec<Block<B>>,
    /// Stage 4 (1/32).
    pub layer4: Vec<Block<B>>,
}

impl<B: Backend> ResnetEncoder<B> {
    /// `images` in [0, 1], `[B, 3 * num_input_images, H, W]`: `groups` batches stacked, whose
    /// BatchNorm statistics in training are their own (see [`BatchNorm2d::forward`]).
    pub fn forward(&self, images: Tensor<B, 4>, groups: usize) -> Vec<Tensor<B, 4>> {
        // Monodepth2 normalises with one mean and std for all channels, not ImageNet's three.
        let x = (images - 0.45) / 0.225;
        let f0 = relu(self.bn1.forward(self.conv1.forward(x), groups));
        let pooled = max_pool2d(f0.clone(), [3, 3], [2, 2], [1, 1], [1, 1], false);
        let f1 = run_stage(&self.layer1, pooled, groups);
        let f2 = run_stage(&self.layer2, f1.clone(), groups);
        let f3 = run_stage(&self.layer3, f2.clone(), groups);
        let f4 = run_stage(&self.layer4, f3.clone(), groups);
        vec![f0, f1, f2, f3, f4]
    }
}

fn run_stage<B: Backend>(blocks: &[Block<B>], x: Tensor<B, 4>, groups: usize) -> Tensor<B, 4> {
    blocks.iter().fold(x, |x, block| block.forward(x, groups))
}

/// A residual block: torchvision's `BasicBlock` (two 3x3 convolutions) or, with `conv3`, its
/// `Bottleneck` (1x1, 3x3 with the stride, 1x1 expanding by 4).
#[derive(Module, Debug)]
pub struct Block<B: Backend> {
    /// First convolution: 3x3 with the stride (basic) or the 1x1 squeeze (bottleneck).
    pub conv1: Conv2d<B>,
    /// BatchNorm after `conv1`.
    pub bn1: BatchNorm2d<B>,
    /// Second convolution: 3x3 (with the stride in a bottleneck).
    pub conv2: Conv2d<B>,
    /// BatchNorm after `conv2`.
    pub bn2: BatchNorm2d<B>,
    /// The bottleneck's expanding 1x1 convolution; `None` in a basic block.
    pub conv3: Option<Conv2d<B>>,
    /// BatchNorm after `conv3`; `None` in a basic block.
    pub bn3: Option<BatchNorm2d<B>>,
    /// The shortcut's projection, where the block changes resolution or channels.
    pub downsample: Option<Downsample<B>>,
}

/// The 1x1 projection of the shortcut when a block changes shape.
#[derive(Module, Debug)]
pub struct Downsample<B: Backend> {
    /// The 1x1 convolution with the block's stride.
    pub conv: Conv2d<B>,
    /// BatchNorm after it.
    pub bn: BatchNorm2d<B>,
}

impl<B: Backend> Block<B> {
    fn new(
        in_channels: usize,
        width: usize,
        stride: usize,
        bottleneck: bool,
        device: &B::Device,
    ) -> Self {
        let out_channels = if bottleneck { width * 4 } else { width };
        let downsample = (stride != 1 || in_channels != out_channels).then(|| Downsample {
            conv: conv2d([in_channels, out_channels], 1, stride, 0, false, device),
            bn: BatchNorm2d::new(out_channels, device),
        });
        if bottleneck {
            Self {
                conv1: conv2d([in_channels, width], 1, 1, 0, false, device),
                bn1: BatchNorm2d::new(width, device),
                conv2: conv2d([width, width], 3, stride, 1, false, device),
                bn2: BatchNorm2d::new(width, device),
                conv3: Some(conv2d([width, out_channels], 1, 1, 0, false, device)),
                bn3: Some(BatchNorm2d::new(out_channels, device)),
                downsample,
            }
        } else {
            Self {
                conv1: conv2d([in_channels, width], 3, stride, 1, false, device),
                bn1: BatchNorm2d::new(width, device),
                conv2: conv2d([width, width], 3, 1, 1, false, device),
                bn2: BatchNorm2d::new(width, device),
                conv3: None,
                bn3: None,
                downsample,
            }
        }
    }

    fn forward(&self, x: Tensor<B, 4>, groups: usize) -> Tensor<B, 4> {
        let identity = match &self.downsample {
            Some(down) => down.bn.forward(down.conv.forward(x.clone()), groups),
            None => x.clone(),
        };
        let out = relu(self.bn1.forward(self.conv1.forward(x), groups));
        let mut out = self.bn2.forward(self.conv2.forward(out), groups);
        if let (Some(conv3), Some(bn3)) = (&self.conv3, &self.bn3) {
            out = bn3.forward(conv3.forward(relu(out)), groups);
        }
        relu(out + identity)
    }
}

/// Torchvision's key of the tensor at our `path`: the same but for the shortcut, whose
/// `downsample.conv`/`downsample.bn` torchvision's `nn.Sequential` names `downsample.0`/`.1`.
fn torchvision_key(path: &str, _rank: usize) -> (String, Layout) {
    let key = path
        .replace("downsample.conv.", "downsample.0.")
        .replace("downsample.bn.", "downsample.1.");
    (key, Layout::Same)
}

/// Load torchvision's ImageNet weights of the same ResNet (`resnet18-f37072fd.pth`,
/// `resnet50-0676ba61.pth`, as torchvision downloads them) into a single-image `encoder`.
/// Every tensor must be there with its shape; the classifier `fc.*` (and any other key the
/// encoder has no tensor for) is reported unused.
pub fn load_imagenet<B: Backend>(
    encoder: &mut ResnetEncoder<B>,
    tensors: &NamedTensors,
) -> Result<KeyReport, AuthorsWeightsError> {
    authors_keys::load_reporting(encoder, tensors, "", torchvision_key, |_| false)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use crate::params::{Select, layout};

    /// torchvision's ResNet18 and ResNet50 without their classifier (`fc`): 11,689,512 -
    /// 513,000 and 25,557,032 - 2,049,000 trainable parameters (the BatchNorm running
    /// statistics are not parameters).
    #[test]
    fn resnets_have_torchvisions_parameter_counts() {
        for (layers, expected) in [(18, 11_176_512), (50, 23_508_032)] {
            let encoder = ResnetEncoderConfig::new()
                .with_layers(layers)
                .init::<Cpu>(&Default::default());
            let trainable: usize = layout(&encoder, Select::Params)
                .iter()
                .map(|(_, n)| n)
                .sum();
            assert_eq!(trainable, expected, "ResNet{layers}");
        }
    }
}
