//! AdamW over one flat f32 buffer of all trainable parameters (DeepSpeed's flat partitions): the
//! master weights, the moments and the accumulated gradients are each one tensor, so a step is a
//! handful of kernels whatever the number of LoRA matrices, and ZeRO shards the buffers by slicing
//! them. The model keeps its own (bf16 or f32) parameters; they are written back after each step.
//!
//! ZeRO stage 1 and up ([`FlatAdamW::partition`]; [`crate::plan::Plan::optimizer`] builds it): each rank keeps the master weights and moments of
//! its 1/N of the flat buffer only and updates that slice; the updated slices are all-gathered into
//! the model's parameters. Stage 2 and up reduce-scatter the gradients (each rank receives the sum of
//! its slice) instead of all-reducing them. Checkpoints hold the whole state (gathered), so a run
//! resumes on any number of ranks at any stage.
//!
//! Overlapped step ([`FlatAdamW::pipeline`]): with the buffers on the host and unpartitioned, `step`
//! hands the update to a thread that steps layer by layer in the order the next forward uses the
//! parameters, writing each layer's back and then opening its [`UpdateGate`]; the layer loop's
//! fetch of layer i waits on the gate, so the next forward starts while later layers update. The
//! math is the synchronous step's (every parameter is updated before its first use), bit for bit.
//!
//! Optimizer offload with the model on a GPU: the gradients and the updated parameters cross through
//! pinned memory in bulk, on a copy stream of their own (`host_link`), never tensor by tensor.

use std::path::Path;
use std::rc::Rc;
use std::sync::{Arc, Condvar, Mutex};

use ogd_checkpoints::safetensors::{save, Checkpoint};
use ogd_models::layer_loop::LayerStore;
use tch::{Device, Kind, Tensor};

use crate::data_parallel::DataParallel;
use crate::host_link::HostLink;
use crate::stage::ZeroStage;
use crate::{ParallelError, Result};

/// AdamW's settings apart from the learning rate (which the schedule gives each step).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AdamWConfig {
    pub betas: [f64; 2],
    pub eps: f64,
    pub weight_decay: f64,
    /// Clip the global gradient norm to this; none to disable.
    pub grad_clip: Option<f64>,
}

fn bad(message: String) -> ParallelError {
    ParallelError::Optimizer(message)
}

/// This rank's part of the flat buffers (ZeRO stage 1 and up): `[start, start + len)` of the buffer
/// padded to `len` x ranks.
struct Partition {
    dp: Rc<DataParallel>,
    start: i64,
    len: i64,
    /// Stage 2 and up: gradients reduce-scattered rather than all-reduced.
    reduce_scatter: bool,
}

/// How far an overlapped optimizer step has written the parameters back; a layer's fetch waits on it.
#[derive(Default)]
pub struct UpdateGate {
    state: Mutex<GateState>,
    moved: Condvar,
}

#[derive(Default)]
struct GateState {
    pending: bool,
    /// Layers below this one hold the update.
    ready: usize,
}

impl UpdateGate {
    /// Block until layer `i`'s trainable parameters hold the last step's update (at once when no
    /// update is in flight); how long it blocked.
    pub fn wait(&self, i: usize) -> std::time::Duration {
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        if !(s.pending && s.ready <= i) {
            return std::time::Duration::ZERO;
        }
        let t = std::time::Instant::now();
        while s.pending && s.ready <= i {
            s = self.moved.wait(s).unwrap_or_else(|e| e.into_inner());
        }
        t.elapsed()
    }

    fn set(&self, pending: bool, ready: usize) {
        let mut s = self.state.lock().unwrap_or_else(|e| e.into_inner());
        *s = GateState { pending, ready };
        self.moved.notify_all();
    }
}

/// A layer store whose fetch of layer i first waits for layer i's update ([`UpdateGate::wait`]).
pub struct Gated<S: ?Sized> {
    pub gate: Arc<UpdateGate>,
    /// Host time fetches spent waiting on the gate: the part of the update the forward did not hide.
    pub waited: std::time::Duration,
    pub inner: Box<S>,
}

impl<S: LayerStore + ?Sized> LayerStore for Gated<S> {
    fn fetch(&mut self, i: usize) -> ogd_models::Result<()> {
        self.waited += self.gate.wait(i);
        self.inner.fetch(i)
    }
    fn release(&mut self, i: usize) -> ogd_models::Result<()> {
        self.inner.release(i)
    }
    fn collective(&self) -> bool {
        self.inner.collective()
    }
    fn keep_resident(&mut self, bytes: u64) -> ogd_models::Result<usize> {
        self.inner.keep_resident(bytes)
    }
    fn streamed_bytes_per_pass(&self) -> u64 {
        self.inner.streamed_bytes_per_pass()
    }
    fn time_stalls(&mut self) {
        self.inner.time_stalls()
    }
    fn stalled_seconds(&mut self) -> ogd_models::Result<f64> {
        self.inner.stalled_seconds()
    }
}

