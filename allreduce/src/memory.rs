//! Allocator settings for a process that runs the ring.
//!
//! The ring allocates and frees megabyte blocks at gigabytes a second (its outgoing pieces,
//! HTTP/2's receive buffers). By default glibc's malloc hands such blocks back to the kernel
//! (each one mapped and unmapped, or trimmed off the top of the heap), and the next is faulted
//! in again page by page: page faults took a sixth of an all-reduce's CPU time, and a process
//! per rank ran a quarter slower than with the settings below.

/// Keeps freed blocks of up to 32 MiB in the process for reuse; call once at start-up. Does
/// nothing where the C library is not glibc.
pub fn keep_freed_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: `mallopt` only sets tuning parameters, and these values are within its ranges
    // (32 MiB is glibc's largest mmap threshold on 64-bit machines).
    unsafe {
        libc::mallopt(libc::M_MMAP_THRESHOLD, 32 << 20);
        // Up to this much free memory stays at the top of the heap.
        libc::mallopt(libc::M_TRIM_THRESHOLD, 512 << 20);
    }
}
