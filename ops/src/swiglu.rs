//! SwiGLU, `silu(g) * u`, with its gradient computed in the forward pass (kernels/swiglu.cu): one
//! kernel reads g and u once and writes h and both partials; backward is one broadcast multiply
//! (`kernels::attach_grad2`). Autograd's `silu(g) * u` is five kernels (silu, mul; two muls and
//! silu's backward) and keeps g, silu(g) and u; this is two and keeps the two partials.
//!
//! [`swiglu_composite`] is the same formula in tensor ops, f32 inside and each output rounded once:
//! the CPU path and the reference the kernel is held to. Either rounds h once where `silu(g) * u`
//! rounds twice, so in bf16 it may differ from that by one rounding.

use tch::{Device, Kind, Tensor};

use crate::{OpsError, Result};

/// h = silu(g) * u for `g`, `u` of one shape, with the gradient of [`swiglu_parts`] attached where
/// either input requires one (else h alone, the same values: nothing else is written).
pub fn swiglu(g: &Tensor, u: &Tensor) -> Result<Tensor> {
    if !(g.requires_grad() || u.requires_grad()) {
        return Ok(run(g, u, false)?.0);
    }
    let (h, partials) = swiglu_parts(g, u)?;
    crate::kernels::attach_grad2(g, u, &h, &partials)
}

/// h and the partials [2, *shape] (dh/dg, dh/du) by the kernel on CUDA (bf16, f32), else by
/// [`swiglu_composite`].
pub fn swiglu_parts(g: &Tensor, u: &Tensor) -> Result<(Tensor, Tensor)> {
    match run(g, u, true)? {
        (h, Some(partials)) => Ok((h, partials)),
        (_, None) => Err(OpsError::Tensor { name: "swiglu", expected: "the partials it was asked for".into(), found: "none".into() }),
    }
}

fn run(g: &Tensor, u: &Tensor, partials: bool) -> Result<(Tensor, Option<Tensor>)> {
    if g.size() != u.size() || g.kind() != u.kind() || g.device() != u.device() {
        return Err(OpsError::Tensor { name: "swiglu", expected: format!("u like g {:?} {:?} {:?}", g.size(), g.kind(), g.device()), found: format!("{:?} {:?} {:?}", u.size(), u.kind(), u.device()) });
    }
    match g.device() {
        Device::Cuda(ordinal) if matches!(g.kind(), Kind::BFloat16 | Kind::Float) && crate::cuda::driver_present() => swiglu_cuda(g, u, ordinal, partials),
        _ if partials => swiglu_composite(g, u).map(|(h, p)| (h, Some(p))),
        _ => Ok((swiglu_value_composite(g, u)?, None)),
    }
}

/// [`swiglu_composite`]'s h alone.
fn swiglu_value_composite(g: &Tensor, u: &Tensor) -> Result<Tensor> {
    let gf = g.f_to_kind(Kind::Float)?.f_detach()?;
    Ok(gf.f_mul(&gf.f_sigmoid()?)?.f_mul(&u.f_to_kind(Kind::Float)?.f_detach()?)?.f_to_kind(g.kind())?)
}

/// The formula in tensor ops: s = sigmoid(g), h = g s u, dh/dg = u s (1 + g (1 - s)), dh/du = g s,
/// in f32, each rounded once to g's dtype.
pub fn swiglu_composite(g: &Tensor, u: &Tensor) -> Result<(Tensor, Tensor)> {
    let kind = g.kind();
    let (gf, uf) = (g.f_to_kind(Kind::Float)?.f_detach()?, u.f_to_kind(Kind::Float)?.f_detach()?);
    let s = gf.f_sigmoid()?;
    let silu = gf.f_mul(&s)?;
    let h = silu.f_mul(&uf)?.f_to_kind(kind)?;
    let dg = uf.f_mul(&s.f_mul(&(gf.f_mul(&s.f_neg()?.f_add_scalar(1.0)?)?.f_add_scalar(1.0)?))?)?;
    let partials = Tensor::f_stack(&[dg, silu], 0)?.f_to_kind(kind)?;
    Ok((h, partials))
}

