//! Open MPI through the `mpi` crate: rank discovery, the NCCL id broadcast and CPU collectives.
//!
//! Behind the cargo feature `mpi`, because a binary that links libmpi.so.40 does not start on a machine
//! without an MPI runtime (the GPU machine has none); that build uses the launcher's environment and
//! exchanges what it must by other means.

use mpi::collective::{CommunicatorCollectives, Root, SystemOperation};
use mpi::topology::{Communicator, SimpleCommunicator};

use crate::{ParallelError, Result};

/// MPI_COMM_WORLD, initialised for this process; finalises MPI when dropped.
pub struct MpiGroup {
    world: SimpleCommunicator,
    _universe: mpi::environment::Universe,
}

impl MpiGroup {
    /// MPI_Init. Without mpirun this makes a singleton of size 1.
    pub fn init() -> Result<MpiGroup> {
        let universe = mpi::initialize().ok_or_else(|| ParallelError::Mpi("MPI was already initialised".into()))?;
        let world = universe.world();
        Ok(MpiGroup { world, _universe: universe })
    }

    pub fn rank(&self) -> usize {
        self.world.rank() as usize
    }

    pub fn size(&self) -> usize {
        self.world.size() as usize
    }

    pub fn barrier(&self) {
        self.world.barrier();
    }

    /// Overwrite `buf` on every rank with `root`'s copy (e.g. the 128-byte NCCL unique id).
    pub fn broadcast_bytes(&self, buf: &mut [u8], root: usize) {
        self.world.process_at_rank(root as i32).broadcast_into(buf);
    }

    /// In-place element-wise sum of `buf` over all ranks (gradient buffers on the CPU).
    pub fn all_reduce_sum_f32(&self, buf: &mut [f32]) {
        let send = buf.to_vec();
        self.world.all_reduce_into(&send[..], buf, SystemOperation::sum());
    }

    /// Every rank's `send` (all of one length), concatenated in rank order, on every rank.
    pub fn all_gather_bytes(&self, send: &[u8]) -> Vec<u8> {
        let mut out = vec![0u8; send.len() * self.size()];
        self.world.all_gather_into(send, &mut out[..]);
        out
    }

    /// Element-wise sum of `values` over all ranks, returned on every rank.
    pub fn all_reduce_sum(&self, values: &[f64]) -> Vec<f64> {
        let mut out = vec![0.0; values.len()];
        self.world.all_reduce_into(values, &mut out[..], SystemOperation::sum());
        out
    }
}

/// "Open MPI v4.1.4, ..." as the library reports itself, and the MPI standard version.
pub fn library_version() -> (String, (i32, i32)) {
    let lib = mpi::environment::library_version().unwrap_or_else(|_| "unknown".into());
    let first = lib.split(',').next().unwrap_or(&lib).trim().to_string();
    (first, mpi::environment::version())
}
