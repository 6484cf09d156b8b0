//! `TrainConfig`: the one description of a training run. The coordinator owns it, every worker
//! receives it, every checkpoint records it.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::architecture::{Decoder, Encoder, MonodepthConfig, NUM_SCALES, read_offset_refinement};
use crate::variant::{StepRules, Variant};

/// Depth of sigmoid disparity 1 (Monodepth2's `min_depth`), in the network's up-to-scale units.
pub const MIN_DEPTH: f64 = 0.1;
/// Depth of sigmoid disparity 0 (Monodepth2's `max_depth`).
pub const MAX_DEPTH: f64 = 100.0;

/// What the networks and losses do: the two starting points of a run's configuration.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum Method {
    /// Monodepth2: no distillation, no offset refinement ([`TrainConfig::baseline`]).
    Baseline,
    /// The paper: self-reference distillation with the multiview mask, and the HR decoder with
    /// disparity offset refinement ([`TrainConfig::paper`]).
    Paper,
}

impl Method {
    /// This method's run of `data`'s `split`, every other field at its default.
    pub fn config(self, data: PathBuf, split: PathBuf) -> TrainConfig {
        match self {
            Method::Baseline => TrainConfig::baseline(data, split),
            Method::Paper => TrainConfig::paper(data, split),
        }
    }
}

/// How the learning rate decays over epochs.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub enum LrSchedule {
    /// `lr * gamma^epoch` (MonoViT and the paper authors' code: gamma 0.9).
    Exponential {
        /// Decay factor per epoch.
        gamma: f64,
    },
    /// `lr * factor` from `epoch` on (Monodepth2: x0.1 at epoch 15).
    Step {
        /// First 0-based epoch at the lowered rate.
        epoch: usize,
        /// Factor applied from then on.
        factor: f64,
    },
}

impl LrSchedule {
    /// The learning rate of a 0-based epoch.
    pub fn lr(&self, base: f64, epoch: usize) -> f64 {
        match *self {
            LrSchedule::Exponential { gamma } => base * gamma.powi(epoch as i32),
            LrSchedule::Step { epoch: at, factor } => {
                if epoch >= at {
                    base * factor
                } else {
                    base
                }
            }
        }
    }
}

/// Which teacher depths the multiview check trusts.
///
/// Recorded as the flag spells it (`"hard"`); configurations of earlier versions, which
/// recorded `"Hard"`, still read. The same holds for every choice a flag offers.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum MaskKind {
    /// The paper: keep pixels whose reprojection and geometric errors are below alpha/beta
    /// times their image means, for every source.
    #[serde(alias = "Hard")]
    Hard,
    /// `M = clamp(1 - e_geo, 0, 1)`.
    #[serde(alias = "Soft")]
    Soft,
    /// `M = 1`: distil every pixel.
    #[serde(alias = "None")]
    None,
    /// Monodepth2's auto-mask, applied to the distillation (the paper's Table II): keep the
    /// pixels where a warped source explains the target better than every unwarped one, from
    /// the student's photometric errors at each scale. Needs the loss's auto-masking.
    Auto,
    /// Bian et al. 2019's self-discovered mask, on the photometric loss instead of the
    /// distillation (the paper's Table II): each pixel's error weighted by
    /// `1 - |D_t->s - D_s| / (D_t->s + D_s)`, the teacher's depth consistency between the
    /// target point seen from the source and the source's depth there; every pixel distilled.
    SelfDiscovered,
}

impl MaskKind {
    /// Whether the mask comes from the teacher's multiview check (hard, soft, self-discovered);
    /// none and auto need only the teacher's depths of the target.
    pub fn checks_views(self) -> bool {
        match self {
            MaskKind::Hard | MaskKind::Soft | MaskKind::SelfDiscovered => true,
            MaskKind::None | MaskKind::Auto => false,
        }
    }
}

/// The format gradients travel in between workers. The all-reduce sums in f32 in a fixed
/// order either way, so every worker ends with the same bits; a half-width wire halves the
/// bytes and rounds each partial sum and the mean (to nearest, ties to even).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum AllreduceDtype {
    /// Exact: the sum's order is the only rounding.
    #[default]
    F32,
    /// bfloat16: f32's range, 8 bits of mantissa.
    Bf16,
    /// IEEE half: 11 bits of mantissa, gradients beyond 65504 overflow and stop the run.
    F16,
}