/// One launch of `swiglu_forward_{bf16,f32}` on device `ordinal`; with `want_partials`, the
/// partials too.
fn swiglu_cuda(g: &Tensor, u: &Tensor, ordinal: usize, want_partials: bool) -> Result<(Tensor, Option<Tensor>)> {
    use crate::cuda::{kernel_arg, Gpu};
    let gpu = Gpu::get(ordinal)?;
    let kind = g.kind();
    let (g, u) = (g.f_detach()?.f_contiguous()?, u.f_detach()?.f_contiguous()?);
    let shape = g.size();
    let h = Tensor::f_empty(shape.as_slice(), (kind, g.device()))?;
    let mut pshape = vec![2];
    pshape.extend(&shape);
    let partials = if want_partials { Some(Tensor::f_empty(pshape.as_slice(), (kind, g.device()))?) } else { None };
    let n = g.numel() as i64;
    if n == 0 {
        return Ok((h, partials));
    }
    let mut ptrs = [kernel_arg(&gpu, "g", &g, kind)?, kernel_arg(&gpu, "u", &u, kind)?, kernel_arg(&gpu, "h", &h, kind)?];
    let mut p_ptr = match &partials {
        Some(p) => kernel_arg(&gpu, "partials", p, kind)?,
        None => 0u64,
    };
    let (f, work) = if kind == Kind::BFloat16 {
        // 16-byte loads where every pointer (the partials' second half too) is 16-byte aligned.
        let vec = n % 8 == 0 && ptrs.iter().chain([&p_ptr]).all(|p| p % 16 == 0);
        (gpu.function("swiglu", "swiglu_forward_bf16")?, if vec { (n / 8, 1i32) } else { (n, 0) })
    } else {
        (gpu.function("swiglu", "swiglu_forward_f32")?, (n, 0))
    };
    let (mut n_arg, mut vec) = (n, work.1);
    let mut params: Vec<*mut std::ffi::c_void> = ptrs.iter_mut().map(|p| (p as *mut u64).cast()).collect();
    params.extend([(&mut p_ptr as *mut u64).cast(), (&mut n_arg as *mut i64).cast()]);
    if kind == Kind::BFloat16 {
        params.push((&mut vec as *mut i32).cast());
    }
    // On libtorch's current stream: a forward captured as a CUDA graph (the decoder's inference, the
    // graph decode path) takes the launch in.
    let grid = crate::kernels::grid_for(&gpu, &f, work.0 as usize)?;
    // SAFETY: the parameters match the kernel's; g, u, h (and the partials) hold n (2n) elements of
    // `kind` on this device, g and u this function's contiguous borrows, h and the partials returned.
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, (grid, 1, 1), (crate::kernels::THREADS, 1, 1), &mut params, "launching swiglu_forward") }?;
    Ok((h, partials))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal, Key};

    /// The op's values and gradients against autograd's `silu(g) * u`: f32 within 1e-6; bf16 within
    /// a rounding; the partials as the formula says.
    #[test]
    fn swiglu_equals_silu_times_u_values_and_gradients() {
        for kind in [Kind::Float, Kind::BFloat16] {
            let g = (normal(Key::new(1), &[3, 5, 24], Kind::Float, Device::Cpu).unwrap() * 3.0).to_kind(kind).set_requires_grad(true);
            let u = normal(Key::new(2), &[3, 5, 24], Kind::Float, Device::Cpu).unwrap().to_kind(kind).set_requires_grad(true);
            let dy = normal(Key::new(3), &[3, 5, 24], Kind::Float, Device::Cpu).unwrap().to_kind(kind);
            let run = |fused: bool| -> [Tensor; 3] {
                let h = if fused { swiglu(&g, &u).unwrap() } else { g.silu() * &u };
                (&h.to_kind(Kind::Float) * dy.to_kind(Kind::Float)).sum(Kind::Float).backward();
                let out = [h.detach().to_kind(Kind::Float).copy(), g.grad().to_kind(Kind::Float).copy(), u.grad().to_kind(Kind::Float).copy()];
                g.shallow_clone().zero_grad();
                u.shallow_clone().zero_grad();
                out
            };
            let (ours, theirs) = (run(true), run(false));
            let tol = if kind == Kind::Float { 1e-6 } else { 2e-2 };
            for (what, a, b) in [("h", &ours[0], &theirs[0]), ("dg", &ours[1], &theirs[1]), ("du", &ours[2], &theirs[2])] {
                let rel = f64::try_from((a - b).abs().max()).unwrap() / f64::try_from(b.abs().max()).unwrap();
                assert!(rel <= tol, "{kind:?} {what}: {rel:.2e} of the largest");
            }
            assert!(ours[0].abs().max().double_value(&[]) > 0.1, "a real output");
        }
    }

    /// Without gradients the op gives the same h (and no partials are made).
    #[test]
    fn without_gradients_the_same_values() {
        let g = normal(Key::new(4), &[7, 9], Kind::Float, Device::Cpu).unwrap();
        let u = normal(Key::new(5), &[7, 9], Kind::Float, Device::Cpu).unwrap();
        let h = swiglu(&g, &u).unwrap();
        assert!(!h.requires_grad());
        assert!(h.equal(&swiglu_composite(&g, &u).unwrap().0));
    }

    #[test]
    fn mismatched_inputs_are_an_error() {
        let g = Tensor::zeros([2, 3], (Kind::Float, Device::Cpu));
        let u = Tensor::zeros([3, 2], (Kind::Float, Device::Cpu));
        assert!(swiglu(&g, &u).unwrap_err().to_string().contains("swiglu"));
    }
}