/// Opens the gate when the update thread ends, however it ends (an error or a panic included), so a
/// waiting forward never hangs; the error comes out of [`FlatAdamW::finish`].
struct OpenOnDrop(Arc<UpdateGate>);

impl Drop for OpenOnDrop {
    fn drop(&mut self) {
        self.0.set(false, usize::MAX);
    }
}

/// [`FlatAdamW::pipeline`]'s plan: the gate, and where each layer's parameters end in the flat buffer.
struct Pipeline {
    gate: Arc<UpdateGate>,
    ends: Vec<i64>,
}

pub struct FlatAdamW {
    /// The model's trainable tensors (handles), with their offsets in the flat buffers.
    params: Vec<(Tensor, i64)>,
    names: Vec<String>,
    /// Trainable values in all.
    numel: i64,
    /// Master weights and moments: all `numel` of them, or this rank's slice when partitioned.
    master: Tensor,
    m: Tensor,
    v: Tensor,
    /// The gradient accumulator over the whole (padded) flat buffer.
    grad: Tensor,
    /// The summed gradient of this rank's slice (partitioned), between `reduce_gradients` and `step`.
    grad_part: Option<Tensor>,
    partition: Option<Partition>,
    /// Values per reduction call ([`FlatAdamW::reduce_in_buckets`]).
    bucket: i64,
    pub steps: i64,
    cfg: AdamWConfig,
    pipeline: Option<Pipeline>,
    /// The overlapped update in flight; it returns its host seconds.
    pending: Option<std::thread::JoinHandle<Result<f64>>>,
    /// Threads of the host update (the one-pass kernel); none: torch's intra-op thread count.
    host_threads: Option<usize>,
    /// Gradient clipping's factor for the next step, folded into AdamW's read of the gradient (no
    /// pass of its own over a host buffer); 1 when not clipping.
    clip_scale: f64,
    /// The summed gradient's norm, taken on the card before it landed (one rank, optimizer offload):
    /// `clip` then reads no host buffer.
    landed_norm: Option<f64>,
    /// Host seconds of the last host update (AdamW over the host buffers and the parameters'
    /// write-back), overlapped or not; what a bench reports beside the step.
    pub last_host_update_s: Option<f64>,
    /// Host buffers for a model on a GPU (optimizer offload): gradients summed on the card and
    /// landed in pinned memory, parameters sent back from pinned memory (`host_link`). Last: the
    /// pinned memory outlives the views of it above.
    link: Option<HostLink>,
    /// Pinned host memory for [`FlatAdamW::snapshot`] of a state on a GPU ([3, numel]: master, m, v),
    /// reused while no snapshot still holds it (its lease's count), so a checkpoint's host copy runs
    /// at the link's rate instead of pageable memory's.
    staging: Option<(Tensor, Arc<()>)>,
}

impl FlatAdamW {
    pub fn new(params: Vec<(String, Tensor)>, cfg: &AdamWConfig, device: Device) -> Result<FlatAdamW> {
        if params.is_empty() {
            return Err(bad("nothing to train: no trainable parameters".into()));
        }
        let mut offset = 0;
        let mut with_offsets = Vec::with_capacity(params.len());
        let mut pieces = Vec::with_capacity(params.len());
        let mut names = Vec::with_capacity(params.len());
        for (name, t) in params {
            pieces.push(t.detach().to_kind(Kind::Float).to_device(device).reshape([-1]));
            let n = t.numel() as i64;
            with_offsets.push((t, offset));
            names.push(name);
            offset += n;
        }
        let master = Tensor::cat(&pieces, 0);
        let zeros = || Tensor::zeros([offset], (Kind::Float, device));
        let link = if device == Device::Cpu { HostLink::new(&with_offsets, offset)? } else { None };
        Ok(FlatAdamW {
            numel: offset,
            m: zeros(),
            v: zeros(),
            grad: link.as_ref().map_or_else(zeros, |l| l.landed.shallow_clone()),
            params: with_offsets,
            names,
            grad_part: None,
            master,
            partition: None,
            bucket: i64::MAX,
            steps: 0,
            cfg: *cfg,
            pipeline: None,
            pending: None,
            host_threads: None,
            clip_scale: 1.0,
            landed_norm: None,
            last_host_update_s: None,
            link,
            staging: None,
        })
    }

    /// Overlap each host step with the next forward: `first_use(name)` is the layer (of `layers`)
    /// whose fetch first needs the parameter (`layers` or more: after the last layer; the rest
    /// belongs to the last layer's group). Returns false, and steps synchronously, when the flat
    /// order is not the order of use. It takes effect while the buffers are on the host and not
    /// partitioned (ZeRO stage 0; optimizer offload or a CPU run).
    pub fn pipeline(&mut self, gate: Arc<UpdateGate>, layers: usize, first_use: impl Fn(&str) -> usize) -> bool {
        if layers == 0 {
            return false;
        }
        let groups: Vec<usize> = self.names.iter().map(|n| first_use(n).min(layers - 1)).collect();
        if groups.windows(2).any(|w| w[1] < w[0]) {
            tracing::info!("the trainable tensors are not in layer order: AdamW steps before the next forward");
            return false;
        }
        let mut ends = vec![self.numel; layers];
        let mut k = 0;
        let mut end = 0;
        for (g, e) in ends.iter_mut().enumerate().take(layers - 1) {
            while k < groups.len() && groups[k] <= g {
                end = self.params[k].1 + self.params[k].0.numel() as i64;
                k += 1;
            }
            *e = end;
        }
        self.pipeline = Some(Pipeline { gate, ends });
        true
    }

