//! CPU offload of the frozen layer weights (DeepSpeed's `offload_param`): every layer's weights live in
//! (pinned) host memory and visit the device only while the layer loop runs that layer, so the device
//! holds about one layer of weights instead of the whole model.
//!
//! The store swaps the data of the model's own weight tensors (`set_data`, as DeepSpeed swaps
//! `param.data`): the model code is unchanged. Copies are queued non-blocking on the compute stream
//! from pinned memory; the allocator reuses a released layer's block in stream order, so no sync is
//! needed.

use ogd_models::layer_loop::{LayerStack, LayerStore};
use ogd_models::ModelError;
use tch::{Device, Tensor};

use crate::Result;

struct Slot {
    /// Shares the model's tensor: setting its data is setting the model's.
    handle: Tensor,
    host: Tensor,
}

/// Layer weights in host memory, fetched to `device` per layer.
pub struct HostOffload {
    device: Device,
    layers: Vec<Vec<Slot>>,
    on_device: Vec<bool>,
}

impl HostOffload {
    /// Moves every layer's weights of `stack` to host memory (pinned when `device` is CUDA) and frees
    /// them on the device.
    pub fn new<S: LayerStack>(stack: &S, device: Device) -> Result<HostOffload> {
        let mut layers = Vec::with_capacity(stack.num_layers());
        for i in 0..stack.num_layers() {
            let mut slots = Vec::new();
            for (_, mut handle) in stack.layer_weights(i) {
                // A copy even when the model is on the CPU: the host tensor must not share storage.
                let mut host = handle.f_to_device_(Device::Cpu, handle.kind(), false, true)?;
                if device.is_cuda() {
                    host = host.f_pin_memory(device)?;
                }
                handle.f_set_data(&Tensor::f_empty([0], (handle.kind(), device))?)?;
                slots.push(Slot { handle, host });
            }
            layers.push(slots);
        }
        let n = layers.len();
        Ok(HostOffload { device, layers, on_device: vec![false; n] })
    }

    /// Bytes of weights held in host memory.
    pub fn host_bytes(&self) -> u64 {
        self.layers.iter().flatten().map(|s| (s.host.numel() * s.host.kind().elt_size_in_bytes()) as u64).sum()
    }

    /// Layers whose weights are on the device now.
    pub fn resident_layers(&self) -> usize {
        self.on_device.iter().filter(|r| **r).count()
    }
}

fn store_err(layer: usize) -> impl Fn(tch::TchError) -> ModelError {
    move |e| ModelError::Store { layer, message: format!("offload: {e}") }
}

impl LayerStore for HostOffload {
    fn fetch(&mut self, i: usize) -> ogd_models::Result<()> {
        let slots = self.layers.get_mut(i).ok_or(ModelError::Store { layer: i, message: "no such layer".into() })?;
        if !self.on_device[i] {
            for s in slots.iter_mut() {
                let on = s.host.f_to_device_(self.device, s.host.kind(), true, false).map_err(store_err(i))?;
                s.handle.f_set_data(&on).map_err(store_err(i))?;
            }
            self.on_device[i] = true;
        }
        Ok(())
    }

    fn release(&mut self, i: usize) -> ogd_models::Result<()> {
        let slots = self.layers.get_mut(i).ok_or(ModelError::Store { layer: i, message: "no such layer".into() })?;
        for s in slots.iter_mut() {
            let empty = Tensor::f_empty([0], (s.host.kind(), self.device)).map_err(store_err(i))?;
            s.handle.f_set_data(&empty).map_err(store_err(i))?;
        }
        self.on_device[i] = false;
        Ok(())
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
        assert_eq!(store.resident_layers(), 0);
        assert_eq!(logits.size(), logits2.size());
        assert!(logits.allclose(&logits2, 1e-6, 1e-6, false));
        assert_eq!(grads.len(), grads2.len());
        for (a, b) in grads.iter().zip(&grads2) {
            assert!(f64::try_from(a.abs().max()).unwrap() > 0.0);
            assert!(a.allclose(b, 1e-6, 1e-7, false));
        }
    }
}
