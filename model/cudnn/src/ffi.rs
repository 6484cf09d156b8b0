//! cuDNN's C API for one convolution: descriptors that free themselves, the three passes, and
//! their timed algorithm searches. Raw device pointers come from CubeCL's buffers.

use std::collections::HashMap;
use std::collections::hash_map::Entry;
use std::ffi::c_void;

use cudarc::cudnn::sys as dnn;
use cudarc::cudnn::sys::cudnnStatus_t::CUDNN_STATUS_SUCCESS;
use cudarc::driver::result as cu;
use cudarc::driver::sys::{CUdeviceptr, CUstream};

use cudnn_plan::{Layout, Measured, Pass, Problem};

/// A failed cuDNN or driver call.
#[derive(Debug, Clone, thiserror::Error)]
#[error("{call}: {status}")]
pub(crate) struct CallError {
    call: &'static str,
    status: String,
}

pub(crate) fn check(call: &'static str, status: dnn::cudnnStatus_t) -> Result<(), CallError> {
    if status == CUDNN_STATUS_SUCCESS {
        return Ok(());
    }
    // SAFETY: cuDNN returns a static string for every status.
    let text = unsafe { std::ffi::CStr::from_ptr(dnn::cudnnGetErrorString(status)) };
    Err(CallError {
        call,
        status: format!("{status:?} ({})", text.to_string_lossy()),
    })
}

pub(crate) fn driver<T>(
    call: &'static str,
    result: Result<T, cudarc::driver::DriverError>,
) -> Result<T, CallError> {
    result.map_err(|e| CallError {
        call,
        status: format!("{e:?}"),
    })
}

fn int(v: usize) -> i32 {
    // Problem::new refused every size beyond i32.
    v as i32
}

/// The four descriptors of a problem, destroyed on drop.
pub(crate) struct Descriptors {
    x: dnn::cudnnTensorDescriptor_t,
    y: dnn::cudnnTensorDescriptor_t,
    w: dnn::cudnnFilterDescriptor_t,
    conv: dnn::cudnnConvolutionDescriptor_t,
}

impl Drop for Descriptors {
    fn drop(&mut self) {
        // SAFETY: each was created by `Descriptors::new` (null ones are ignored by cuDNN).
        unsafe {
            dnn::cudnnDestroyTensorDescriptor(self.x);
            dnn::cudnnDestroyTensorDescriptor(self.y);
            dnn::cudnnDestroyFilterDescriptor(self.w);
            dnn::cudnnDestroyConvolutionDescriptor(self.conv);
        }
    }
}

fn tensor(desc: dnn::cudnnTensorDescriptor_t, layout: &Layout) -> Result<(), CallError> {
    let [n, c, h, w] = layout.dims.map(int);
    let [sn, sc, sh, sw] = layout.strides.map(int);
    let f32 = dnn::cudnnDataType_t::CUDNN_DATA_FLOAT;
    // SAFETY: `desc` is a live tensor descriptor.
    let status =
        unsafe { dnn::cudnnSetTensor4dDescriptorEx(desc, f32, n, c, h, w, sn, sc, sh, sw) };
    check("cudnnSetTensor4dDescriptorEx", status)
}

