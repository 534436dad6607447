//! The optimizer offload's traffic with a model on a GPU. The gradients are summed on the card and
//! land in pinned host memory in one copy a step; the updated parameters go back from pinned memory
//! on a copy stream of their own, torch's stream waiting for them on an event. Copying each of the
//! model's hundreds of tensors on its own through pageable memory blocks the host on torch's stream at
//! every copy: behind the next forward (the overlapped step) each copy waits for the layers that
//! forward has queued, and the update no longer runs beside it (measured on an H200: the host
//! optimizer cost 0.29 s a step over the GPU one, of which its arithmetic was 20 ms).

use std::ops::Range;
use std::sync::Arc;

use cudarc::driver::{CudaStream, DriverError, PinnedHostSlice};
use ogd_ops::cuda::Gpu;
use tch::{Device, Kind, Tensor};

use crate::{ParallelError, Result};

fn driver(what: &'static str) -> impl Fn(DriverError) -> ParallelError {
    move |e| ParallelError::Offload(format!("{what}: {e}"))
}

/// Pinned staging of the parameters and the stream that sends them to the card; shared (shallow)
/// with the overlapped update's thread.
pub struct Uplink {
    gpu: Arc<Gpu>,
    copy: Arc<CudaStream>,
    /// One view per parameter, in its own kind, into pinned memory.
    stage: Vec<Tensor>,
}

impl Uplink {
    /// A handle on the same staging and stream, for another thread.
    pub fn share(&self) -> Uplink {
        Uplink { gpu: self.gpu.clone(), copy: self.copy.clone(), stage: self.stage.iter().map(Tensor::shallow_clone).collect() }
    }

    /// Before a step's sends: the last step's copies are done with the staging, and the copy stream
    /// follows torch's work queued so far (the backward that read the parameters).
    pub fn ready(&self) -> Result<()> {
        self.gpu.context().bind_to_thread().map_err(driver("binding the device"))?;
        self.copy.synchronize().map_err(driver("copy stream"))?;
        let queued = self.gpu.stream().record_event(None).map_err(driver("event"))?;
        self.copy.wait(&queued).map_err(driver("ordering the copy stream"))
    }

    /// Write `params[range]` (global indices `range`) from the flat f32 values `full` on the host:
    /// each converted into its staging view, copied to the card on the copy stream; torch's stream
    /// waits for the copies (an event), so work queued after this call reads the new values.
    pub fn send(&self, params: &[(Tensor, i64)], range: Range<usize>, full: &Tensor) -> Result<()> {
        if range.is_empty() {
            return Ok(());
        }
        self.gpu.context().bind_to_thread().map_err(driver("binding the device"))?;
        for i in range {
            let ((p, off), stage) = (&params[i], &self.stage[i]);
            let n = p.numel() as i64;
            tch::no_grad(|| stage.shallow_clone().f_copy_(&full.f_narrow(0, *off, n)?))?;
            let bytes = p.numel() * p.kind().elt_size_in_bytes();
            // SAFETY: the staging view is pinned, owned by the link (alive until `ready` or the
            // link's drop has synchronized the stream) and holds `bytes`; the parameter is contiguous
            // on this device (checked when the link was made) with `bytes` of storage, and nothing
            // on torch's stream touches it until the wait below.
            unsafe {
                let src = std::slice::from_raw_parts(stage.data_ptr() as *const u8, bytes);
                cudarc::driver::result::memcpy_htod_async(p.data_ptr() as u64, src, self.copy.cu_stream()).map_err(driver("copying a parameter"))?;
            }
        }
        let sent = self.copy.record_event(None).map_err(driver("event"))?;
        self.gpu.stream().wait(&sent).map_err(driver("ordering torch's stream"))
    }
}

/// The optimizer's host buffers linked to parameters on one GPU.
pub struct HostLink {
    pub up: Uplink,
    /// Gradients accumulated on the card since they last landed (flat f32, the optimizer's order).
    grad_dev: Tensor,
    pending: bool,
    /// The host gradient buffer, pinned (`numel` f32): what `land` copies into.
    pub landed: Tensor,
    /// Declared last: the views above are dropped before the memory they view.
    _pinned: PinnedHostSlice<u8>,
}

