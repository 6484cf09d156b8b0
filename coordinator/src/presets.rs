//! Named starting points for a run's configuration; explicit flags override them.

use clap::ValueEnum;
use config::{LrSchedule, OptimizerConfig, TrainConfig};

/// Run sizes.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Preset {
    /// The paper's 640x192 setup: one worker, batch 12, 20 epochs, AdamW 1e-4.
    #[value(name = "paper-640x192")]
    Paper640x192,
    /// The paper's 1024x320 setup: 4 workers x batch 4, 20 epochs, AdamW 1e-4.
    #[value(name = "paper-1024x320-4gpu")]
    Paper1024x320x4,
    /// Minutes on two CPU cores: 2 workers x batch 2 at 96x64, 2 epochs of 4 steps.
    Demo,
}

/// The optimiser. The flag's own choice rather than a library enum: the library has one
/// optimiser, AdamW, which is Adam when its weight decay is 0.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Optimizer {
    /// Adam without weight decay (Monodepth2's `torch.optim.Adam`).
    Adam,
    /// AdamW with weight decay 1e-2 (the paper's).
    Adamw,
}

impl Optimizer {
    pub fn apply(self, config: &mut OptimizerConfig) {
        config.weight_decay = match self {
            Optimizer::Adam => 0.0,
            Optimizer::Adamw => OptimizerConfig::default().weight_decay,
        };
    }
}

/// How the learning rate decays. The flag's own choice rather than [`LrSchedule`], whose
/// parameters come from other flags.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Scheduler {
    /// x0.9 every epoch (the paper, as MonoViT).
    Exponential,
    /// x0.1 from epoch --scheduler-step-size on (Monodepth2's StepLR).
    Step,
}

impl Scheduler {
    /// Monodepth2's `--scheduler_step_size`.
    pub const DEFAULT_STEP_SIZE: usize = 15;

    /// The schedule; `step_size` is the epochs at the full rate for `step`.
    pub fn schedule(self, step_size: usize) -> LrSchedule {
        match self {
            Scheduler::Exponential => LrSchedule::Exponential { gamma: 0.9 },
            Scheduler::Step => LrSchedule::Step {
                epoch: step_size,
                factor: 0.1,
            },
        }
    }
}

/// A part of the method turned on or off, whatever `--method` says.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Switch {
    On,
    Off,
}

impl Switch {
    pub fn on(self) -> bool {
        self == Switch::On
    }
}

/// Whose pose the multiview check moves the teacher's depth with.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum MvcPose {
    /// The frozen teacher's (the paper).
    Teacher,
    /// The student's, detached.
    Student,
}

impl Preset {
    /// The paper's setups start from ImageNet weights, as the paper trains; the demo from
    /// random ones, so that it needs no download.
    pub fn trains_from_imagenet(self) -> bool {
        match self {
            Preset::Paper640x192 | Preset::Paper1024x320x4 => true,
            Preset::Demo => false,
        }
    }

    pub fn apply(self, config: &mut TrainConfig) {
        let (width, height, workers, batch, epochs, steps) = match self {
            Preset::Paper640x192 => (640, 192, 1, 12, 20, None),
            Preset::Paper1024x320x4 => (1024, 320, 4, 4, 20, None),
            Preset::Demo => (96, 64, 2, 2, 2, Some(4)),
        };
        config.width = width;
        config.height = height;
        config.workers = workers;
        config.batch_size = batch;
        config.grad_accum = 1;
        config.epochs = epochs;
        config.steps_per_epoch = steps;
        config.optimizer.lr = 1e-4;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use config::Method;

    #[test]
    fn presets_set_the_paper_sizes() {
        let mut config = Method::Paper.config("d".into(), "s".into());
        Preset::Paper1024x320x4.apply(&mut config);
        assert_eq!((config.width, config.height), (1024, 320));
        assert_eq!(
            (config.workers, config.batch_size, config.epochs),
            (4, 4, 20)
        );
        assert!(config.method.distillation && config.model.offset_refinement);
        let baseline = Method::Baseline.config("d".into(), "s".into());
        assert!(!baseline.method.distillation && !baseline.model.offset_refinement);
        use config::Decoder;
        assert_eq!(config.model.decoder, Decoder::Hr);
        assert_eq!(baseline.model.decoder, Decoder::Monodepth2);
    }
}
