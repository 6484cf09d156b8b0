//! burn's CUDA backend with its 2-D convolutions through cuDNN.
//!
//! [`Cuda`] is `burn::backend::Cuda` (Fusion over CubeCL's CUDA backend) with one change: the
//! backend under Fusion is [`CudnnBackend`], which forwards every op to CubeCL's
//! ([`Inner`], `delegate.rs`, generated) except `conv2d`, `conv2d_x_backward` and
//! `conv2d_weight_backward` (`conv.rs`). Autodiff computes a convolution's gradients with
//! those two, and Fusion records module ops without fusing them, so every convolution of a
//! model reaches cuDNN with the model unchanged, and everything else runs as before.
//!
//! cuDNN is opened at run time: a build needs no CUDA, and where the library does not load (or
//! refuses a problem) the convolution runs on CubeCL's kernels, counted and said once.
//!
//! Uploads staged with burn's `Backend::staging` go from page-locked memory straight to the
//! device (`upload.rs`), without the two host copies CubeCL's own path makes.
//! [`configure`] picks the engine and the math mode before the first convolution.

mod conv;
mod delegate;
mod ffi;
mod ir;
mod launch;
mod rebrand;
mod settings;
mod upload;

use burn_backend::{Backend, BackendTypes, DTypeUsageSet, ExecutionError, TensorData};
use burn_cubecl::CubeBackend;
use burn_cubecl::tensor::CubeTensor;
use cubecl::cuda::{CudaDevice, CudaRuntime};

pub use conv::{ConvCounts, counts};
pub use settings::{ConvEngine, Settings, SettingsError, configure, describe};

use rebrand::Rebrand;

/// CubeCL's CUDA backend: what [`CudnnBackend`] forwards to.
pub type Inner = CubeBackend<CudaRuntime, f32, i32, u8>;

/// `burn::backend::Cuda` with the convolutions through cuDNN.
pub type Cuda = burn_fusion::Fusion<CudnnBackend>;

/// CubeCL's CUDA backend with its 2-D convolutions through cuDNN (see the crate's docs).
#[derive(Clone, Copy, Debug, Default)]
pub struct CudnnBackend;

impl BackendTypes for CudnnBackend {
    type Device = CudaDevice;
    type FloatElem = f32;
    type IntElem = i32;
    type BoolElem = u8;
    type FloatTensorPrimitive = CubeTensor<CudaRuntime>;
    type IntTensorPrimitive = CubeTensor<CudaRuntime>;
    type BoolTensorPrimitive = CubeTensor<CudaRuntime>;
    type QuantizedTensorPrimitive = CubeTensor<CudaRuntime>;
}

// Every method, defaults included, so that none of CubeCL's own overrides is lost.
impl Backend for CudnnBackend {
    fn ad_enabled(device: &Self::Device) -> bool {
        Inner::ad_enabled(device)
    }

    fn memory_persistent_allocations<
        Output: Send,
        Input: Send,
        Func: Fn(Input) -> Output + Send,
    >(
        device: &Self::Device,
        input: Input,
        func: Func,
    ) -> Output {
        Inner::memory_persistent_allocations(device, input, func)
    }

    fn memory_cleanup(device: &Self::Device) {
        Inner::memory_cleanup(device)
    }

    fn name(device: &Self::Device) -> String {
        format!("{}+cudnn", Inner::name(device))
    }

    fn seed(device: &Self::Device, seed: u64) {
        Inner::seed(device, seed)
    }

    fn sync(device: &Self::Device) -> Result<(), ExecutionError> {
        Inner::sync(device)
    }

    fn staging<'a, Iter>(data: Iter, device: &Self::Device)
    where
        Iter: Iterator<Item = &'a mut TensorData>,
    {
        upload::stage(data, device)
    }

    fn supports_dtype(device: &Self::Device, dtype: burn_backend::DType) -> bool {
        Inner::supports_dtype(device, dtype)
    }

    fn dtype_usage(device: &Self::Device, dtype: burn_backend::DType) -> DTypeUsageSet {
        Inner::dtype_usage(device, dtype)
    }

    fn device_count(type_id: u16) -> usize {
        Inner::device_count(type_id)
    }
}