    /// Threads for the host update (optimizer offload): fewer than the cores leave some to the
    /// thread that launches the overlapped forward's kernels. None: torch's intra-op count.
    pub fn set_host_threads(&mut self, threads: Option<usize>) {
        self.host_threads = threads.map(|t| t.max(1));
    }

    /// Where the overlapped update of each layer ends in the flat buffer (layer i's gate opens once
    /// values `[0, ends[i])` hold the update); None without [`FlatAdamW::pipeline`].
    pub fn pipeline_ends(&self) -> Option<&[i64]> {
        self.pipeline.as_ref().map(|p| p.ends.as_slice())
    }

    /// Whether `step` runs behind the next forward: a pipeline set, the buffers on the host and not
    /// partitioned.
    pub fn overlaps(&self) -> bool {
        self.pipeline.is_some() && self.master.device() == Device::Cpu && self.partition.is_none()
    }

    /// Wait for the overlapped update in flight, if any; its error, if it failed.
    pub fn finish(&mut self) -> Result<()> {
        match self.pending.take() {
            Some(h) => {
                self.last_host_update_s = Some(h.join().map_err(|_| bad("the overlapped AdamW step panicked".into()))??);
                Ok(())
            }
            None => Ok(()),
        }
    }

    pub fn numel(&self) -> i64 {
        self.numel
    }

    /// Reduce the gradients `values` at a time (`zero_optimization.reduce_bucket_size`); the sums are
    /// the same as in one call.
    pub fn reduce_in_buckets(&mut self, values: u64) {
        self.bucket = i64::try_from(values).unwrap_or(i64::MAX).max(1);
    }

    /// ZeRO `stage` over the ranks of `dp`: from stage 1 this rank keeps and updates only its 1/N
    /// of the master weights and moments; from stage 2 the gradients are reduce-scattered. Nothing
    /// changes on one rank or at stage 0. Call before loading a checkpoint.
    pub fn partition(&mut self, dp: &Rc<DataParallel>, stage: ZeroStage) -> Result<()> {
        self.finish()?;
        let ranks = dp.world_size as i64;
        if !stage.partitions_optimizer() || ranks == 1 {
            return Ok(());
        }
        let len = (self.numel + ranks - 1) / ranks;
        let start = dp.rank as i64 * len;
        let device = self.master.device();
        let slice = |t: &Tensor| -> Result<Tensor> { Ok(pad(t, len * ranks)?.f_narrow(0, start, len)?.f_detach_copy()?) };
        self.master = slice(&self.master)?;
        self.m = slice(&self.m)?;
        self.v = slice(&self.v)?;
        self.grad = Tensor::f_zeros([len * ranks], (Kind::Float, device))?;
        self.partition = Some(Partition { dp: dp.clone(), start, len, reduce_scatter: stage.reduce_scatters() });
        tracing::info!(stage = stage.number(), ranks, values = len, of = self.numel, "optimizer state partitioned ({stage})");
        Ok(())
    }

    /// Add the parameters' gradients (from one micro-batch) into the flat f32 accumulator and clear
    /// them, so bf16 gradients never accumulate in bf16.
    pub fn accumulate(&mut self) -> Result<()> {
        self.finish()?;
        // A norm taken before these gradients no longer holds.
        self.landed_norm = None;
        for (t, off) in &mut self.params {
            let g = t.grad();
            if g.defined() {
                if let Some(link) = &mut self.link {
                    link.add(*off, &g)?;
                    t.zero_grad();
                    continue;
                }
                let n = t.numel() as i64;
                let mut slot = self.grad.narrow(0, *off, n);
                // The buffers may live on the host (optimizer offload) while the model is on the GPU.
                let _ = slot.g_add_(&g.reshape([-1]).to_kind(Kind::Float).to_device(self.grad.device()));
                t.zero_grad();
            }
        }
        Ok(())
    }

