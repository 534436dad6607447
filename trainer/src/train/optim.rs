//! AdamW over one flat f32 buffer of all trainable parameters (DeepSpeed's flat partitions): the
//! master weights, the moments and the accumulated gradients are each one tensor, so a step is a
//! handful of kernels whatever the number of LoRA matrices, and ZeRO can later shard the buffers by
//! slicing them. The model keeps its own (bf16 or f32) parameters; they are written back after
//! each step.

use std::path::Path;

use anyhow::{ensure, Context};
use ogd_checkpoints::safetensors::{save, Checkpoint};
use tch::{Device, Kind, Tensor};

use crate::config::{Decay, OptimizerConfig, ScheduleConfig};

pub struct FlatAdamW {
    /// The model's trainable tensors (handles), with their offsets in the flat buffers.
    params: Vec<(Tensor, i64)>,
    pub master: Tensor,
    m: Tensor,
    v: Tensor,
    grad: Tensor,
    pub steps: i64,
    cfg: OptimizerConfig,
}

impl FlatAdamW {
    pub fn new(params: Vec<(String, Tensor)>, cfg: &OptimizerConfig, device: Device) -> anyhow::Result<FlatAdamW> {
        ensure!(!params.is_empty(), "nothing to train: no trainable parameters");
        let mut offset = 0;
        let mut with_offsets = Vec::with_capacity(params.len());
        let mut pieces = Vec::with_capacity(params.len());
        for (_, t) in params {
            pieces.push(t.detach().to_kind(Kind::Float).to_device(device).reshape([-1]));
            let n = t.numel() as i64;
            with_offsets.push((t, offset));
            offset += n;
        }
        let master = Tensor::cat(&pieces, 0);
        let zeros = || Tensor::zeros([offset], (Kind::Float, device));
        Ok(FlatAdamW { params: with_offsets, m: zeros(), v: zeros(), grad: zeros(), master, steps: 0, cfg: cfg.clone() })
    }

    pub fn numel(&self) -> i64 {
        self.master.size()[0]
    }

    /// Add the parameters' gradients (from one micro-batch) into the flat f32 accumulator and clear
    /// them, so bf16 gradients never accumulate in bf16.
    pub fn accumulate(&mut self) {
        for (t, off) in &mut self.params {
            let g = t.grad();
            if g.defined() {
                let n = t.numel() as i64;
                let mut slot = self.grad.narrow(0, *off, n);
                // The buffers may live on the host (optimizer offload) while the model is on the GPU.
                let _ = slot.g_add_(&g.reshape([-1]).to_kind(Kind::Float).to_device(self.grad.device()));
                t.zero_grad();
            }
        }
    }

    /// The flat f32 gradient accumulator (summed over ranks by data parallelism before `clip`).
    pub fn grad_mut(&mut self) -> &mut Tensor {
        &mut self.grad
    }

    /// Global gradient norm before clipping; clips the accumulator to `grad_clip` when set.
    pub fn clip(&mut self) -> f64 {
        let norm = f64::try_from(self.grad.norm()).unwrap_or(f64::NAN);
        if let Some(c) = self.cfg.grad_clip {
            if norm.is_finite() && norm > c {
                let _ = self.grad.g_mul_scalar_(c / (norm + 1e-6));
            }
        }
        norm
    }

    /// One AdamW step at `lr` (decoupled weight decay), then write the model's parameters and zero
    /// the accumulator. Buffers on the host (optimizer offload) take the one-pass threaded host
    /// kernel; on the GPU, the tch composite (`ogd_ops::adamw`: the same formula).
    pub fn step(&mut self, lr: f64) -> anyhow::Result<()> {
        self.steps += 1;
        let [beta1, beta2] = self.cfg.betas;
        let h = ogd_ops::adamw::AdamW { lr, beta1, beta2, eps: self.cfg.eps, weight_decay: self.cfg.weight_decay, step: self.steps as i32 };
        if self.master.device() == Device::Cpu {
            ogd_ops::adamw::step_host_tensors(&mut self.master, &mut self.m, &mut self.v, &self.grad, &h, tch::get_num_threads().max(1) as usize)?;
        } else {
            ogd_ops::adamw::step_composite(&mut self.master, &mut self.m, &mut self.v, &self.grad, &h)?;
        }
        tch::no_grad(|| {
            let _ = self.grad.zero_();
            for (p, off) in &mut self.params {
                let n = p.numel() as i64;
                let src = self.master.narrow(0, *off, n).view(p.size().as_slice()).to_kind(p.kind()).to_device(p.device());
                p.copy_(&src);
            }
        });
        Ok(())
    }

