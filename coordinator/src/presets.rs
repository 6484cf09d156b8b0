//! Named starting points for a run's configuration; explicit flags override them.

use clap::ValueEnum;
use model::config::TrainConfig;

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

/// What the networks and losses do.
#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Method {
    /// Monodepth2: no distillation, no offset refinement (`TrainConfig::baseline`).
    Baseline,
    /// The paper: self-reference distillation with the multiview mask and disparity offset
    /// refinement (`TrainConfig::paper`).
    Paper,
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

impl Method {
    pub fn config(self, data: std::path::PathBuf, split: std::path::PathBuf) -> TrainConfig {
        match self {
            Method::Baseline => TrainConfig::baseline(data, split),
            Method::Paper => TrainConfig::paper(data, split),
        }
    }
}

impl Preset {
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
    }
}