impl Descriptors {
    pub(crate) fn new(problem: &Problem, math: dnn::cudnnMathType_t) -> Result<Self, CallError> {
        use dnn::cudnnConvolutionMode_t::CUDNN_CROSS_CORRELATION;
        use dnn::cudnnDataType_t::CUDNN_DATA_FLOAT;
        use dnn::cudnnTensorFormat_t::CUDNN_TENSOR_NCHW;
        let mut d = Descriptors {
            x: std::ptr::null_mut(),
            y: std::ptr::null_mut(),
            w: std::ptr::null_mut(),
            conv: std::ptr::null_mut(),
        };
        let [k, c, r, s] = problem.w.map(int);
        let [ph, pw] = problem.padding.map(int);
        let [sh, sw] = problem.stride.map(int);
        let [dh, dw] = problem.dilation.map(int);
        // SAFETY: creation writes each handle; the setters take the live handles.
        unsafe {
            check(
                "cudnnCreateTensorDescriptor",
                dnn::cudnnCreateTensorDescriptor(&mut d.x),
            )?;
            check(
                "cudnnCreateTensorDescriptor",
                dnn::cudnnCreateTensorDescriptor(&mut d.y),
            )?;
            check(
                "cudnnCreateFilterDescriptor",
                dnn::cudnnCreateFilterDescriptor(&mut d.w),
            )?;
            let conv = dnn::cudnnCreateConvolutionDescriptor(&mut d.conv);
            check("cudnnCreateConvolutionDescriptor", conv)?;
            tensor(d.x, &problem.x)?;
            tensor(d.y, &problem.y)?;
            let filter = dnn::cudnnSetFilter4dDescriptor(
                d.w,
                CUDNN_DATA_FLOAT,
                CUDNN_TENSOR_NCHW,
                k,
                c,
                r,
                s,
            );
            check("cudnnSetFilter4dDescriptor", filter)?;
            let conv = dnn::cudnnSetConvolution2dDescriptor(
                d.conv,
                ph,
                pw,
                sh,
                sw,
                dh,
                dw,
                CUDNN_CROSS_CORRELATION,
                CUDNN_DATA_FLOAT,
            );
            check("cudnnSetConvolution2dDescriptor", conv)?;
            let groups = dnn::cudnnSetConvolutionGroupCount(d.conv, int(problem.groups));
            check("cudnnSetConvolutionGroupCount", groups)?;
            check(
                "cudnnSetConvolutionMathType",
                dnn::cudnnSetConvolutionMathType(d.conv, math),
            )?;
        }
        Ok(d)
    }
}

/// The device buffers of one pass: the two inputs and the output, by pass
/// (forward: x, w -> y; data: w, dy -> dx; filter: x, dy -> dw).
#[derive(Clone, Copy, Debug)]
pub(crate) struct Buffers {
    pub inputs: [CUdeviceptr; 2],
    pub output: CUdeviceptr,
}

/// A per-device cuDNN handle, a stream of its own for searches, the workspace its algorithms
/// use and the descriptors of every problem it ran.
pub(crate) struct Context {
    handle: dnn::cudnnHandle_t,
    stream: CUstream,
    workspace: CUdeviceptr,
    workspace_bytes: usize,
    /// The stream whose queued passes may still read the workspace.
    workspace_user: Option<CUstream>,
    /// By problem and math type: built once, as a step repeats its convolutions.
    descriptors: HashMap<(Problem, u32), Descriptors>,
}

impl Context {
    /// A handle on a new non-blocking stream of the current CUDA context.
    pub(crate) fn new() -> Result<Self, CallError> {
        let stream = driver(
            "cuStreamCreate",
            cu::stream::create(cu::stream::StreamKind::NonBlocking),
        )?;
        let mut handle = std::ptr::null_mut();
        // SAFETY: `handle` is written by cudnnCreate, then bound to the live stream.
        unsafe {
            check("cudnnCreate", dnn::cudnnCreate(&mut handle))?;
            check(
                "cudnnSetStream",
                dnn::cudnnSetStream(handle, stream as dnn::cudaStream_t),
            )?;
        }
        Ok(Context {
            handle,
            stream,
            workspace: 0,
            workspace_bytes: 0,
            workspace_user: None,
            descriptors: HashMap::new(),
        })
    }

    /// A workspace of at least `bytes` for passes queued on `stream`. Passes queued on another
    /// stream may still read the current one, and a smaller one is freed to grow: either way
    /// its last user is waited for first (rare: a step's streams and sizes settle at once).
    fn reserve(&mut self, bytes: usize, stream: CUstream) -> Result<(), CallError> {
        let grows = bytes > self.workspace_bytes;
        if let Some(user) = self.workspace_user.filter(|&user| grows || user != stream) {
            // SAFETY: CubeCL's streams and this context's live as long as the device.
            driver("cuStreamSynchronize", unsafe {
                cu::stream::synchronize(user)
            })?;
        }
        if grows {
            self.release();
            // SAFETY: a plain device allocation, freed by `release`.
            self.workspace = driver("cuMemAlloc", unsafe { cu::malloc_sync(bytes) })?;
            self.workspace_bytes = bytes;
        }
        self.workspace_user = Some(stream);
        Ok(())
    }

    /// Frees the workspace, whose users are idle: after a search, whose workspace was the
    /// largest offered.
    fn release(&mut self) {
        if self.workspace_bytes > 0 {
            // SAFETY: allocated by `reserve`, unused once its users are idle.
            unsafe {
                let _ = cu::free_sync(self.workspace);
            }
        }
        (self.workspace, self.workspace_bytes, self.workspace_user) = (0, 0, None);
    }

