//! Monodepth2 with self-reference distillation and disparity offset refinement, in burn.
//!
//! The maths lives here, one concept per module; nothing in this crate knows about gRPC.

pub mod backend;
pub mod bench;
pub mod bilinear;
pub mod count;
pub mod distill;
pub mod folder_weights;
pub mod geometry;
pub mod loss;
pub mod mvc;
pub mod nets;
pub mod optim;
pub mod pad;
pub mod params;
pub mod precision;
pub mod pretrained;
pub mod pth;
pub mod resize;
pub mod ssim;
pub mod train;
pub mod validation;
pub mod weights;