    /// Sum the accumulated gradients over the ranks of `dp`: all-reduced, or (ZeRO-2 and up)
    /// reduce-scattered so each rank receives the sum of its slice.
    pub fn reduce_gradients(&mut self, dp: &DataParallel) -> Result<()> {
        self.finish()?;
        // One rank, unpartitioned: the gradient that lands is the sum, so its norm can come from the
        // card (one reduction there, read once the landing copy has waited for it anyway).
        let norm = match &self.link {
            Some(l) if dp.world_size == 1 && self.partition.is_none() => l.norm()?,
            _ => None,
        };
        self.land()?;
        self.landed_norm = norm.map(f64::try_from).transpose()?;
        let all_reduce = |dp: &DataParallel, grad: &Tensor, bucket: i64| -> Result<()> {
            for (s, n) in spans(grad.numel() as i64, bucket) {
                dp.all_reduce_sum(&mut grad.narrow(0, s, n))?;
            }
            Ok(())
        };
        match &self.partition {
            None => all_reduce(dp, &self.grad, self.bucket)?,
            Some(p) if p.reduce_scatter => {
                // Bucket k holds the k-th piece of every rank's slice, in rank order, so each
                // reduce-scatter hands every rank the sum of its own piece.
                let ranks = p.dp.world_size as i64;
                let per = (self.bucket / ranks).max(1);
                let mine = Tensor::f_empty([p.len], (Kind::Float, self.grad.device()))?;
                for (s, n) in spans(p.len, per) {
                    let pieces: Vec<Tensor> = (0..ranks).map(|r| self.grad.narrow(0, r * p.len + s, n)).collect();
                    let staged = if n == p.len { self.grad.shallow_clone() } else { Tensor::f_cat(&pieces, 0)? };
                    mine.narrow(0, s, n).f_copy_(&p.dp.reduce_scatter_sum(&staged)?)?;
                }
                self.grad_part = Some(mine);
            }
            Some(p) => {
                all_reduce(&p.dp, &self.grad, self.bucket)?;
                self.grad_part = Some(self.grad.narrow(0, p.start, p.len));
            }
        }
        Ok(())
    }

    /// Global gradient norm before clipping (over every rank's slice when partitioned); clips the
    /// summed gradient to `grad_clip` when set.
    pub fn clip(&mut self) -> Result<f64> {
        self.finish()?;
        self.land()?;
        let norm = match (&self.partition, &self.grad_part, self.landed_norm.take()) {
            (Some(p), Some(g), _) => {
                // Each slice's norm (no temporary the size of the slice), squared and summed over ranks.
                let part = f64::try_from(g.norm())?;
                p.dp.all_reduce_f64(&[part * part])?[0].sqrt()
            }
            (_, _, Some(n)) => n,
            _ => f64::try_from(self.grad.norm()).unwrap_or(f64::NAN),
        };
        self.clip_scale = 1.0;
        if let Some(c) = self.cfg.grad_clip {
            if norm.is_finite() && norm > c {
                // Applied as AdamW reads each value: the same f32 products as scaling the buffer first.
                self.clip_scale = c / (norm + 1e-6);
            }
        }
        Ok(norm)
    }

    /// One AdamW step at `lr` (decoupled weight decay) over this rank's master weights, then write
    /// the model's parameters (all-gathered when partitioned) and zero the accumulator. Buffers on
    /// the host (optimizer offload) take the one-pass threaded host kernel; on the GPU, the tch
    /// composite (`ogd_ops::adamw`: the same formula). Pipelined (module docs), it returns once the
    /// update has started.
    pub fn step(&mut self, lr: f64) -> Result<()> {
        self.finish()?;
        self.land()?;
        if let Some(l) = &self.link {
            l.up.ready()?;
        }
        self.steps += 1;
        let [beta1, beta2] = self.cfg.betas;
        let h = ogd_ops::adamw::AdamW { lr, beta1, beta2, eps: self.cfg.eps, weight_decay: self.cfg.weight_decay, step: self.steps as i32, grad_scale: std::mem::replace(&mut self.clip_scale, 1.0) };
        let grad = match self.grad_part.take() {
            Some(g) => g,
            None => {
                if self.partition.is_some() {
                    return Err(bad("a partitioned optimizer step needs reduce_gradients first".into()));
                }
                self.grad.shallow_clone()
            }
        };
        let threads = self.host_threads.unwrap_or_else(|| tch::get_num_threads().max(1) as usize);
        let t0 = std::time::Instant::now();
        if let Some(p) = self.pipeline.as_ref().filter(|_| self.overlaps()) {
            let (gate, ends) = (p.gate.clone(), p.ends.clone());
            let [master, m, v] = [&self.master, &self.m, &self.v].map(|t| t.shallow_clone());
            let params: Vec<(Tensor, i64)> = self.params.iter().map(|(t, o)| (t.shallow_clone(), *o)).collect();
            let up = self.link.as_ref().map(|l| l.up.share());
            gate.set(true, 0);
            let open = OpenOnDrop(gate);
            // The buffers and parameters are this thread's until `finish` joins it: every other use
            // of them (accumulate, clip, step, snapshot, load) finishes first, and the model reads a
            // layer's parameters only past its gate.
            let mut grad = grad;
            let run = move || -> Result<f64> {
                let mut from = 0;
                let mut k = 0;
                for (layer, &to) in ends.iter().enumerate() {
                    if to > from {
                        let [mut p, mut mm, mut vv] = [&master, &m, &v].map(|t| t.narrow(0, from, to - from));
                        ogd_ops::adamw::step_host_tensors(&mut p, &mut mm, &mut vv, &grad.narrow(0, from, to - from), &h, threads)?;
                    }
                    let first = k;
                    while k < params.len() && params[k].1 < to {
                        k += 1;
                    }
                    match &up {
                        Some(up) => up.send(&params, first..k, &master)?,
                        None => write_params(&params[first..k], &master),
                    }
                    open.0.set(true, layer + 1);
                    from = to;
                }
                let _ = grad.zero_();
                Ok(t0.elapsed().as_secs_f64())
            };
            self.pending = Some(std::thread::Builder::new().name("adamw".into()).spawn(run).map_err(|e| bad(format!("starting the AdamW thread: {e}")))?);
            return Ok(());
        }
        let host = self.master.device() == Device::Cpu;
        if host {
            ogd_ops::adamw::step_host_tensors(&mut self.master, &mut self.m, &mut self.v, &grad, &h, threads)?;
        } else {
            // On the card the accumulator is scaled in place (the composite's folded factor would
            // take a temporary of its size); it is cleared below anyway.
            if h.grad_scale != 1.0 {
                let _ = grad.shallow_clone().f_mul_scalar_(h.grad_scale)?;
            }
            ogd_ops::adamw::step_composite(&mut self.master, &mut self.m, &mut self.v, &grad, &ogd_ops::adamw::AdamW { grad_scale: 1.0, ..h })?;
        }
        drop(grad);
        let _ = self.grad.zero_();
        let full = self.whole(&self.master)?;
        self.write_back(&full)?;
        if host {
            self.last_host_update_s = Some(t0.elapsed().as_secs_f64());
        }
        Ok(())
    }

