//! CPU offload of the frozen layer weights (DeepSpeed's `offload_param`): every layer's weights live in
//! (pinned) host memory and visit the device only while the layer loop runs that layer, so the device
//! holds two layers of weights instead of the whole model.
//!
//! Each layer is one flat host buffer, laid out as ZeRO-3 lays out its gathered layers
//! (`flat::place`), and the store swaps the data of the model's own weight tensors for views into a
//! device buffer (`set_data`, as DeepSpeed swaps `param.data`): the model code is unchanged.
//!
//! On a GPU the layers stream through two device buffers on a copy stream of their own: `fetch(i)`
//! makes torch's stream wait for layer i's copy (an event, never a host sync) and queues the copy of
//! the next layer of the sweep into the other buffer, which waits for the compute that last read that
//! buffer; so the copy of layer i+1 runs while layer i computes. A layer's graph must be done with its
//! weights by its `release` (true of the layer loop's checkpointed forward and backward; a plain pass
//! with a graph over offloaded layers is refused by the job's validation). On the CPU (tests) `fetch`
//! points the weights into the layer's host buffer itself.

use cudarc::driver::PinnedHostSlice;
use ogd_models::layer_loop::{LayerStack, LayerStore};
use ogd_models::ModelError;
use ogd_ops::cuda::Gpu;
use tch::{Device, Kind, Tensor};

use crate::flat::{empty, place, point_into, slots, Slot};
use crate::pipeline::{driver, next_layer, Pipeline};
use crate::{ParallelError, Result};

struct Layer {
    /// The model's weight tensors (handles share them), their shapes and offsets in the flat buffer.
    weights: Vec<Slot>,
    /// The layer's flat buffer in host memory: on a GPU a view of `pinned` (declared first, so it is
    /// dropped before the memory it views).
    host: Tensor,
    /// Page-locked memory from the driver, exactly the layer's size (torch's pinned allocator would
    /// round each block up to a power of two: up to twice the model in host memory).
    _pinned: Option<PinnedHostSlice<u8>>,
    /// The layer's own copy on the device when a memory budget keeps it there ([`LayerStore::keep_resident`]).
    kept: Option<Tensor>,
    /// The device buffer it streams through: streamed layers alternate, so the next one's copy
    /// never waits on the current one's compute.
    slot: usize,
}

/// Layer weights in host memory, fetched to `device` per layer.
pub struct HostOffload {
    device: Device,
    kind: Kind,
    layers: Vec<Layer>,
    /// On a GPU: the two device buffers and the copy stream the layers stream through.
    pipe: Option<Pipeline>,
    on_device: Vec<bool>,
}

impl HostOffload {
    /// Moves every layer's weights of `stack` into one flat host buffer per layer (pinned when
    /// `device` is CUDA, with the two device buffers and the copy stream) and frees them on the device.
    pub fn new<S: LayerStack>(stack: &S, device: Device) -> Result<HostOffload> {
        let mut kind = None;
        let mut layers = Vec::with_capacity(stack.num_layers());
        for i in 0..stack.num_layers() {
            let (placed, numel) = place(stack, i, 1, &mut kind)?;
            let k = kind.unwrap_or(Kind::Float);
            let (host, pinned) = match device {
                Device::Cuda(d) => {
                    let bytes = numel as usize * k.elt_size_in_bytes();
                    // SAFETY: every weight's bytes are written below before any read (the alignment
                    // gaps are copied along to the device but never read as weights).
                    let mut mem = unsafe { Gpu::get(d)?.context().alloc_pinned_with_flags::<u8>(bytes.max(1), 0) }.map_err(driver("offload: pinned host memory"))?;
                    let ptr = mem.as_mut_ptr().map_err(driver("offload: pinned host memory"))?;
                    // SAFETY: `mem` outlives the tensor (same Layer, dropped after it) and holds `numel` values of `k`.
                    let t = unsafe { Tensor::from_blob(ptr as *const u8, &[numel], &[1], k, Device::Cpu) };
                    (t, Some(mem))
                }
                _ => (Tensor::f_zeros([numel], (k, Device::Cpu))?, None),
            };
            for (_, handle, _, offset) in &placed {
                host.f_narrow(0, *offset, handle.numel() as i64)?.f_copy_(&handle.f_reshape([-1])?)?;
            }
            layers.push(Layer { weights: slots(placed, k, device)?, host, _pinned: pinned, kept: None, slot: i % 2 });
        }
        let kind = kind.unwrap_or(Kind::Float);
        let pipe = match device {
            Device::Cuda(d) => {
                let copy = Gpu::get(d)?.context().new_stream().map_err(driver("offload: copy stream"))?;
                let most = layers.iter().map(|l| l.host.numel() as i64).max().unwrap_or(0);
                Some(Pipeline::new(d, copy, most, kind)?)
            }
            _ => None,
        };
        let n = layers.len();
        Ok(HostOffload { device, kind, layers, pipe, on_device: vec![false; n] })
    }