/// Which source frames the multiview check uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum MvcSources {
    /// Frames -1 and +1 (the paper).
    #[serde(alias = "Both")]
    Both,
    /// Frame +1 only (the authors' public code).
    #[serde(alias = "Next")]
    Next,
}

/// A number format for the teacher's forward passes (the `model` crate maps it to burn's
/// dtype).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
#[serde(rename_all = "kebab-case")]
pub enum Precision {
    /// Single precision, as the student.
    #[serde(alias = "F32")]
    F32,
    /// IEEE half precision: half the bytes of f32, values up to 65504.
    #[serde(alias = "F16")]
    F16,
}

/// AdamW with PyTorch's conventions (burn's own defaults differ: eps 1e-5, weight decay 1e-4).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OptimizerConfig {
    /// Learning rate at epoch 0.
    pub lr: f64,
    /// Decay rate of the first moment estimate.
    pub beta1: f64,
    /// Decay rate of the second moment estimate.
    pub beta2: f64,
    /// Added to the root of the second moment, for numerical stability.
    pub epsilon: f64,
    /// Decoupled weight decay, per unit learning rate (PyTorch's `weight_decay`).
    pub weight_decay: f64,
    /// How the learning rate decays over epochs.
    pub schedule: LrSchedule,
}

impl Default for OptimizerConfig {
    /// The paper's: lr 1e-4 decaying by 0.9 an epoch, PyTorch's AdamW moments and weight decay.
    fn default() -> Self {
        OptimizerConfig {
            lr: 1e-4,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            weight_decay: 1e-2,
            schedule: LrSchedule::Exponential { gamma: 0.9 },
        }
    }
}

/// Monodepth2's loss options (its `--disable_automasking`, `--no_ssim`, `--avg_reprojection`,
/// `--disparity_smoothness`, `--scales`, `--min_depth`, `--max_depth`), with its defaults.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct LossConfig {
    /// The per-pixel minimum also runs over the unwarped sources, so that pixels that do not
    /// move (a static camera, objects moving with it) drop out of the loss.
    pub automasking: bool,
    /// The photometric error is 0.85 SSIM + 0.15 L1; without, L1 alone.
    pub ssim: bool,
    /// The sources' errors are averaged per pixel instead of taking their minimum.
    pub avg_reprojection: bool,
    /// Weight of the edge-aware smoothness at scale 0; scale s uses it divided by 2^s.
    pub disparity_smoothness: f64,
    /// The decoder's scales the loss uses, ascending, each below 4 (0 is full resolution).
    pub scales: Vec<usize>,
    /// Depth of sigmoid disparity 1, in the network's up-to-scale units.
    pub min_depth: f64,
    /// Depth of sigmoid disparity 0.
    pub max_depth: f64,
}

impl Default for LossConfig {
    /// Monodepth2's defaults.
    fn default() -> Self {
        LossConfig {
            automasking: true,
            ssim: true,
            avg_reprojection: false,
            disparity_smoothness: 1e-3,
            scales: vec![0, 1, 2, 3],
            min_depth: MIN_DEPTH,
            max_depth: MAX_DEPTH,
        }
    }
}

impl LossConfig {
    /// Refuses options that make no loss.
    pub fn check(&self) -> Result<(), LossConfigError> {
        if self.scales.is_empty() {
            return Err(LossConfigError::NoScales);
        }
        if let Some(&scale) = self.scales.iter().find(|&&s| s >= NUM_SCALES) {
            return Err(LossConfigError::NoSuchScale(scale));
        }
        if !self.scales.windows(2).all(|pair| pair[0] < pair[1]) {
            return Err(LossConfigError::ScalesOrder(self.scales.clone()));
        }
        let (min, max) = (self.min_depth, self.max_depth);
        if !(min > 0.0 && min < max && max.is_finite()) {
            return Err(LossConfigError::DepthRange { min, max });
        }
        Ok(())
    }
}

