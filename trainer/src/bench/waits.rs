//! Where a benchmarked training step waits, for the reports of `ogd bench distill` and `decoder`.

use std::cell::RefCell;
use std::time::Instant;

use ogd_models::layer_loop::LayerStore;
use tch::Device;

use crate::train::optim::Gated;

/// Where a step waits, read one step late (reading a timed event waits for it; by the next step
/// the last one's work is done): the compute's waits for fetched layers (the offload's copies,
/// ZeRO-3's gathers: what the prefetch did not hide), the gradient reduction (NCCL on torch's
/// stream, or the host transport), and the forward's host waits for the overlapped AdamW.
#[derive(Default)]
pub struct Waits {
    /// Per step: layer fetch, gradient reduce, AdamW wait, in seconds.
    steps: Vec<[f64; 3]>,
    ran: bool,
    pub reduce: Option<Span>,
}

impl Waits {
    /// The step that ran last is over (call before the next and after the last): read its waits,
    /// those of the layer store when the model has one.
    pub fn close_step(&mut self, store: Option<&RefCell<Gated<dyn LayerStore>>>) -> anyhow::Result<()> {
        let (fetch, adamw) = match store {
            Some(s) => {
                let mut s = s.borrow_mut();
                (s.stalled_seconds()?, std::mem::take(&mut s.waited).as_secs_f64())
            }
            None => (0.0, 0.0),
        };
        let reduce = self.reduce.take().map_or(Ok(0.0), Span::seconds)?;
        if std::mem::replace(&mut self.ran, true) {
            self.steps.push([fetch, reduce, adamw]);
        }
        Ok(())
    }

    /// The mean over the last `iters` steps (the timed ones), and as shares of the step time.
    pub fn report(&self, iters: usize, step_s: f64) -> serde_json::Value {
        let timed = &self.steps[self.steps.len().saturating_sub(iters)..];
        let mean = |k: usize| timed.iter().map(|w| w[k]).sum::<f64>() / timed.len().max(1) as f64;
        let (fetch, reduce, adamw) = (mean(0), mean(1), mean(2));
        serde_json::json!({
            "layer_fetch_s": fetch, "grad_reduce_s": reduce, "adamw_s": adamw,
            "layer_fetch_share": fetch / step_s, "grad_reduce_share": reduce / step_s, "adamw_share": adamw / step_s,
        })
    }
}

/// How long a phase held torch's stream (two timed events: the stream's time, not the host's),
/// or, for host work, the wall time.
pub enum Span {
    Stream(usize, cudarc::driver::CudaEvent, Option<cudarc::driver::CudaEvent>),
    Host(Instant, Option<f64>),
}

impl Span {
    pub fn start(dev: Device) -> anyhow::Result<Span> {
        Ok(match dev {
            Device::Cuda(d) => Span::Stream(d, timed_event(d)?, None),
            _ => Span::Host(Instant::now(), None),
        })
    }

    pub fn end(self) -> anyhow::Result<Span> {
        Ok(match self {
            Span::Stream(d, a, _) => Span::Stream(d, a, Some(timed_event(d)?)),
            Span::Host(t, _) => Span::Host(t, Some(t.elapsed().as_secs_f64())),
        })
    }

    fn seconds(self) -> anyhow::Result<f64> {
        Ok(match self {
            Span::Stream(_, a, Some(b)) => a.elapsed_ms(&b)? as f64 / 1e3,
            Span::Host(_, Some(s)) => s,
            _ => 0.0,
        })
    }
}

/// A timed event recorded on torch's stream of GPU `d`.
fn timed_event(d: usize) -> anyhow::Result<cudarc::driver::CudaEvent> {
    Ok(ogd_ops::cuda::Gpu::get(d)?.stream().record_event(Some(cudarc::driver::sys::CUevent_flags::CU_EVENT_DEFAULT))?)
}