    /// Bytes of weights held in host memory.
    pub fn host_bytes(&self) -> u64 {
        self.layers.iter().map(Layer::bytes).sum()
    }

    /// Layers fetched and not yet released.
    pub fn fetched_layers(&self) -> usize {
        self.on_device.iter().filter(|r| **r).count()
    }

    /// Layers kept on the device for good (a memory budget's room).
    pub fn kept_layers(&self) -> usize {
        self.layers.iter().filter(|l| l.kept.is_some()).count()
    }
}

impl Layer {
    fn bytes(&self) -> u64 {
        (self.host.numel() * self.host.kind().elt_size_in_bytes()) as u64
    }
}

/// Queue the copy of `layer`'s host buffer into `dst` on the copy stream.
fn copy_in(layer: &Layer, dst: &Tensor, copy: &cudarc::driver::CudaStream) -> Result<()> {
    let bytes = layer.bytes() as usize;
    // SAFETY: the host buffer is pinned and owned by the store (alive past the copy); the device
    // buffer holds at least `bytes`, and nothing reads it until torch's stream waits on the fill.
    unsafe {
        let src = std::slice::from_raw_parts(layer.host.data_ptr() as *const u8, bytes);
        cudarc::driver::result::memcpy_htod_async(dst.data_ptr() as u64, src, copy.cu_stream()).map_err(driver("offload: copy"))?;
    }
    Ok(())
}

/// The next layer after `i` of `n` in this sweep that streams (`kept(j)`: layer j needs no copy).
fn next_streamed(kept: impl Fn(usize) -> bool, n: usize, last: Option<usize>, i: usize) -> Option<usize> {
    let mut j = next_layer(last, i, n)?;
    let up = j > i;
    while kept(j) {
        j = if up { Some(j + 1).filter(|&k| k < n)? } else { j.checked_sub(1)? };
    }
    Some(j)
}

/// Which `k` of `n` layers a budget keeps: spread evenly (every other one at half), so each
/// streamed layer's copy overlaps as much compute as there is.
fn spread(k: usize, n: usize) -> Vec<usize> {
    let k = k.min(n);
    (0..k).map(|j| (2 * j + 1) * n / (2 * k)).collect()
}

fn store_err(layer: usize) -> impl Fn(ParallelError) -> ModelError {
    move |e| ModelError::Store { layer, message: format!("offload: {e}") }
}

impl LayerStore for HostOffload {
    fn fetch(&mut self, i: usize) -> ogd_models::Result<()> {
        let layer = self.layers.get(i).ok_or(ModelError::Store { layer: i, message: "no such layer".into() })?;
        if self.on_device[i] {
            return Ok(());
        }
        let err = store_err(i);
        let terr = |e: tch::TchError| store_err(i)(e.into());
        let flat = match (&layer.kept, self.pipe.as_mut()) {
            (Some(kept), s) => {
                if let Some(s) = s {
                    // Still start the next streamed layer's copy, for it to overlap this layer.
                    if let Some(j) = next_streamed(|j| self.layers[j].kept.is_some(), self.layers.len(), s.last, i) {
                        let l = &self.layers[j];
                        s.fill(j, l.slot, |dst, copy| copy_in(l, dst, copy)).map_err(&err)?;
                    }
                    s.last = Some(i);
                }
                kept.shallow_clone()
            }
            (None, Some(s)) => {
                s.fill(i, layer.slot, |dst, copy| copy_in(layer, dst, copy)).map_err(&err)?;
                let flat = s.take(layer.slot).map_err(&err)?;
                let next = next_streamed(|j| self.layers[j].kept.is_some(), self.layers.len(), s.last, i);
                s.last = Some(i);
                if let Some(j) = next {
                    let l = &self.layers[j];
                    s.fill(j, l.slot, |dst, copy| copy_in(l, dst, copy)).map_err(&err)?;
                }
                flat
            }
            (None, None) => layer.host.f_to_device(self.device).map_err(terr)?,
        };
        point_into(&mut self.layers[i].weights, &flat).map_err(terr)?;
        self.on_device[i] = true;
        Ok(())
    }

