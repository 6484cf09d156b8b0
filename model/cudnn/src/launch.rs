//! Running a pass on CubeCL's device thread, in order with the kernels queued before it.
//!
//! CubeCL 0.10 gives no access to its CUDA stream. A task submitted to the device's thread
//! runs after every launch queued before it, so there: the buffers' pointers are resolved,
//! CubeCL's stream is waited for (its kernels wrote the inputs), cuDNN runs on a stream of
//! its own, and that stream is waited for before the thread goes on to the kernels that read
//! the output. The waits are on the device thread, not the caller's: the host keeps queueing.

use std::cell::RefCell;
use std::collections::HashMap;

use cubecl::Runtime;
use cubecl::cuda::{CudaDevice, CudaRuntime};
use cubecl::device::Device;
use cubecl::device_handle::DeviceHandle;
use cubecl::future::block_on;
use cubecl::server::{Binding, ComputeServer};
use cubecl::stream_id::StreamId;

use crate::ffi::{self, Buffers, CallError, Context, Descriptors};
use cudnn_plan::{Choice, Measured, pick};
use cudnn_plan::{Pass, Problem};

type Server = <CudaRuntime as Runtime>::Server;

/// The most workspace a search offers an algorithm: PyTorch offers what is free; a quarter of
/// it, at most 1 GiB, keeps the memory pool's room.
const SEARCH_WORKSPACE: usize = 1 << 30;

/// One pass of one convolution, its buffers CubeCL's.
pub(crate) struct Job {
    pub pass: Pass,
    pub problem: Problem,
    /// By pass: forward x, w; data w, dy; filter x, dy.
    pub inputs: [Binding; 2],
    pub output: Binding,
    /// The algorithm, or `None` to search for it first.
    pub choice: Option<Choice>,
    pub tf32: bool,
}

/// Why a pass did not run on cuDNN.
#[derive(Debug, Clone, thiserror::Error)]
pub(crate) enum LaunchError {
    #[error(transparent)]
    Call(#[from] CallError),
    #[error("CubeCL: {0}")]
    Server(String),
    #[error(
        "no deterministic algorithm fits {limit} bytes of workspace (the search found: {found})"
    )]
    NoAlgorithm { limit: usize, found: String },
}

thread_local! {
    /// The cuDNN context of each device this (device) thread serves.
    static CONTEXTS: RefCell<HashMap<usize, Context>> = RefCell::new(HashMap::new());
}

/// Runs `job` and waits for it: the algorithm it ran with, or why it could not.
pub(crate) fn run_waiting(device: &CudaDevice, job: Job) -> Result<Choice, LaunchError> {
    let (index, stream) = (device.index, StreamId::current());
    DeviceHandle::<Server>::new(device.to_id())
        .submit_blocking(move |server| execute(server, stream, index, job))
        .map_err(|e| LaunchError::Server(format!("{e:?}")))?
}

/// Queues `job` (an algorithm that already ran here) without waiting for it.
pub(crate) fn run_queued(device: &CudaDevice, job: Job) {
    let (index, stream) = (device.index, StreamId::current());
    DeviceHandle::<Server>::new(device.to_id()).submit(move |server| {
        if let Err(error) = execute(server, stream, index, job) {
            // An algorithm that ran before failing now is a broken device, not a fallback.
            tracing::error!("cuDNN convolution failed after running before: {error}");
        }
    });
}

fn execute(
    server: &mut Server,
    stream: StreamId,
    device: usize,
    job: Job,
) -> Result<Choice, LaunchError> {
    let Job {
        pass,
        problem,
        inputs,
        output,
        choice,
        tf32,
    } = job;
    let server_error = |e: cubecl::server::ServerError| LaunchError::Server(format!("{e:?}"));
    // Held to the end: they keep the buffers allocated while cuDNN uses them.
    let [a, b] = inputs.map(|binding| server.get_resource(binding, stream));
    let (a, b, out) = (
        a.map_err(server_error)?,
        b.map_err(server_error)?,
        server.get_resource(output, stream).map_err(server_error)?,
    );
    let buffers = Buffers {
        inputs: [a.resource().ptr, b.resource().ptr],
        output: out.resource().ptr,
    };
    block_on(server.sync(stream)).map_err(server_error)?;
    CONTEXTS.with_borrow_mut(|contexts| {
        let context = match contexts.entry(device) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => e.insert(Context::new()?),
        };
        let choice = match choice {
            Some(choice) => choice,
            None => search(context, pass, &problem, buffers, tf32)?,
        };
        let math = if tf32 {
            ffi::math_from(choice.math)
        } else {
            ffi::math(false)
        };
        let descriptors = Descriptors::new(&problem, math)?;
        context.reserve(choice.workspace)?;
        context.run(pass, &descriptors, choice.algo, buffers)?;
        context.synchronize()?;
        Ok(choice)
    })
}

/// cuDNN's timed search for `problem`'s pass; its temporary workspace is freed after.
fn search(
    context: &mut Context,
    pass: Pass,
    problem: &Problem,
    buffers: Buffers,
    tf32: bool,
) -> Result<Choice, LaunchError> {
    let descriptors = Descriptors::new(problem, ffi::math(tf32))?;
    let (free, _) = ffi::driver("cuMemGetInfo", cudarc::driver::result::mem_get_info())?;
    let limit = SEARCH_WORKSPACE.min(free / 4);
    context.reserve(limit)?;
    let measured = context.search(pass, &descriptors, buffers);
    context.synchronize()?;
    context.release();
    let measured = measured?;
    pick(&measured, limit).ok_or_else(|| LaunchError::NoAlgorithm {
        limit,
        found: found(&measured),
    })
}

/// What a search returned, for the reason a pass falls back.
fn found(measured: &[Measured]) -> String {
    let each = measured.iter().map(|m| {
        let status = match (m.ok, m.deterministic) {
            (false, _) => "failed",
            (true, true) => "deterministic",
            (true, false) => "non-deterministic",
        };
        format!("algo {} {status}, {} B", m.algo, m.workspace)
    });
    each.collect::<Vec<_>>().join("; ")
}
