//! Monodepth2 with self-reference distillation and disparity offset refinement, in burn.
//!
//! The maths lives here, one concept per module; nothing in this crate knows about gRPC.

pub mod backend;
pub mod geometry;
pub mod loss;
pub mod nets;
pub mod resize;
pub mod ssim;
pub mod weights;
