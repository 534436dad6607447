//! AdamW on flat f32 buffers (master weights, moments, accumulated gradient), PyTorch's formulation
//! with decoupled weight decay. Two paths, one formula:
//! - [`step_composite`]: tch tensor ops, on any device (the GPU path: a handful of kernels);
//! - [`step_host`]: one pass over host memory, split over threads, vectorised (AVX2 where the CPU has
//!   it): the optimizer-offload path, where the composite's ten passes over the buffers are the cost.
//!   Elementwise with no reduction, so its result does not depend on the thread count.
//!
//! Both compute, per element, in f32 with the scalars rounded to f32 as torch does:
//! m += (1 - b1)(g - m); v = b2 v + (1 - b2) g²; p *= 1 - lr wd; p -= (lr / bc1) m / (sqrt(v / bc2) + eps).

use tch::{Device, Kind, Tensor};

use crate::{OpsError, Result};

/// One step's hyper-parameters; `step` counts from 1 (bias corrections 1 - beta^step).
#[derive(Debug, Clone, Copy)]
pub struct AdamW {
    pub lr: f64,
    pub beta1: f64,
    pub beta2: f64,
    pub eps: f64,
    pub weight_decay: f64,
    pub step: i32,
    /// The gradient's factor (gradient clipping's), applied as each value is read: the clipped
    /// gradient without a pass of its own over it. 1: none.
    pub grad_scale: f64,
}

impl AdamW {
    fn bias_corrections(&self) -> (f64, f64) {
        (1.0 - self.beta1.powi(self.step), 1.0 - self.beta2.powi(self.step))
    }
}

/// The step as tch ops on `master`, `m`, `v` (in place) from `grad`; a `grad_scale` other than 1
/// takes a temporary of the gradient's size (a caller that owns the gradient scales it in place).
pub fn step_composite(master: &mut Tensor, m: &mut Tensor, v: &mut Tensor, grad: &Tensor, h: &AdamW) -> Result<()> {
    let (bc1, bc2) = h.bias_corrections();
    tch::no_grad(|| -> Result<()> {
        let scaled;
        let grad = if h.grad_scale == 1.0 {
            grad
        } else {
            scaled = grad.f_mul_scalar(h.grad_scale)?;
            &scaled
        };
        let _ = m.f_lerp_(grad, 1.0 - h.beta1)?;
        let _ = v.f_mul_scalar_(h.beta2)?;
        let _ = v.f_add_(&(grad.f_square()? * (1.0 - h.beta2)))?;
        if h.weight_decay > 0.0 {
            let _ = master.f_mul_scalar_(1.0 - h.lr * h.weight_decay)?;
        }
        let denom = (&*v / bc2).f_sqrt()? + h.eps;
        let update = (&*m / &denom) * (h.lr / bc1);
        let _ = master.f_sub_(&update)?;
        Ok(())
    })
}

/// The scalars of one step, rounded to f32 once.
#[derive(Clone, Copy)]
struct Scalars {
    w1: f32,
    b2: f32,
    w2: f32,
    decay: Option<f32>,
    inv_bc2: f32,
    eps: f32,
    step_size: f32,
    grad_scale: f32,
}

#[inline(always)]
fn kernel(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], s: Scalars) {
    let n = p.len();
    let (m, v, g) = (&mut m[..n], &mut v[..n], &g[..n]);
    // No decay is a factor of exactly 1 (p * 1.0 == p), so one loop serves both.
    let d = s.decay.unwrap_or(1.0);
    for i in 0..n {
        // A factor of 1 is exact (g * 1.0 == g): one loop serves clipped and unclipped steps.
        let gi = g[i] * s.grad_scale;
        let mi = m[i] + s.w1 * (gi - m[i]);
        let vi = v[i] * s.b2 + gi * gi * s.w2;
        m[i] = mi;
        v[i] = vi;
        p[i] = p[i] * d - mi / ((vi * s.inv_bc2).sqrt() + s.eps) * s.step_size;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn kernel_avx2(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], s: Scalars) {
    kernel(p, m, v, g, s)
}

fn kernel_best(p: &mut [f32], m: &mut [f32], v: &mut [f32], g: &[f32], s: Scalars) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU has AVX2 (checked just above).
        return unsafe { kernel_avx2(p, m, v, g, s) };
    }
    kernel(p, m, v, g, s)
}