    /// Queues `pass` of `problem` with `algo` on `stream` (CubeCL's), in order with the work
    /// queued there, not waited for.
    pub(crate) fn run_on(
        &mut self,
        stream: CUstream,
        pass: Pass,
        problem: &Problem,
        math: dnn::cudnnMathType_t,
        (algo, workspace): (u32, usize),
        buffers: Buffers,
    ) -> Result<(), CallError> {
        self.reserve(workspace, stream)?;
        // SAFETY: the handle is live; `stream` is a live CUDA stream of this context.
        check("cudnnSetStream", unsafe {
            dnn::cudnnSetStream(self.handle, stream as dnn::cudaStream_t)
        })?;
        let key = (*problem, math as u32);
        if let Entry::Vacant(entry) = self.descriptors.entry(key) {
            entry.insert(Descriptors::new(problem, math)?);
        }
        self.run(pass, &self.descriptors[&key], algo, buffers)
    }

    /// Runs `pass` with `algo` on `buffers`, on the handle's stream, not waited for.
    fn run(
        &self,
        pass: Pass,
        d: &Descriptors,
        algo: u32,
        buffers: Buffers,
    ) -> Result<(), CallError> {
        let (one, zero) = (1.0f32, 0.0f32);
        let (a, b) = (
            &one as *const f32 as *const c_void,
            &zero as *const f32 as *const c_void,
        );
        let [i0, i1] = buffers.inputs.map(|p| p as *const c_void);
        let out = buffers.output as *mut c_void;
        let (ws, wsn) = (self.workspace as *mut c_void, self.workspace_bytes);
        let h = self.handle;
        // SAFETY: the algorithm numbers come from cuDNN's own search for these descriptors, and
        // the buffers hold the descriptors' sizes (CubeCL's live allocations).
        unsafe {
            match pass {
                Pass::Forward => {
                    let algo = std::mem::transmute::<u32, dnn::cudnnConvolutionFwdAlgo_t>(algo);
                    let s = dnn::cudnnConvolutionForward(
                        h, a, d.x, i0, d.w, i1, d.conv, algo, ws, wsn, b, d.y, out,
                    );
                    check("cudnnConvolutionForward", s)
                }
                Pass::Data => {
                    let algo = std::mem::transmute::<u32, dnn::cudnnConvolutionBwdDataAlgo_t>(algo);
                    let s = dnn::cudnnConvolutionBackwardData(
                        h, a, d.w, i0, d.y, i1, d.conv, algo, ws, wsn, b, d.x, out,
                    );
                    check("cudnnConvolutionBackwardData", s)
                }
                Pass::Filter => {
                    let algo =
                        std::mem::transmute::<u32, dnn::cudnnConvolutionBwdFilterAlgo_t>(algo);
                    let s = dnn::cudnnConvolutionBackwardFilter(
                        h, a, d.x, i0, d.y, i1, d.conv, algo, ws, wsn, b, d.w, out,
                    );
                    check("cudnnConvolutionBackwardFilter", s)
                }
            }
        }
    }

    /// cuDNN's timed search (`cudnnFind*AlgorithmEx`: every algorithm run on `buffers`, whose
    /// output it overwrites), fastest first, offering `workspace` bytes; on this context's own
    /// stream, waited for, its workspace freed after. The buffers must be written.
    pub(crate) fn search(
        &mut self,
        pass: Pass,
        problem: &Problem,
        math: dnn::cudnnMathType_t,
        buffers: Buffers,
        workspace: usize,
    ) -> Result<Vec<Measured>, CallError> {
        let descriptors = Descriptors::new(problem, math)?;
        self.reserve(workspace, self.stream)?;
        // SAFETY: the handle and its own stream are live.
        check("cudnnSetStream", unsafe {
            dnn::cudnnSetStream(self.handle, self.stream as dnn::cudaStream_t)
        })?;
        let measured = self.find(pass, &descriptors, buffers);
        // SAFETY: the stream lives as long as the context.
        driver("cuStreamSynchronize", unsafe {
            cu::stream::synchronize(self.stream)
        })?;
        self.release();
        measured
    }

