//! The three passes of a 2-D convolution: on cuDNN when it runs and takes the problem, else on
//! CubeCL's kernels, counted by pass and said once per reason.

use std::collections::HashMap;
use std::sync::Mutex;
use std::sync::atomic::{AtomicU64, Ordering};

use burn_backend::ops::{ConvOptions, FloatTensorOps, ModuleOps};
use burn_backend::{DType, Shape, TensorMetadata};
use burn_cubecl::kernel::into_contiguous;
use burn_cubecl::tensor::CubeTensor;
use cubecl::cuda::{CudaDevice, CudaRuntime};

use crate::Inner;
use crate::launch::{self, Job};
use crate::settings::active;
use cudnn_plan::{Algorithms, Known, Layout, Pass, Problem};

type Tensor = CubeTensor<CudaRuntime>;

/// `y = conv(x, w) + bias`.
pub(crate) fn conv2d(
    x: Tensor,
    weight: Tensor,
    bias: Option<Tensor>,
    options: ConvOptions<2>,
) -> Tensor {
    let y = match forward(&x, &weight, &options) {
        Ok(y) => y,
        Err(why) => {
            fell_back(Pass::Forward, why);
            return Inner::conv2d(x, weight, bias, options);
        }
    };
    match bias {
        Some(bias) => {
            let channels = bias.shape().num_elements();
            Inner::float_add(
                y,
                Inner::float_reshape(bias, Shape::new([1, channels, 1, 1])),
            )
        }
        None => y,
    }
}

/// The input's gradient.
pub(crate) fn conv2d_x_backward(
    x: Tensor,
    weight: Tensor,
    output_grad: Tensor,
    options: ConvOptions<2>,
) -> Tensor {
    match data_gradient(&x, &weight, &output_grad, &options) {
        Ok(dx) => dx,
        Err(why) => {
            fell_back(Pass::Data, why);
            Inner::conv2d_x_backward(x, weight, output_grad, options)
        }
    }
}

/// The filter's gradient.
pub(crate) fn conv2d_weight_backward(
    x: Tensor,
    weight: Tensor,
    output_grad: Tensor,
    options: ConvOptions<2>,
) -> Tensor {
    match filter_gradient(&x, &weight, &output_grad, &options) {
        Ok(dw) => dw,
        Err(why) => {
            fell_back(Pass::Filter, why);
            Inner::conv2d_weight_backward(x, weight, output_grad, options)
        }
    }
}

/// Why a pass ran on CubeCL.
enum Fallback {
    /// The settings chose CubeCL, or cuDNN did not load: said at the start, not here.
    Engine,
    /// cuDNN is not asked (a dtype, a shape) or refused the problem.
    Refused(String),
}

fn forward(x: &Tensor, w: &Tensor, options: &ConvOptions<2>) -> Result<Tensor, Fallback> {
    let tf32 = engaged()?;
    let (x, x_layout) = readable(x);
    let w = into_contiguous(w.clone());
    let problem = Problem::new([x.dtype, w.dtype], x_layout, w.shape().as_slice(), options)
        .map_err(|why| Fallback::Refused(why.to_string()))?;
    let y = empty_like(&x, problem.y.dims);
    run(&x.device, Pass::Forward, problem, [&x, &w], &y, tf32)?;
    Ok(y)
}

fn data_gradient(
    x: &Tensor,
    w: &Tensor,
    dy: &Tensor,
    options: &ConvOptions<2>,
) -> Result<Tensor, Fallback> {
    let tf32 = engaged()?;
    let w = into_contiguous(w.clone());
    let dims: [usize; 4] = x.shape().as_slice().try_into().map_err(|_| not_4d())?;
    let problem = Problem::new(
        [dy.dtype, w.dtype],
        Layout::packed(dims),
        w.shape().as_slice(),
        options,
    )
    .map_err(|why| Fallback::Refused(why.to_string()))?;
    let attempt = |(dy, dy_layout): (Tensor, Layout)| {
        let problem = matching(problem, dy_layout)?;
        let dx = empty_like(&dy, dims);
        run(&dy.device, Pass::Data, problem, [&w, &dy], &dx, tf32).map(|()| dx)
    };
    // In place when cuDNN takes dy's layout; every algorithm refused some of the HR
    // decoder's 1x1 convolutions' gradients in place (H200, cuDNN 9.14): then packed.
    let (in_place, layout) = readable(dy);
    match attempt((in_place, layout)) {
        Err(Fallback::Refused(_)) if layout != Layout::packed(layout.dims) => attempt(packed(dy)),
        result => result,
    }
}