    /// Host copies of the master weights and moments, for a checkpoint written while training goes on.
    pub fn snapshot(&self) -> anyhow::Result<OptimizerSnapshot> {
        let host = |t: &Tensor| -> anyhow::Result<Tensor> { Ok(if t.device() == Device::Cpu { t.copy() } else { t.f_to_device(Device::Cpu)? }) };
        Ok(OptimizerSnapshot { master: host(&self.master)?, m: host(&self.m)?, v: host(&self.v)?, steps: self.steps })
    }

    pub fn load(&mut self, path: &Path) -> anyhow::Result<()> {
        let c = Checkpoint::open(path).with_context(|| format!("opening the optimizer state {}", path.display()))?;
        let dev = self.master.device();
        for (name, dst) in [("master", &mut self.master), ("exp_avg", &mut self.m), ("exp_avg_sq", &mut self.v)] {
            let t = c.load(name, Kind::Float, dev)?;
            ensure!(t.size() == dst.size(), "{}: `{name}` has {:?} values, this run trains {:?}: the checkpoint is of another model or LoRA setup", path.display(), t.size(), dst.size());
            *dst = t;
        }
        self.steps = i64::try_from(c.load("steps", Kind::Int64, Device::Cpu)?.get(0))?;
        tch::no_grad(|| {
            for (p, off) in &mut self.params {
                let n = p.numel() as i64;
                p.copy_(&self.master.narrow(0, *off, n).view(p.size().as_slice()).to_kind(p.kind()).to_device(p.device()));
            }
        });
        Ok(())
    }
}

/// What [`FlatAdamW::snapshot`] took: owned host tensors, safe to write from another thread.
pub struct OptimizerSnapshot {
    master: Tensor,
    m: Tensor,
    v: Tensor,
    steps: i64,
}

impl OptimizerSnapshot {
    /// The state as `FlatAdamW::load` reads it.
    pub fn save(&self, path: &Path) -> anyhow::Result<()> {
        let steps = Tensor::from_slice(&[self.steps]);
        save(path, &[("master", &self.master), ("exp_avg", &self.m), ("exp_avg_sq", &self.v), ("steps", &steps)], None)?;
        Ok(())
    }
}

/// The learning rate at optimizer step `step` (0-based) of `total`: linear warm-up, then decay.
pub fn lr_at(opt: &OptimizerConfig, s: &ScheduleConfig, step: u64, total: u64) -> f64 {
    let lr = opt.lr;
    if step < s.warmup_steps {
        return lr * (step + 1) as f64 / s.warmup_steps as f64;
    }
    let span = total.saturating_sub(s.warmup_steps).max(1) as f64;
    let p = ((step - s.warmup_steps) as f64 / span).clamp(0.0, 1.0);
    let min = lr * s.min_lr_ratio;
    match s.decay {
        Decay::Constant => lr,
        Decay::Linear => min + (lr - min) * (1.0 - p),
        Decay::Cosine => min + (lr - min) * 0.5 * (1.0 + (std::f64::consts::PI * p).cos()),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Against AdamW written out per element (PyTorch's formulation).
    #[test]
    fn adamw_matches_the_formula() {
        let cfg = OptimizerConfig { lr: 0.1, betas: [0.9, 0.99], eps: 1e-8, weight_decay: 0.01, grad_clip: None };
        let p = Tensor::from_slice(&[1.0f32, -2.0, 0.5]).set_requires_grad(true);
        let mut opt = FlatAdamW::new(vec![("p".into(), p.shallow_clone())], &cfg, Device::Cpu).unwrap();
        let (mut x, mut m, mut v) = ([1.0f64, -2.0, 0.5], [0.0f64; 3], [0.0f64; 3]);
        for t in 1..=3 {
            let loss = (&p * &p * Tensor::from_slice(&[1.0f32, 2.0, 3.0])).sum(Kind::Float);
            loss.backward();
            opt.accumulate();
            opt.step(cfg.lr).unwrap();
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

    #[test]
    fn schedule_warms_up_and_decays() {
        let opt = OptimizerConfig { lr: 1.0, ..Default::default() };
        let s = ScheduleConfig { warmup_steps: 4, decay: Decay::Linear, min_lr_ratio: 0.1, ..Default::default() };
        assert_eq!(lr_at(&opt, &s, 0, 14), 0.25);
        assert_eq!(lr_at(&opt, &s, 3, 14), 1.0);
        assert!((lr_at(&opt, &s, 4, 14) - 1.0).abs() < 1e-12);
        assert!((lr_at(&opt, &s, 14, 14) - 0.1).abs() < 1e-12);
    }
}
