//! The student on held-out frames, as Monodepth2's `val()`: BatchNorm on its running
//! statistics, the photometric loss without distillation, and the scale-0 disparities the
//! depth metrics need; and the maps a few of those frames are shown with.

use burn::tensor::Tensor;
use burn::tensor::backend::Backend;
use config::TrainConfig;

use crate::loss::photometric_loss;
use crate::nets::Monodepth;
use crate::train::{BatchTensors, poses, teacher_targets, to_host};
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
    let tensors = BatchTensors::<B>::upload(batch.clone(), device);
    let disps = networks.depth.forward(tensors.frames[1].clone()).disps;
    let poses = poses(&networks.pose, &tensors.frames);
    let loss = photometric_loss(&disps, &tensors.loss_inputs(&poses, config), &config.loss);
    let terms = to_host(Tensor::cat(vec![loss.reprojection, loss.smoothness], 0));
    let disparities = disps[0].clone().into_data().convert::<f32>();
    Validation {
        photometric: terms[0],
        smoothness: terms[1],
        disparities: disparities.into_vec().expect("f32 data"),
    }
}

/// What a few validation frames are shown with, row-major host arrays of `n` samples.
#[derive(Clone, Debug, PartialEq)]
pub struct ValidationMaps {
    /// The frames `[n, 3, height, width]`, in [0, 1].
    pub images: Vec<f32>,
    /// Sigmoid disparities at scale 0 `[n, height, width]`.
    pub disparities: Vec<f32>,
    /// The multiview check's mask of the teacher `[n, height, width]` (1 kept), when the run
    /// distils and has a teacher.
    pub mask: Option<Vec<f32>>,
    /// The offset refinement's full-resolution offsets `[n, 2, height, width]` (x, then y),
    /// when the decoder refines.
    pub offsets: Option<Vec<f32>>,
}

/// The maps of the first `n` samples of `batch`, for `networks` and the frozen `teacher`.
pub fn validation_maps<B: Backend>(
    networks: &Monodepth<B>,
    teacher: Option<&Monodepth<B>>,
    batch: &Batch,
    n: usize,
    config: &TrainConfig,
    device: &B::Device,
) -> ValidationMaps {
    let tensors = BatchTensors::<B>::upload(batch.clone(), device);
    let target = tensors.frames[1].clone();
    let n = n.min(batch.len());
    let host = |t: Tensor<B, 4>| to_host(t.narrow(0, 0, n).flatten(0, 3));
    let out = networks.depth.forward(target.clone());
    let mask = teacher
        .filter(|_| config.method.distillation)
        .map(|teacher| {
            let student_poses = poses(&networks.pose, &tensors.frames);
            let targets = teacher_targets(teacher, &tensors, student_poses, config, &mut |_| {});
            host(targets.masks[0].clone())
        });
    let offsets = out.offsets.first().cloned().map(host);
    ValidationMaps {
        images: host(target),
        disparities: host(out.disps[0].clone()),
        mask,
        offsets,
    }
}