impl HostLink {
    /// A link for `params` (with their flat offsets, `numel` values in all) when they all live,
    /// contiguous, on one GPU; `None` otherwise (the CPU, or a mix), where the plain copies serve.
    pub fn new(params: &[(Tensor, i64)], numel: i64) -> Result<Option<HostLink>> {
        let Some(Device::Cuda(d)) = params.first().map(|(p, _)| p.device()) else { return Ok(None) };
        if params.iter().any(|(p, _)| p.device() != Device::Cuda(d) || !p.is_contiguous()) {
            return Ok(None);
        }
        let gpu = Gpu::get(d)?;
        // Each parameter's staging starts on a 64-byte boundary, after the f32 gradients.
        let align = |b: usize| b.div_ceil(64) * 64;
        let grad_bytes = align(numel as usize * 4);
        let mut at = Vec::with_capacity(params.len());
        let mut end = grad_bytes;
        for (p, _) in params {
            at.push(end);
            end += align(p.numel() * p.kind().elt_size_in_bytes());
        }
        // SAFETY: the gradient part is zeroed below and every staging view is written before it is read.
        let mut pinned = unsafe { gpu.context().alloc_pinned_with_flags::<u8>(end.max(1), 0) }.map_err(driver("pinned host memory"))?;
        let base = pinned.as_mut_ptr().map_err(driver("pinned host memory"))?;
        let view = |offset: usize, n: i64, kind: Kind| {
            // SAFETY: `[offset, offset + n values)` lies inside `pinned`, which outlives the view (field order).
            unsafe { Tensor::from_blob(base.add(offset) as *const u8, &[n], &[1], kind, Device::Cpu) }
        };
        let landed = view(0, numel, Kind::Float);
        let _ = landed.shallow_clone().f_zero_()?;
        let stage = params.iter().zip(&at).map(|((p, _), &o)| view(o, p.numel() as i64, p.kind())).collect();
        let copy = gpu.context().new_stream().map_err(driver("copy stream"))?;
        let grad_dev = Tensor::f_zeros([numel], (Kind::Float, Device::Cuda(d)))?;
        tracing::info!(pinned_mib = end as f64 / (1 << 20) as f64, "optimizer offload: gradients summed on the card, parameters sent from pinned memory");
        Ok(Some(HostLink { up: Uplink { gpu, copy, stage }, grad_dev, pending: false, landed, _pinned: pinned }))
    }

    /// Add one parameter's gradient (`off` in the flat order) into the card's accumulator.
    pub fn add(&mut self, off: i64, g: &Tensor) -> Result<()> {
        let n = g.numel() as i64;
        let _ = self.grad_dev.f_narrow(0, off, n)?.f_add_(&g.f_reshape([-1])?.f_to_kind(Kind::Float)?)?;
        self.pending = true;
        Ok(())
    }

    /// The L2 norm of the gradients accumulated on the card (a 0-dim f32 tensor there, queued on
    /// torch's stream), None when nothing was added since they last landed.
    pub fn norm(&self) -> Result<Option<Tensor>> {
        Ok(if self.pending { Some(self.grad_dev.f_norm()?) } else { None })
    }

    /// Copy the card's accumulated gradients into `into` (the host accumulator, zero since the last
    /// step: in this mode nothing else adds to it) and clear them; one copy, one wait on torch's stream.
    pub fn land(&mut self, into: &Tensor) -> Result<()> {
        if !self.pending {
            return Ok(());
        }
        let n = self.grad_dev.numel() as i64;
        if (into.numel() as i64) < n {
            return Err(ParallelError::Offload(format!("the host accumulator holds {} values, the card's {n}", into.numel())));
        }
        // Through the pinned buffer even when the accumulator is another (ZeRO's padded one).
        let _ = self.landed.shallow_clone().f_copy_(&self.grad_dev)?;
        if into.data_ptr() != self.landed.data_ptr() {
            let _ = into.f_narrow(0, 0, n)?.f_copy_(&self.landed)?;
        }
        let _ = self.grad_dev.f_zero_()?;
        self.pending = false;
        Ok(())
    }
}

impl Drop for HostLink {
    /// A copy may still be reading the staging when the pinned memory would be freed.
    fn drop(&mut self) {
        let _ = self.up.copy.synchronize();
    }
}
