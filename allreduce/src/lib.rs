//! Ring all-reduce of `f32` buffers between processes, over gRPC streams.
//!
//! Each of N ranks streams to its successor and receives from its predecessor (one
//! long-lived `Peer.Ring` stream per link, framed by hand so that payloads are never
//! copied: `wire`). A buffer is cut into N segments;
//! in N - 1 reduce-scatter steps every segment travels once around the ring accumulating the
//! sum, in N - 1 all-gather steps its final value travels on. Each rank sends and receives
//! 2 (N - 1) / N of the buffer, the minimum for an all-reduce. Segments are cut into pieces so
//! that receiving, reducing and forwarding overlap.
//!
//! The mean of a segment is computed (sum, then divided by N) on one rank only and copied
//! everywhere else, so every rank ends with bit-identical values.
//!
//! Values travel as `f32` or, to halve the traffic, rounded to bf16 or f16 (`WireDtype`); the
//! sums are `f32` either way.
//!
//! This crate knows bytes and `f32` slices; nothing about what they mean.

mod error;
mod layout;
pub mod loopback;
mod memory;
mod peer;
mod ring;
mod wire;
mod wire_values;

pub use error::RingError;
pub use memory::keep_freed_memory;
pub use peer::{Inbox, PeerService};
pub use ring::{Place, Ring, RingOptions};
pub use wire_values::WireDtype;
