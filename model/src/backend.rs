//! The backends this build was compiled with, and the runtime choice among them.
//!
//! Code is generic over `burn::tensor::backend::Backend`; binaries turn a `--backend` value
//! into one of the concrete types below with [`parse_compiled`] (to a [`BackendKind`]) and
//! [`run_on`].

use config::{BackendError, BackendKind, ConvEngine};

/// burn's portable CPU backend.
#[cfg(feature = "cpu")]
pub type Cpu = burn::backend::Flex;
/// NVIDIA GPUs through CubeCL's CUDA runtime, the convolutions through cuDNN where it loads
/// (see [`ConvEngine`]).
#[cfg(feature = "cuda")]
pub type Cuda = cudnn_backend::Cuda;
/// Vulkan / Metal / DX12 through CubeCL's wgpu runtime.
#[cfg(feature = "wgpu")]
pub type Wgpu = burn::backend::Wgpu;

/// The backends compiled into this binary.
fn enabled() -> Vec<BackendKind> {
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

/// The backend `name` names, refused unless it is compiled into this binary: what a
/// `--backend` flag parses with, so that a missing backend is a usage error.
pub fn parse_compiled(name: &str) -> Result<BackendKind, BackendError> {
    let kind: BackendKind = name.parse()?;
    if !enabled().contains(&kind) {
        return Err(BackendError::NotCompiled {
            requested: kind.name().to_string(),
            enabled: enabled_names(),
        });
    }
    Ok(kind)
}

/// Whether device `index` of backend `kind` can be used, asked before any work is queued on
/// it: CubeCL meets a missing CUDA driver or device with a panic in its device thread.
pub fn check_device(kind: BackendKind, index: usize) -> Result<(), BackendError> {
    match kind {
        BackendKind::Cpu if index != 0 => Err(BackendError::NoSuchDevice(index)),
        #[cfg(feature = "cuda")]
        BackendKind::Cuda => {
            // SAFETY: this loads the driver library, as CubeCL's first CUDA call would.
            if !unsafe { cudarc::driver::sys::is_culib_present() } {
                return Err(BackendError::NoCudaDriver);
            }
            let count = cudarc::driver::CudaContext::device_count()
                .map_err(|e| BackendError::CudaDriver(e.to_string()))?;
            let count = count.max(0) as usize;
            if index >= count {
                return Err(BackendError::NoSuchGpu { index, count });
            }
            Ok(())
        }
        _ => Ok(()),
    }
}

/// Work to run on the backend a `--backend` value names. Generic functions cannot be passed
/// as values, so callers implement this (training uses `B`, inference `B::InnerBackend`).
pub trait BackendTask {
    /// What the task returns.
    type Output;
    /// Runs the task on `device` of backend `B` (an autodiff backend; `B::InnerBackend` for
    /// inference).
    fn run<B: burn::tensor::backend::AutodiffBackend>(self, device: B::Device) -> Self::Output;
}

/// Run `task` on device `index` of backend `kind`, under autodiff.
pub fn run_on<T: BackendTask>(
    kind: BackendKind,
    index: usize,
    task: T,
) -> Result<T::Output, BackendError> {
    // A build without backends uses neither `task` nor Autodiff.
    let _ = &task;
    check_device(kind, index)?;
    match kind {
        #[cfg(feature = "cpu")]
        BackendKind::Cpu => Ok(task.run::<burn::backend::Autodiff<Cpu>>(Default::default())),
        #[cfg(feature = "cuda")]
        BackendKind::Cuda => {
            Ok(task
                .run::<burn::backend::Autodiff<Cuda>>(burn::backend::cuda::CudaDevice::new(index)))
        }
        #[cfg(feature = "wgpu")]
        BackendKind::Wgpu => Ok(task.run::<burn::backend::Autodiff<Wgpu>>(wgpu_device(index))),
        #[allow(unreachable_patterns)]
        other => Err(BackendError::NotCompiled {
            requested: other.name().to_string(),
            enabled: enabled_names(),
        }),
    }
}

/// Device `index` of the wgpu backend: the `index`-th discrete GPU, unless
/// `CUBECL_WGPU_DEFAULT_DEVICE` names another kind, which CubeCL then picks (`IntegratedGpu(0)`
/// for a laptop's GPU, `Cpu` for a software Vulkan such as Mesa's lavapipe).
#[cfg(feature = "wgpu")]
pub fn wgpu_device(index: usize) -> cubecl::wgpu::WgpuDevice {
    use cubecl::wgpu::WgpuDevice;
    match std::env::var_os("CUBECL_WGPU_DEFAULT_DEVICE") {
        Some(_) => WgpuDevice::DefaultDevice,
        None => WgpuDevice::DiscreteGpu(index),
    }
}

fn enabled_names() -> String {
    let names: Vec<_> = enabled().iter().map(|k| k.name()).collect();
    names.join(", ")
}

/// How the GPU runtime is set up for this process. Must be applied before the first GPU
/// operation: CubeCL and the convolution engine read their configuration once.
#[derive(Clone, Debug)]
#[cfg_attr(feature = "clap", derive(clap::Args))]
pub struct GpuRuntimeOptions {
    /// Folder for compiled kernels, autotune results and cuDNN's algorithm choices: later
    /// runs (and every worker sharing the folder) skip compilation, tuning and searches.
    /// Without it CubeCL caches under `target/`.
    #[cfg_attr(feature = "clap", arg(long, env = "MONODIST_KERNEL_CACHE"))]
    pub kernel_cache: Option<std::path::PathBuf>,
    /// Time every GPU kernel and write the time per kernel name to this file at each device
    /// sync (the last table is the last step). Slows the run: for finding where time goes.
    #[cfg_attr(feature = "clap", arg(long))]
    pub kernel_profile: Option<std::path::PathBuf>,
    /// Log every autotuned kernel key (its candidates' times and the winner) to this file:
    /// where a cold start spends its minutes.
    #[cfg_attr(feature = "clap", arg(long))]
    pub autotune_log: Option<std::path::PathBuf>,
    /// What runs the CUDA backend's convolutions: `auto` takes cuDNN 9 when it loads (from
    /// the loader's path: LD_LIBRARY_PATH), `cudnn` refuses to start without it, `cubecl`
    /// keeps CubeCL's kernels.
    #[cfg_attr(feature = "clap", arg(long, value_enum, default_value = "auto"))]
    pub conv: ConvEngine,
    /// Let cuDNN use TF32 tensor cores for f32 convolutions (`on`, PyTorch's default), or
    /// compute them in strict f32 (`off`).
    #[cfg_attr(
        feature = "clap",
        arg(long, default_value = "on", action = clap::ArgAction::Set,
            value_parser = clap::builder::BoolishValueParser::new())
    )]
    pub tf32: bool,
}

