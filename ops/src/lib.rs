//! ogd-ops: the numerics that are ours.
//!
//! Each operation comes as an f64 CPU reference, a tch composite that runs on any device with autograd,
//! and, where it pays, a CUDA kernel (source in `kernels/*.cu`, compiled at run time by NVRTC and launched
//! through cudarc on libtorch's stream, straight on tch tensors). [`cuda`] holds the GPU plumbing:
//! finding the driver without panicking, the kernel table, and borrowing tch tensors as device memory;
//! Each op launches its kernel beside its CPU reference; [`kernels`] holds what the launchers share, and
//! `csrc/autograd.cpp` lets a kernel's gradient join tch autograd.
//!
//! - [`rfs`]: the Rater Feedback Score exactly as the official metric computes it, and ADE (every
//!   constant of the metric in [`metric`], which the kernels' header is generated from);
//! - [`worst_axis`]: the paper's worst-axis waypoint loss;
//! - [`distill`]: the student's distillation loss (CE + top-k KL + embedding L2) in token chunks;
//! - [`adamw`]: AdamW on flat f32 buffers, as tch ops (any device) and one threaded pass on the host;
//! - [`decode`]: the fused decode step's RoPE and KV-cache write in one launch;
//! - [`norm`]: RMSNorm of each row for inference, on libtorch's current stream (the decode step's graph);
//! - [`gemv`]: the decode step's linears at a few rows (matrix-vector products reading each weight once);
//! - [`fp8`]: row-wise e4m3 quantization for the FP8 frozen-weight GEMMs (LoRA's base, the frozen vision tower);
//! - [`rope`]: RoPE over a whole sequence in one launch (prefill and the decoder's prediction);
//! - [`swiglu`]: SwiGLU with its gradient from the forward's one pass (the MLPs of Qwen2);
//! - [`rng`]: counter-based random numbers (a pure function of a key: no global generator, replayable);
//! - [`memory`]: GPU memory as PyTorch's allocator counts it (benchmarks, metrics), libtorch's
//!   deterministic-algorithms switch;
//! - [`phases`]: where a step's time goes (named phases timed at synchronised edges, for the benches);
//! - [`graph`]: CUDA graphs (capture a step of tch ops once, replay it per token; csrc/graph.cpp).
//! - [`readback`]: device values read on the host behind the work before them (an event on torch's
//!   stream, page-locked memory), without waiting for what was queued after.

pub mod adamw;
pub mod cuda;
pub mod decode;
pub mod distill;
mod error;
pub mod fp8;
pub mod gemv;
pub mod graph;
pub mod kernels;
pub mod memory;
pub mod metric;
pub mod norm;
pub mod phases;
pub mod readback;
pub mod rfs;
pub mod rng;
pub mod rope;
pub mod swiglu;
pub mod worst_axis;

pub use error::{OpsError, Result};
