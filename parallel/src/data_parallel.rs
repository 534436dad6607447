//! Data parallelism over the ranks of a run (ZeRO stage 0): every rank holds the model, takes its
//! share of each global batch, and the flat gradient buffer is summed over ranks before the
//! (identical) optimizer step. The transport follows the launcher and the device: host collectives go
//! over MPI under mpirun (cargo feature `mpi`) or over the TCP group of `ogd launch` / torchrun-style
//! variables (MASTER_ADDR, MASTER_PORT) and of Slurm's srun (the job's first node); CUDA tensors over NCCL, its id sent over the host transport.
//! One rank needs none.

use tch::{Device, Tensor};

use crate::launch::World;
use crate::{ParallelError, Result};

pub enum Transport {
    Single,
    /// NCCL alone, with no MPI beside it: CUDA tensors only (CPU collectives of one rank are no-ops).
    /// What a one-rank GPU check uses; later the built-in launcher's TCP rendezvous.
    NcclOnly(crate::nccl::NcclGroup),
    /// `ogd launch` / torchrun-style ranks: TCP for host collectives, NCCL (when on GPUs) for CUDA ones.
    Tcp { tcp: crate::tcp::TcpGroup, nccl: Option<crate::nccl::NcclGroup> },
    #[cfg(feature = "mpi")]
    Mpi(crate::mpi::MpiGroup),
    #[cfg(feature = "mpi")]
    Nccl { mpi: crate::mpi::MpiGroup, nccl: crate::nccl::NcclGroup },
}

pub struct DataParallel {
    pub rank: usize,
    pub world_size: usize,
    /// The device this rank computes on (CUDA: its local rank's GPU).
    pub device: Device,
    transport: Transport,
    /// On GPUs, a second communicator on a stream of its own for ZeRO-3's layer gathers, so the next
    /// layer's gather runs while the current layer computes (`zero3`, `pipeline`).
    gather: Option<crate::nccl::NcclGroup>,
}

impl DataParallel {
    /// The group for `world` computing on `device` (`Device::Cuda(_)` is replaced by the local
    /// rank's GPU).
    /// A collective that waits longer than `timeout` for a rank fails naming it (TCP transport; under
    /// mpirun, mpirun ends the job when a rank dies).
    pub fn new(world: &World, device: Device, timeout: std::time::Duration) -> Result<DataParallel> {
        let device = if device.is_cuda() { Device::Cuda(world.local_rank) } else { device };
        if world.world_size == 1 {
            return Ok(DataParallel { rank: 0, world_size: 1, device, transport: Transport::Single, gather: None });
        }
        // NCCL's own settings (interfaces, transports, debug) come from the environment as the user
        // or the launcher gave it; logged so a multi-node run's log shows what each rank used.
        let nccl: Vec<String> = std::env::vars().filter(|(k, _)| k.starts_with("NCCL_")).map(|(k, v)| format!("{k}={v}")).collect();
        tracing::info!(rank = world.rank, ranks = world.world_size, node = world.node_rank, launcher = world.launcher.name(), nccl = %nccl.join(" "), "joining the ranks");
        // torchrun-style and Slurm (srun) ranks meet over TCP: no MPI runtime needed.
        if matches!(world.launcher, crate::Launcher::Torchrun | crate::Launcher::Slurm) {
            let (addr, port) = world.rendezvous(|k| std::env::var(k).ok())?;
            return Self::over_tcp(world, &addr, port, device, timeout);
        }
        Self::connect(world, device)
    }

