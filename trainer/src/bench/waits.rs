//! Where a benchmarked training step waits, for the reports of `ogd bench distill` and `decoder`.

use std::cell::RefCell;
use std::time::Instant;

use anyhow::Context;
use ogd_models::layer_loop::LayerStore;
use tch::Device;

use ogd_parallel::optimizer::Gated;

/// Where each step waits: the compute's waits for fetched layers (the offload's copies, ZeRO-3's
/// gathers: what the prefetch did not hide), the gradient reduction (NCCL on torch's stream, or the
/// host transport), and the forward's host waits for the overlapped AdamW.
#[derive(Default)]
pub struct Waits {
    /// Per step: layer fetch, gradient reduce, AdamW wait, in seconds.
    steps: Vec<[f64; 3]>,
    /// The reductions of the step under way.
    reduces: Vec<Span>,
}

impl Waits {
    /// Runs one step `f` and records its waits, those of the layer store when the model has one
    /// (reading them waits for the step's timed events: the work of the step is then done).
    pub fn step(&mut self, store: Option<&RefCell<Gated<dyn LayerStore>>>, f: impl FnOnce(&mut Self) -> anyhow::Result<f64>) -> anyhow::Result<f64> {
        let loss = f(self)?;
        let (fetch, adamw) = match store {
            Some(s) => {
                let mut s = s.borrow_mut();
                (s.stalled_seconds()?, std::mem::take(&mut s.waited).as_secs_f64())
            }
            None => (0.0, 0.0),
        };
        let reduce = self.reduces.drain(..).map(Span::seconds).sum::<anyhow::Result<f64>>()?;
        self.steps.push([fetch, reduce, adamw]);
        Ok(loss)
    }

    /// `reduce()`, timed: on torch's stream of `dev`'s GPU (two timed events: the stream's time,
    /// not the host's), or the wall time when the gradients are on the host.
    pub fn reduce(&mut self, dev: Device, reduce: impl FnOnce() -> anyhow::Result<()>) -> anyhow::Result<()> {
        match dev {
            Device::Cuda(d) => {
                let start = timed_event(d)?;
                reduce()?;
                self.reduces.push(Span::Stream(start, timed_event(d)?));
            }
            _ => {
                let t = Instant::now();
                reduce()?;
                self.reduces.push(Span::Host(t.elapsed().as_secs_f64()));
            }
        }
        Ok(())
    }

    /// Adds `waits` to a step report: the mean over its last `iters` steps (the timed ones), in
    /// seconds and as shares of the report's `step_s`.
    pub fn add_to(&self, result: &mut serde_json::Value, iters: usize) -> anyhow::Result<()> {
        let timed = &self.steps[self.steps.len().saturating_sub(iters.max(1))..];
        let mean = |k: usize| timed.iter().map(|w| w[k]).sum::<f64>() / timed.len().max(1) as f64;
        let (fetch, reduce, adamw) = (mean(0), mean(1), mean(2));
        let step_s = result["step_s"].as_f64().unwrap_or(f64::NAN);
        let waits = serde_json::json!({
            "layer_fetch_s": fetch, "grad_reduce_s": reduce, "adamw_s": adamw,
            "layer_fetch_share": fetch / step_s, "grad_reduce_share": reduce / step_s, "adamw_share": adamw / step_s,
        });
        result.as_object_mut().context("the report is an object")?.insert("waits".into(), waits);
        Ok(())
    }
}

enum Span {
    Stream(cudarc::driver::CudaEvent, cudarc::driver::CudaEvent),
    Host(f64),
}

impl Span {
    fn seconds(self) -> anyhow::Result<f64> {
        Ok(match self {
            Span::Stream(a, b) => a.elapsed_ms(&b)? as f64 / 1e3,
            Span::Host(s) => s,
        })
    }
}

/// A timed event recorded on torch's stream of GPU `d`.
fn timed_event(d: usize) -> anyhow::Result<cudarc::driver::CudaEvent> {
    Ok(ogd_ops::cuda::Gpu::get(d)?.timed_event()?)
}
