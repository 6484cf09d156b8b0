//! Multiply-accumulates of a forward pass, counted from the shapes of the operations that ran.
//!
//! [`Counting`] is burn's router backend over [`Flex`] with a channel of its own: every operation
//! reaches the channel's client as burn's IR, shapes included, before it runs. A network runs on
//! it unchanged, and each convolution, linear layer, matrix product and attention is counted from
//! the shapes it ran with. Elementwise operations, norms, pooling and resampling are not counted,
//! as thop and fvcore (where papers' FLOPs columns come from) leave them out.

use std::sync::Mutex;

use burn::backend::Flex;
use burn::backend::flex::FlexDevice;
use burn::backend::ir::{BackendIr, ModuleOperationIr, OperationIr, TensorId, TensorIr};
use burn::backend::router::{
    BackendRouter, MultiBackendBridge, RouterTensor, Runner, RunnerChannel, RunnerClient,
};
use burn::module::Module;
use burn::tensor::Tensor;
use burn::tensor::backend::{Backend, BackendTypes, DTypeUsageSet, ExecutionError};
use burn::tensor::{DType, Shape, TensorData};
use config::MonodepthConfig;
use serde::Serialize;

use crate::nets::Monodepth;

/// burn's CPU backend, with the multiply-accumulates of what runs on it counted (see the
/// module's docs).
pub type Counting = BackendRouter<CountingChannel>;

/// Multiply-accumulates by kind of operation.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize)]
pub struct Macs {
    /// Convolutions: 1-, 2- and 3-D, transposed and deformable.
    pub convolution: u64,
    /// burn's linear module.
    pub linear: u64,
    /// Matrix products (attention as transformers compute it by hand among them).
    pub matmul: u64,
    /// burn's fused attention: the scores and the weighted sum.
    pub attention: u64,
}

impl Macs {
    /// Every kind together.
    pub fn total(&self) -> u64 {
        self.convolution + self.linear + self.matmul + self.attention
    }

    fn add(&mut self, other: Macs) {
        self.convolution += other.convolution;
        self.linear += other.linear;
        self.matmul += other.matmul;
        self.attention += other.attention;
    }
}

/// What the counting client has seen since [`count`] began.
static TALLY: Mutex<Macs> = Mutex::new(Macs {
    convolution: 0,
    linear: 0,
    matmul: 0,
    attention: 0,
});

/// Runs `work` on [`Counting`]'s device and returns what it returned with the
/// multiply-accumulates of the operations it ran. One count runs at a time; work of other
/// threads on [`Counting`] meanwhile would be counted too.
pub fn count<T>(work: impl FnOnce(&FlexDevice) -> T) -> (T, Macs) {
    static TURN: Mutex<()> = Mutex::new(());
    let _turn = TURN.lock().unwrap_or_else(|poisoned| poisoned.into_inner());
    *tally() = Macs::default();
    let out = work(&FlexDevice);
    (out, *tally())
}

fn tally() -> std::sync::MutexGuard<'static, Macs> {
    TALLY
        .lock()
        .unwrap_or_else(|poisoned| poisoned.into_inner())
}