    /// Rank `world.rank` of a TCP group whose rank 0 listens at `addr:port` (and NCCL over it for
    /// CUDA): what `ogd launch` ranks use, and tests run as threads.
    pub fn over_tcp(world: &World, addr: &str, port: u16, device: Device, timeout: std::time::Duration) -> Result<DataParallel> {
        let tcp = crate::tcp::TcpGroup::connect(world.rank, world.world_size, world.node_rank, addr, port, timeout)?;
        let (nccl, gather) = if device.is_cuda() {
            let mut ids = if world.rank == 0 { Self::two_ids()? } else { [0u8; 256] };
            tcp.broadcast_bytes(&mut ids)?;
            let (a, b) = Self::split_ids(&ids);
            (Some(crate::nccl::NcclGroup::new(world.local_rank, world.rank, world.world_size, a)?), Some(crate::nccl::NcclGroup::on_own_stream(world.local_rank, world.rank, world.world_size, b)?))
        } else {
            (None, None)
        };
        Ok(DataParallel { rank: world.rank, world_size: world.world_size, device, transport: Transport::Tcp { tcp, nccl }, gather })
    }

    /// The ids of the two communicators (collectives on torch's stream; layer gathers on their own).
    fn two_ids() -> Result<[u8; 256]> {
        let mut ids = [0u8; 256];
        ids[..128].copy_from_slice(&crate::nccl::unique_id()?);
        ids[128..].copy_from_slice(&crate::nccl::unique_id()?);
        Ok(ids)
    }

    fn split_ids(ids: &[u8; 256]) -> ([u8; 128], [u8; 128]) {
        let (mut a, mut b) = ([0u8; 128], [0u8; 128]);
        a.copy_from_slice(&ids[..128]);
        b.copy_from_slice(&ids[128..]);
        (a, b)
    }

    /// The communicator for ZeRO-3's prefetched layer gathers (CUDA ranks over NCCL), if any.
    pub fn gather_group(&self) -> Option<&crate::nccl::NcclGroup> {
        self.gather.as_ref()
    }

    /// One rank whose collectives on CUDA tensors really go through a one-rank NCCL communicator on
    /// GPU `ordinal` (not the no-op of [`Transport::Single`]): proves the NCCL path on one GPU.
    pub fn nccl_one_rank(ordinal: usize) -> Result<DataParallel> {
        let nccl = crate::nccl::NcclGroup::new(ordinal, 0, 1, crate::nccl::unique_id()?)?;
        let gather = crate::nccl::NcclGroup::on_own_stream(ordinal, 0, 1, crate::nccl::unique_id()?)?;
        Ok(DataParallel { rank: 0, world_size: 1, device: Device::Cuda(ordinal), transport: Transport::NcclOnly(nccl), gather: Some(gather) })
    }

    fn nccl_only_cpu(&self, what: &str) -> Result<()> {
        if self.world_size == 1 {
            Ok(())
        } else {
            Err(ParallelError::Mpi(format!("{what} of a CPU tensor over {} ranks needs MPI (build with the `mpi` feature)", self.world_size)))
        }
    }

    #[cfg(feature = "mpi")]
    fn connect(world: &World, device: Device) -> Result<DataParallel> {
        let mpi = crate::mpi::MpiGroup::init()?;
        if mpi.size() != world.world_size || mpi.rank() != world.rank {
            return Err(ParallelError::Mpi(format!("MPI sees rank {} of {}, the launcher said {} of {}: launch with mpirun", mpi.rank(), mpi.size(), world.rank, world.world_size)));
        }
        let (transport, gather) = if device.is_cuda() {
            let mut ids = if mpi.rank() == 0 { Self::two_ids()? } else { [0u8; 256] };
            mpi.broadcast_bytes(&mut ids, 0);
            let (a, b) = Self::split_ids(&ids);
            let nccl = crate::nccl::NcclGroup::new(world.local_rank, world.rank, world.world_size, a)?;
            let gather = crate::nccl::NcclGroup::on_own_stream(world.local_rank, world.rank, world.world_size, b)?;
            (Transport::Nccl { mpi, nccl }, Some(gather))
        } else {
            (Transport::Mpi(mpi), None)
        };
        Ok(DataParallel { rank: world.rank, world_size: world.world_size, device, transport, gather })
    }

    #[cfg(not(feature = "mpi"))]
    fn connect(world: &World, _device: Device) -> Result<DataParallel> {
        Err(ParallelError::Mpi(format!("{} ranks launched, but this ogd was built without the `mpi` feature (the GPU-machine build): build with default features for multi-rank runs", world.world_size)))
    }

