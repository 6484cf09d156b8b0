//! Running a pass on CubeCL's device thread, in order with the kernels queued before it.
//!
//! A task submitted to the device's thread runs after every launch queued before it. There the
//! buffers' pointers are resolved and the pass is queued on CubeCL's own CUDA stream (the one
//! method the patched cubecl-cuda adds, `patched/PATCH.md`), between the kernels that wrote its
//! inputs and those that read its output: nothing waits. Only a search, the first time a
//! problem is seen, waits for the stream (it times algorithms on the real inputs) and runs on
//! a stream of its own.

use std::cell::RefCell;
use std::collections::HashMap;

use cubecl::Runtime;
use cubecl::cuda::{CudaDevice, CudaRuntime};
use cubecl::device::Device;
use cubecl::device_handle::DeviceHandle;
use cubecl::future::block_on;
use cubecl::server::{Binding, ComputeServer};
use cubecl::stream_id::StreamId;

use crate::ffi::{self, Buffers, CallError, Context};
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

/// Runs `job` on the device thread and waits for that thread (not for the device): the
/// algorithm the pass was queued with, or why it could not be.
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
    // The stream CubeCL's kernels run on, aligned with the inputs' writers: the pass queues
    // there, after the kernels that wrote its inputs and before those that read its output.
    let cuda_stream = server
        .cuda_stream(stream, inputs.iter().chain([&output]))
        .map_err(server_error)?;
    // Held to the end: they keep the buffers allocated while cuDNN is handed them.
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
    CONTEXTS.with_borrow_mut(|contexts| {
        let context = match contexts.entry(device) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => e.insert(Context::new()?),
        };
        let choice = match choice {
            Some(choice) => choice,
            None => {
                // The search runs every algorithm on the inputs: they must be written.
                block_on(server.sync(stream)).map_err(server_error)?;
                search(context, pass, &problem, buffers, tf32)?
            }
        };
        let math = if tf32 {
            ffi::math_from(choice.math)
        } else {
            ffi::math(false)
        };
        let algorithm = (choice.algo, choice.workspace);
        context.run_on(cuda_stream, pass, &problem, math, algorithm, buffers)?;
        Ok(choice)
    })
}

/// cuDNN's timed search for `problem`'s pass, its inputs written.
fn search(
    context: &mut Context,
    pass: Pass,
    problem: &Problem,
    buffers: Buffers,
    tf32: bool,
) -> Result<Choice, LaunchError> {
    let (free, _) = ffi::driver("cuMemGetInfo", cudarc::driver::result::mem_get_info())?;
    let limit = SEARCH_WORKSPACE.min(free / 4);
    let measured = context.search(pass, problem, ffi::math(tf32), buffers, limit)?;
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
