//! ogd-parallel: how the ranks of a run find each other and exchange tensors.
//!
//! [`launch`] reads the rank layout from the launcher (mpirun, Slurm, torchrun, or none: one rank);
//! [`data_parallel`] sums gradients over ranks (MPI for CPU tensors, NCCL for CUDA ones);
//! [`mpi`] (cargo feature `mpi`) is the CPU transport for rank discovery, the NCCL id broadcast and CPU
//! collectives under mpirun; [`tcp`] is the same for `ogd launch` and torchrun-style variables, with
//! no MPI runtime (the GPU machines); [`nccl`] all-reduces tch CUDA tensors through cudarc. [`offload`] is a layer store for
//! the model's layer loop (`ogd_models::layer_loop`) that keeps weights in host memory; [`zero3`] is
//! the one that partitions them over the ranks and gathers each layer for its turn; [`host_link`]
//! is the optimizer offload's pinned link between the card's gradients and parameters and the host;
//! [`optimizer`] is the flat AdamW every stage trains with, its state partitioned over the ranks from
//! ZeRO stage 1 (reduce-scattered gradients from stage 2), on the host under the optimizer offload;
//! [`plan`] builds all of it from the job's `[parallel]` settings, in one documented order.

pub mod data_parallel;
mod flat;
pub mod host_link;
pub mod launch;
#[cfg(feature = "mpi")]
pub mod mpi;
pub mod nccl;
pub mod offload;
pub mod optimizer;
mod pipeline;
pub mod plan;
mod stage;
pub mod tcp;
pub mod zero3;
mod error;

pub use error::{ParallelError, Result};
pub use launch::{Launcher, World};
pub use plan::Plan;
pub use stage::ZeroStage;