    /// Write the flat master values `full` into the model's parameters: through the pinned link
    /// when there is one, else tensor by tensor.
    fn write_back(&self, full: &Tensor) -> Result<()> {
        match &self.link {
            Some(l) => {
                l.up.ready()?;
                Ok(l.up.send(&self.params, 0..self.params.len(), full)?)
            }
            None => {
                write_params(&self.params, full);
                Ok(())
            }
        }
    }

    /// Bring gradients summed on the card (optimizer offload) into the host accumulator.
    fn land(&mut self) -> Result<()> {
        match &mut self.link {
            Some(l) => Ok(l.land(&self.grad)?),
            None => Ok(()),
        }
    }

    /// All `numel` values of a partitioned buffer (an all-gather: every rank calls it), or the buffer.
    fn whole(&self, t: &Tensor) -> Result<Tensor> {
        Ok(match &self.partition {
            Some(p) => p.dp.all_gather(t)?.f_reshape([-1])?.f_narrow(0, 0, self.numel)?,
            None => t.shallow_clone(),
        })
    }

    /// Host copies of the master weights and moments, for a checkpoint written while training goes
    /// on. Partitioned, the slices are gathered: every rank must call it, and only `keep` ranks
    /// (rank 0) get it; unpartitioned, only those ranks copy anything.
    pub fn snapshot(&mut self, keep: bool) -> Result<Option<OptimizerSnapshot>> {
        self.finish()?;
        if self.partition.is_none() && !keep {
            return Ok(None);
        }
        let whole = [self.whole(&self.master)?, self.whole(&self.m)?, self.whole(&self.v)?];
        if !keep {
            return Ok(None);
        }
        let dev = whole[0].device();
        if dev == Device::Cpu {
            let [master, m, v] = whole.map(|t| t.copy());
            return Ok(Some(OptimizerSnapshot { master, m, v, steps: self.steps, _lease: None }));
        }
        let free = matches!(&self.staging, Some((_, lease)) if Arc::strong_count(lease) == 1);
        if !free {
            let buf = Tensor::f_empty([3, self.numel], (Kind::Float, Device::Cpu))?.f_pin_memory(dev)?;
            self.staging = Some((buf, Arc::new(())));
        }
        let (buf, lease) = self.staging.as_ref().expect("staging set above");
        for (k, t) in whole.iter().enumerate() {
            buf.get(k as i64).f_copy_(t)?;
        }
        let [master, m, v] = [0, 1, 2].map(|k| buf.get(k));
        Ok(Some(OptimizerSnapshot { master, m, v, steps: self.steps, _lease: Some(lease.clone()) }))
    }

    /// Load the whole state (of any rank count and stage) and keep this rank's slice of it.
    pub fn load(&mut self, path: &Path) -> Result<()> {
        self.finish()?;
        let c = Checkpoint::open(path)?;
        let dev = self.master.device();
        let mut whole = Vec::with_capacity(3);
        for name in ["master", "exp_avg", "exp_avg_sq"] {
            let t = c.load(name, Kind::Float, dev)?;
            if t.size() != [self.numel] {
                return Err(bad(format!("{}: `{name}` has {:?} values, this run trains [{}]: the checkpoint is of another model or LoRA setup", path.display(), t.size(), self.numel)));
            }
            whole.push(t);
        }
        self.steps = i64::try_from(c.load("steps", Kind::Int64, Device::Cpu)?.get(0))?;
        self.write_back(&whole[0])?;
        let part = self.partition.as_ref().map(|p| (p.start, p.len, p.dp.world_size as i64));
        let mut it = whole.into_iter().map(|t| -> Result<Tensor> {
            Ok(match part {
                Some((start, len, ranks)) => pad(&t, len * ranks)?.f_narrow(0, start, len)?.f_detach_copy()?,
                None => t,
            })
        });
        (self.master, self.m, self.v) = (it.next().unwrap()?, it.next().unwrap()?, it.next().unwrap()?);
        Ok(())
    }
}