    fn release(&mut self, i: usize) -> ogd_models::Result<()> {
        let layer = self.layers.get_mut(i).ok_or(ModelError::Store { layer: i, message: "no such layer".into() })?;
        let terr = |e: tch::TchError| store_err(i)(e.into());
        empty(&mut layer.weights, self.kind, self.device).map_err(terr)?;
        if let (Some(s), None) = (self.pipe.as_mut(), &layer.kept) {
            // The buffer may be refilled once the compute queued so far (this layer's) is done.
            s.done(layer.slot).map_err(store_err(i))?;
        }
        self.on_device[i] = false;
        Ok(())
    }

    fn keep_resident(&mut self, bytes: u64) -> ogd_models::Result<usize> {
        let err = |e: ParallelError| ModelError::Store { layer: 0, message: format!("offload: keeping layers resident: {e}") };
        if let Some(s) = self.pipe.as_mut() {
            // No copy may be in flight into a buffer whose layers are about to change.
            s.forget().map_err(err)?;
        }
        let most = self.layers.iter().map(Layer::bytes).max().unwrap_or(0);
        let k = if most == 0 { 0 } else { (bytes / most) as usize };
        let keep = spread(k, self.layers.len());
        let mut streamed = 0;
        for (i, l) in self.layers.iter_mut().enumerate() {
            l.kept = None;
            if keep.contains(&i) {
                l.kept = Some(l.host.f_to_device_(self.device, l.host.kind(), false, true).map_err(|e| err(e.into()))?);
            } else {
                l.slot = streamed % 2;
                streamed += 1;
            }
        }
        Ok(keep.len())
    }

    fn time_stalls(&mut self) {
        if let Some(p) = self.pipe.as_mut() {
            p.time_stalls();
        }
    }

    fn stalled_seconds(&mut self) -> ogd_models::Result<f64> {
        self.pipe.as_mut().map_or(Ok(0.0), |p| p.stalled_seconds().map_err(store_err(0)))
    }