fn filter_gradient(
    x: &Tensor,
    w: &Tensor,
    dy: &Tensor,
    options: &ConvOptions<2>,
) -> Result<Tensor, Fallback> {
    let tf32 = engaged()?;
    let (x, x_layout) = packed(x);
    let (dy, dy_layout) = packed(dy);
    let w_dims: [usize; 4] = w.shape().as_slice().try_into().map_err(|_| not_4d())?;
    let problem = Problem::new([x.dtype, dy.dtype], x_layout, &w_dims, options)
        .map_err(|why| Fallback::Refused(why.to_string()))?;
    let problem = matching(problem, dy_layout)?;
    let dw = empty_like(&x, w_dims);
    run(&x.device, Pass::Filter, problem, [&x, &dy], &dw, tf32)?;
    Ok(dw)
}

/// Whether cuDNN runs convolutions in this process, and in which math mode.
fn engaged() -> Result<bool, Fallback> {
    let active = active();
    match active.cudnn {
        Some(_) => Ok(active.settings.tf32),
        None => Err(Fallback::Engine),
    }
}

fn not_4d() -> Fallback {
    Fallback::Refused("a tensor that is not 4-D".into())
}

/// The problem with the output gradient's layout, which must have the output's shape.
fn matching(problem: Problem, dy: Layout) -> Result<Problem, Fallback> {
    match problem.y.dims == dy.dims {
        true => Ok(problem.with_output_layout(dy)),
        false => Err(Fallback::Refused(format!(
            "an output gradient of shape {:?} for an output of {:?}",
            dy.dims, problem.y.dims
        ))),
    }
}

/// `t` as cuDNN can read it (a contiguous copy when its strides overlap or broadcast).
fn readable(t: &Tensor) -> (Tensor, Layout) {
    if let Some(layout) = Layout::of(t.shape().as_slice(), t.meta.strides()) {
        return (t.clone(), layout);
    }
    contiguous(t.clone())
}

/// A packed NCHW copy of `t`.
fn contiguous(t: Tensor) -> (Tensor, Layout) {
    let t = into_contiguous(t);
    let dims: [usize; 4] = t.shape().as_slice().try_into().unwrap_or([0; 4]);
    (t, Layout::packed(dims))
}

/// `t` packed NCHW, copied when it is not: how cuDNN 9's deterministic weight-gradient
/// algorithms read their inputs (they refused inputs with gaps and NHWC inputs beside an
/// NCHW output gradient, H200, cuDNN 9.14, where the other two passes mostly take both).
fn packed(t: &Tensor) -> (Tensor, Layout) {
    match readable(t) {
        (t, layout) if layout == Layout::packed(layout.dims) => (t, layout),
        (t, _) => contiguous(t),
    }
}

/// A new packed NCHW f32 tensor on `like`'s device.
fn empty_like(like: &Tensor, dims: [usize; 4]) -> Tensor {
    let bytes = dims.iter().product::<usize>() * DType::F32.size();
    let handle = like.client.empty(bytes);
    CubeTensor::new_contiguous(
        like.client.clone(),
        like.device.clone(),
        Shape::new(dims),
        handle,
        DType::F32,
    )
}

/// The device's algorithm choices, loaded from the kernel cache on first use.
static ALGORITHMS: Mutex<Option<HashMap<usize, Algorithms>>> = Mutex::new(None);

fn with_algorithms<T>(device: &CudaDevice, f: impl FnOnce(&mut Algorithms) -> T) -> T {
    let mut all = ALGORITHMS.lock().unwrap_or_else(|e| e.into_inner());
    let algorithms = all
        .get_or_insert_with(HashMap::new)
        .entry(device.index)
        .or_insert_with(|| {
            let active = active();
            let card = cudarc::driver::CudaContext::new(device.index)
                .and_then(|context| context.name())
                .unwrap_or_else(|_| format!("cuda{}", device.index));
            Algorithms::load(
                active.settings.cache_dir.as_deref(),
                &card,
                active.cudnn.unwrap_or(0),
            )
        });
    f(algorithms)
}

