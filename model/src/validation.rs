//! The student on held-out frames, as Monodepth2's `val()`: BatchNorm on its running
//! statistics, the photometric loss without distillation, and the scale-0 disparities the
//! depth metrics need.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;

use crate::config::TrainConfig;
use crate::loss::photometric_loss;
use crate::nets::Monodepth;
use crate::train::{BatchTensors, poses, to_host};
use data::loader::Batch;

/// What one validation batch gives.
#[derive(Clone, Debug, PartialEq)]
pub struct Validation {
    /// The reprojection term, the batch's mean.
    pub photometric: f32,
    /// The weighted smoothness term, the batch's mean.
    pub smoothness: f32,
    /// Sigmoid disparities at scale 0, `[n, height, width]` row-major.
    pub disparities: Vec<f32>,
}

/// `networks` (on a backend without autodiff, so in eval mode) on an un-augmented `batch`.
pub fn validate<B: Backend>(
    networks: &Monodepth<B>,
    batch: &Batch,
    config: &TrainConfig,
    device: &B::Device,
) -> Validation {
    let tensors = BatchTensors::<B>::from_batch(batch, device);
    let disps = networks.depth.forward(tensors.frames[1].clone()).disps;
    let poses = poses(&networks.pose, &tensors.frames);
    let loss = photometric_loss(&disps, &tensors.loss_inputs(&poses), &config.loss);
    let terms = to_host(Tensor::cat(vec![loss.reprojection, loss.smoothness], 0));
    let disparities = disps[0].clone().into_data().convert::<f32>();
    Validation {
        photometric: terms[0],
        smoothness: terms[1],
        disparities: disparities.into_vec().expect("f32 data"),
    }
}