/// The multiply-accumulates of one operation, from its tensors' shapes.
fn macs_of(op: &OperationIr) -> Macs {
    use ModuleOperationIr as M;
    let n = |t: &TensorIr| t.shape.num_elements() as u64;
    let last = |t: &TensorIr| t.shape.last().copied().unwrap_or(1) as u64;
    // A convolution's weight is [out, in / groups, kernel...]: each output value sums over
    // all but its first dimension. A transposed one's is [in, out / groups, kernel...]: each
    // input value is spread over the same.
    let per_value = |w: &TensorIr| w.shape[1..].iter().product::<usize>() as u64;
    let convolution = |values: u64, w: &TensorIr| Macs {
        convolution: values * per_value(w),
        ..Macs::default()
    };
    match op {
        OperationIr::Module(M::Conv1d(d)) => convolution(n(&d.out), &d.weight),
        OperationIr::Module(M::Conv2d(d)) => convolution(n(&d.out), &d.weight),
        OperationIr::Module(M::Conv3d(d)) => convolution(n(&d.out), &d.weight),
        OperationIr::Module(M::DeformableConv2d(d)) => convolution(n(&d.out), &d.weight),
        OperationIr::Module(M::ConvTranspose1d(d)) => convolution(n(&d.x), &d.weight),
        OperationIr::Module(M::ConvTranspose2d(d)) => convolution(n(&d.x), &d.weight),
        OperationIr::Module(M::ConvTranspose3d(d)) => convolution(n(&d.x), &d.weight),
        OperationIr::Module(M::Linear(d)) => Macs {
            linear: n(&d.out) * last(&d.x),
            ..Macs::default()
        },
        // query [.., Lq, d] · key [.., Lk, d]ᵀ, then the scores · value [.., Lk, dv].
        OperationIr::Module(M::Attention(d)) => {
            let keys = d.key.shape[d.key.shape.len() - 2] as u64;
            Macs {
                attention: (n(&d.query) + n(&d.out)) * keys,
                ..Macs::default()
            }
        }
        OperationIr::Float(_, burn::backend::ir::FloatOperationIr::Matmul(d)) => Macs {
            matmul: n(&d.out) * last(&d.lhs),
            ..Macs::default()
        },
        _ => Macs::default(),
    }
}

/// The parameters of a configuration's networks, and the multiply-accumulates of one forward
/// pass of each at a size (batch 1).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize)]
pub struct NetworkCount {
    /// The depth network's parameters (the teacher, when there is one, is a copy).
    pub depth_params: usize,
    /// The pose network's parameters.
    pub pose_params: usize,
    /// The depth network on one image.
    pub depth_macs: Macs,
    /// The pose network on one pair of frames.
    pub pose_macs: Macs,
}

/// Counts `config`'s networks (random weights: counts depend on shapes alone) at `height` x
/// `width`.
pub fn count_networks(config: &MonodepthConfig, height: usize, width: usize) -> NetworkCount {
    let device = FlexDevice;
    let nets = Monodepth::<Counting>::init(config, &device);
    let image = Tensor::<Counting, 4>::zeros([1, 3, height, width], &device);
    let (_, depth_macs) = count(|_| nets.depth.forward(image));
    let pair = Tensor::<Counting, 4>::zeros([1, 6, height, width], &device);
    let (_, pose_macs) = count(|_| nets.pose.forward(pair, 1));
    NetworkCount {
        depth_params: nets.depth.num_params(),
        pose_params: nets.pose.num_params(),
        depth_macs,
        pose_macs,
    }
}

/// A read in flight (burn's `DynFut`, which burn does not re-export).
type Pending<T> = std::pin::Pin<Box<dyn std::future::Future<Output = T> + Send>>;

/// The router's channel to one CPU runner whose client counts.
#[derive(Clone)]
pub struct CountingChannel;

/// The CPU runner, each operation counted before it runs.
#[derive(Clone, Debug)]
pub struct CountingClient {
    runner: Runner<Flex>,
}

impl RunnerClient for CountingClient {
    type Device = FlexDevice;

    fn register_op(&self, op: OperationIr) {
        tally().add(macs_of(&op));
        self.runner.register_op(op)
    }

    fn read_tensor_async(&self, tensor: TensorIr) -> Pending<Result<TensorData, ExecutionError>> {
        self.runner.read_tensor_async(tensor)
    }

    fn sync(&self) -> Result<(), ExecutionError> {
        self.runner.sync()
    }

    fn create_empty_handle(&self) -> TensorId {
        self.runner.create_empty_handle()
    }

    fn register_tensor_data(&self, data: TensorData) -> RouterTensor<Self> {
        let ir = self.runner.register_tensor_data_desc(data);
        RouterTensor::new(ir.id, ir.shape, ir.dtype, self.clone())
    }

    fn device(&self) -> FlexDevice {
        self.runner.device()
    }

    fn seed(&self, seed: u64) {
        self.runner.seed(seed)
    }

    fn dtype_usage(&self, dtype: DType) -> DTypeUsageSet {
        self.runner.dtype_usage(dtype)
    }
}

/// One device: tensors never change backend.
pub struct SameDevice;