/// Why [`LossConfig`] makes no loss.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum LossConfigError {
    /// No scale to compute the loss at.
    #[error("the loss needs at least one scale")]
    NoScales,
    /// A scale the decoder does not output.
    #[error("{0} is not a decoder scale (they are 0 to 3, 0 the full resolution)")]
    NoSuchScale(usize),
    /// Scales repeated or out of order.
    #[error("scales {0:?} must be ascending, each once")]
    ScalesOrder(Vec<usize>),
    /// Not `0 < min < max < infinity`.
    #[error("the depth range needs 0 < min < max (got min {min}, max {max})")]
    DepthRange {
        /// Depth of disparity 1.
        min: f64,
        /// Depth of disparity 0.
        max: f64,
    },
}

/// The paper's additions to Monodepth2, each switchable for the ablations.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct MethodConfig {
    /// Self-reference distillation from the previous epoch's snapshot (from epoch 2 on).
    pub distillation: bool,
    /// Weight of the distillation loss.
    pub gamma: f64,
    /// Which teacher depths the multiview check trusts.
    pub mask: MaskKind,
    /// Hard mask: a pixel's reprojection error must be below `alpha` times its image's mean.
    pub alpha: f64,
    /// Hard mask: a pixel's geometric error must be below `beta` times its image's mean.
    pub beta: f64,
    /// Which source frames the multiview check uses.
    pub sources: MvcSources,
    /// Use the teacher's pose for the multiview check (the paper); else the student's.
    pub teacher_pose: bool,
    /// The number format of the frozen teacher's forward passes (its depths and poses come
    /// back in f32 for the multiview check and the loss); f32 when absent.
    pub teacher_precision: Option<Precision>,
    /// The paper's rule or the authors' code, where they differ ([`Variant::rules`]).
    pub variant: Variant,
    /// Two-stage distillation's frozen teacher, from a finished run: it teaches from the first
    /// epoch and is never updated. `None`: self-reference, each epoch's teacher the student at
    /// the end of the one before. Recorded only when set: runs of one stage record what they
    /// always did.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub teacher_weights: Option<TeacherWeights>,
}

/// A frozen teacher's folder (a checkpoint, or Monodepth2's model), which every worker reads,
/// and the digest of its files when the run began: a folder changed since is refused.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TeacherWeights {
    /// The folder.
    pub folder: PathBuf,
    /// SHA-256 of its weight files, in the order [`WeightsFolder::files`] lists them.
    ///
    /// [`WeightsFolder::files`]: crate::weights_folder::WeightsFolder::files
    pub sha256: String,
}

impl Default for MethodConfig {
    /// Monodepth2 alone (distillation off), the paper's settings for the rest.
    fn default() -> Self {
        MethodConfig {
            distillation: false,
            gamma: 0.1,
            mask: MaskKind::Hard,
            alpha: 4.0,
            beta: 4.0,
            sources: MvcSources::Both,
            teacher_pose: true,
            teacher_precision: None,
            variant: Variant::Paper,
            teacher_weights: None,
        }
    }
}

impl MethodConfig {
    /// Switches to `variant`, setting the knobs whose value it decides: the authors' check
    /// uses source +1 alone (`trainer_single_gpu.py:611-635`), the student's pose (line 626),
    /// and keeps geometric errors below 1x their mean (`utils.py:202-205`).
    pub fn set_variant(&mut self, variant: Variant) {
        self.variant = variant;
        let (sources, teacher_pose, beta) = match variant {
            Variant::Paper => {
                let paper = MethodConfig::default();
                (paper.sources, paper.teacher_pose, paper.beta)
            }
            Variant::Authors => (MvcSources::Next, false, 1.0),
        };
        (self.sources, self.teacher_pose, self.beta) = (sources, teacher_pose, beta);
    }

    /// What the step does where the variants differ.
    pub fn rules(&self) -> StepRules {
        self.variant.rules()
    }

    /// Refuses a method the loss cannot serve.
    pub fn check(&self, loss: &LossConfig) -> Result<(), MethodConfigError> {
        if self.mask == MaskKind::Auto && !loss.automasking {
            return Err(MethodConfigError::AutoMaskWithoutAutomasking);
        }
        if self.mask == MaskKind::SelfDiscovered && !self.distillation {
            return Err(MethodConfigError::SelfDiscoveredWithoutTeacher);
        }
        if self.teacher_weights.is_some() && !self.distillation {
            return Err(MethodConfigError::FrozenTeacherWithoutDistillation);
        }
        Ok(())
    }
}

