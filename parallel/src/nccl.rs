//! NCCL collectives on tch CUDA tensors, through cudarc.
//!
//! A communicator runs on torch's default stream (see `ogd_ops::cuda`), so a collective is ordered
//! with the tch ops that produce and consume its buffers, with no host synchronisation; or, for ZeRO-3's
//! prefetched layer gathers, on a stream of its own, ordered with torch's by events (`pipeline`).

use std::sync::Arc;

use cudarc::driver::DeviceSlice;
use cudarc::nccl::{Comm, Id, ReduceOp};
use ogd_ops::cuda::{self, Gpu, TensorSlice};
use tch::Tensor;

use crate::{ParallelError, Result};

fn nccl_err(what: &'static str) -> impl FnOnce(cudarc::nccl::result::NcclError) -> ParallelError {
    move |e| ParallelError::Nccl { what, message: format!("{e:?}") }
}

fn require_nccl() -> Result<()> {
    if cuda::nccl_present() {
        Ok(())
    } else {
        Err(ParallelError::Nccl {
            what: "library",
            message: "libnccl.so not found: link it to torch's nvidia/nccl/lib/libnccl.so.2 in a folder on \
                      LD_LIBRARY_PATH (docs/gpu.md)"
                .into(),
        })
    }
}

/// The NCCL version as "2.28.9".
pub fn version() -> Result<String> {
    require_nccl()?;
    let v = cudarc::nccl::result::get_nccl_version().map_err(nccl_err("version"))?;
    Ok(format!("{}.{}.{}", v / 10000, (v % 10000) / 100, v % 100))
}

/// A new unique id (made by rank 0, then sent to the others) as its 128 bytes.
pub fn unique_id() -> Result<[u8; 128]> {
    require_nccl()?;
    let id = Id::new().map_err(nccl_err("ncclGetUniqueId"))?;
    Ok(id.internal().map(|c| c as u8))
}

/// One rank's NCCL communicator on one GPU.
pub struct NcclGroup {
    gpu: Arc<Gpu>,
    comm: Comm,
    stream: Arc<cudarc::driver::CudaStream>,
}

impl NcclGroup {
    /// Join the communicator `id` as `rank` of `world_size` on GPU `ordinal`.
    pub fn new(ordinal: usize, rank: usize, world_size: usize, id: [u8; 128]) -> Result<NcclGroup> {
        Self::create(ordinal, rank, world_size, id, false)
    }

    /// The same on a stream of its own (non-blocking): its collectives run beside torch's work, and
    /// whoever queues one orders it with events.
    pub fn on_own_stream(ordinal: usize, rank: usize, world_size: usize, id: [u8; 128]) -> Result<NcclGroup> {
        Self::create(ordinal, rank, world_size, id, true)
    }

    fn create(ordinal: usize, rank: usize, world_size: usize, id: [u8; 128], own_stream: bool) -> Result<NcclGroup> {
        require_nccl()?;
        let gpu = Gpu::get(ordinal)?;
        gpu.context().bind_to_thread().map_err(|e| ParallelError::Nccl { what: "binding the device", message: e.to_string() })?;
        let stream = if own_stream { gpu.context().new_stream().map_err(|e| ParallelError::Nccl { what: "a stream", message: e.to_string() })? } else { gpu.stream().clone() };
        let id = Id::uninit(id.map(|b| b as std::ffi::c_char));
        let comm = Comm::from_rank(stream.clone(), rank, world_size, id).map_err(nccl_err("ncclCommInitRank"))?;
        Ok(NcclGroup { gpu, comm, stream })
    }

    /// The stream its collectives run on.
    pub fn stream(&self) -> &Arc<cudarc::driver::CudaStream> {
        &self.stream
    }

    pub fn rank(&self) -> usize {
        self.comm.rank()
    }

    pub fn world_size(&self) -> usize {
        self.comm.world_size()
    }

    /// Sum `src` over all ranks into `dst` (same shape), both contiguous f32 on this group's GPU.
    pub fn all_reduce_sum_into(&self, src: &Tensor, dst: &mut Tensor) -> Result<()> {
        let send = TensorSlice::<f32>::new(&self.gpu, "all_reduce input", src)?;
        let mut recv = TensorSlice::<f32>::new(&self.gpu, "all_reduce output", dst)?;
        if send.len() != recv.len() {
            return Err(ParallelError::Nccl { what: "ncclAllReduce", message: format!("input has {} elements, output {}", send.len(), recv.len()) });
        }
        self.comm.all_reduce(&send, &mut recv, &ReduceOp::Sum).map_err(nccl_err("ncclAllReduce"))?;
        Ok(())
    }

    /// Sum `src` over all ranks and keep this rank's 1/N of the sum in `dst` (ZeRO-2's gradient
    /// reduce-scatter): contiguous f32 on this group's GPU, `src` N times as long as `dst`.
    pub fn reduce_scatter_sum(&self, src: &Tensor, dst: &mut Tensor) -> Result<()> {
        let send = TensorSlice::<f32>::new(&self.gpu, "reduce_scatter input", src)?;
        let mut recv = TensorSlice::<f32>::new(&self.gpu, "reduce_scatter output", dst)?;
        if send.len() != recv.len() * self.world_size() {
            return Err(ParallelError::Nccl { what: "ncclReduceScatter", message: format!("input has {} elements, output {} for {} ranks", send.len(), recv.len(), self.world_size()) });
        }
        self.comm.reduce_scatter(&send, &mut recv, &ReduceOp::Sum).map_err(nccl_err("ncclReduceScatter"))?;
        Ok(())
    }

    /// Every rank's `src` (contiguous bytes on this group's GPU, one length everywhere) concatenated
    /// in rank order into `dst`.
    pub fn all_gather_bytes(&self, src: &Tensor, dst: &mut Tensor) -> Result<()> {
        let send = TensorSlice::<u8>::new(&self.gpu, "all_gather input", src)?;
        let mut recv = TensorSlice::<u8>::new(&self.gpu, "all_gather output", dst)?;
        if send.len() * self.world_size() != recv.len() {
            return Err(ParallelError::Nccl { what: "ncclAllGather", message: format!("input has {} bytes, output {} for {} ranks", send.len(), recv.len(), self.world_size()) });
        }
        self.comm.all_gather(&send, &mut recv).map_err(nccl_err("ncclAllGather"))?;
        Ok(())
    }

    /// Sum `t` over all ranks, in place. `t` must be a contiguous f32 tensor on this group's GPU.
    pub fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()> {
        let mut buf = TensorSlice::<f32>::new(&self.gpu, "all_reduce buffer", t)?;
        self.comm.all_reduce_in_place(&mut buf, &ReduceOp::Sum).map_err(nccl_err("ncclAllReduce"))?;
        Ok(())
    }
}