impl Drop for FlatAdamW {
    fn drop(&mut self) {
        let _ = self.finish();
    }
}

/// Write the flat master values `full` into the model's parameters (in their kind and device).
fn write_params(params: &[(Tensor, i64)], full: &Tensor) {
    tch::no_grad(|| {
        for (p, off) in params {
            let n = p.numel() as i64;
            let _ = p.shallow_clone().copy_(&full.narrow(0, *off, n).view(p.size().as_slice()).to_kind(p.kind()).to_device(p.device()));
        }
    });
}

/// `[start, start + len)` pieces of `n` values, `bucket` at a time.
fn spans(n: i64, bucket: i64) -> impl Iterator<Item = (i64, i64)> {
    (0..n).step_by(bucket.max(1) as usize).map(move |s| (s, bucket.min(n - s)))
}

/// `t` (1-D) with zeros appended up to `len` values.
fn pad(t: &Tensor, len: i64) -> Result<Tensor> {
    let n = t.size()[0];
    Ok(if len > n { Tensor::f_cat(&[t.shallow_clone(), Tensor::f_zeros([len - n], (t.kind(), t.device()))?], 0)? } else { t.shallow_clone() })
}

/// What [`FlatAdamW::snapshot`] took: owned host tensors, safe to write from another thread.
pub struct OptimizerSnapshot {
    master: Tensor,
    m: Tensor,
    v: Tensor,
    steps: i64,
    /// Held while these are views of the optimizer's pinned staging memory: the next snapshot takes
    /// fresh memory instead of overwriting a state not yet written.
    _lease: Option<Arc<()>>,
}