/// Why a [`MethodConfig`] cannot run with the loss it is given.
#[derive(Debug, thiserror::Error, PartialEq)]
pub enum MethodConfigError {
    /// `--mask auto` with the loss's auto-masking off.
    #[error(
        "--mask auto distils where the loss's auto-mask keeps pixels, and \
         --disable-automasking turns that mask off: drop one of them"
    )]
    AutoMaskWithoutAutomasking,
    /// `--mask self-discovered` without a teacher to check the depths.
    #[error(
        "--mask self-discovered weights the photometric loss by the teacher's depth \
         consistency, and only distillation has a teacher: add --distillation on \
         (or --method paper), or choose another --mask"
    )]
    SelfDiscoveredWithoutTeacher,
    /// `--teacher-weights` without distillation to use the teacher.
    #[error(
        "--teacher-weights gives distillation its frozen teacher, and distillation is off: \
         add --distillation on (or --method paper), or drop --teacher-weights"
    )]
    FrozenTeacherWithoutDistillation,
}

/// Everything a training run is: data, input size, batching, networks, optimiser and method.
///
/// The fields [`new`](Self::new) takes come first: that is the order checkpoints' `config.json`
/// has recorded them in since burn's `Config` derive wrote it.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrainConfig {
    /// KITTI raw root (or a dataset made by `monodist synth`).
    pub data: PathBuf,
    /// Training split file in Monodepth2's format.
    pub split: PathBuf,
    /// The networks' architecture.
    pub model: MonodepthConfig,
    /// AdamW's settings and the learning-rate schedule.
    pub optimizer: OptimizerConfig,
    /// The paper's additions (distillation, multiview mask) and their settings.
    pub method: MethodConfig,
    /// Held-out split the workers validate on after every epoch (Monodepth2's
    /// `val_files.txt`): the photometric loss, and with `val_gt` the depth metrics.
    pub val_split: Option<PathBuf>,
    /// Ground truth of `val_split`'s lines, in order, as `monodist export-gt` writes it.
    pub val_gt: Option<PathBuf>,
    /// Network input height, in pixels.
    pub height: usize,
    /// Network input width, in pixels.
    pub width: usize,
    /// Samples per worker per micro-batch.
    pub batch_size: usize,
    /// Micro-batches accumulated per optimiser step on each worker.
    pub grad_accum: usize,
    /// Number of workers (data-parallel replicas).
    pub workers: usize,
    /// Number of epochs to train.
    pub epochs: usize,
    /// Cap on optimiser steps per epoch (the whole shard when absent).
    pub steps_per_epoch: Option<usize>,
    /// Seed of the initial weights, the epoch order and the augmentation.
    pub seed: u64,
    /// Also checkpoint inside epochs, after every optimiser step of the run whose number is a
    /// multiple of this (an epoch's last step has the epoch's checkpoint). The ranks then
    /// average their BatchNorm running statistics there as at an epoch's end: each rank's
    /// statistics are an exponential moving average, linear in its batches, so that changes
    /// only their rounding, and a resume from such a checkpoint is exact.
    pub save_every_steps: Option<u64>,
    /// Lost workers the run replaces before it gives up (elastic recovery): the survivors
    /// keep the last step every replica completed, and the ring re-forms with a replacement
    /// that starts from a survivor's state. Above 0 the ranks also average their BatchNorm
    /// running statistics every step (with the gradient, in the same all-reduce), so that
    /// any survivor holds the whole state.
    pub max_restarts: u32,
    /// Monodepth2's loss options.
    pub loss: LossConfig,
    /// ImageNet weights of the depth encoder, in the official file of `model`'s encoder
    /// (torchvision's ResNet `.pth`, MPViT's or Swin's `{'model': ...}` checkpoint; see
    /// [`crate::pretrained_urls`]); also the pose encoder's when that is the same ResNet, as
    /// Monodepth2's `--weights_init pretrained`. Random initialisation when absent.
    pub pretrained: Option<PathBuf>,
    /// Torchvision's ImageNet ResNet of the pose encoder, when it is not `pretrained` (a depth
    /// encoder other than the pose network's ResNet); see [`Self::pose_pretrained_file`].
    pub pose_pretrained: Option<PathBuf>,
    /// The folder every network's weights start from, to fine-tune: a checkpoint of this
    /// project or a Monodepth2 model (see [`crate::weights_folder`]). Loaded after `pretrained`,
    /// so it wins (the coordinator refuses both). The optimizer starts afresh.
    pub load_weights: Option<PathBuf>,
    /// Flip and colour-jitter augmentation.
    pub augment: bool,
    /// Monodepth2's 1e-5 noise on the auto-mask's identity terms, drawn by the loader with
    /// each sample.
    pub tie_break_noise: bool,
    /// Skip split lines whose frames are missing instead of failing.
    pub skip_missing: bool,
    /// Drop samples whose images cannot be decoded instead of failing.
    pub skip_bad: bool,
    /// The format gradients travel in between workers (the all-reduce's wire).
    pub allreduce_dtype: AllreduceDtype,
}