impl Default for GpuRuntimeOptions {
    fn default() -> Self {
        GpuRuntimeOptions {
            kernel_cache: None,
            kernel_profile: None,
            autotune_log: None,
            conv: ConvEngine::Auto,
            tf32: true,
        }
    }
}

impl GpuRuntimeOptions {
    /// Whether any option differs from its default (so that a build without a GPU backend
    /// should say it ignores them).
    pub fn any(&self) -> bool {
        self.kernel_cache.is_some()
            || self.kernel_profile.is_some()
            || self.autotune_log.is_some()
            || self.conv != ConvEngine::Auto
            || !self.tf32
    }

    /// Apply the options; `Ok(false)` (doing nothing) in a build without a GPU backend.
    /// Environment variables such as `CUBECL_AUTOTUNE_LEVEL` still override.
    pub fn apply(&self) -> Result<bool, BackendError> {
        #[cfg(any(feature = "cuda", feature = "wgpu"))]
        {
            use cubecl::config::cache::CacheConfig;
            use cubecl::config::profiling::ProfilingLogLevel;
            use cubecl::config::{CubeClRuntimeConfig, RuntimeConfig};
            let mut config = CubeClRuntimeConfig::default();
            if let Some(dir) = &self.kernel_cache {
                config.autotune.cache = CacheConfig::File(dir.join("autotune"));
                config.compilation.cache = Some(CacheConfig::File(dir.join("kernels")));
            }
            if let Some(file) = &self.kernel_profile {
                config.profiling.logger.level = ProfilingLogLevel::Basic;
                config.profiling.logger.file = Some(file.clone());
                config.profiling.logger.append = false;
            }
            if let Some(file) = &self.autotune_log {
                config.autotune.logger.file = Some(file.clone());
                config.autotune.logger.append = false;
            }
            CubeClRuntimeConfig::set(config.override_from_env());
            #[cfg(feature = "cuda")]
            self.apply_convolutions()?;
            Ok(true)
        }
        #[cfg(not(any(feature = "cuda", feature = "wgpu")))]
        {
            Ok(false)
        }
    }