/// The step in one pass over host slices of equal length, on `threads` threads.
pub fn step_host(master: &mut [f32], m: &mut [f32], v: &mut [f32], grad: &[f32], h: &AdamW, threads: usize) -> Result<()> {
    let n = master.len();
    if m.len() != n || v.len() != n || grad.len() != n {
        return Err(OpsError::Shape(format!("AdamW buffers of {n}, {}, {} and {} values: they must be equal", m.len(), v.len(), grad.len())));
    }
    let (bc1, bc2) = h.bias_corrections();
    // torch rounds each f64 scalar to the tensor's f32 before the elementwise op.
    let s = Scalars {
        w1: (1.0 - h.beta1) as f32,
        b2: h.beta2 as f32,
        w2: (1.0 - h.beta2) as f32,
        decay: (h.weight_decay > 0.0).then(|| (1.0 - h.lr * h.weight_decay) as f32),
        inv_bc2: (1.0 / bc2) as f32,
        eps: h.eps as f32,
        step_size: (h.lr / bc1) as f32,
        grad_scale: h.grad_scale as f32,
    };
    // Below a few hundred thousand values a thread costs more than it saves.
    let threads = threads.clamp(1, n.div_ceil(1 << 16).max(1));
    if threads == 1 {
        kernel_best(master, m, v, grad, s);
        return Ok(());
    }
    let chunk = n.div_ceil(threads).next_multiple_of(64);
    std::thread::scope(|scope| {
        for (((p, m), v), g) in master.chunks_mut(chunk).zip(m.chunks_mut(chunk)).zip(v.chunks_mut(chunk)).zip(grad.chunks(chunk)) {
            scope.spawn(move || kernel_best(p, m, v, g, s));
        }
    });
    Ok(())
}

/// A contiguous f32 CPU tensor's values, for [`step_host`].
fn host_slice(t: &Tensor, what: &str) -> Result<(*mut f32, usize)> {
    if t.device() != Device::Cpu || t.kind() != Kind::Float || !t.is_contiguous() {
        return Err(OpsError::Shape(format!("{what}: the host AdamW needs a contiguous f32 CPU tensor, got {:?} {:?}", t.kind(), t.device())));
    }
    Ok((t.data_ptr() as *mut f32, t.numel()))
}