impl MultiBackendBridge for SameDevice {
    type TensorHandle = <Flex as BackendIr>::Handle;
    type Device = FlexDevice;

    fn change_backend_float(
        tensor: Self::TensorHandle,
        _: Shape,
        _: &FlexDevice,
    ) -> Self::TensorHandle {
        tensor
    }

    fn change_backend_int(
        tensor: Self::TensorHandle,
        _: Shape,
        _: &FlexDevice,
    ) -> Self::TensorHandle {
        tensor
    }

    fn change_backend_bool(
        tensor: Self::TensorHandle,
        _: Shape,
        _: &FlexDevice,
    ) -> Self::TensorHandle {
        tensor
    }
}

impl RunnerChannel for CountingChannel {
    type Device = FlexDevice;
    type Bridge = SameDevice;
    type Client = CountingClient;
    type FloatElem = <Flex as BackendTypes>::FloatElem;
    type IntElem = <Flex as BackendTypes>::IntElem;
    type BoolElem = <Flex as BackendTypes>::BoolElem;

    fn name(device: &FlexDevice) -> String {
        format!("counting<{}>", Flex::name(device))
    }

    fn init_client(device: &FlexDevice) -> CountingClient {
        CountingClient {
            runner: Runner::new(*device),
        }
    }

    fn get_tensor_handle(
        tensor: &TensorIr,
        client: &CountingClient,
    ) -> <Flex as BackendIr>::Handle {
        client.runner.get_tensor_handle(tensor)
    }

    fn register_tensor(
        client: &CountingClient,
        handle: <Flex as BackendIr>::Handle,
        shape: Shape,
        dtype: DType,
    ) -> RouterTensor<CountingClient> {
        client
            .runner
            .register_tensor(handle, shape, dtype, client.clone())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::nets::resnet::ResnetEncoderConfig;
    use burn::nn::LinearConfig;
    use burn::nn::conv::Conv2dConfig;

    #[test]
    fn a_convolution_counts_each_output_over_its_kernel_and_groups() {
        let device = FlexDevice;
        let conv = Conv2dConfig::new([4, 8], [3, 3])
            .with_stride([2, 2])
            .with_padding(burn::nn::PaddingConfig2d::Explicit(1, 1, 1, 1))
            .with_groups(2)
            .init::<Counting>(&device);
        let x = Tensor::<Counting, 4>::zeros([1, 4, 8, 8], &device);
        let (_, macs) = count(|_| conv.forward(x));
        // 8 channels x 4 x 4 outputs, each over 4 / 2 input channels x 3 x 3.
        assert_eq!(macs.convolution, 8 * 4 * 4 * (2 * 9));
        assert_eq!(macs.total(), macs.convolution);
    }

    #[test]
    fn linear_layers_and_matrix_products_count_rows_times_columns_times_depth() {
        let device = FlexDevice;
        let linear = LinearConfig::new(5, 7).init::<Counting>(&device);
        let x = Tensor::<Counting, 2>::ones([2, 5], &device);
        let a = Tensor::<Counting, 3>::ones([2, 3, 4], &device);
        let b = Tensor::<Counting, 3>::ones([2, 4, 6], &device);
        let (_, macs) = count(|_| (linear.forward(x), a.matmul(b)));
        assert_eq!(macs.linear, 2 * 7 * 5);
        assert_eq!(macs.matmul, 2 * 3 * 6 * 4);
    }

    #[test]
    fn resnet18_at_224_is_the_known_1_81_giga_macs_of_its_convolutions() {
        let device = FlexDevice;
        let encoder = ResnetEncoderConfig::new().init::<Counting>(&device);
        let images = Tensor::<Counting, 4>::zeros([1, 3, 224, 224], &device);
        let (features, macs) = count(|_| encoder.forward(images, 1));
        assert_eq!(features.len(), 5);
        // The stem 118 013 952, layer1 4 x 115 605 504, layers 2-4 411 041 792 each (two 3x3
        // convolutions per block, the first strided, and a 1x1 projection): torchvision's
        // ResNet18 without its classifier.
        assert_eq!(macs.convolution, 1_813_561_344);
        assert!(encoder.num_params() > 11_000_000);
    }
}
