//! One training step, and the replica that repeats it.
//!
//! [`train_step`] is a plain function from (student, teacher, batch) to (loss terms, gradient).
//! [`Replica`] owns what persists between steps (the student, the frozen teacher, AdamW's state)
//! and exchanges only flat f32 vectors and safetensors blobs with the outside, so that the
//! worker can all-reduce bytes without knowing what they mean.

use std::collections::HashMap;
use std::hash::Hasher;

use burn::module::{AutodiffModule, Module};
use burn::tensor::backend::{AutodiffBackend, Backend};
use burn::tensor::{DType, Int, Tensor, TensorData};
use config::weights_folder::TeacherError;
use config::{MaskKind, MvcSources, TeacherFrames, TeacherNorm, TeacherWeights, TrainConfig};
use data::batch_draws_seed;
use data::image_io::PlanarValue;
use data::loader::Batch;

use crate::distill::distillation_loss;
use crate::folder_weights;
use crate::geometry::transformation_from_parameters;
use crate::loss::{LossInputs, full_resolution_depth, photometric_loss, tile};
use crate::mvc::{check_views, distillation_mask, self_discovered_mask};
use crate::nets::layers::seed_drop_path;
use crate::nets::{Monodepth, PoseNet};
use crate::optim::AdamW;
use crate::params::{Select, flat_gradients, flatten, layout, require_grad, unflatten};
use crate::precision::{in_dtype, in_f32, teacher_dtype};
use crate::pretrained::{Loaded, PretrainedError, load_configured};
use crate::weights::{
    NamedTensors, WeightsError, apply_named, decode_named, encode_safetensors, named_tensors,
};

/// The loss and its parts for one (micro-)batch, as plain numbers.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct LossTerms {
    /// The loss the gradient is of: `photometric + smoothness + gamma * distillation`.
    pub total: f32,
    /// Monodepth2's reprojection term: the per-pixel error's mean over the scales used.
    pub photometric: f32,
    /// Monodepth2's weighted edge-aware smoothness, mean over the scales used.
    pub smoothness: f32,
    /// The masked depth L1 against the teacher (0 without a teacher).
    pub distillation: f32,
    /// Fraction of pixels the multiview check kept (1 without distillation).
    pub mask_kept: f32,
}

/// A step's loss terms still on the device, `[total, photometric, smoothness, distillation,
/// mask_kept]`.
/// Reading them waits for the device, so a step queues all its work (backward, flattening,
/// the optimiser) before anything reads them: a read in the middle would leave the GPU idle
/// while the host queues the rest.
pub struct PendingLossTerms<B: Backend>(Tensor<B, 1>);

impl<B: Backend> PendingLossTerms<B> {
    fn new(terms: [Tensor<B, 1>; 5]) -> Self {
        PendingLossTerms(Tensor::cat(terms.to_vec(), 0))
    }

    /// The mean of several micro-batches' terms.
    fn mean(terms: Vec<Self>) -> Self {
        let n = terms.len().max(1) as f64;
        PendingLossTerms(
            Tensor::stack::<2>(terms.into_iter().map(|t| t.0).collect(), 0)
                .sum_dim(0)
                .reshape([5])
                / n,
        )
    }

    /// Wait for the device and read the terms.
    pub fn read(self) -> LossTerms {
        let values = to_host(self.0);
        LossTerms {
            total: values[0],
            photometric: values[1],
            smoothness: values[2],
            distillation: values[3],
            mask_kept: values[4],
        }
    }
}

/// A batch on the device, frames split out.
pub struct BatchTensors<B: Backend> {
    /// Un-jittered frames -1, 0, +1 `[B, 3, H, W]`: what the losses and the teacher see.
    pub frames: [Tensor<B, 4>; 3],
    /// Jittered frames: what the student sees.
    pub frames_aug: [Tensor<B, 4>; 3],
    /// The un-jittered target at scales 1..3.
    pub target_scaled: Vec<Tensor<B, 4>>,
    /// Intrinsics `[B, 4, 4]` at full resolution.
    pub k: Tensor<B, 3>,
    /// Their inverses `[B, 4, 4]`.
    pub inv_k: Tensor<B, 3>,
    /// The batch's tie-break draws `[B, 2, H, W]`, if it carries them.
    pub identity_noise: Option<Tensor<B, 4>>,
}

