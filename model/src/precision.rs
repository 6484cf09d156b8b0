//! The number format the frozen teacher computes in.
//!
//! The teacher is three forward passes per step without autodiff (target and both sources),
//! most of the method's cost; in half precision they move half the bytes. What needs the
//! range or the resolution of f32 (pixel coordinates of the offset warp, pose matrices, the
//! multiview check, the loss) stays in f32.

use burn::tensor::backend::Backend;
use burn::tensor::{DType, Tensor};
use config::{MethodConfig, Precision};

/// The burn dtype of `precision`.
pub fn dtype(precision: Precision) -> DType {
    match precision {
        Precision::F32 => DType::F32,
        Precision::F16 => DType::F16,
    }
}

/// The dtype of the teacher's forward passes: the method's `teacher_precision`, f32 when
/// absent.
pub fn teacher_dtype(method: &MethodConfig) -> DType {
    dtype(method.teacher_precision.unwrap_or(Precision::F32))
}

/// `tensor` in `dtype`; as it is when it has it already, so that the f32 path (the student
/// under autodiff) gains no cast node.
pub fn in_dtype<B: Backend, const D: usize>(tensor: Tensor<B, D>, dtype: DType) -> Tensor<B, D> {
    if tensor.dtype() == dtype {
        tensor
    } else {
        tensor.cast(dtype)
    }
}

/// `tensor` in f32 (see [`in_dtype`]).
pub fn in_f32<B: Backend, const D: usize>(tensor: Tensor<B, D>) -> Tensor<B, D> {
    in_dtype(tensor, DType::F32)
}
