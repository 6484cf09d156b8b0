//! The op traits' structs generic over the backend (`MaxPool2dWithIndices<B>`, ...) hold the
//! same primitives for [`CudnnBackend`] and [`Inner`]; a forwarded op rebuilds them for the other
//! backend type, field by field.

use burn_backend::ops::{
    DeformConv2dBackward, MaxPool1dBackward, MaxPool1dWithIndices, MaxPool2dBackward,
    MaxPool2dWithIndices, TransactionPrimitive,
};
use burn_backend::quantization::QuantizationParametersPrimitive;
use burn_backend::{Backend, BackendTypes, TensorPrimitive};

use crate::{CudnnBackend, Inner};

/// A value of a struct generic over the backend, as the same struct of the other backend.
pub(crate) trait Rebrand<T> {
    fn rebrand(self) -> T;
}

/// Both backends' primitives are the same types; this states it where Rust must see it.
trait SamePrimitives<To: Backend>:
    BackendTypes<
        FloatTensorPrimitive = To::FloatTensorPrimitive,
        IntTensorPrimitive = To::IntTensorPrimitive,
        BoolTensorPrimitive = To::BoolTensorPrimitive,
        QuantizedTensorPrimitive = To::QuantizedTensorPrimitive,
    >
{
}
impl SamePrimitives<Inner> for CudnnBackend {}
impl SamePrimitives<CudnnBackend> for Inner {}

impl<A: Backend + SamePrimitives<B>, B: Backend> Rebrand<MaxPool2dWithIndices<B>>
    for MaxPool2dWithIndices<A>
{
    fn rebrand(self) -> MaxPool2dWithIndices<B> {
        MaxPool2dWithIndices::new(self.output, self.indices)
    }
}

impl<A: Backend + SamePrimitives<B>, B: Backend> Rebrand<MaxPool1dWithIndices<B>>
    for MaxPool1dWithIndices<A>
{
    fn rebrand(self) -> MaxPool1dWithIndices<B> {
        MaxPool1dWithIndices::new(self.output, self.indices)
    }
}

impl<A: Backend + SamePrimitives<B>, B: Backend> Rebrand<MaxPool2dBackward<B>>
    for MaxPool2dBackward<A>
{
    fn rebrand(self) -> MaxPool2dBackward<B> {
        MaxPool2dBackward::new(self.x_grad)
    }
}

impl<A: Backend + SamePrimitives<B>, B: Backend> Rebrand<MaxPool1dBackward<B>>
    for MaxPool1dBackward<A>
{
    fn rebrand(self) -> MaxPool1dBackward<B> {
        MaxPool1dBackward::new(self.x_grad)
    }
}

impl<A: Backend + SamePrimitives<B>, B: Backend> Rebrand<DeformConv2dBackward<B>>
    for DeformConv2dBackward<A>
{
    fn rebrand(self) -> DeformConv2dBackward<B> {
        DeformConv2dBackward::new(
            self.x_grad,
            self.offset_grad,
            self.weight_grad,
            self.mask_grad,
            self.bias_grad,
        )
    }
}

impl<A: Backend + SamePrimitives<B>, B: Backend> Rebrand<TensorPrimitive<B>>
    for TensorPrimitive<A>
{
    fn rebrand(self) -> TensorPrimitive<B> {
        match self {
            TensorPrimitive::Float(tensor) => TensorPrimitive::Float(tensor),
            TensorPrimitive::QFloat(tensor) => TensorPrimitive::QFloat(tensor),
        }
    }
}

impl<A: Backend + SamePrimitives<B>, B: Backend> Rebrand<QuantizationParametersPrimitive<B>>
    for QuantizationParametersPrimitive<A>
{
    fn rebrand(self) -> QuantizationParametersPrimitive<B> {
        QuantizationParametersPrimitive {
            scales: self.scales,
        }
    }
}

// `tr_execute` receives a transaction whose read order was already taken out
// (`TransactionPrimitive::execute_async`), so rebuilding it with none loses nothing.
impl<A: Backend + SamePrimitives<B>, B: Backend> Rebrand<TransactionPrimitive<B>>
    for TransactionPrimitive<A>
{
    fn rebrand(self) -> TransactionPrimitive<B> {
        TransactionPrimitive::new(
            self.read_floats,
            self.read_qfloats,
            self.read_ints,
            self.read_bools,
        )
    }
}
