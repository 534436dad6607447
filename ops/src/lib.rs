//! ogd-ops: the numerics that are ours.
//!
//! Each operation comes as an f64 CPU reference, a tch composite that runs on any device with autograd,
//! and, where it pays, a CUDA kernel (source in `kernels/*.cu`, compiled at run time by NVRTC and launched
//! through cudarc on libtorch's stream, straight on tch tensors). [`cuda`] holds the only GPU plumbing:
//! finding the driver without panicking, the kernel table, and borrowing tch tensors as device memory.

pub mod cuda;
mod error;

pub use error::{OpsError, Result};
