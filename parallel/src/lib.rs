//! ogd-parallel: how the ranks of a run find each other and exchange tensors.
//!
//! [`launch`] reads the rank layout from the launcher (mpirun, Slurm, torchrun, or none: one rank);
//! [`mpi`] (cargo feature `mpi`) is the CPU transport for rank discovery, the NCCL id broadcast and CPU
//! collectives; [`nccl`] all-reduces tch CUDA tensors through cudarc. ZeRO partitioning and CPU
//! offload will drive the model's layer loop from here.

pub mod launch;
#[cfg(feature = "mpi")]
pub mod mpi;
pub mod nccl;
mod error;

pub use error::{ParallelError, Result};
pub use launch::{Launcher, World};