    #[cfg(feature = "cuda")]
    fn apply_convolutions(&self) -> Result<(), BackendError> {
        cudnn_backend::configure(cudnn_backend::Settings {
            engine: self.conv,
            tf32: self.tf32,
            cache_dir: self.kernel_cache.clone(),
        })
        .map_err(|e| BackendError::Convolutions(e.to_string()))
    }

    /// One line on what runs the convolutions (CUDA builds), for a run's start.
    pub fn describe_convolutions(&self) -> Option<String> {
        #[cfg(feature = "cuda")]
        return Some(cudnn_backend::describe());
        #[cfg(not(feature = "cuda"))]
        None
    }
}

/// How many convolution passes (forward, data gradient, weight gradient) ran on cuDNN and on
/// CubeCL in this process (CUDA builds), then each reason for CubeCL with its count: what
/// shows that they reach cuDNN.
pub fn convolution_counts() -> Option<String> {
    #[cfg(feature = "cuda")]
    {
        let counts = cudnn_backend::counts();
        let list = |c: [u64; 3]| {
            format!(
                "{} forward, {} data gradient, {} weight gradient",
                c[0], c[1], c[2]
            )
        };
        let mut line = format!(
            "convolution passes: cuDNN {}; CubeCL {}",
            list(counts.cudnn),
            list(counts.cubecl)
        );
        for (why, times) in &counts.reasons {
            line.push_str(&format!("\n  {times} x {why}"));
        }
        Some(line)
    }
    #[cfg(not(feature = "cuda"))]
    None
}

/// What a device is, for benchmark tables.
#[derive(Clone, Debug)]
pub struct DeviceReport {
    /// The card's name as the driver reports it (the backend's name where it has none).
    pub name: String,
    /// Bytes the backend's memory pool holds on the device, what PyTorch calls reserved
    /// (compare with `max_memory_reserved`, not `max_memory_allocated`). Read after a run it
    /// is close to the run's peak but may be below it: some of CubeCL's pools release pages
    /// that stay idle.
    pub memory_reserved: Option<u64>,
}

/// Describe device `index` of backend `kind`.
pub fn device_report(kind: BackendKind, index: usize) -> DeviceReport {
    let _ = index;
    match kind {
        #[cfg(feature = "cuda")]
        BackendKind::Cuda => {
            use cubecl::Runtime;
            let client = cubecl::cuda::CudaRuntime::client(&cubecl::cuda::CudaDevice::new(index));
            DeviceReport {
                name: cudarc::driver::CudaContext::new(index)
                    .and_then(|context| context.name())
                    .unwrap_or_else(|_| format!("cuda:{index}")),
                memory_reserved: client.memory_usage().ok().map(|usage| usage.bytes_reserved),
            }
        }
        #[cfg(feature = "wgpu")]
        BackendKind::Wgpu => {
            use cubecl::Runtime;
            let client = cubecl::wgpu::WgpuRuntime::client(&wgpu_device(index));
            DeviceReport {
                name: format!("wgpu:{index}"),
                memory_reserved: client.memory_usage().ok().map(|usage| usage.bytes_reserved),
            }
        }
        _ => DeviceReport {
            name: kind.name().to_string(),
            memory_reserved: None,
        },
    }
}

#[cfg(all(test, feature = "cpu"))]
mod tests {
    use super::*;

    #[test]
    fn a_backend_not_compiled_in_is_refused_naming_those_that_are() {
        assert_eq!(parse_compiled("flex").unwrap(), BackendKind::Cpu);
        if !enabled().contains(&BackendKind::Cuda) {
            let refused = parse_compiled("cuda").unwrap_err().to_string();
            assert!(
                refused.starts_with("backend `cuda` is not compiled"),
                "{refused}"
            );
        }
    }

    struct DeviceName;
    impl BackendTask for DeviceName {
        type Output = String;
        fn run<B: burn::tensor::backend::AutodiffBackend>(self, device: B::Device) -> String {
            format!("{device:?}")
        }
    }

    #[test]
    fn run_on_dispatches_and_refuses_a_missing_device() {
        assert!(run_on(BackendKind::Cpu, 0, DeviceName).is_ok());
        let refused = run_on(BackendKind::Cpu, 1, DeviceName).unwrap_err();
        assert_eq!(
            refused.to_string(),
            "the cpu backend has one device, 0 (got device 1)"
        );
    }
}