impl TrainConfig {
    /// A run of these networks, optimizer and method on `data`'s `split`; every other field
    /// takes its default.
    pub fn new(
        data: PathBuf,
        split: PathBuf,
        model: MonodepthConfig,
        optimizer: OptimizerConfig,
        method: MethodConfig,
    ) -> Self {
        TrainConfig {
            data,
            split,
            model,
            optimizer,
            method,
            val_split: None,
            val_gt: None,
            height: 192,
            width: 640,
            batch_size: 12,
            grad_accum: 1,
            workers: 1,
            epochs: 20,
            steps_per_epoch: None,
            seed: 0,
            save_every_steps: None,
            max_restarts: 0,
            loss: LossConfig::default(),
            pretrained: None,
            pose_pretrained: None,
            load_weights: None,
            augment: true,
            tie_break_noise: true,
            skip_missing: false,
            skip_bad: false,
            allreduce_dtype: AllreduceDtype::F32,
        }
    }

    /// A run of Monodepth2 (no distillation, no offset refinement).
    pub fn baseline(data: PathBuf, split: PathBuf) -> Self {
        TrainConfig::new(
            data,
            split,
            MonodepthConfig::default(),
            OptimizerConfig::default(),
            MethodConfig::default(),
        )
    }

    /// The paper's full method: distillation with the hard multiview mask, and the HR decoder
    /// with offset refinement (the SRD authors' decoder).
    pub fn paper(data: PathBuf, split: PathBuf) -> Self {
        let mut config = Self::baseline(data, split);
        config.model.offset_refinement = true;
        config.model.decoder = Decoder::Hr;
        config.method.distillation = true;
        config
    }

    /// The file the pose encoder's ImageNet weights come from: `pose_pretrained`, else
    /// `pretrained` when the depth encoder is the pose network's ResNet (one torchvision file
    /// serves both, as in Monodepth2); `None` leaves it randomly initialised.
    pub fn pose_pretrained_file(&self) -> Option<&Path> {
        self.pose_pretrained.as_deref().or(self
            .pretrained
            .as_deref()
            .filter(|_| self.pretrained_serves_pose()))
    }

    /// Whether the depth encoder is the pose network's ResNet, so that `pretrained` builds
    /// both.
    pub fn pretrained_serves_pose(&self) -> bool {
        self.model.depth_resnet_layers() == Some(self.model.pose_layers)
    }

    /// Whether the run checkpoints after its `global_step`-th step (counted from the run's
    /// start) when that step is inside an epoch: the epoch's last has the epoch's checkpoint.
    pub fn saves_after(&self, global_step: u64) -> bool {
        self.save_every_steps
            .is_some_and(|n| n > 0 && global_step.is_multiple_of(n))
    }

    /// Samples each worker consumes per optimiser step.
    pub fn samples_per_step(&self) -> usize {
        self.batch_size * self.grad_accum
    }

    /// Reads a recorded configuration (a checkpoint's `config.json`, the coordinator's message)
    /// that may predate fields of this version: each field it lacks takes its default, as
    /// `TrainConfig::new` gives it. The derived `Deserialize` knows no field defaults (a missing
    /// field is an error, or `None` for an option), so without this every added field would
    /// make earlier checkpoints unreadable.
    pub fn from_recorded_json(json: &str) -> serde_json::Result<Self> {
        let recorded: serde_json::Value = serde_json::from_str(json)?;
        serde_json::from_value(Self::completed(recorded)?)
    }

