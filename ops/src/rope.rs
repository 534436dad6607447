//! RoPE over a whole sequence in one launch (kernels/rope.cu): the prefill's and the batch-1 decoder
//! prediction's q and k rotated on their projections' layout, where the composite (`Rope::apply_seq`
//! in ogd-models: a roll, two multiplies over broadcast tables, an add) takes four launches a tensor.
//! The kernel rounds each product and the sum as the composite does, so the two agree bit for bit
//! (doctor's `rope-seq-kernel`). [`apply_seq`] is for tensors that take no gradient; [`apply_seq_grad`]
//! is the same kernel as one autograd node (csrc/autograd.cpp `RopeSeq`) whose backward is the kernel
//! again with the sin table negated: the training steps' RoPE, where autograd's composite takes about
//! twelve strided launches a layer and tensor (doctor's `rope-grad-kernel`).

use std::ffi::c_char;

use tch::{Device, Kind, Tensor};

use crate::Result;

extern "C" {
    fn ogd_set_rope_kernel(f: KernelFn);
    fn ogd_rope_seq(x: *mut torch_sys::C_tensor, cos: *mut torch_sys::C_tensor, sin: *mut torch_sys::C_tensor, composite: i32, error: *mut *mut c_char) -> *mut torch_sys::C_tensor;
}

type KernelFn = unsafe extern "C" fn(*mut torch_sys::C_tensor, *mut torch_sys::C_tensor, *mut torch_sys::C_tensor, *mut *mut torch_sys::C_tensor) -> *mut c_char;

/// x [B, S, heads, d] (contiguous bf16 on CUDA) rotated by `cos` and the signed sin `sin_signed`
/// ([S, d], or [B, 1, S, d] for per-sample positions, x's dtype): `x cos + roll(x, d/2) sin'`. None
/// where the kernel does not apply (another device or dtype, a gradient to keep, tables of another
/// layout, an odd d): the caller runs the composite then.
pub fn apply_seq(x: &Tensor, cos: &Tensor, sin_signed: &Tensor) -> Result<Option<Tensor>> {
    if x.requires_grad() {
        return Ok(None);
    }
    launch(x, cos, sin_signed)
}

/// [`apply_seq`]'s rotation as one autograd node: x [B, S, heads, d] (any float dtype and device), the
/// tables as there. Forward and backward (dx = g cos - roll(g, d/2) sin_signed, the rotation's
/// transpose) each one kernel on CUDA in bf16, else autograd's composite ops
/// inside the node; with `composite`, those ops whatever the device (the reference the kernel is held
/// to). The values and gradients are the composite's bit for bit.
pub fn apply_seq_grad(x: &Tensor, cos: &Tensor, sin_signed: &Tensor, composite: bool) -> Result<Tensor> {
    install();
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: the three pointers are live tch tensors (at::Tensor*) the shim only reads; it returns a
    // new heap tensor, or null with a malloc'ed message.
    let out = unsafe { ogd_rope_seq(x.as_ptr() as *mut _, cos.as_ptr() as *mut _, sin_signed.as_ptr() as *mut _, composite as i32, &mut error) };
    crate::kernels::shim_tensor(out, error)
}

/// Hand csrc's RopeSeq the kernel (once, where a CUDA driver is present).
fn install() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if crate::cuda::driver_present() {
            // SAFETY: a plain function pointer, valid for the program's life.
            unsafe { ogd_set_rope_kernel(rope_hook) };
        }
    });
}

/// csrc's kernel hook: x (contiguous), the tables borrowed; the output handed over as a new heap
/// tensor, or null where the kernel does not apply; null, or a strdup'ed message.
unsafe extern "C" fn rope_hook(x: *mut torch_sys::C_tensor, cos: *mut torch_sys::C_tensor, sin: *mut torch_sys::C_tensor, out: *mut *mut torch_sys::C_tensor) -> *mut c_char {
    let run = || -> Result<()> {
        // Borrowed, not owned: ManuallyDrop keeps tch from freeing csrc's tensors.
        // SAFETY: csrc passes live at::Tensor*.
        let (x, c, s) = unsafe { (std::mem::ManuallyDrop::new(Tensor::from_ptr(x)), std::mem::ManuallyDrop::new(Tensor::from_ptr(cos)), std::mem::ManuallyDrop::new(Tensor::from_ptr(sin))) };
        let y = launch(&x, &c, &s)?;
        // SAFETY: csrc takes ownership of the output (and deletes it).
        unsafe {
            *out = match y {
                Some(mut y) => {
                    let p = y.as_mut_ptr();
                    std::mem::forget(y);
                    p
                }
                None => std::ptr::null_mut(),
            };
        }
        Ok(())
    };
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(Ok(())) => std::ptr::null_mut(),
        Ok(Err(e)) => crate::kernels::c_message(&e.to_string()),
        Err(_) => crate::kernels::c_message("the RoPE kernel panicked"),
    }
}