impl<B: Backend> BatchTensors<B> {
    /// Uploads `batch` to `device`, splitting its frames. The buffers move (no host copy),
    /// staged first where the backend has a faster path for staged data (page-locked memory
    /// on CUDA); the frames travel as bytes and become floats on the device.
    pub fn upload(batch: Batch, device: &B::Device) -> Self {
        let [n, _, _, h, w] = batch.images_shape();
        let mut bytes = vec![TensorData::new(batch.images, [n, 3, 3, h, w])];
        bytes.extend(
            (batch.scaled.into_iter().enumerate())
                .map(|(i, values)| TensorData::new(values, [n, 3, 3, h >> (i + 1), w >> (i + 1)])),
        );
        let jittered = batch.jittered.iter().filter(|&&j| j).count();
        let mut frames_aug = TensorData::new(batch.images_aug, [jittered, 3, 3, h, w]);
        let draws = batch.identity_noise.len() / (n * 2 * h * w);
        let mut noise =
            (draws > 0).then(|| TensorData::new(batch.identity_noise, [n, draws, 2, h, w]));
        let staged = bytes
            .iter_mut()
            .chain([&mut frames_aug])
            .chain(noise.as_mut());
        B::staging(staged, device);
        let split = |all: Tensor<B, 5>| {
            let [n, _, _, h, w] = all.dims();
            [0, 1, 2].map(|f| all.clone().narrow(1, f, 1).reshape([n, 3, h, w]))
        };
        let mut frames = bytes.into_iter().map(|data| unit_floats(data, device));
        let full = frames.next().expect("the frames");
        let full_aug = with_jittered(full.clone(), &batch.jittered, frames_aug);
        let matrices =
            |values: Vec<f32>| Tensor::from_data(TensorData::new(values, [n, 4, 4]), device);
        Self {
            frames: split(full),
            frames_aug: split(full_aug),
            target_scaled: frames
                .map(|all| {
                    let [_, target, _] = split(all);
                    target
                })
                .collect(),
            k: matrices(batch.k),
            inv_k: matrices(batch.k_inv),
            // Scale after scale, as the loss stacks its scales.
            identity_noise: noise.map(|data| {
                let noise = Tensor::<B, 5>::from_data(data, device);
                match draws {
                    1 => noise.reshape([n, 2, h, w]),
                    _ => noise.swap_dims(0, 1).reshape([draws * n, 2, h, w]),
                }
            }),
        }
    }

    /// What the photometric loss compares: the un-jittered target at every scale, the
    /// un-jittered sources and the poses that map the target to them.
    pub fn loss_inputs(&self, poses: &[Tensor<B, 3>; 2], config: &TrainConfig) -> LossInputs<B> {
        let mut target = vec![self.frames[1].clone()];
        target.extend(self.target_scaled.iter().cloned());
        LossInputs {
            target,
            sources: vec![self.frames[0].clone(), self.frames[2].clone()],
            poses: poses.to_vec(),
            k: self.k.clone(),
            inv_k: self.inv_k.clone(),
            identity_noise: self.identity_noise.clone(),
            warp_align_corners: config.method.rules().warp_align_corners,
            want_auto_masks: config.method.mask == MaskKind::Auto,
            pixel_weights: None,
        }
    }

    fn inner(&self) -> BatchTensors<B::InnerBackend>
    where
        B: AutodiffBackend,
    {
        BatchTensors {
            frames: self.frames.clone().map(|t| t.inner()),
            frames_aug: self.frames_aug.clone().map(|t| t.inner()),
            target_scaled: self
                .target_scaled
                .iter()
                .map(|t| t.clone().inner())
                .collect(),
            k: self.k.clone().inner(),
            inv_k: self.inv_k.clone().inner(),
            identity_noise: self.identity_noise.clone().map(|t| t.inner()),
        }
    }
}

/// The networks' input `[B, 3, 3, H, W]`: `frames` with the samples `jittered` marks replaced,
/// in order, by the rows of `jittered_rows`.
fn with_jittered<B: Backend>(
    frames: Tensor<B, 5>,
    jittered: &[bool],
    jittered_rows: TensorData,
) -> Tensor<B, 5> {
    let count = jittered_rows.shape[0];
    if count == 0 {
        return frames;
    }
    let device = frames.device();
    let rows = Tensor::<B, 5>::from_data(jittered_rows, &device);
    if count == jittered.len() {
        return rows;
    }
    // Row i of [frames; rows]: sample i itself, or its jittered row after the B samples.
    let mut next = jittered.len() as i64;
    let pick: Vec<i64> = (0..jittered.len() as i64)
        .zip(jittered)
        .map(|(i, &j)| {
            if !j {
                return i;
            }
            next += 1;
            next - 1
        })
        .collect();
    let pick = Tensor::<B, 1, Int>::from_data(TensorData::new(pick, [jittered.len()]), &device);
    Tensor::cat(vec![frames, rows], 0).select(0, pick)
}

/// Image bytes as the `[0, 1]` floats `ToTensor` makes of them: `v / 255`, one correctly
/// rounded division as the loader's table computes it. Converted on the device where it holds
/// bytes (WGSL has none: there, on the host).
fn unit_floats<B: Backend>(data: TensorData, device: &B::Device) -> Tensor<B, 5> {
    if B::supports_dtype(device, DType::U8) {
        return Tensor::<B, 5, Int>::from_data(data, (device, DType::U8)).float() / 255.0;
    }
    let shape = data.shape.clone();
    let bytes = data.as_slice::<u8>().expect("image bytes");
    let values: Vec<f32> = bytes.iter().map(|&b| f32::from_byte(b)).collect();
    Tensor::from_data(TensorData::new(values, shape), device)
}

/// A micro-batch on a replica's device ([`Replica::upload`]).
pub struct DeviceBatch<B: Backend> {
    tensors: BatchTensors<B>,
    /// The first sample's index: a batch's drop-path draws follow it.
    first_sample: u64,
}