    /// A recorded configuration with every field it lacks filled in with its default, not yet
    /// read: what [`from_recorded_json`](Self::from_recorded_json) reads. Keys this version
    /// does not know stay in, so that a caller reading it can name them.
    pub fn completed(recorded: serde_json::Value) -> serde_json::Result<serde_json::Value> {
        // The dataset has no default worth guessing: a record without it is not a config.
        if let Some(field) = ["data", "split"]
            .into_iter()
            .find(|f| recorded.get(f).is_none())
        {
            return Err(serde::de::Error::missing_field(field));
        }
        let mut recorded = recorded;
        read_imagenet_weights(&mut recorded);
        if let Some(model) = recorded.get_mut("model") {
            read_offset_refinement(model);
        }
        let mut merged = serde_json::to_value(Self::baseline(PathBuf::new(), PathBuf::new()))?;
        fill_in(&mut merged, recorded);
        Ok(merged)
    }

    /// Draws of tie-break noise each sample carries: none, one for every scale, or one per
    /// loss scale where the variant draws anew at each.
    pub fn tie_break_draws(&self) -> usize {
        match (self.tie_break_noise, self.method.rules().noise_per_scale) {
            (false, _) => 0,
            (true, false) => 1,
            (true, true) => self.loss.scales.len(),
        }
    }

    /// Distillation weight in a 0-based epoch: off in the first epoch (no teacher yet) unless
    /// the teacher is frozen.
    pub fn distillation_weight(&self, epoch: usize) -> f64 {
        let frozen = self.method.teacher_weights.is_some();
        if self.method.distillation && (epoch > 0 || frozen) {
            self.method.gamma
        } else {
            0.0
        }
    }

    /// Whether 0-based `epoch` distils from the student at the end of the epoch before (self
    /// reference), which checkpoints inside it and workers joining it must be given.
    pub fn teacher_from_last_epoch(&self, epoch: usize) -> bool {
        self.method.teacher_weights.is_none() && self.distillation_weight(epoch) > 0.0
    }
}

/// Configurations recorded before `pretrained` name torchvision's ResNet `imagenet_weights`:
/// it was both encoders' with a ResNet depth encoder, which `pretrained` now is, and the pose
/// encoder's alone beside a transformer, which is `pose_pretrained`.
fn read_imagenet_weights(recorded: &mut serde_json::Value) {
    let Some(fields) = recorded.as_object_mut() else {
        return;
    };
    let Some(path) = fields.remove("imagenet_weights") else {
        return;
    };
    let encoder = fields
        .get("model")
        .and_then(|model| model.get("encoder"))
        .and_then(|encoder| serde_json::from_value::<Option<Encoder>>(encoder.clone()).ok())
        .flatten();
    let transformer = encoder.is_some_and(|e| e.resnet_layers().is_none());
    let field = if transformer {
        "pose_pretrained"
    } else {
        "pretrained"
    };
    fields.entry(field).or_insert(path);
}

