//! Uploads from page-locked host memory.
//!
//! burn 0.21's CubeCL backend copies every upload into a fresh pageable vector
//! (cubecl-runtime 0.10 `client.rs`, `do_create`), which the driver copies once more through
//! its own staging before the transfer: a 640x192 batch of 12 (135 MB) took 225 ms a step.
//! Here [`stage`] (burn's `Backend::staging`) copies the data once into page-locked memory
//! from a pool kept for the process, and [`float_from_data`] of staged data reserves the device
//! buffer and queues the transfer on CubeCL's stream as it is: the host does not wait, and
//! the pool's buffers go back to it once CubeCL drops the data after the transfer.

use std::collections::HashMap;
use std::mem::MaybeUninit;
use std::sync::Mutex;

use burn_backend::ops::{FloatTensorOps, IntTensorOps};
use burn_backend::{Shape, TensorData};
use burn_cubecl::tensor::CubeTensor;
use cubecl::Runtime;
use cubecl::bytes::{AllocationController, AllocationProperty, Bytes};
use cubecl::cuda::{CudaDevice, CudaRuntime};
use cubecl::device::Device;
use cubecl::device_handle::DeviceHandle;
use cubecl::server::{ComputeServer, CopyDescriptor};
use cubecl::stream_id::StreamId;
use cubecl::zspace::Strides;

use crate::Inner;

type Server = <CudaRuntime as Runtime>::Server;

/// Smaller uploads (parameters, intrinsics) are not worth a page-locked buffer.
const MIN_STAGED: usize = 1 << 20;

/// Pool buffers are sized in steps of this, so that batches of one shape reuse them.
const GRANULE: usize = 1 << 20;

/// Copies each large `data` into page-locked memory (left as it is where none can be had).
pub(crate) fn stage<'a>(data: impl Iterator<Item = &'a mut TensorData>, device: &CudaDevice) {
    for data in data {
        let len = data.bytes.len();
        if len < MIN_STAGED || data.bytes.property() == AllocationProperty::Pinned {
            continue;
        }
        let Some(mut buffer) = lease(len, device) else {
            return;
        };
        copy_parallel(&data.bytes, &mut buffer.as_mut_slice()[..len]);
        // SAFETY: the first `len` bytes were just written.
        data.bytes = unsafe { Bytes::from_controller(Box::new(buffer), len) };
    }
}

/// Float `data` on `device`: staged data written as it is, anything else as CubeCL does it.
pub(crate) fn float_from_data(data: TensorData, device: &CudaDevice) -> CubeTensor<CudaRuntime> {
    from_data(data, device, Inner::float_from_data)
}

/// Integer `data` (image bytes) on `device`, as [`float_from_data`].
pub(crate) fn int_from_data(data: TensorData, device: &CudaDevice) -> CubeTensor<CudaRuntime> {
    from_data(data, device, Inner::int_from_data)
}

/// Staged `data` written to `device` as it is; `unstaged` for anything else.
fn from_data(
    data: TensorData,
    device: &CudaDevice,
    unstaged: fn(TensorData, &CudaDevice) -> CubeTensor<CudaRuntime>,
) -> CubeTensor<CudaRuntime> {
    if data.bytes.property() != AllocationProperty::Pinned {
        return unstaged(data, device);
    }
    let client = CudaRuntime::client(device);
    let len = data.bytes.len();
    let handle = client.empty(len);
    // As bytes: a contiguous copy, whatever the element type.
    let descriptor = CopyDescriptor::new(
        handle.clone().binding(),
        Shape::new([len]),
        Strides::new(&[1]),
        1,
    );
    let stream = StreamId::current();
    DeviceHandle::<Server>::new(device.to_id())
        .submit(move |server| server.write(vec![(descriptor, data.bytes)], stream));
    CubeTensor::new_contiguous(client, device.clone(), data.shape, handle, data.dtype)
}

