//! Two device buffers that layer weights pass through on a side stream: the CPU offload's copies from
//! pinned host memory (`offload`), ZeRO-3's all-gathers on a communicator of their own (`zero3`).
//! `fill` queues layer i into its buffer on the side stream once the compute that last read that
//! buffer is done (an event recorded by `done`); `take` makes torch's stream wait for the fill (an
//! event); so the next layer's fill runs while the current layer computes, and the host never waits.
//! With `time_stalls` on, `take` brackets its wait with two timed events on torch's stream: the time
//! between them is how long the compute sat waiting for a fill that the overlap did not hide.

use std::sync::Arc;

use cudarc::driver::sys::CUevent_flags;
use cudarc::driver::{CudaEvent, CudaStream};
use ogd_ops::cuda::Gpu;
use tch::{Device, Kind, Tensor};

use crate::{ParallelError, Result};

pub(crate) fn driver(what: &'static str) -> impl Fn(cudarc::driver::DriverError) -> ParallelError {
    move |e| ParallelError::Ops(ogd_ops::OpsError::CudaUnavailable(format!("{what}: {e}")))
}

pub(crate) struct Pipeline {
    gpu: Arc<Gpu>,
    side: Arc<CudaStream>,
    buffers: [Tensor; 2],
    /// The layer each buffer holds, or is being filled with.
    holds: [Option<usize>; 2],
    /// Recorded on the side stream when a buffer's fill is queued.
    filled: [Option<CudaEvent>; 2],
    /// Recorded on torch's stream when the layer last in a buffer was released.
    freed: [Option<CudaEvent>; 2],
    /// The layer fetched last: which way the sweep runs, so which layer to fill next.
    pub(crate) last: Option<usize>,
    /// With stall timing on: a timed event pair around each wait of torch's stream for a fill.
    stalls: Option<Vec<(CudaEvent, CudaEvent)>>,
}

impl Pipeline {
    /// Two buffers of `numel` values of `kind` on GPU `ordinal`, filled on `side`. The side stream
    /// first waits for torch's work queued so far (what the fills will read was written there).
    pub(crate) fn new(ordinal: usize, side: Arc<CudaStream>, numel: i64, kind: Kind) -> Result<Pipeline> {
        let gpu = Gpu::get(ordinal)?;
        let device = Device::Cuda(ordinal);
        let buffers = [Tensor::f_empty([numel], (kind, device))?, Tensor::f_empty([numel], (kind, device))?];
        let ready = gpu.stream().record_event(None).map_err(driver("event"))?;
        side.wait(&ready).map_err(driver("ordering the side stream"))?;
        Ok(Pipeline { gpu, side, buffers, holds: [None; 2], filled: [None, None], freed: [None, None], last: None, stalls: None })
    }

    /// Queue layer `i` into buffer `slot` unless it holds it already: `fill(buffer, side stream)`
    /// queues the work on the side stream, after the compute that last read the buffer.
    pub(crate) fn fill(&mut self, i: usize, slot: usize, fill: impl FnOnce(&Tensor, &CudaStream) -> Result<()>) -> Result<()> {
        if self.holds[slot] == Some(i) {
            return Ok(());
        }
        if let Some(e) = &self.freed[slot] {
            self.side.wait(e).map_err(driver("waiting for compute"))?;
        }
        self.gpu.context().bind_to_thread().map_err(driver("binding the device"))?;
        fill(&self.buffers[slot], &self.side)?;
        self.filled[slot] = Some(self.side.record_event(None).map_err(driver("event"))?);
        self.holds[slot] = Some(i);
        Ok(())
    }

    /// Buffer `slot` for torch's stream, which waits for its fill first.
    pub(crate) fn take(&mut self, slot: usize) -> Result<Tensor> {
        if let Some(e) = &self.filled[slot] {
            let torch = self.gpu.stream();
            let timed = || torch.record_event(Some(CUevent_flags::CU_EVENT_DEFAULT)).map_err(driver("timed event"));
            let before = self.stalls.is_some().then(timed).transpose()?;
            torch.wait(e).map_err(driver("waiting for the fill"))?;
            if let (Some(b), Some(v)) = (before, self.stalls.as_mut()) {
                v.push((b, timed()?));
            }
        }
        Ok(self.buffers[slot].shallow_clone())
    }

    /// Start timing how long torch's stream waits for fills (`stalled_seconds` reads it).
    pub(crate) fn time_stalls(&mut self) {
        self.stalls.get_or_insert_with(Vec::new);
    }

    /// Seconds torch's stream waited for fills since the last call (waits for the timed events:
    /// call it after the work whose stalls it counts).
    pub(crate) fn stalled_seconds(&mut self) -> Result<f64> {
        let Some(v) = self.stalls.as_mut() else { return Ok(0.0) };
        let mut ms = 0.0;
        for (a, b) in v.drain(..) {
            ms += a.elapsed_ms(&b).map_err(driver("reading a timed event"))? as f64;
        }
        Ok(ms / 1e3)
    }

    /// The layer in buffer `slot` is released: it may be refilled once the compute queued so far is done.
    pub(crate) fn done(&mut self, slot: usize) -> Result<()> {
        self.freed[slot] = Some(self.gpu.stream().record_event(None).map_err(driver("event"))?);
        Ok(())
    }

    /// Wait for every fill, and forget what the buffers hold (their layers' slots are about to change).
    pub(crate) fn forget(&mut self) -> Result<()> {
        self.side.synchronize().map_err(driver("side stream"))?;
        self.holds = [None; 2];
        Ok(())
    }
}

impl Drop for Pipeline {
    /// A fill may still be writing into a buffer that the allocator would hand out again.
    fn drop(&mut self) {
        let _ = self.side.synchronize();
    }
}

/// The layer a sweep fetches after `i` of `n`, given the one fetched before: up after the layer
/// below (or from the bottom), down after the layer above or when turning at the top (the
/// checkpointed forward ends where the backward starts).
pub(crate) fn next_layer(last: Option<usize>, i: usize, n: usize) -> Option<usize> {
    let down = last != i.checked_sub(1) && (last == Some(i + 1) || i + 1 == n);
    if down {
        i.checked_sub(1)
    } else {
        Some(i + 1).filter(|&j| j < n)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The prefetch follows the layer loop: up through forward, down through the backward that
    /// starts at the top, up again for the next step's forward.
    #[test]
    fn the_prefetch_follows_the_sweep() {
        let (n, mut last, mut order) = (4, None, Vec::new());
        for i in [0, 1, 2, 3, 3, 2, 1, 0, 0, 1] {
            order.push(next_layer(last, i, n));
            last = Some(i);
        }
        assert_eq!(order, [Some(1), Some(2), Some(3), None, Some(2), Some(1), Some(0), None, Some(1), Some(2)]);
        assert_eq!(next_layer(None, 0, 1), None);
    }
}