    fn streamed_bytes_per_pass(&self) -> u64 {
        self.layers.iter().filter(|l| l.kept.is_none()).map(Layer::bytes).sum()
    }
}
#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use ogd_checkpoints::safetensors::Checkpoint;
    use ogd_checkpoints::weights::{Source, Weights};
    use ogd_models::layer_loop::{self, Resident};
    use ogd_models::lora::{apply, LoraConfig, LoraTargets, Targets};
    use ogd_models::qwen2::{Qwen2, Qwen2Config};
    use std::sync::Arc;
    use tch::Kind;

    pub(crate) fn tiny() -> Qwen2 {
        tiny_from(false).0
    }

    /// The tiny Qwen2 with LoRA (B nonzero, keyed by name: the same on any thread), and its
    /// checkpoint; with `skeleton_layers` its decoder layers' weights are skeletons (shapes only).
    pub(crate) fn tiny_from(skeleton_layers: bool) -> (Qwen2, Arc<Checkpoint>) {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/models/qwen2-tiny");
        let cfg = Qwen2Config::from_file(&dir.join("config.json")).unwrap();
        let ckpt = Arc::new(Checkpoint::open(&dir.join("model.safetensors")).unwrap());
        let w = Weights::new(Source::Checkpoint(ckpt.clone()), Kind::Float, Device::Cpu);
        let mut m = Qwen2::new(&if skeleton_layers { w.skeleton_under("model.layers.") } else { w }, &cfg).unwrap();
        let lcfg = LoraConfig { r: 4, lora_alpha: 8.0, lora_dropout: 0.0, use_rslora: false, target_modules: Targets::Names(vec!["q_proj".into(), "up_proj".into()]) };
        apply(&mut m, &lcfg, 1).unwrap();
        for (name, l) in m.linears_mut() {
            if let Some(a) = l.lora.as_mut() {
                let key = ogd_ops::rng::Key::new(5).fold_str(&name);
                a.b = (ogd_ops::rng::normal(key, &a.b.size(), Kind::Float, Device::Cpu).unwrap() * 0.05).set_requires_grad(true);
            }
        }
        (m, ckpt)
    }

    /// One checkpointed forward + backward: (logits, LoRA gradients).
    pub(crate) fn step(m: &mut Qwen2, store: &mut impl LayerStore) -> (Tensor, Vec<Tensor>) {
        let ids = Tensor::from_slice(&[3i64, 17, 99, 5, 250, 8, 42, 7]).view([2, 4]);
        let embeds = m.embed(&ids).unwrap();
        let (out, saved) = layer_loop::forward(&*m, store, &embeds).unwrap();
        let (_, logits) = m.head(&out).unwrap();
        logits.square().sum(Kind::Float).backward();
        let _ = layer_loop::backward(&*m, store, &saved, &out.grad()).unwrap();
        let grads = m.linears_mut().into_iter().filter_map(|(_, l)| l.lora.as_mut()).flat_map(|a| {
            let g = vec![a.a.grad().copy(), a.b.grad().copy()];
            a.a.zero_grad();
            a.b.zero_grad();
            g
        });
        (logits.detach(), grads.collect())
    }

    /// A budget keeps layers spread over the stack, and the next streamed layer skips the kept ones.
    #[test]
    fn a_budget_keeps_layers_spread_and_the_rest_stream() {
        assert_eq!(spread(1, 28), [14]);
        assert_eq!(spread(14, 28), (0..14).map(|j| 2 * j + 1).collect::<Vec<_>>());
        assert_eq!(spread(40, 4), [0, 1, 2, 3]);
        assert!(spread(0, 4).is_empty());
        // With layers 1 and 3 of 6 kept, the prefetch after each layer skips them both ways.
        let kept = |j: usize| j == 1 || j == 3;
        assert_eq!(next_streamed(kept, 6, None, 0), Some(2));
        assert_eq!(next_streamed(kept, 6, Some(1), 2), Some(4));
        assert_eq!(next_streamed(kept, 6, Some(5), 5), Some(4), "turning at the top");
        assert_eq!(next_streamed(kept, 6, Some(5), 4), Some(2));
        assert_eq!(next_streamed(kept, 6, Some(3), 2), Some(0));
        assert_eq!(next_streamed(kept, 6, Some(1), 0), None);
        let mut m = tiny();
        let (logits, grads) = step(&mut m, &mut Resident);
        let mut store = HostOffload::new(&m, Device::Cpu).unwrap();
        let per_layer = store.host_bytes() / m.num_layers() as u64;
        assert_eq!(store.keep_resident(per_layer + per_layer / 2).unwrap(), 1, "room for one layer and a half keeps one");
        assert_eq!(store.kept_layers(), 1);
        assert_eq!(store.streamed_bytes_per_pass(), store.host_bytes() - per_layer);
        let kept = spread(1, m.num_layers())[0];
        assert!(store.layers[kept].kept.is_some());
        let streamed: Vec<usize> = (0..m.num_layers()).filter(|&i| i != kept).collect();
        // Streamed layers alternate buffers; the prefetch after the layer below the kept one skips it.
        for w in streamed.windows(2) {
            assert_ne!(store.layers[w[0]].slot, store.layers[w[1]].slot);
        }
        let (logits2, grads2) = step(&mut m, &mut store);
        assert!(logits.allclose(&logits2, 1e-6, 1e-6, false));
        assert!(grads.iter().zip(&grads2).all(|(a, b)| a.allclose(b, 1e-6, 1e-7, false)));
        assert_eq!(m.layers[kept].self_attn.q_proj.weight.numel(), 0, "kept layers too are released between uses");
        assert_eq!(store.keep_resident(0).unwrap(), 0);
        assert_eq!(store.kept_layers(), 0);
        assert_eq!(store.streamed_bytes_per_pass(), store.host_bytes());
    }

    /// Offloaded weights leave the model's tensors empty between uses, yet the loop gives the same
    /// logits and LoRA gradients as with everything resident.
    #[test]
    fn offloaded_loop_equals_resident() {
        let mut m = tiny();
        let (logits, grads) = step(&mut m, &mut Resident);
        let mut store = HostOffload::new(&m, Device::Cpu).unwrap();
        assert!(store.host_bytes() > 0);
        assert_eq!(m.layers[0].self_attn.q_proj.weight.numel(), 0, "weights stay on the device");
        // Without the store the layers have no weights: the loop must fail, not run on garbage.
        assert!(layer_loop::forward(&m, &mut Resident, &m.embed(&Tensor::from_slice(&[1i64, 2]).view([1, 2])).unwrap()).is_err());
        let (logits2, grads2) = step(&mut m, &mut store);
        assert_eq!(store.fetched_layers(), 0);
        assert_eq!(logits.size(), logits2.size());
        assert!(logits.allclose(&logits2, 1e-6, 1e-6, false));
        assert_eq!(grads.len(), grads2.len());
        for (a, b) in grads.iter().zip(&grads2) {
            assert!(f64::try_from(a.abs().max()).unwrap() > 0.0);
            assert!(a.allclose(b, 1e-6, 1e-7, false));
        }
    }
}