/// `source` into `target` (of equal length) by several threads: one thread copies a few GB/s.
fn copy_parallel(source: &[u8], target: &mut [u8]) {
    let threads = std::thread::available_parallelism().map_or(1, |n| n.get().min(8));
    let chunk = source.len().div_ceil(threads).max(1);
    std::thread::scope(|scope| {
        for (from, to) in source.chunks(chunk).zip(target.chunks_mut(chunk)) {
            scope.spawn(move || to.copy_from_slice(from));
        }
    });
}

/// A page-locked host buffer, freed only with the process (the pool keeps it).
struct Pinned {
    ptr: *mut u8,
    capacity: usize,
}

// SAFETY: the buffer is plain host memory owned by one `Pinned` at a time.
unsafe impl Send for Pinned {}

/// Free buffers by capacity.
static POOL: Mutex<Option<HashMap<usize, Vec<Pinned>>>> = Mutex::new(None);

/// A buffer of at least `len` bytes from the pool, else newly allocated; `None` when the
/// driver gives none.
fn lease(len: usize, device: &CudaDevice) -> Option<Lease> {
    let capacity = len.div_ceil(GRANULE) * GRANULE;
    let reused = POOL
        .lock()
        .unwrap_or_else(|e| e.into_inner())
        .get_or_insert_with(HashMap::new)
        .get_mut(&capacity)
        .and_then(Vec::pop);
    let pinned = match reused {
        Some(pinned) => pinned,
        None => allocate(capacity, device)?,
    };
    Some(Lease(Some(pinned)))
}

fn allocate(capacity: usize, device: &CudaDevice) -> Option<Pinned> {
    // Page-locking needs a current context; PORTABLE makes the memory pinned for all of them.
    let context = cudarc::driver::CudaContext::new(device.index).ok()?;
    context.bind_to_thread().ok()?;
    let flags = cudarc::driver::sys::CU_MEMHOSTALLOC_PORTABLE;
    // SAFETY: a plain allocation; the pointer is checked before use.
    match unsafe { cudarc::driver::result::malloc_host(capacity, flags) } {
        Ok(ptr) if !ptr.is_null() => Some(Pinned {
            ptr: ptr.cast(),
            capacity,
        }),
        Ok(_) | Err(_) => {
            tracing::warn!(
                "cannot page-lock {capacity} bytes of host memory: uploads take the slow path"
            );
            None
        }
    }
}

/// A pool buffer lent to one `Bytes`; it goes back to the pool when that is dropped.
struct Lease(Option<Pinned>);

impl Lease {
    fn pinned(&self) -> &Pinned {
        self.0
            .as_ref()
            .expect("a lease holds its buffer until dropped")
    }

    fn as_mut_slice(&mut self) -> &mut [u8] {
        let pinned = self.pinned();
        // SAFETY: `capacity` bytes of host memory owned by this lease; bytes are always valid.
        unsafe { std::slice::from_raw_parts_mut(pinned.ptr, pinned.capacity) }
    }
}

impl Drop for Lease {
    fn drop(&mut self) {
        if let Some(pinned) = self.0.take() {
            let mut pool = POOL.lock().unwrap_or_else(|e| e.into_inner());
            let free = pool.get_or_insert_with(HashMap::new);
            free.entry(pinned.capacity).or_default().push(pinned);
        }
    }
}

impl AllocationController for Lease {
    fn alloc_align(&self) -> usize {
        // cuMemHostAlloc returns page-aligned memory.
        4096
    }

    fn property(&self) -> AllocationProperty {
        AllocationProperty::Pinned
    }

    unsafe fn memory_mut(&mut self) -> &mut [MaybeUninit<u8>] {
        let pinned = self.pinned();
        // SAFETY: `capacity` bytes owned by this lease; MaybeUninit<u8> has u8's layout.
        unsafe { std::slice::from_raw_parts_mut(pinned.ptr.cast(), pinned.capacity) }
    }

    fn memory(&self) -> &[MaybeUninit<u8>] {
        let pinned = self.pinned();
        // SAFETY: as above, read-only.
        unsafe { std::slice::from_raw_parts(pinned.ptr.cast(), pinned.capacity) }
    }
}