    /// Sum `t` (a contiguous f32 tensor on this rank's device) over all ranks, in place.
    pub fn all_reduce_sum(&self, t: &mut Tensor) -> Result<()> {
        match &self.transport {
            // One rank: the sum is the tensor itself.
            Transport::Single => {
                let _ = t;
                Ok(())
            }
            Transport::NcclOnly(_) if t.device() == Device::Cpu => self.nccl_only_cpu("all-reduce"),
            Transport::NcclOnly(nccl) => nccl.all_reduce_sum(t),
            Transport::Tcp { nccl: Some(nccl), .. } if t.device() != Device::Cpu => nccl.all_reduce_sum(t),
            Transport::Tcp { tcp, .. } => Self::host_sum(t, |buf| tcp.all_reduce_sum_f32(buf)),
            #[cfg(feature = "mpi")]
            Transport::Mpi(m) => Self::mpi_sum(m, t),
            // Host buffers (optimizer offload) go over MPI even when the model is on GPUs.
            #[cfg(feature = "mpi")]
            Transport::Nccl { mpi, .. } if t.device() == Device::Cpu => Self::mpi_sum(mpi, t),
            #[cfg(feature = "mpi")]
            Transport::Nccl { nccl, .. } => nccl.all_reduce_sum(t),
        }
    }

    #[cfg(feature = "mpi")]
    fn mpi_sum(m: &crate::mpi::MpiGroup, t: &mut Tensor) -> Result<()> {
        Self::host_sum(t, |buf| {
            m.all_reduce_sum_f32(buf);
            Ok(())
        })
    }

    /// Sum a contiguous f32 CPU tensor through a host-buffer all-reduce.
    fn host_sum(t: &mut Tensor, reduce: impl FnOnce(&mut [f32]) -> Result<()>) -> Result<()> {
        if t.device() != Device::Cpu || t.kind() != tch::Kind::Float || !t.is_contiguous() {
            return Err(ParallelError::Mpi(format!("CPU all-reduce needs a contiguous f32 CPU tensor, got {:?} {:?}", t.kind(), t.device())));
        }
        let n = t.numel();
        let mut buf = vec![0f32; n];
        t.f_copy_data(&mut buf, n)?;
        reduce(&mut buf)?;
        let summed = Tensor::f_from_slice(&buf)?.f_view(t.size().as_slice())?;
        t.f_copy_(&summed)?;
        Ok(())
    }

    /// Sum the 1-D f32 tensor `t` (its length a multiple of the ranks) over all ranks and return this
    /// rank's 1/N of the sum (ZeRO-2). NCCL reduce-scatters; the host transports all-reduce a copy
    /// and keep the slice (the same sums, in the same order as [`Self::all_reduce_sum`]).
    pub fn reduce_scatter_sum(&self, t: &Tensor) -> Result<Tensor> {
        let n = t.numel() as i64;
        let w = self.world_size as i64;
        if t.dim() != 1 || n % w != 0 {
            return Err(ParallelError::Partition(format!("reduce-scatter of {:?} values over {w} ranks: expected a 1-D tensor whose length is a multiple of the ranks", t.size())));
        }
        let per = n / w;
        let nccl = match &self.transport {
            Transport::NcclOnly(nccl) | Transport::Tcp { nccl: Some(nccl), .. } if t.device() != Device::Cpu => Some(nccl),
            #[cfg(feature = "mpi")]
            Transport::Nccl { nccl, .. } if t.device() != Device::Cpu => Some(nccl),
            _ => None,
        };
        if let Some(nccl) = nccl {
            let mut out = Tensor::f_empty([per], (t.kind(), t.device()))?;
            nccl.reduce_scatter_sum(&t.f_contiguous()?, &mut out)?;
            return Ok(out);
        }
        let mut sum = t.f_contiguous()?.f_detach_copy()?;
        self.all_reduce_sum(&mut sum)?;
        // Its own storage, so the whole sum is freed here.
        Ok(sum.f_narrow(0, self.rank as i64 * per, per)?.f_detach_copy()?)
    }

