//! `--backend` and `--device` to a concrete burn backend and device.

use anyhow::{Result, bail};
use burn::backend::Autodiff;
use model::backend::BackendKind;

use crate::trainer::{Setup, train};

/// Trains on the chosen backend.
pub fn train_on(kind: BackendKind, device: usize, setup: Setup) -> Result<()> {
    match kind {
        #[cfg(feature = "cpu")]
        BackendKind::Cpu => {
            if device != 0 {
                bail!("the cpu backend has one device, 0 (got --device {device})");
            }
            train::<Autodiff<model::backend::Cpu>>(Default::default(), setup)
        }
        #[cfg(feature = "cuda")]
        BackendKind::Cuda => train::<Autodiff<model::backend::Cuda>>(
            burn::backend::cuda::CudaDevice::new(device),
            setup,
        ),
        #[cfg(feature = "wgpu")]
        BackendKind::Wgpu => train::<Autodiff<model::backend::Wgpu>>(
            burn::backend::wgpu::WgpuDevice::DiscreteGpu(device),
            setup,
        ),
        #[allow(unreachable_patterns)]
        other => bail!("backend {other} is not compiled into this worker"),
    }
}
