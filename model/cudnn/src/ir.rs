//! What Fusion needs of the backend under it: tensor handles (CubeCL's, unchanged) and the
//! fusion runtime, CubeCL's, so that elementwise, reduce and matmul fusion run as before.

use burn_backend::DType;
use burn_backend::tensor::{BoolTensor, FloatTensor, IntTensor, QuantizedTensor};
use burn_cubecl::fusion::FusionCubeRuntime;
use burn_cubecl_fusion::CubeFusionHandle;
use burn_fusion::FusionBackend;
use burn_ir::{BackendIr, TensorHandle};
use cubecl::cuda::CudaRuntime;

use crate::{CudnnBackend, Inner};

impl BackendIr for CudnnBackend {
    type Handle = CubeFusionHandle<CudaRuntime>;

    fn float_tensor(handle: TensorHandle<Self::Handle>) -> FloatTensor<Self> {
        Inner::float_tensor(handle)
    }

    fn int_tensor(handle: TensorHandle<Self::Handle>) -> IntTensor<Self> {
        Inner::int_tensor(handle)
    }

    fn bool_tensor(handle: TensorHandle<Self::Handle>) -> BoolTensor<Self> {
        Inner::bool_tensor(handle)
    }

    fn quantized_tensor(handle: TensorHandle<Self::Handle>) -> QuantizedTensor<Self> {
        Inner::quantized_tensor(handle)
    }

    fn float_tensor_handle(tensor: FloatTensor<Self>) -> Self::Handle {
        Inner::float_tensor_handle(tensor)
    }

    fn int_tensor_handle(tensor: IntTensor<Self>) -> Self::Handle {
        Inner::int_tensor_handle(tensor)
    }

    fn bool_tensor_handle(tensor: BoolTensor<Self>) -> Self::Handle {
        Inner::bool_tensor_handle(tensor)
    }

    fn quantized_tensor_handle(tensor: QuantizedTensor<Self>) -> Self::Handle {
        Inner::quantized_tensor_handle(tensor)
    }
}

impl FusionBackend for CudnnBackend {
    type FusionRuntime = FusionCubeRuntime<CudaRuntime>;
    // f32 is already full precision.
    type FullPrecisionBackend = CudnnBackend;

    fn cast_float(tensor: FloatTensor<Self>, dtype: DType) -> Self::Handle {
        Inner::cast_float(tensor, dtype)
    }
}