    fn find(
        &self,
        pass: Pass,
        d: &Descriptors,
        buffers: Buffers,
    ) -> Result<Vec<Measured>, CallError> {
        const MAX: usize = 16;
        let [i0, i1] = buffers.inputs.map(|p| p as *const c_void);
        let out = buffers.output as *mut c_void;
        let (ws, wsn) = (self.workspace as *mut c_void, self.workspace_bytes);
        let h = self.handle;
        let mut n = 0i32;
        macro_rules! find {
            ($perf:ty, $call:ident($($arg:expr),*)) => {{
                // SAFETY: zeroed perf structs are plain data that cuDNN overwrites.
                let mut perf: [$perf; MAX] = unsafe { std::mem::zeroed() };
                // SAFETY: as `run`; `perf` holds MAX results.
                let status = unsafe { dnn::$call(h, $($arg,)* MAX as i32, &mut n, perf.as_mut_ptr(), ws, wsn) };
                check(stringify!($call), status)?;
                perf[..n as usize]
                    .iter()
                    .map(|p| Measured {
                        algo: p.algo as u32,
                        ok: p.status == CUDNN_STATUS_SUCCESS,
                        deterministic: p.determinism == dnn::cudnnDeterminism_t::CUDNN_DETERMINISTIC,
                        math: p.mathType as u32,
                        workspace: p.memory,
                        ms: p.time,
                    })
                    .collect()
            }};
        }
        Ok(match pass {
            Pass::Forward => find!(
                dnn::cudnnConvolutionFwdAlgoPerf_t,
                cudnnFindConvolutionForwardAlgorithmEx(d.x, i0, d.w, i1, d.conv, d.y, out)
            ),
            Pass::Data => find!(
                dnn::cudnnConvolutionBwdDataAlgoPerf_t,
                cudnnFindConvolutionBackwardDataAlgorithmEx(d.w, i0, d.y, i1, d.conv, d.x, out)
            ),
            Pass::Filter => find!(
                dnn::cudnnConvolutionBwdFilterAlgoPerf_t,
                cudnnFindConvolutionBackwardFilterAlgorithmEx(d.x, i0, d.y, i1, d.conv, d.w, out)
            ),
        })
    }
}

impl Drop for Context {
    fn drop(&mut self) {
        if let Some(user) = self.workspace_user {
            // SAFETY: as in `reserve`; a failure leaves nothing more to do.
            let _ = unsafe { cu::stream::synchronize(user) };
        }
        self.release();
        // SAFETY: created by `Context::new`; nothing runs on them any more.
        unsafe {
            dnn::cudnnDestroy(self.handle);
            let _ = cu::stream::destroy(self.stream);
        }
    }
}

/// The math type a convolution is searched and run with: TF32 tensor cores allowed (cuDNN's
/// default for f32, PyTorch's too) or strict f32.
pub(crate) fn math(tf32: bool) -> dnn::cudnnMathType_t {
    match tf32 {
        true => dnn::cudnnMathType_t::CUDNN_DEFAULT_MATH,
        false => dnn::cudnnMathType_t::CUDNN_FMA_MATH,
    }
}

/// The math type a search reported for an algorithm (as `Measured::math`).
pub(crate) fn math_from(value: u32) -> dnn::cudnnMathType_t {
    // SAFETY: the value came from cuDNN's own enum (or `math`), of the same representation.
    unsafe { std::mem::transmute::<u32, dnn::cudnnMathType_t>(value) }
}

/// Whether libcudnn can be opened, and its version (`cudnnGetVersion`, e.g. 91002).
pub(crate) fn library_version() -> Option<usize> {
    // SAFETY: this dlopens the library by cudarc's candidate names, as its first call would.
    unsafe { dnn::is_culib_present().then(|| dnn::cudnnGetVersion()) }
}

/// The names libcudnn is looked for under, on the loader's path.
pub(crate) fn library_names() -> Vec<String> {
    cudarc::get_lib_name_candidates("cudnn")
}

/// The file the library was opened from, as the loader mapped it.
pub(crate) fn library_file() -> Option<String> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines()
        .filter_map(|line| line.split_whitespace().nth(5))
        .find(|path| {
            std::path::Path::new(path)
                .file_name()
                .and_then(|n| n.to_str())
                .is_some_and(|n| n.starts_with("libcudnn.so"))
        })
        .map(str::to_string)
}
