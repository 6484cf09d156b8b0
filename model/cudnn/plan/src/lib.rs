//! What a cuDNN convolution is, without CUDA: the part of `cudnn-backend` that the CPU can
//! test (and CI does), apart from the part that needs the CUDA stack compiled and a card.
//!
//! [`Problem`] is one convolution as cuDNN's descriptors describe it, built from burn's
//! shapes, strides and options (or refused, [`Unsupported`]); its [`Problem::key`] keys the
//! [`Algorithms`] chosen by cuDNN's timed search ([`pick`]), kept in the kernel cache.

mod algorithms;
mod problem;

pub use algorithms::{Algorithms, Choice, Known, Measured, pick};
pub use problem::{Layout, Pass, Problem, Unsupported};