/// [`step_host`] on four contiguous f32 CPU tensors of one length (the flat optimizer buffers).
pub fn step_host_tensors(master: &mut Tensor, m: &mut Tensor, v: &mut Tensor, grad: &Tensor, h: &AdamW, threads: usize) -> Result<()> {
    let (pp, n) = host_slice(master, "master")?;
    let (mp, nm) = host_slice(m, "exp_avg")?;
    let (vp, nv) = host_slice(v, "exp_avg_sq")?;
    let (gp, ng) = host_slice(grad, "grad")?;
    if [nm, nv, ng] != [n; 3] {
        return Err(OpsError::Shape(format!("AdamW buffers of {n}, {nm}, {nv} and {ng} values: they must be equal")));
    }
    if [mp, vp, gp].contains(&pp) || mp == vp || mp == gp || vp == gp {
        return Err(OpsError::Shape("AdamW buffers must be four distinct tensors".into()));
    }
    // SAFETY: four distinct contiguous f32 buffers of n values each (checked above), borrowed
    // mutably (the first three) for the duration of this call only.
    unsafe {
        step_host(
            std::slice::from_raw_parts_mut(pp, n),
            std::slice::from_raw_parts_mut(mp, n),
            std::slice::from_raw_parts_mut(vp, n),
            std::slice::from_raw_parts(gp, n),
            h,
            threads,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn buffers(n: i64, seed: u64) -> [Tensor; 4] {
        let k = crate::rng::Key::new(seed);
        let r = |i: u64, scale: f64| crate::rng::normal(k.fold(i), &[n], Kind::Float, Device::Cpu).unwrap() * scale;
        [r(0, 1.0), r(1, 1e-2), r(2, 1e-4).abs(), r(3, 0.1)]
    }

    /// The host pass equals the composite (to f32 rounding: 1e-6 relative) over several steps, with and
    /// without weight decay, one of them clipped (`grad_scale`), and gives the same bits on 1 and 4
    /// threads.
    #[test]
    fn host_step_equals_the_composite_on_any_thread_count() {
        let n = 300_001; // not a multiple of the vector width or the chunking
        for wd in [0.0, 0.01] {
            let [p0, m0, v0, g] = buffers(n, 3);
            let (mut pa, mut ma, mut va) = (p0.copy(), m0.copy(), v0.copy());
            let (mut pb, mut mb, mut vb) = (p0.copy(), m0.copy(), v0.copy());
            let (mut pc, mut mc, mut vc) = (p0.copy(), m0.copy(), v0.copy());
            for step in 1..=5 {
                let h = AdamW { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: wd, step, grad_scale: if step == 3 { 0.37 } else { 1.0 } };
                step_composite(&mut pa, &mut ma, &mut va, &g, &h).unwrap();
                step_host_tensors(&mut pb, &mut mb, &mut vb, &g, &h, 1).unwrap();
                step_host_tensors(&mut pc, &mut mc, &mut vc, &g, &h, 4).unwrap();
            }
            for (a, b, what) in [(&pa, &pb, "master"), (&ma, &mb, "exp_avg"), (&va, &vb, "exp_avg_sq")] {
                let rel = f64::try_from((a - b).abs().max()).unwrap() / f64::try_from(a.abs().max()).unwrap();
                assert!(rel < 1e-6, "wd {wd}: {what} {rel:.2e}");
            }
            assert!(f64::try_from((&pb - &pc).abs().max()).unwrap() == 0.0, "1 and 4 threads differ");
            assert!(f64::try_from((&pb - &p0).abs().max()).unwrap() > 1e-4, "the step moved nothing");
        }
    }

    /// Clipping folded into the step (`grad_scale`) is the step on the gradient scaled first (torch's
    /// in-place multiply by the f64 factor), bit for bit, on the host and in the composite.
    #[test]
    fn a_folded_clip_equals_the_gradient_scaled_first() {
        let [p0, m0, v0, g] = buffers(70_001, 5);
        let scale = 0.123_456_789;
        let prescaled = g.copy().g_mul_scalar_(scale);
        for host in [true, false] {
            let [(mut pa, mut ma, mut va), (mut pb, mut mb, mut vb)] = [0, 1].map(|_| (p0.copy(), m0.copy(), v0.copy()));
            let h = |grad_scale: f64| AdamW { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.01, step: 2, grad_scale };
            if host {
                step_host_tensors(&mut pa, &mut ma, &mut va, &g, &h(scale), 2).unwrap();
                step_host_tensors(&mut pb, &mut mb, &mut vb, &prescaled, &h(1.0), 2).unwrap();
            } else {
                step_composite(&mut pa, &mut ma, &mut va, &g, &h(scale)).unwrap();
                step_composite(&mut pb, &mut mb, &mut vb, &prescaled, &h(1.0)).unwrap();
            }
            assert!(pa.equal(&pb) && ma.equal(&mb) && va.equal(&vb), "host {host}: the folded clip differs");
            assert!(!pa.equal(&p0));
        }
    }

    #[test]
    fn host_step_names_what_it_cannot_take() {
        let [mut p, mut m, mut v, g] = buffers(10, 1);
        let h = AdamW { lr: 1e-3, beta1: 0.9, beta2: 0.999, eps: 1e-8, weight_decay: 0.0, step: 1, grad_scale: 1.0 };
        let mut short = Tensor::zeros([9], (Kind::Float, Device::Cpu));
        assert!(step_host_tensors(&mut p, &mut short, &mut v, &g, &h, 1).unwrap_err().to_string().contains("must be equal"));
        let mut half = p.to_kind(Kind::Half);
        assert!(step_host_tensors(&mut half, &mut m, &mut v, &g, &h, 1).unwrap_err().to_string().contains("contiguous f32 CPU"));
    }
}