/// `T_target->source` for the previous and the next frame, from pairs in temporal order.
pub fn poses<B: Backend>(pose_net: &PoseNet<B>, frames: &[Tensor<B, 4>; 3]) -> [Tensor<B, 3>; 2] {
    let [prev, target, next] = frames.clone();
    let [b, _, _, _] = target.dims();
    let pairs = [
        Tensor::cat(vec![prev, target.clone()], 1),
        Tensor::cat(vec![target, next], 1),
    ];
    let first = |t: Tensor<B, 4>| t.narrow(1, 0, 1).reshape([b, 1, 3]);
    // Both pairs in one pass, each with its own BatchNorm statistics as in Monodepth2, which
    // runs the pose network once per pair: half the kernel launches, convolutions twice as
    // large.
    let (axisangle, translation) = pose_net.forward(Tensor::cat(pairs.to_vec(), 0), 2);
    // A teacher in f16 gives its pose in f16; the matrices are built in f32.
    let (axisangle, translation) = (in_f32(axisangle), in_f32(translation));
    let outputs = [0, 1].map(|i| {
        (
            axisangle.clone().narrow(0, i * b, b),
            translation.clone().narrow(0, i * b, b),
        )
    });
    let [(aa_prev, t_prev), (aa_next, t_next)] = outputs;
    [
        transformation_from_parameters(first(aa_prev), first(t_prev), true),
        transformation_from_parameters(first(aa_next), first(t_next), false),
    ]
}

/// What the teacher contributes to a step: its depths (pseudo-labels) at the loss scales, and
/// the masks of the multiview check (one for every scale, or one per loss scale).
pub struct TeacherTargets<B: Backend> {
    /// Full-resolution teacher depths `[B, 1, H, W]`, one per loss scale.
    pub depths: Vec<Tensor<B, 4>>,
    /// Distillation masks `[B, 1, H, W]` (1 kept): one, or one per loss scale.
    pub masks: Vec<Tensor<B, 4>>,
    /// With `--mask self-discovered`, the photometric loss's pixel weights `[B, 1, H, W]`:
    /// one, or one per loss scale.
    pub photometric_weights: Option<Vec<Tensor<B, 4>>>,
}

impl<B: Backend> TeacherTargets<B> {
    /// The targets on the autodiff backend above `B`, requiring no gradient.
    fn lifted<A: AutodiffBackend<InnerBackend = B>>(self) -> TeacherTargets<A> {
        let lift = |tensors: Vec<_>| tensors.into_iter().map(Tensor::from_inner).collect();
        TeacherTargets {
            depths: lift(self.depths),
            masks: lift(self.masks),
            photometric_weights: self.photometric_weights.map(lift),
        }
    }
}

/// The teacher's disparities at every scale, `[(1 + sources) * B, 1, h_s, w_s]`, for the
/// target then each source frame (frame indices into `frames`); with `source_per_scale`, each
/// scale's source disparities from a forward pass of their own.
fn teacher_disparities<B: Backend>(
    teacher: &Monodepth<B>,
    frames: &[Tensor<B, 4>; 3],
    order: &[usize],
    norm: TeacherNorm,
    source_per_scale: bool,
) -> Vec<Tensor<B, 4>> {
    let disps = match norm {
        // In eval mode the frames are independent: one forward of them all, the same numbers.
        TeacherNorm::Running => {
            let stacked = Tensor::cat(order.iter().map(|&f| frames[f].clone()).collect(), 0);
            teacher.depth.forward(stacked).disps
        }
        // Batch statistics are each forward pass's own: one pass per frame.
        TeacherNorm::Batch => {
            let forward = |f: usize| teacher.depth.forward(frames[f].clone()).disps;
            let mut passes: Vec<Vec<_>> = order.iter().map(|&f| forward(f)).collect();
            if source_per_scale {
                for s in 1..passes[0].len() {
                    for (pass, &f) in passes.iter_mut().zip(order).skip(1) {
                        pass[s] = forward(f).swap_remove(s);
                    }
                }
            }
            (0..passes[0].len())
                .map(|s| Tensor::cat(passes.iter().map(|p| p[s].clone()).collect(), 0))
                .collect()
        }
    };
    disps.into_iter().map(in_f32).collect()
}

