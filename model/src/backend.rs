//! The backends this build was compiled with, and the runtime choice among them.
//!
//! Code is generic over `burn::tensor::backend::Backend`; binaries turn a `--backend` value
//! into one of the concrete types below with [`BackendKind`] and a `match`.

use std::fmt;
use std::str::FromStr;

/// burn's portable CPU backend.
#[cfg(feature = "cpu")]
pub type Cpu = burn::backend::Flex;
/// NVIDIA GPUs through CubeCL's CUDA runtime.
#[cfg(feature = "cuda")]
pub type Cuda = burn::backend::Cuda;
/// Vulkan / Metal / DX12 through CubeCL's wgpu runtime.
#[cfg(feature = "wgpu")]
pub type Wgpu = burn::backend::Wgpu;

/// A backend named on the command line.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum BackendKind {
    Cpu,
    Cuda,
    Wgpu,
}

impl BackendKind {
    /// The backends compiled into this binary, in order of preference for a default.
    pub fn enabled() -> Vec<BackendKind> {
        let mut kinds = Vec::new();
        if cfg!(feature = "cuda") {
            kinds.push(BackendKind::Cuda);
        }
        if cfg!(feature = "wgpu") {
            kinds.push(BackendKind::Wgpu);
        }
        if cfg!(feature = "cpu") {
            kinds.push(BackendKind::Cpu);
        }
        kinds
    }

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

#[derive(Debug, thiserror::Error)]
pub enum BackendError {
    #[error("unknown backend `{0}`: expected one of cpu, cuda, wgpu")]
    Unknown(String),
    #[error(
        "backend `{requested}` is not compiled into this binary (enabled: {enabled}); \
         rebuild with `--features {requested}`"
    )]
    NotCompiled { requested: String, enabled: String },
}

impl FromStr for BackendKind {
    type Err = BackendError;

    fn from_str(s: &str) -> Result<Self, Self::Err> {
        let kind = match s.to_ascii_lowercase().as_str() {
            "cpu" | "flex" => BackendKind::Cpu,
            "cuda" => BackendKind::Cuda,
            "wgpu" | "vulkan" => BackendKind::Wgpu,
            _ => return Err(BackendError::Unknown(s.to_string())),
        };
        if !BackendKind::enabled().contains(&kind) {
            let enabled: Vec<_> = BackendKind::enabled().iter().map(|k| k.name()).collect();
            return Err(BackendError::NotCompiled {
                requested: kind.name().to_string(),
                enabled: enabled.join(", "),
            });
        }
        Ok(kind)
    }
}

/// Keep compiled kernels and autotune results in `dir`, so that later runs (and other
/// machines sharing the folder) skip compilation and tuning. Must be called before the first
/// GPU operation of the process; without it CubeCL caches under `target/`. Returns false
/// (and does nothing) in a build without a GPU backend.
pub fn use_kernel_cache(dir: &std::path::Path) -> bool {
    #[cfg(any(feature = "cuda", feature = "wgpu"))]
    {
        use cubecl::config::cache::CacheConfig;
        use cubecl::config::{CubeClRuntimeConfig, RuntimeConfig};
        let mut config = CubeClRuntimeConfig::default();
        config.autotune.cache = CacheConfig::File(dir.join("autotune"));
        config.compilation.cache = Some(CacheConfig::File(dir.join("kernels")));
        CubeClRuntimeConfig::set(config.override_from_env());
        true
    }
    #[cfg(not(any(feature = "cuda", feature = "wgpu")))]
    {
        let _ = dir;
        false
    }
}