    /// Every rank's `t` (one shape and kind everywhere, on this rank's device or the host), concatenated
    /// along a new first axis in rank order: [world_size, ...t.size()]. Data movement only, so any dtype
    /// travels (as bytes): ZeRO-3 gathers a layer's bf16 weights this way.
    pub fn all_gather(&self, t: &Tensor) -> Result<Tensor> {
        let mut shape = vec![self.world_size as i64];
        shape.extend(t.size());
        let t = t.f_contiguous()?;
        match &self.transport {
            Transport::Single => Ok(t.f_view(shape.as_slice())?),
            Transport::Tcp { nccl: Some(nccl), .. } if t.device() != Device::Cpu => Self::nccl_gather(nccl, &t, &shape, self.world_size),
            Transport::Tcp { tcp, .. } => {
                let mut send = vec![0u8; t.numel() * t.kind().elt_size_in_bytes()];
                t.f_copy_data_u8(&mut send, t.numel())?;
                Ok(Tensor::f_from_data_size(&tcp.all_gather_bytes(&send)?, &shape, t.kind())?)
            }
            #[cfg(feature = "mpi")]
            Transport::Mpi(m) => Self::mpi_gather(m, &t, &shape),
            #[cfg(feature = "mpi")]
            Transport::Nccl { mpi, .. } if t.device() == Device::Cpu => Self::mpi_gather(mpi, &t, &shape),
            #[cfg(feature = "mpi")]
            Transport::Nccl { nccl, .. } => Self::nccl_gather(nccl, &t, &shape, self.world_size),
            Transport::NcclOnly(_) if t.device() == Device::Cpu => {
                self.nccl_only_cpu("all-gather")?;
                Ok(t.f_view(shape.as_slice())?)
            }
            Transport::NcclOnly(nccl) => Self::nccl_gather(nccl, &t, &shape, self.world_size),
        }
    }

    fn nccl_gather(nccl: &crate::nccl::NcclGroup, t: &Tensor, shape: &[i64], world_size: usize) -> Result<Tensor> {
        let bytes = t.f_view_dtype(tch::Kind::Uint8)?.f_reshape([-1])?;
        let mut out = Tensor::f_empty([bytes.numel() as i64 * world_size as i64], (tch::Kind::Uint8, t.device()))?;
        nccl.all_gather_bytes(&bytes, &mut out)?;
        Ok(out.f_view_dtype(t.kind())?.f_view(shape)?)
    }

    #[cfg(feature = "mpi")]
    fn mpi_gather(m: &crate::mpi::MpiGroup, t: &Tensor, shape: &[i64]) -> Result<Tensor> {
        let n = t.numel() * t.kind().elt_size_in_bytes();
        let mut send = vec![0u8; n];
        t.f_copy_data_u8(&mut send, t.numel())?;
        let all = m.all_gather_bytes(&send);
        Ok(Tensor::f_from_data_size(&all, shape, t.kind())?)
    }

    /// Sum a few numbers over all ranks (token counts, loss parts for the log).
    pub fn all_reduce_f64(&self, v: &[f64]) -> Result<Vec<f64>> {
        match &self.transport {
            Transport::Single => Ok(v.to_vec()),
            Transport::Tcp { tcp, .. } => tcp.all_reduce_sum(v),
            Transport::NcclOnly(_) => {
                self.nccl_only_cpu("all-reduce")?;
                Ok(v.to_vec())
            }
            #[cfg(feature = "mpi")]
            Transport::Mpi(m) | Transport::Nccl { mpi: m, .. } => Ok(m.all_reduce_sum(v)),
        }
    }

    /// This rank's positions among `n` items of a global batch: every world_size-th.
    pub fn share(&self, n: usize) -> impl Iterator<Item = usize> + '_ {
        (self.rank..n).step_by(self.world_size)
    }

    pub fn is_main(&self) -> bool {
        self.rank == 0
    }
}