/// Runs `pass` on cuDNN: queued when its algorithm already ran in this process, else waited
/// for (searching first when none is known), so that a failure falls back.
fn run(
    device: &CudaDevice,
    pass: Pass,
    problem: Problem,
    inputs: [&Tensor; 2],
    output: &Tensor,
    tf32: bool,
) -> Result<(), Fallback> {
    let key = problem.key(pass, tf32);
    let job = |choice| Job {
        pass,
        problem,
        inputs: inputs.map(|t| t.handle.clone().binding()),
        output: output.handle.clone().binding(),
        choice,
        tf32,
    };
    let choice = match with_algorithms(device, |a| a.get(&key).cloned()) {
        Some(Known::Proven(choice)) => {
            launch::run_queued(device, job(Some(choice)));
            count(&CUDNN, pass);
            return Ok(());
        }
        Some(Known::Refused(why)) => return Err(Fallback::Refused(why)),
        Some(Known::Recorded(choice)) => Some(choice),
        None => None,
    };
    let known = match launch::run_waiting(device, job(choice)) {
        Ok(choice) => Known::Proven(choice),
        Err(error) => Known::Refused(format!("cuDNN refused it: {error}")),
    };
    let result = match &known {
        Known::Refused(why) => Err(Fallback::Refused(why.clone())),
        _ => {
            count(&CUDNN, pass);
            Ok(())
        }
    };
    if let Err(error) = with_algorithms(device, |a| a.set(key, known)) {
        tracing::warn!("cannot write the cuDNN algorithm cache: {error}");
    }
    result
}

static CUDNN: [AtomicU64; 3] = [const { AtomicU64::new(0) }; 3];
static CUBECL: [AtomicU64; 3] = [const { AtomicU64::new(0) }; 3];
/// Each reason a pass fell back, with how often (the first time is also logged).
static REASONS: Mutex<Option<HashMap<String, u64>>> = Mutex::new(None);

fn count(counter: &[AtomicU64; 3], pass: Pass) {
    counter[pass as usize].fetch_add(1, Ordering::Relaxed);
}

fn fell_back(pass: Pass, why: Fallback) {
    count(&CUBECL, pass);
    if let Fallback::Refused(why) = why {
        let line = format!("a convolution's {} runs on CubeCL: {why}", pass.name());
        let mut reasons = REASONS.lock().unwrap_or_else(|e| e.into_inner());
        let seen = reasons.get_or_insert_with(HashMap::new);
        let times = seen.entry(line.clone()).or_insert(0);
        if *times == 0 {
            tracing::warn!("{line} (said once)");
        }
        *times += 1;
    }
}

/// How many passes ran on each engine in this process, by pass (forward, data gradient,
/// weight gradient): what shows that the convolutions reach cuDNN.
#[derive(Clone, Debug, Default, PartialEq, Eq)]
pub struct ConvCounts {
    /// Passes cuDNN ran.
    pub cudnn: [u64; 3],
    /// Passes CubeCL ran.
    pub cubecl: [u64; 3],
    /// Why passes that cuDNN was asked for ran on CubeCL, with how many did, most first.
    pub reasons: Vec<(String, u64)>,
}

/// The counts so far.
pub fn counts() -> ConvCounts {
    let read = |c: &[AtomicU64; 3]| Pass::ALL.map(|p| c[p as usize].load(Ordering::Relaxed));
    let mut reasons: Vec<(String, u64)> = (REASONS.lock().unwrap_or_else(|e| e.into_inner()))
        .iter()
        .flatten()
        .map(|(why, n)| (why.clone(), *n))
        .collect();
    reasons.sort_by(|a, b| b.1.cmp(&a.1).then_with(|| a.0.cmp(&b.0)));
    ConvCounts {
        cudnn: read(&CUDNN),
        cubecl: read(&CUBECL),
        reasons,
    }
}