/// Overwrites `defaults` with `recorded`, descending into objects both have, so what
/// `recorded` lacks keeps its default. Two objects that share no key are different variants of
/// an enum (serde tags them externally: `{"Step": {...}}` against `{"Exponential": {...}}`),
/// so the recorded one replaces the default whole.
fn fill_in(defaults: &mut serde_json::Value, recorded: serde_json::Value) {
    use serde_json::Value::Object;
    match (defaults, recorded) {
        (Object(defaults), Object(recorded))
            if recorded.keys().any(|key| defaults.contains_key(key)) =>
        {
            for (key, value) in recorded {
                match defaults.get_mut(&key) {
                    Some(default) => fill_in(default, value),
                    None => {
                        defaults.insert(key, value);
                    }
                }
            }
        }
        (defaults, recorded) => *defaults = recorded,
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn recorded(config: &TrainConfig) -> serde_json::Value {
        serde_json::to_value(config).unwrap()
    }

    #[test]
    fn a_recorded_config_lacking_fields_reads_with_their_defaults() {
        let mut config = TrainConfig::paper("data".into(), "split.txt".into());
        config.width = 320;
        // Not the default variant: the recorded one must replace it, not merge into it.
        config.optimizer.schedule = LrSchedule::Step {
            epoch: 15,
            factor: 0.1,
        };
        let mut json = recorded(&config);
        json.as_object_mut().unwrap().remove("skip_bad");
        json["model"].as_object_mut().unwrap().remove("pose_layers");
        json["method"]
            .as_object_mut()
            .unwrap()
            .remove("teacher_pose");
        let read = TrainConfig::from_recorded_json(&json.to_string()).unwrap();
        assert_eq!(read, config);
    }

    /// A run recorded before the encoder and decoder were choices trained the ResNet of
    /// `depth_layers` with Monodepth2's decoder, whatever the method's decoder is now.
    #[test]
    fn a_config_recorded_before_the_choices_reads_as_the_network_it_trained() {
        let mut json = recorded(&TrainConfig::paper("d".into(), "s".into()));
        let model = json["model"].as_object_mut().unwrap();
        model.remove("encoder");
        model.remove("decoder");
        model.insert("depth_layers".into(), 50.into());
        let read = TrainConfig::from_recorded_json(&json.to_string()).unwrap();
        assert_eq!(read.model.encoder, None);
        assert_eq!(read.model.depth_resnet_layers(), Some(50));
        assert_eq!(read.model.decoder, Decoder::Monodepth2);
        assert!(read.model.offset_refinement);
    }

    /// `imagenet_weights` was torchvision's ResNet for both encoders, or for the pose encoder
    /// alone beside a transformer.
    #[test]
    fn a_config_recorded_with_imagenet_weights_reads_as_the_files_it_loaded() {
        let read = |encoder: Option<Encoder>| {
            let mut config = TrainConfig::baseline("d".into(), "s".into());
            config.model.encoder = encoder;
            let mut json = recorded(&config);
            let fields = json.as_object_mut().unwrap();
            fields.remove("pretrained");
            fields.remove("pose_pretrained");
            fields.insert("imagenet_weights".into(), "resnet18.pth".into());
            TrainConfig::from_recorded_json(&json.to_string()).unwrap()
        };
        let file = Some(Path::new("resnet18.pth"));
        for resnet in [None, Some(Encoder::Resnet18)] {
            let config = read(resnet);
            assert_eq!(config.pretrained.as_deref(), file);
            assert_eq!(config.pose_pretrained_file(), file);
        }
        let transformer = read(Some(Encoder::SwinTiny));
        assert_eq!(transformer.pretrained, None);
        assert_eq!(transformer.pose_pretrained.as_deref(), file);
    }

    /// The depth encoder's file serves the pose encoder only when both are the same ResNet.
    #[test]
    fn the_pose_encoder_takes_the_depth_encoders_file_only_when_it_fits() {
        let mut config = TrainConfig::baseline("d".into(), "s".into());
        config.pretrained = Some("depth.pth".into());
        assert_eq!(config.pose_pretrained_file(), Some(Path::new("depth.pth")));
        config.model.encoder = Some(Encoder::Resnet50);
        assert_eq!(config.pose_pretrained_file(), None);
        config.pose_pretrained = Some("resnet18.pth".into());
        assert_eq!(
            config.pose_pretrained_file(),
            Some(Path::new("resnet18.pth"))
        );
    }

    /// Before the HR decoder could go without offset refinement, configurations recorded
    /// `offset_refinement`, which it ignored: an HR run read back refines, as it trained.
    #[test]
    fn earlier_records_keep_the_offset_refinement_they_trained_with() {
        let recorded = |decoder: &str, old: bool| {
            let mut json =
                serde_json::to_value(TrainConfig::baseline("d".into(), "s".into())).unwrap();
            let model = json["model"].as_object_mut().unwrap();
            model.remove("refine_offsets");
            model.insert("offset_refinement".into(), old.into());
            model.insert("decoder".into(), decoder.into());
            TrainConfig::from_recorded_json(&json.to_string())
                .unwrap()
                .model
        };
        assert!(recorded("hr", false).offset_refinement);
        assert!(recorded("monodepth2", true).offset_refinement);
        assert!(!recorded("monodepth2", false).offset_refinement);
        let mut hr_without = TrainConfig::baseline("d".into(), "s".into());
        hr_without.model.decoder = Decoder::Hr;
        let json = serde_json::to_string(&hr_without).unwrap();
        assert!(
            !TrainConfig::from_recorded_json(&json)
                .unwrap()
                .model
                .offset_refinement
        );
    }

    /// Checkpoints' `config.json` has recorded `new`'s fields first since burn's `Config`
    /// derive wrote it, the rest in declaration order: what the declaration order keeps.
    #[test]
    fn a_config_is_recorded_with_the_fields_new_takes_first() {
        let json = serde_json::to_string(&TrainConfig::baseline("d".into(), "s".into())).unwrap();
        let expected = concat!(
            r#"{"data":"d","split":"s","#,
            r#""model":{"depth_layers":18,"pose_layers":18,"refine_offsets":false,"#,
            r#""encoder":null,"decoder":"monodepth2","drop_path":0.0},"#,
            r#""optimizer":{"lr":0.0001,"beta1":0.9,"beta2":0.999,"epsilon":1e-8,"#,
            r#""weight_decay":0.01,"schedule":{"Exponential":{"gamma":0.9}}},"#,
            r#""method":{"distillation":false,"gamma":0.1,"mask":"hard","alpha":4.0,"beta":4.0,"#,
            r#""sources":"both","teacher_pose":true,"teacher_precision":null,"variant":"paper"},"#,
            r#""val_split":null,"val_gt":null,"height":192,"width":640,"batch_size":12,"#,
            r#""grad_accum":1,"workers":1,"epochs":20,"steps_per_epoch":null,"seed":0,"#,
            r#""save_every_steps":null,"max_restarts":0,"#,
            r#""loss":{"automasking":true,"ssim":true,"avg_reprojection":false,"#,
            r#""disparity_smoothness":0.001,"scales":[0,1,2,3],"min_depth":0.1,"#,
            r#""max_depth":100.0},"#,
            r#""pretrained":null,"pose_pretrained":null,"load_weights":null,"augment":true,"#,
            r#""tie_break_noise":true,"skip_missing":false,"skip_bad":false,"#,
            r#""allreduce_dtype":"f32"}"#,
        );
        assert_eq!(json, expected);
    }

    /// Choices are recorded as their flags spell them, and the capitalised names earlier
    /// versions recorded still read.
    #[test]
    fn choices_read_in_the_flags_spelling_and_the_old_one() {
        let mut json = recorded(&TrainConfig::paper("d".into(), "s".into()));
        assert_eq!(json["method"]["mask"], "hard");
        assert_eq!(json["method"]["sources"], "both");
        json["method"]["mask"] = "Soft".into();
        json["method"]["sources"] = "Next".into();
        json["method"]["teacher_precision"] = "F16".into();
        let read = TrainConfig::from_recorded_json(&json.to_string()).unwrap();
        assert_eq!(read.method.mask, MaskKind::Soft);
        assert_eq!(read.method.sources, MvcSources::Next);
        assert_eq!(read.method.teacher_precision, Some(Precision::F16));
    }

    /// The variant decides the knobs the authors' check has no choice of, and going back to
    /// the paper's rule restores the paper's values.
    #[test]
    fn a_variant_sets_the_knobs_it_decides() {
        let paper = MethodConfig {
            distillation: true,
            ..MethodConfig::default()
        };
        let mut method = paper.clone();
        method.set_variant(Variant::Authors);
        assert_eq!(method.variant, Variant::Authors);
        assert_eq!(method.sources, MvcSources::Next);
        assert!(!method.teacher_pose);
        assert_eq!(method.beta, 1.0);
        assert_ne!(method.rules(), paper.rules());
        method.set_variant(Variant::Paper);
        assert_eq!(method, paper);
    }

    #[test]
    fn a_recorded_config_without_its_dataset_or_with_a_wrong_type_is_refused() {
        let json = recorded(&TrainConfig::baseline("d".into(), "s".into()));
        let mut wrong_type = json.clone();
        wrong_type["batch_size"] = serde_json::json!("twelve");
        let error = TrainConfig::from_recorded_json(&wrong_type.to_string()).unwrap_err();
        assert!(error.to_string().contains("invalid type"), "{error}");
        let mut no_split = json;
        no_split.as_object_mut().unwrap().remove("split");
        let error = TrainConfig::from_recorded_json(&no_split.to_string()).unwrap_err();
        assert_eq!(error.to_string(), "missing field `split`");
    }
}
