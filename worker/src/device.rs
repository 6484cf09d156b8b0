//! `--backend` and `--device` to a concrete burn backend and device.

use anyhow::Result;
use burn::tensor::backend::AutodiffBackend;
use config::BackendKind;
use model::backend::{BackendTask, run_on};

use crate::trainer::{Setup, train};

/// Trains on the chosen backend.
pub fn train_on(kind: BackendKind, device: usize, setup: Setup) -> Result<()> {
    struct Train<'a>(Setup<'a>);
    impl BackendTask for Train<'_> {
        type Output = Result<()>;
        fn run<B: AutodiffBackend>(self, device: B::Device) -> Result<()> {
            train::<B>(device, self.0)
        }
    }
    run_on(kind, device, Train(setup))?
}