/// One launch of `rope_seq_bf16` where it applies (see [`apply_seq`]), whether or not x takes a
/// gradient (the node's forward and backward run it under no autograd).
fn launch(x: &Tensor, cos: &Tensor, sin_signed: &Tensor) -> Result<Option<Tensor>> {
    let Device::Cuda(ordinal) = x.device() else { return Ok(None) };
    let size = x.size();
    if size.len() != 4 || x.kind() != Kind::BFloat16 || !x.is_contiguous() || !crate::cuda::driver_present() {
        return Ok(None);
    }
    let (b, s, heads, d) = (size[0], size[1], size[2], size[3]);
    let table = |t: &Tensor| -> Result<Option<Tensor>> {
        if t.kind() != Kind::BFloat16 || t.device() != x.device() {
            return Ok(None);
        }
        Ok(match t.size()[..] {
            [ts, td] if ts == s && td == d => Some(t.f_contiguous()?),
            [tb, 1, ts, td] if tb == b && ts == s && td == d => Some(t.f_contiguous()?.f_view([b, s, d])?),
            _ => None,
        })
    };
    let (Some(c), Some(sn)) = (table(cos)?, table(sin_signed)?) else { return Ok(None) };
    if d % 2 != 0 || c.size() != sn.size() {
        return Ok(None);
    }
    let per_sample = c.dim() == 3;
    let out = Tensor::f_empty(size.as_slice(), (Kind::BFloat16, x.device()))?;
    if x.numel() == 0 {
        return Ok(Some(out));
    }
    use crate::cuda::{kernel_arg, Gpu};
    let gpu = Gpu::get(ordinal)?;
    let mut ptrs = [kernel_arg(&gpu, "x", x, Kind::BFloat16)?, kernel_arg(&gpu, "cos", &c, Kind::BFloat16)?, kernel_arg(&gpu, "sin", &sn, Kind::BFloat16)?, kernel_arg(&gpu, "out", &out, Kind::BFloat16)?];
    let vec = d % 16 == 0 && ptrs.iter().all(|p| p % 16 == 0);
    let (mut rows, mut h, mut dd, mut seq, mut ps, mut v) = (b * s, heads as i32, d as i32, s, per_sample as i32, vec as i32);
    let f = gpu.function("rope", "rope_seq_bf16")?;
    let mut params: Vec<*mut std::ffi::c_void> = ptrs.iter_mut().map(|p| (p as *mut u64).cast()).collect();
    params.extend([(&mut rows as *mut i64).cast(), (&mut h as *mut i32).cast(), (&mut dd as *mut i32).cast(), (&mut seq as *mut i64).cast(), (&mut ps as *mut i32).cast(), (&mut v as *mut i32).cast()]);
    let items = (b * s * heads * d / if vec { 8 } else { 1 }) as usize;
    let grid = crate::kernels::grid_for(&gpu, &f, items)?;
    // SAFETY: the ten parameters match the kernel's; x, the tables (contiguous, [S or B x S, d]) and out
    // hold what the sizes say on this device, x and the tables borrowed, out returned.
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, (grid, 1, 1), (crate::kernels::THREADS, 1, 1), &mut params, "launching rope_seq_bf16") }?;
    Ok(Some(out))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Autograd's composite, as `Rope::apply_seq` in ogd-models writes it: the reference.
    fn composite(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Tensor {
        let heads = |t: &Tensor| if t.dim() == 2 { t.unsqueeze(1) } else { t.transpose(1, 2) };
        let d = x.size()[3];
        x * heads(cos) + x.roll([d / 2], [-1]) * heads(sin)
    }

    /// Tables as ogd-models builds them: cos and the signed sin of cat(freqs, freqs).
    fn tables(rows: &[i64], s: i64, d: i64, kind: Kind) -> (Tensor, Tensor) {
        let freqs = Tensor::randn([s, d / 2], (Kind::Float, Device::Cpu)) * 3.0;
        let emb = Tensor::cat(&[&freqs, &freqs], -1);
        let (cos, sin) = (emb.cos().to_kind(kind), emb.sin().to_kind(kind));
        let signed = Tensor::cat(&[sin.narrow(-1, 0, d / 2).neg(), sin.narrow(-1, d / 2, d / 2)], -1);
        match rows {
            [b] => (cos.unsqueeze(0).expand([*b, s, d], false).unsqueeze(1).contiguous(), signed.unsqueeze(0).expand([*b, s, d], false).unsqueeze(1).contiguous()),
            _ => (cos, signed),
        }
    }

    /// The node's values and gradients are autograd's composite's bit for bit, f32 and bf16, tables
    /// of [S, d] and [B, 1, S, d], an upstream gradient in the transposed layout attention hands back.
    #[test]
    fn the_node_is_the_composite_bit_for_bit() {
        tch::manual_seed(7);
        for kind in [Kind::Float, Kind::BFloat16] {
            for per_sample in [false, true] {
                let (b, s, h, d) = (2, 11, 3, 16);
                let (cos, sin) = tables(if per_sample { &[2] } else { &[] }, s, d, kind);
                let x0 = Tensor::randn([b, s, h, d], (Kind::Float, Device::Cpu)).to_kind(kind);
                let up = Tensor::randn([b, h, s, d], (Kind::Float, Device::Cpu)).to_kind(kind);
                let run = |node: bool| {
                    let x = x0.detach().set_requires_grad(true);
                    let y = if node { apply_seq_grad(&x, &cos, &sin, false).unwrap() } else { composite(&x, &cos, &sin) };
                    // As attention takes it: [B, heads, S, d], so the gradient comes back transposed.
                    (y.transpose(1, 2) * &up).sum(Kind::Float).backward();
                    (y.detach(), x.grad())
                };
                let ((y1, g1), (y0, g0)) = (run(true), run(false));
                let what = format!("{kind:?}, per-sample tables {per_sample}");
                assert!(y1.equal(&y0), "{what}: values differ by {}", (&y1 - &y0).abs().max().double_value(&[]));
                assert!(g1.equal(&g0), "{what}: gradients differ by {}", (&g1 - &g0).abs().max().double_value(&[]));
                assert!(g1.abs().sum(Kind::Float).double_value(&[]) > 0.0, "{what}: no gradient");
            }
        }
    }
}
