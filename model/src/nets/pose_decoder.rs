//! Monodepth2's pose decoder: relative camera motion from the pose encoder's last features.

use burn::module::Module;
use burn::nn::conv::Conv2d;
use burn::tensor::Tensor;
use burn::tensor::activation::relu;
use burn::tensor::backend::Backend;

use super::layers::conv2d;

/// Monodepth2 predicts two frames' poses from a pair and the trainer uses the first; keeping
/// the second output keeps official weights loadable.
const FRAMES_PREDICTED: usize = 2;

/// Monodepth2's `PoseDecoder`: a 1x1 squeeze and three convolutions, averaged over the image.
#[derive(Module, Debug)]
pub struct PoseDecoder<B: Backend> {
    /// 1x1 convolution to 256 channels.
    pub squeeze: Conv2d<B>,
    /// First 3x3 convolution.
    pub pose0: Conv2d<B>,
    /// Second 3x3 convolution.
    pub pose1: Conv2d<B>,
    /// 1x1 convolution to six values (axis-angle, translation) per predicted frame.
    pub pose2: Conv2d<B>,
}

impl<B: Backend> PoseDecoder<B> {
    /// A decoder of the pose encoder's last feature map (`encoder_channels` wide), with fresh
    /// weights.
    pub fn new(encoder_channels: usize, device: &B::Device) -> Self {
        Self {
            squeeze: conv2d([encoder_channels, 256], 1, 1, 0, true, device),
            pose0: conv2d([256, 256], 3, 1, 1, true, device),
            pose1: conv2d([256, 256], 3, 1, 1, true, device),
            pose2: conv2d([256, 6 * FRAMES_PREDICTED], 1, 1, 0, true, device),
        }
    }

    /// Axis-angle and translation, each `[B, 2, 1, 3]`, from the last encoder features.
    pub fn forward(&self, last_features: Tensor<B, 4>) -> (Tensor<B, 4>, Tensor<B, 4>) {
        let x = relu(self.squeeze.forward(last_features));
        let x = relu(self.pose0.forward(x));
        let x = relu(self.pose1.forward(x));
        let x = self.pose2.forward(x);
        let [b, _, _, _] = x.dims();
        // Mean over H and W; the 0.01 keeps initial motions small.
        let out = x
            .mean_dim(3)
            .mean_dim(2)
            .reshape([b, FRAMES_PREDICTED, 1, 6])
            * 0.01;
        (out.clone().narrow(3, 0, 3), out.narrow(3, 3, 3))
    }
}