impl OptimizerSnapshot {
    /// The state as `FlatAdamW::load` reads it.
    pub fn save(&self, path: &Path) -> Result<()> {
        let steps = Tensor::from_slice(&[self.steps]);
        save(path, &[("master", &self.master), ("exp_avg", &self.m), ("exp_avg_sq", &self.v), ("steps", &steps)], None)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against AdamW written out per element (PyTorch's formulation).
    #[test]
    fn adamw_matches_the_formula() {
        let cfg = AdamWConfig { betas: [0.9, 0.99], eps: 1e-8, weight_decay: 0.01, grad_clip: None };
        let p = Tensor::from_slice(&[1.0f32, -2.0, 0.5]).set_requires_grad(true);
        let mut opt = FlatAdamW::new(vec![("p".into(), p.shallow_clone())], &cfg, Device::Cpu).unwrap();
        let (mut x, mut m, mut v) = ([1.0f64, -2.0, 0.5], [0.0f64; 3], [0.0f64; 3]);
        for t in 1..=3 {
            let loss = (&p * &p * Tensor::from_slice(&[1.0f32, 2.0, 3.0])).sum(Kind::Float);
            loss.backward();
            opt.accumulate().unwrap();
            opt.step(0.1).unwrap();
            for i in 0..3 {
                let g = 2.0 * x[i] * (i + 1) as f64;
                m[i] = 0.9 * m[i] + 0.1 * g;
                v[i] = 0.99 * v[i] + 0.01 * g * g;
                x[i] *= 1.0 - 0.1 * 0.01;
                let (mh, vh) = (m[i] / (1.0 - 0.9f64.powi(t)), v[i] / (1.0 - 0.99f64.powi(t)));
                x[i] -= 0.1 * mh / (vh.sqrt() + 1e-8);
            }
        }
        let got: Vec<f32> = Vec::try_from(&p).unwrap();
        for i in 0..3 {
            assert!((got[i] as f64 - x[i]).abs() < 1e-5, "{i}: {} vs {}", got[i], x[i]);
        }
    }

    /// ZeRO-1 and ZeRO-2 over 2 ranks (threads joined by the TCP group) step as one whole
    /// optimizer over the summed gradients, bit for bit; with clipping, the norm over the slices is
    /// the whole norm; the gathered state, loaded on one rank, continues the same.
    #[test]
    fn partitioned_steps_equal_the_whole_optimizer() {
        use crate::{Launcher, World};
        // 7 + 5 + 1 = 13 values: odd, so the last slice is padded. Gradients are multiples of 1/8
        // (their sums exact in any order); rank r's at step t is c(r, t).
        const SHAPES: [usize; 3] = [7, 5, 1];
        let c = |r: usize, t: usize, k: usize| ((((k * 7 + r * 3 + t * 5) % 11) as f32) - 5.0) / 8.0;
        let fresh = || -> Vec<(String, Tensor)> {
            let mut k = 0;
            SHAPES.iter().enumerate().map(|(i, &n)| {
                let v: Vec<f32> = (k..k + n).map(|j| 0.1 * j as f32 - 0.4).collect();
                k += n;
                (format!("p{i}"), Tensor::from_slice(&v).set_requires_grad(true))
            }).collect()
        };
        // Set the gradients to `g` (13 values over the three parameters) and accumulate them.
        let feed = |opt: &mut FlatAdamW, params: &[(String, Tensor)], g: &dyn Fn(usize) -> f32| {
            let mut k = 0;
            for (_, p) in params {
                let n = p.numel();
                let w = Tensor::from_slice(&(k..k + n).map(g).collect::<Vec<_>>());
                (p * w).sum(Kind::Float).backward();
                k += n;
            }
            opt.accumulate().unwrap();
        };
        let handles = |params: &[(String, Tensor)]| -> Vec<(String, Tensor)> { params.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect() };
        let values = |params: &[(String, Tensor)]| -> Vec<f32> { params.iter().flat_map(|(_, p)| Vec::<f32>::try_from(p).unwrap()).collect() };
        // Buckets (values per reduction call) smaller than the buffer give the same sums.
        for (stage, clip, bucket) in [(1u8, None, None), (2, None, None), (2, Some(0.5), None), (0, None, Some(4)), (1, None, Some(3)), (2, None, Some(3)), (2, None, Some(1))] {
            let cfg = AdamWConfig { betas: [0.9, 0.99], eps: 1e-8, weight_decay: 0.01, grad_clip: clip };
            // The whole optimizer, fed the sum of both ranks' gradients.
            let whole = fresh();
            let mut reference = FlatAdamW::new(handles(&whole), &cfg, Device::Cpu).unwrap();
            let single = Rc::new(DataParallel::new(&World::single(), Device::Cpu, std::time::Duration::from_secs(5)).unwrap());
            let mut norms = Vec::new();
            for t in 0..3 {
                feed(&mut reference, &whole, &|k| c(0, t, k) + c(1, t, k));
                reference.reduce_gradients(&single).unwrap();
                norms.push(reference.clip().unwrap());
                reference.step(0.05).unwrap();
            }
            let port = std::net::TcpListener::bind("127.0.0.1:0").unwrap().local_addr().unwrap().port();
            let ranks: Vec<_> = (0..2)
                .map(|rank| {
                    let cfg = cfg;
                    std::thread::spawn(move || {
                        let world = World { rank, world_size: 2, local_rank: rank, local_world_size: 2, node_rank: 0, launcher: Launcher::Torchrun };
                        let dp = Rc::new(DataParallel::over_tcp(&world, "127.0.0.1", port, Device::Cpu, std::time::Duration::from_secs(20)).unwrap());
                        let params = fresh();
                        let mut opt = FlatAdamW::new(handles(&params), &cfg, Device::Cpu).unwrap();
                        if let Some(b) = bucket {
                            opt.reduce_in_buckets(b);
                        }
                        opt.partition(&dp, crate::stage::ZeroStage::from_number(stage).unwrap()).unwrap();
                        assert_eq!(opt.master.numel(), if stage > 0 { 7 } else { 13 }, "half of 13, rounded up");
                        let mut norms = Vec::new();
                        for t in 0..3 {
                            feed(&mut opt, &params, &|k| c(rank, t, k));
                            opt.reduce_gradients(&dp).unwrap();
                            norms.push(opt.clip().unwrap());
                            opt.step(0.05).unwrap();
                        }
                        let snap = opt.snapshot(rank == 0).unwrap();
                        (values(&params), norms, snap.map(|s| (s.master, s.m, s.v, s.steps)))
                    })
                })
                .collect::<Vec<_>>()
                .into_iter()
                .map(|h| h.join().unwrap())
                .collect();
            let want = values(&whole);
            for (rank, (got, n, _)) in ranks.iter().enumerate() {
                if clip.is_none() {
                    assert_eq!(got, &want, "ZeRO-{stage} rank {rank}, buckets of {bucket:?}");
                } else {
                    // The norm over slices rounds otherwise than the whole one, so the clip factor
                    // may differ in its last bits.
                    let gap = got.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                    assert!(gap < 1e-6, "ZeRO-{stage} rank {rank}, clipped: {gap:.2e} from the whole optimizer");
                }
                for (a, b) in n.iter().zip(&norms) {
                    assert!((a - b).abs() <= 1e-6 * b, "ZeRO-{stage} norm {a} vs {b}");
                }
            }
            // The gathered state is the whole optimizer's; saved and loaded unpartitioned, it steps on.
            let (master, m, v, steps) = ranks[0].2.as_ref().unwrap();
            let close = |a: &Tensor, b: &Tensor| if clip.is_none() { a.equal(b) } else { a.allclose(b, 1e-5, 1e-7, false) };
            assert!(close(master, &reference.master) && close(m, &reference.m) && close(v, &reference.v) && *steps == 3);
            let dir = std::env::temp_dir().join(format!("ogd-zero-opt-{}-{stage}-{}", std::process::id(), clip.is_some()));
            std::fs::create_dir_all(&dir).unwrap();
            let path = dir.join("optimizer.safetensors");
            OptimizerSnapshot { master: master.copy(), m: m.copy(), v: v.copy(), steps: *steps, _lease: None }.save(&path).unwrap();
            let resumed = fresh();
            let mut again = FlatAdamW::new(handles(&resumed), &cfg, Device::Cpu).unwrap();
            again.load(&path).unwrap();
            assert_eq!(values(&resumed), ranks[0].0, "loaded: the parameters the ranks ended with");
            for (o, p) in [(&mut again, &resumed), (&mut reference, &whole)] {
                feed(o, p, &|k| c(0, 3, k));
                o.reduce_gradients(&single).unwrap();
                o.clip().unwrap();
                o.step(0.05).unwrap();
            }
            let gap = values(&resumed).iter().zip(values(&whole)).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            assert!(if clip.is_none() { gap == 0.0 } else { gap < 1e-6 }, "ZeRO-{stage}: the resumed step is {gap:.2e} from the whole optimizer's");
            let _ = std::fs::remove_dir_all(&dir);
        }
    }

    /// The overlapped step (four layers of two tensors, and a tail used after them): a layer read
    /// once its gate opens holds what the synchronous step gives, bit for bit, over steps with
    /// clipping; the order check refuses a tensor used first but stored last.
    #[test]
    fn the_overlapped_step_equals_the_synchronous_one() {
        let cfg = AdamWConfig { betas: [0.9, 0.99], eps: 1e-8, weight_decay: 0.01, grad_clip: Some(1.0) };
        let fresh = || -> Vec<(String, Tensor)> {
            let mut v = Vec::new();
            for l in 0..4u64 {
                for (j, n) in [(0u64, 300_001i64), (1, 17)] {
                    let t = ogd_ops::rng::normal(ogd_ops::rng::Key::new(l * 2 + j), &[n], Kind::Float, Device::Cpu).unwrap();
                    v.push((format!("layers.{l}.w{j}"), t.set_requires_grad(true)));
                }
            }
            v.push(("projection.weight".into(), Tensor::from_slice(&[0.5f32, -0.25, 2.0]).set_requires_grad(true)));
            v
        };
        let handles = |params: &[(String, Tensor)]| -> Vec<(String, Tensor)> { params.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect() };
        let first_use = |name: &str| name.strip_prefix("layers.").and_then(|r| r.split('.').next()).and_then(|i| i.parse().ok()).unwrap_or(usize::MAX);
        let feed = |opt: &mut FlatAdamW, params: &[(String, Tensor)], t: u64| {
            for (k, (_, p)) in params.iter().enumerate() {
                let w = ogd_ops::rng::normal(ogd_ops::rng::Key::new(100 + t).fold(k as u64), &[p.numel() as i64], Kind::Float, Device::Cpu).unwrap();
                (p * w).sum(Kind::Float).backward();
            }
            opt.accumulate().unwrap();
            opt.clip().unwrap();
        };
        let (sync, piped) = (fresh(), fresh());
        let mut reference = FlatAdamW::new(handles(&sync), &cfg, Device::Cpu).unwrap();
        let mut opt = FlatAdamW::new(handles(&piped), &cfg, Device::Cpu).unwrap();
        let gate = Arc::new(UpdateGate::default());
        assert!(opt.pipeline(gate.clone(), 4, first_use));
        assert_eq!(opt.pipeline.as_ref().unwrap().ends, vec![300_018, 600_036, 900_054, 1_200_075], "the tail joins the last layer");
        for t in 0..3 {
            feed(&mut reference, &sync, t);
            reference.step(0.05).unwrap();
            feed(&mut opt, &piped, t);
            opt.step(0.05).unwrap();
            // The next forward: each layer's tensors read as soon as its gate lets it.
            for l in 0..4 {
                gate.wait(l);
                for k in [2 * l, 2 * l + 1] {
                    assert!(piped[k].1.equal(&sync[k].1), "step {t}: {} read at its gate", piped[k].0);
                }
            }
            assert!(piped[8].1.equal(&sync[8].1), "step {t}: the tail after the last layer's gate");
        }
        opt.finish().unwrap();
        assert!(opt.master.equal(&reference.master) && opt.m.equal(&reference.m) && opt.v.equal(&reference.v));
        assert_eq!(f64::try_from(opt.grad.abs().sum(Kind::Float)).unwrap(), 0.0, "the accumulator is cleared by the update");
        // A tensor needed before layer 0 (first_use 0) stored after layer 3's: refused, synchronous.
        let mut odd = fresh();
        odd.push(("vision.w".into(), Tensor::zeros([2], (Kind::Float, Device::Cpu)).set_requires_grad(true)));
        let mut o = FlatAdamW::new(handles(&odd), &cfg, Device::Cpu).unwrap();
        assert!(!o.pipeline(gate, 4, |n| if n.starts_with("vision") { 0 } else { first_use(n) }));
    }
}
