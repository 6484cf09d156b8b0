//! The tensor backend a command line names (`--backend`), and why one cannot be used.
//!
//! Which backends a binary has compiled in, and the devices they drive, the `model` crate
//! knows (its `backend` module); the names are here so that the coordinator can offer them
//! to the workers it starts without compiling any.

use std::fmt;
use std::str::FromStr;

/// A backend named on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendKind {
    /// burn's portable CPU backend: `cpu` (or `flex`).
    Cpu,
    /// NVIDIA GPUs through CUDA: `cuda`.
    Cuda,
    /// GPUs through wgpu (Vulkan, Metal, DX12): `wgpu` (or `vulkan`).
    Wgpu,
}

impl BackendKind {
    /// Every backend, compiled in or not.
    pub const ALL: [BackendKind; 3] = [BackendKind::Cpu, BackendKind::Cuda, BackendKind::Wgpu];

    /// The name `--backend` takes for it.
    pub fn name(self) -> &'static str {
        match self {
            BackendKind::Cpu => "cpu",
            BackendKind::Cuda => "cuda",
            BackendKind::Wgpu => "wgpu",
        }
    }
}

impl fmt::Display for BackendKind {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

impl FromStr for BackendKind {
    type Err = BackendError;

    /// The backend a name or alias means, compiled in or not.
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s.to_ascii_lowercase().as_str() {
            "cpu" | "flex" => Ok(BackendKind::Cpu),
            "cuda" => Ok(BackendKind::Cuda),
            "wgpu" | "vulkan" => Ok(BackendKind::Wgpu),
            _ => Err(BackendError::Unknown(s.to_string())),
        }
    }
}

/// Why a backend or device cannot be used.
#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    /// The name is none of the known backends; holds the name.
    #[error(
        "unknown backend `{0}`: expected one of {names}",
        names = BackendKind::ALL.map(BackendKind::name).join(", ")
    )]
    Unknown(String),
    /// The backend is known but not compiled into this binary.
    #[error(
        "backend `{requested}` is not compiled into this binary (enabled: {enabled}); \
         rebuild with `--features {requested}`"
    )]
    NotCompiled {
        /// The backend asked for.
        requested: String,
        /// The backends this binary has, comma-separated.
        enabled: String,
    },
    /// The cpu backend was asked for a device other than 0; holds the index.
    #[error("the cpu backend has one device, 0 (got device {0})")]
    NoSuchDevice(usize),
    /// `libcuda.so` cannot be loaded.
    #[error(
        "no CUDA driver: libcuda.so was not found (is the NVIDIA driver installed, and its \
         library on LD_LIBRARY_PATH or mounted into the container?)"
    )]
    NoCudaDriver,
    /// The CUDA driver failed to count its devices; holds its message.
    #[error("the CUDA driver did not start: {0}")]
    CudaDriver(String),
    /// The convolution settings cannot be applied (`--conv cudnn` without cuDNN); holds why.
    #[error("{0}")]
    Convolutions(String),
    /// The CUDA device index is not below the number of devices the driver sees.
    #[error(
        "CUDA device {index} does not exist: the driver sees {count} (CUDA_VISIBLE_DEVICES may hide some)"
    )]
    NoSuchGpu {
        /// The device asked for.
        index: usize,
        /// Devices the driver sees.
        count: usize,
    },
}

/// What runs the 2-D convolutions of the CUDA backend.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
#[cfg_attr(feature = "clap", derive(clap::ValueEnum))]
pub enum ConvEngine {
    /// cuDNN when the library loads (said at start), else CubeCL's kernels.
    #[default]
    Auto,
    /// cuDNN, or refuse to start.
    Cudnn,
    /// CubeCL's own kernels.
    Cubecl,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn all_lists_every_backend_once_and_the_error_names_them() {
        for kind in BackendKind::ALL {
            // A new variant fails this match, and then this test until `ALL` lists it.
            let position = match kind {
                BackendKind::Cpu => 0,
                BackendKind::Cuda => 1,
                BackendKind::Wgpu => 2,
            };
            assert_eq!(BackendKind::ALL[position], kind);
            assert_eq!(kind.name().parse::<BackendKind>().unwrap(), kind);
        }
        let err = "tpu".parse::<BackendKind>().unwrap_err();
        assert_eq!(
            err.to_string(),
            "unknown backend `tpu`: expected one of cpu, cuda, wgpu"
        );
    }
}