/// The teacher's depths and the multiview check's masks for `batch`, with the student's poses
/// where the check uses them; the variant's rules decide the teacher's inputs and mode and the
/// check's scales, sampling and test. A mask that needs no check (none, auto) gets the
/// target's depths alone and every pixel kept.
pub fn teacher_targets<B: Backend>(
    teacher: &Monodepth<B>,
    batch: &BatchTensors<B>,
    student_poses: [Tensor<B, 3>; 2],
    config: &TrainConfig,
    phase_done: &mut impl FnMut(&'static str),
) -> TeacherTargets<B> {
    let [b, _, h, w] = batch.frames[1].dims();
    let method = &config.method;
    let rules = method.rules();
    // None and auto take the teacher's target depths alone: no sources, pose or check.
    let sources: &[usize] = match (method.mask.checks_views(), method.sources) {
        (false, _) => &[],
        (true, MvcSources::Both) => &[0, 2],
        (true, MvcSources::Next) => &[2],
    };
    let frames = match rules.teacher_frames {
        TeacherFrames::Plain => &batch.frames,
        TeacherFrames::Jittered => &batch.frames_aug,
    };
    let frames = frames.clone().map(|f| in_dtype(f, teacher_dtype(method)));
    let order: Vec<usize> = std::iter::once(1).chain(sources.iter().copied()).collect();
    // Without drop path the repeated forwards give the same numbers: they are skipped.
    let source_per_scale = rules.source_forward_per_scale && config.model.drop_path > 0.0;
    let disps = teacher_disparities(
        teacher,
        &frames,
        &order,
        rules.teacher_norm,
        source_per_scale,
    );
    // Full-resolution depths of `count` frames from the `first` of `order`, at scale `s`.
    let depth_at = |s: usize, first: usize, count: usize| {
        let disp = disps[s].clone().narrow(0, first * b, count * b);
        full_resolution_depth(disp, [h, w], &config.loss)
    };
    let depths: Vec<_> = config
        .loss
        .scales
        .iter()
        .map(|&s| depth_at(s, 0, 1))
        .collect();
    let target_depth = |s: usize| match config.loss.scales.iter().position(|&l| l == s) {
        Some(i) => depths[i].clone(),
        None => depth_at(s, 0, 1),
    };
    phase_done("teacher depth");
    if sources.is_empty() {
        let every_pixel = Tensor::ones([b, 1, h, w], &batch.k.device());
        return TeacherTargets {
            depths,
            masks: vec![every_pixel],
            photometric_weights: None,
        };
    }
    let poses = if method.teacher_pose {
        let poses = poses(&teacher.pose, &frames);
        phase_done("teacher pose");
        poses
    } else {
        student_poses
    };
    // Every check runs in one pass, stacked along the batch (view, scale, image).
    let check_scales = match rules.mask_per_scale {
        true => config.loss.scales.clone(),
        false => vec![0],
    };
    let (views, n) = (sources.len(), check_scales.len());
    let targets = Tensor::cat(check_scales.iter().map(|&s| target_depth(s)).collect(), 0);
    let per_view = |view: usize| check_scales.iter().map(move |&s| depth_at(s, 1 + view, 1));
    let checks = check_views(
        tile(targets, views),
        Tensor::cat((0..views).flat_map(per_view).collect(), 0),
        Tensor::cat(
            sources
                .iter()
                .map(|&f| tile(poses[f / 2].clone(), n))
                .collect(),
            0,
        ),
        tile(batch.k.clone(), views * n),
        tile(batch.inv_k.clone(), views * n),
        rules.depth_sampling,
    );
    let per_scale = |mask: Tensor<B, 4>| (0..n).map(|i| mask.clone().narrow(0, i * b, b)).collect();
    let masks = per_scale(distillation_mask(&checks, views, method));
    let photometric_weights = (method.mask == MaskKind::SelfDiscovered)
        .then(|| per_scale(self_discovered_mask(&checks, views)));
    phase_done("multiview check");
    TeacherTargets {
        depths,
        masks,
        photometric_weights,
    }
}

/// The teacher's targets for the student's step, on the autodiff backend without gradient,
/// with the student's poses detached where the check uses them.
fn distillation_targets<B: AutodiffBackend>(
    teacher: &Monodepth<B::InnerBackend>,
    batch: &BatchTensors<B>,
    student_poses: &[Tensor<B, 3>; 2],
    config: &TrainConfig,
    phase_done: &mut impl FnMut(&'static str),
) -> TeacherTargets<B> {
    let detached = student_poses.clone().map(|p| p.detach());
    match config.method.rules().teacher_norm {
        TeacherNorm::Running => {
            let poses = detached.map(|p| p.inner());
            teacher_targets(teacher, &batch.inner(), poses, config, phase_done).lifted()
        }
        // Batch statistics follow the autodiff backend (`BatchNorm2d::forward`), so the
        // teacher runs there, with nothing requiring a gradient.
        TeacherNorm::Batch => {
            let teacher = Monodepth::<B>::from_inner(teacher.clone()).no_grad();
            teacher_targets(&teacher, batch, detached, config, phase_done)
        }
    }
}

/// One step's loss and the gradient of every trainable parameter, flattened in parameter
/// order. The teacher (if any) runs without autodiff on the un-augmented frames.
///
/// `phase_done(name)` is called as each phase of the step has been queued: training passes
/// `&mut |_| {}`, the profiler waits for the device there and takes the time.
pub fn train_step<B: AutodiffBackend>(
    student: &Monodepth<B>,
    teacher: Option<&Monodepth<B::InnerBackend>>,
    batch: &BatchTensors<B>,
    config: &TrainConfig,
    epoch: usize,
    phase_done: &mut impl FnMut(&'static str),
) -> (
    PendingLossTerms<B::InnerBackend>,
    Tensor<B::InnerBackend, 1>,
) {
    let disps = student.depth.forward(batch.frames_aug[1].clone()).disps;
    phase_done("depth forward");
    let student_poses = poses(&student.pose, &batch.frames_aug);
    phase_done("pose forward");
    // The teacher before the loss: the self-discovered mask weights the photometric loss.
    let gamma = config.distillation_weight(epoch);
    let targets = teacher
        .filter(|_| gamma > 0.0)
        .map(|teacher| distillation_targets(teacher, batch, &student_poses, config, phase_done));
    let mut inputs = batch.loss_inputs(&student_poses, config);
    inputs.pixel_weights = targets
        .as_ref()
        .and_then(|targets| targets.photometric_weights.clone());
    let photometric = photometric_loss(&disps, &inputs, &config.loss);
    phase_done("loss forward");

    let device = photometric.total.device();
    let (total, distillation, mask_kept) = match targets {
        Some(targets) => {
            let masks = match config.method.mask {
                MaskKind::Auto => photometric.auto_masks.clone().expect(
                    "the loss gives its auto-masks when --mask auto asks (checked at start)",
                ),
                _ => targets.masks,
            };
            let mask_kept = Tensor::cat(masks.clone(), 0).mean().inner();
            let loss = distillation_loss(
                &targets.depths,
                &photometric.depths,
                &masks,
                config.method.rules().distill_mean,
            );
            phase_done("distillation loss");
            (
                photometric.total.clone() + loss.clone() * gamma,
                loss.inner(),
                mask_kept,
            )
        }
        None => (
            photometric.total.clone(),
            Tensor::zeros([1], &device),
            Tensor::ones([1], &device),
        ),
    };
    let grads = total.backward();
    phase_done("backward");
    let terms = PendingLossTerms::new([
        total.inner(),
        photometric.reprojection.inner(),
        photometric.smoothness.inner(),
        distillation,
        mask_kept,
    ]);
    let gradient = flat_gradients(student, &grads);
    phase_done("flatten gradients");
    (terms, gradient)
}

/// Why a replica could not be built, or refused a vector or a state it was handed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The networks cannot take the configured images.
    #[error(transparent)]
    Architecture(#[from] config::ArchitectureError),
    /// The loss options make no loss.
    #[error(transparent)]
    Loss(#[from] config::LossConfigError),
    /// The method cannot run with the loss options.
    #[error(transparent)]
    Method(#[from] config::MethodConfigError),
    /// A weights or optimizer file cannot be read or does not fit the network.
    #[error(transparent)]
    Weights(#[from] WeightsError),
    /// The configured ImageNet weights cannot be read or do not fit their encoder.
    #[error(transparent)]
    Pretrained(#[from] PretrainedError),
    /// The configured `load_weights` folder cannot be read or does not hold these networks.
    #[error(transparent)]
    WeightsFolder(#[from] folder_weights::LoadError),
    /// The frozen teacher's folder cannot be used.
    #[error("the frozen teacher in {}: {problem}", folder.display())]
    FrozenTeacher {
        /// The folder.
        folder: std::path::PathBuf,
        /// What is wrong with it.
        problem: TeacherError,
    },
    /// A flat vector (gradient, statistics, moment) has the wrong length for this network.
    #[error("{what} has {actual} values; this network needs {expected}")]
    Size {
        /// Which vector.
        what: &'static str,
        /// Values it has.
        actual: usize,
        /// Values the network needs.
        expected: usize,
    },
    /// A flat vector holds NaN or an infinity.
    #[error("{what} contains a non-finite value at index {index}")]
    NonFinite {
        /// Which vector.
        what: &'static str,
        /// Index of the first non-finite value.
        index: usize,
    },
}

/// A data-parallel replica: student, optional frozen teacher, optimiser state.
pub struct Replica<B: AutodiffBackend> {
    /// The run this replica trains.
    pub config: TrainConfig,
    student: Monodepth<B>,
    /// The frozen snapshot of the previous epoch, once loaded (for distillation).
    pub teacher: Option<Monodepth<B::InnerBackend>>,
    optimizer: AdamW<B::InnerBackend>,
    pretrained: Vec<Loaded>,
    /// The flat vector whose slices the student's parameters are, since the last update: the
    /// next update starts from it instead of concatenating every parameter again.
    flat_params: Option<Tensor<B::InnerBackend, 1>>,
    num_params: usize,
    num_running_stats: usize,
    device: B::Device,
}

impl<B: AutodiffBackend> Replica<B> {
    /// A replica with freshly initialised networks (seeded by the config), the encoders from
    /// the ImageNet files the config names ([`crate::pretrained::load_configured`]), then
    /// every network from the `load_weights` folder, if any; the frozen teacher from its
    /// folder when the method has one.
    pub fn new(config: &TrainConfig, device: &B::Device) -> Result<Self, TrainError> {
        config.model.check(config.height, config.width)?;
        config.loss.check()?;
        config.method.check(&config.loss)?;
        B::seed(device, config.seed);
        let mut student = Monodepth::<B>::init(&config.model, device);
        let pretrained = load_configured(&mut student, config)?;
        if let Some(dir) = &config.load_weights {
            folder_weights::load(dir, &mut student, &config.model)?;
        }
        let num_params = layout(&student, Select::Params)
            .iter()
            .map(|(_, n)| n)
            .sum();
        let num_running_stats = layout(&student, Select::RunningStats)
            .iter()
            .map(|(_, n)| n)
            .sum();
        let mut replica = Self {
            config: config.clone(),
            student,
            teacher: None,
            optimizer: AdamW::new(num_params, device),
            pretrained,
            flat_params: None,
            num_params,
            num_running_stats,
            device: device.clone(),
        };
        if let Some(teacher) = &config.method.teacher_weights {
            replica.load_frozen_teacher(teacher)?;
        }
        Ok(replica)
    }

    /// The networks being trained. Read-only: [`Replica::apply`] keeps their parameters as
    /// slices of one flat vector.
    pub fn student(&self) -> &Monodepth<B> {
        &self.student
    }

    /// The ImageNet files the encoders were built from, and what of each was left aside: for
    /// the log of whoever built the replica.
    pub fn pretrained(&self) -> &[Loaded] {
        &self.pretrained
    }

    /// Number of trainable parameters: the length of a flat gradient.
    pub fn num_params(&self) -> usize {
        self.num_params
    }

    /// The gradient of the mean loss over `micro_batches`, each run separately (its own
    /// BatchNorm statistics, as on separate workers). Running statistics end as the mean of
    /// each micro-batch's update from the same start, which is what averaging across workers
    /// gives: so k micro-batches on one worker equal k workers with one each.
    pub fn gradients(
        &mut self,
        micro_batches: Vec<Batch>,
        epoch: usize,
    ) -> (
        PendingLossTerms<B::InnerBackend>,
        Tensor<B::InnerBackend, 1>,
    ) {
        let uploaded = micro_batches.into_iter().map(|b| self.upload(b)).collect();
        self.gradients_of(uploaded, epoch)
    }

    /// `batch` on this replica's device, for a later [`gradients_of`](Self::gradients_of):
    /// uploaded while the device still works on the step before, its host-side work and its
    /// transfer overlap that step.
    pub fn upload(&self, batch: Batch) -> DeviceBatch<B> {
        DeviceBatch {
            first_sample: batch.indices.first().copied().unwrap_or_default() as u64,
            tensors: BatchTensors::upload(batch, &self.device),
        }
    }

    /// [`gradients`](Self::gradients) of micro-batches already on the device.
    pub fn gradients_of(
        &mut self,
        micro_batches: Vec<DeviceBatch<B>>,
        epoch: usize,
    ) -> (
        PendingLossTerms<B::InnerBackend>,
        Tensor<B::InnerBackend, 1>,
    ) {
        // One micro-batch keeps its own update: no snapshot to restore, no mean to take (each
        // costs a kernel per BatchNorm tensor on a GPU).
        let start = (micro_batches.len() > 1).then(|| self.running_stats());
        let mut stats_sum: Option<Tensor<B::InnerBackend, 1>> = None;
        let mut grad_sum: Option<Tensor<B::InnerBackend, 1>> = None;
        let k = micro_batches.len() as f64;
        let mut terms = Vec::with_capacity(micro_batches.len());
        for batch in micro_batches {
            if let Some(start) = &start {
                self.set_running_stats_tensor(start.clone());
            }
            if self.config.model.drop_path > 0.0 {
                let first = batch.first_sample;
                seed_drop_path(batch_draws_seed(self.config.seed, epoch as u64, first));
            }
            let (t, g) = train_step(
                &self.student,
                self.teacher.as_ref(),
                &batch.tensors,
                &self.config,
                epoch,
                &mut |_| {},
            );
            terms.push(t);
            if start.is_some() {
                let stats = self.running_stats();
                stats_sum = Some(stats_sum.map_or(stats.clone(), |s| s + stats));
            }
            grad_sum = Some(grad_sum.map_or(g.clone(), |s| s + g));
        }
        if let Some(sum) = stats_sum {
            self.set_running_stats_tensor(sum / k);
        }
        let grad_sum = grad_sum.expect("at least one micro-batch");
        // Dividing one micro-batch's gradient by 1 would be a pass over every parameter.
        let gradient = if start.is_some() {
            grad_sum / k
        } else {
            grad_sum
        };
        (PendingLossTerms::mean(terms), gradient)
    }

    /// Apply AdamW with the averaged gradient; identical inputs give identical replicas.
    pub fn apply(&mut self, grads: Tensor<B::InnerBackend, 1>, epoch: usize) {
        let lr = self
            .config
            .optimizer
            .schedule
            .lr(self.config.optimizer.lr, epoch);
        let inner = self.student.valid();
        let params = self
            .flat_params
            .take()
            .unwrap_or_else(|| flatten(&inner, Select::Params));
        let updated = self
            .optimizer
            .update(&self.config.optimizer, lr, params, grads);
        self.set_student(unflatten(inner, Select::Params, updated.clone()));
        self.flat_params = Some(updated);
    }

    /// A host gradient (e.g. from the all-reduce) on this replica's device, checked.
    pub fn gradient_from_host(
        &self,
        values: &[f32],
    ) -> Result<Tensor<B::InnerBackend, 1>, TrainError> {
        check_vector("gradient", values, self.num_params)?;
        Ok(Tensor::from_data(
            TensorData::new(values.to_vec(), [values.len()]),
            &self.device,
        ))
    }

    /// Replace the student by a module built on the inner backend.
    fn set_student(&mut self, inner: Monodepth<B::InnerBackend>) {
        self.student = require_grad(Monodepth::from_inner(inner));
    }

    fn running_stats(&self) -> Tensor<B::InnerBackend, 1> {
        flatten(&self.student.valid(), Select::RunningStats)
    }

    fn set_running_stats_tensor(&mut self, stats: Tensor<B::InnerBackend, 1>) {
        self.set_student(unflatten(self.student.valid(), Select::RunningStats, stats));
    }

    /// BatchNorm running statistics, flattened, for averaging across workers.
    pub fn running_stats_host(&self) -> Vec<f32> {
        to_host(self.running_stats())
    }

    /// Replaces the BatchNorm running statistics by `values` (as
    /// [`running_stats_host`](Self::running_stats_host) lays them out); refuses a wrong length or a
    /// non-finite value.
    pub fn set_running_stats_host(&mut self, values: &[f32]) -> Result<(), TrainError> {
        check_vector("BatchNorm statistics", values, self.num_running_stats)?;
        let stats = Tensor::from_data(
            TensorData::new(values.to_vec(), [values.len()]),
            &self.device,
        );
        self.set_running_stats_tensor(stats);
        Ok(())
    }

    /// Weights and BatchNorm statistics as safetensors, by parameter path.
    pub fn state_bytes(&self) -> Vec<u8> {
        encode_safetensors(&named_tensors(&self.student.valid()), None)
            .expect("f32 tensors serialise")
    }

    /// Replaces the student's weights and statistics by a [`state_bytes`](Self::state_bytes) blob.
    pub fn load_state_bytes(&mut self, bytes: &[u8]) -> Result<(), TrainError> {
        let mut inner = self.student.valid();
        apply_named(&mut inner, decode_named(bytes)?)?;
        self.set_student(inner);
        self.flat_params = None;
        Ok(())
    }

    /// Make the teacher an exact copy of the given state (the epoch-end snapshot), frozen.
    pub fn load_teacher_bytes(&mut self, bytes: &[u8]) -> Result<(), TrainError> {
        self.load_teacher_tensors(decode_named(bytes)?)
    }

    /// Make the teacher the configured frozen one, from its folder, refusing a folder whose
    /// files changed since the run recorded their digest.
    fn load_frozen_teacher(&mut self, recorded: &TeacherWeights) -> Result<(), TrainError> {
        recorded
            .verify()
            .map_err(|problem| TrainError::FrozenTeacher {
                folder: recorded.folder.clone(),
                problem,
            })?;
        let mut teacher = Monodepth::<B::InnerBackend>::init(&self.config.model, &self.device);
        folder_weights::load(&recorded.folder, &mut teacher, &self.config.model)?;
        self.load_teacher_tensors(named_tensors(&teacher))
    }

    /// Make the teacher these networks' tensors, in the teacher's number format.
    fn load_teacher_tensors(&mut self, tensors: NamedTensors) -> Result<(), TrainError> {
        let mut teacher = Monodepth::<B::InnerBackend>::init(&self.config.model, &self.device);
        let dtype = teacher_dtype(&self.config.method);
        let tensors = tensors
            .into_iter()
            .map(|(name, data)| {
                let data = if data.dtype.is_float() {
                    data.convert_dtype(dtype)
                } else {
                    data
                };
                (name, data)
            })
            .collect();
        apply_named(&mut teacher, tensors)?;
        self.teacher = Some(teacher);
        Ok(())
    }

    /// AdamW's step and moments as safetensors (`exp_avg`, `exp_avg_sq`, metadata `step`).
    pub fn optimizer_bytes(&self) -> Vec<u8> {
        let mut tensors = NamedTensors::new();
        tensors.insert("exp_avg".into(), self.optimizer.exp_avg.to_data());
        tensors.insert("exp_avg_sq".into(), self.optimizer.exp_avg_sq.to_data());
        let metadata = HashMap::from([("step".to_string(), self.optimizer.step.to_string())]);
        encode_safetensors(&tensors, Some(metadata)).expect("f32 tensors serialise")
    }

    /// Replaces AdamW's state by an [`optimizer_bytes`](Self::optimizer_bytes) blob.
    pub fn load_optimizer_bytes(&mut self, bytes: &[u8]) -> Result<(), TrainError> {
        let (tensors, metadata) = crate::weights::decode_with_metadata(bytes)?;
        let moment = |name: &'static str| -> Result<Tensor<B::InnerBackend, 1>, TrainError> {
            let data = tensors.get(name).ok_or(WeightsError::Mismatch(format!(
                "optimizer state lacks `{name}`"
            )))?;
            check_vector(name, data.as_slice::<f32>().unwrap(), self.num_params)?;
            Ok(Tensor::from_data(data.clone(), &self.device))
        };
        let step =
            metadata
                .get("step")
                .and_then(|s| s.parse().ok())
                .ok_or(WeightsError::Mismatch(
                    "optimizer state lacks its `step`".into(),
                ))?;
        self.optimizer = AdamW {
            step,
            exp_avg: moment("exp_avg")?,
            exp_avg_sq: moment("exp_avg_sq")?,
        };
        Ok(())
    }

    /// A hash of every weight and statistic, bit for bit: replicas must agree exactly.
    pub fn weights_hash(&self) -> u64 {
        let mut hasher = std::collections::hash_map::DefaultHasher::new();
        for v in to_host(flatten(&self.student.valid(), Select::Params)) {
            hasher.write_u32(v.to_bits());
        }
        for v in self.running_stats_host() {
            hasher.write_u32(v.to_bits());
        }
        hasher.finish()
    }
}

/// A device vector on the host.
pub fn to_host<B: Backend>(t: Tensor<B, 1>) -> Vec<f32> {
    t.into_data().convert::<f32>().into_vec().expect("f32 data")
}

fn check_vector(what: &'static str, values: &[f32], expected: usize) -> Result<(), TrainError> {
    if values.len() != expected {
        return Err(TrainError::Size {
            what,
            actual: values.len(),
            expected,
        });
    }
    match values.iter().position(|v| !v.is_finite()) {
        Some(index) => Err(TrainError::NonFinite { what, index }),
        None => Ok(()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::backend::Cpu;
    use crate::nets::layers::seed_drop_path;
    use burn::backend::Autodiff;
    use burn::tensor::Distribution;
    use config::{Encoder, MonodepthConfig};

    /// The frames travel as bytes and an un-jittered sample's input not at all: on the device
    /// the loss target is `v / 255` exactly, as the loader's table, and the networks' input
    /// takes each jittered sample's own rows and the others' frames.
    #[test]
    fn upload_builds_frames_from_bytes_and_jittered_rows() {
        let (n, h, w) = (3, 8, 16);
        let mut batch = crate::bench::random_batch(5, n, h, w);
        assert_eq!(batch.jittered, [true, false, true]);
        batch.images_aug.iter_mut().for_each(|v| *v = 1.0 - *v);
        let unit = |bytes: &[u8]| bytes.iter().map(|&b| f32::from_byte(b)).collect::<Vec<_>>();
        let (target, aug, half) = (
            unit(&batch.images),
            batch.images_aug.clone(),
            unit(&batch.scaled[0]),
        );
        let tensors = BatchTensors::<Cpu>::upload(batch, &Default::default());
        let rows = |t: &Tensor<Cpu, 4>| to_host(t.clone().reshape([-1]));
        let (frame, sample) = (3 * h * w, 9 * h * w);
        for f in 0..3 {
            let (frames, frames_aug) = (rows(&tensors.frames[f]), rows(&tensors.frames_aug[f]));
            for i in 0..n {
                let own = &frames[i * frame..][..frame];
                assert_eq!(own, &target[i * sample + f * frame..][..frame]);
                let input = &frames_aug[i * frame..][..frame];
                match i {
                    1 => assert_eq!(input, own),
                    _ => assert_eq!(input, &aug[(i / 2) * sample + f * frame..][..frame]),
                }
            }
        }
        let (frame, sample) = (frame / 4, sample / 4);
        let scaled = rows(&tensors.target_scaled[0]);
        for i in 0..n {
            assert_eq!(
                scaled[i * frame..][..frame],
                half[i * sample + frame..][..frame]
            );
        }
    }

    /// With drop path in a train-mode teacher, a source forward of its own per scale gives
    /// each scale's source disparities draws of their own; the target's and scale 0's stay.
    #[test]
    fn each_scale_can_take_its_own_source_forward() {
        type A = Autodiff<Cpu>;
        let device = Default::default();
        let config = MonodepthConfig {
            encoder: Some(Encoder::MpvitTiny),
            drop_path: 0.5,
            ..MonodepthConfig::default()
        };
        let teacher = Monodepth::<A>::init(&config, &device).no_grad();
        let frames = [0, 1, 2].map(|_| {
            Tensor::<A, 4>::random([2, 3, 64, 64], Distribution::Uniform(0.0, 1.0), &device)
        });
        let disparities = |per_scale| {
            seed_drop_path(3);
            let disps =
                teacher_disparities(&teacher, &frames, &[1, 2], TeacherNorm::Batch, per_scale);
            disps
                .into_iter()
                .map(|d| to_host(d.inner().reshape([-1])))
                .collect::<Vec<_>>()
        };
        let (once, per_scale) = (disparities(false), disparities(true));
        let half = |v: &Vec<f32>, source: bool| {
            let n = v.len() / 2;
            if source {
                v[n..].to_vec()
            } else {
                v[..n].to_vec()
            }
        };
        assert_eq!(once[0], per_scale[0]);
        for s in 1..4 {
            assert_eq!(
                half(&once[s], false),
                half(&per_scale[s], false),
                "target, scale {s}"
            );
            assert_ne!(
                half(&once[s], true),
                half(&per_scale[s], true),
                "source, scale {s}"
            );
        }
    }
}
