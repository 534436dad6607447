//! What every launcher of our CUDA kernels (kernels/*.cu) shares: the grid size, the reduction ticket,
//! and [`attach_grad`], how a kernel that computes its own gradient joins tch autograd. Each op's
//! launcher sits beside its CPU reference (`worst_axis`, `rfs`, `rng`); nothing here knows an op.

use std::collections::HashMap;
use std::ffi::c_char;
use std::sync::{Mutex, OnceLock};

use tch::{Device, Kind, Tensor};

use crate::cuda::Gpu;
use crate::{OpsError, Result};

extern "C" {
    fn ogd_attach_grad(
        input: *mut torch_sys::C_tensor,
        value: *mut torch_sys::C_tensor,
        grad: *mut torch_sys::C_tensor,
        error: *mut *mut c_char,
    ) -> *mut torch_sys::C_tensor;
    fn ogd_lora_linear(
        x: *mut torch_sys::C_tensor,
        w: *mut torch_sys::C_tensor,
        bias: *mut torch_sys::C_tensor,
        a: *mut torch_sys::C_tensor,
        b: *mut torch_sys::C_tensor,
        keep: *mut torch_sys::C_tensor,
        scale: f64,
        w_scale: *mut torch_sys::C_tensor,
        fp8_gemms: i32,
        error: *mut *mut c_char,
    ) -> *mut torch_sys::C_tensor;
    fn ogd_attach_grad2(
        a: *mut torch_sys::C_tensor,
        b: *mut torch_sys::C_tensor,
        value: *mut torch_sys::C_tensor,
        partials: *mut torch_sys::C_tensor,
        error: *mut *mut c_char,
    ) -> *mut torch_sys::C_tensor;
    fn ogd_set_scale_kernel(f: ScaleFn);
    fn free(ptr: *mut std::ffi::c_void);
    fn strdup(s: *const c_char) -> *mut c_char;
    fn ogd_flash_varlen(
        q: *mut torch_sys::C_tensor,
        k: *mut torch_sys::C_tensor,
        v: *mut torch_sys::C_tensor,
        cu_q: *mut torch_sys::C_tensor,
        cu_k: *mut torch_sys::C_tensor,
        max_q: i64,
        max_k: i64,
        error: *mut *mut c_char,
    ) -> *mut torch_sys::C_tensor;
}

/// Causal attention of sequences of `lengths` packed one after another: q [total, heads, d], k and v
/// [total, kv heads, d] (kv heads dividing heads) -> [total, heads, d], by FlashAttention-2's
/// variable-length forward in one launch (csrc/autograd.cpp; CUDA, bf16 or f16, no gradient). None
/// where it does not apply (the caller attends sequence by sequence).
pub fn flash_varlen(q: &Tensor, k: &Tensor, v: &Tensor, lengths: &[i64]) -> Result<Option<Tensor>> {
    flash_varlen_kv(q, k, v, lengths, lengths)
}

/// [`flash_varlen`] where sequence i has `q_lengths[i]` queries and `k_lengths[i]` (no fewer) keys:
/// its queries are its last tokens, each attending to every key up to its own (a shared prefix's
/// keys first, then its own causally). q [Σ q_lengths, heads, d], k and v [Σ k_lengths, kv heads, d].
pub fn flash_varlen_kv(q: &Tensor, k: &Tensor, v: &Tensor, q_lengths: &[i64], k_lengths: &[i64]) -> Result<Option<Tensor>> {
    let (qs, ks) = (q.size(), k.size());
    let applies = q.device().is_cuda()
        && matches!(q.kind(), Kind::BFloat16 | Kind::Half)
        && k.kind() == q.kind()
        && v.kind() == q.kind()
        && !q.requires_grad()
        && !k.requires_grad()
        && !v.requires_grad()
        && qs.len() == 3
        && ks.len() == 3
        && v.size() == ks
        && ks[2] == qs[2]
        && ks[1] > 0
        && qs[1] % ks[1] == 0
        && qs[2] % 8 == 0
        && qs[2] <= 256
        && q_lengths.len() == k_lengths.len()
        && q_lengths.iter().zip(k_lengths).all(|(&lq, &lk)| lq > 0 && lk >= lq)
        && q_lengths.iter().sum::<i64>() == qs[0]
        && k_lengths.iter().sum::<i64>() == ks[0];
    if !applies {
        return Ok(None);
    }
    let cumulative = |lengths: &[i64]| -> Result<Tensor> {
        let mut cu = Vec::with_capacity(lengths.len() + 1);
        cu.push(0i32);
        for &l in lengths {
            let l = i32::try_from(l).map_err(|_| OpsError::Shape(format!("a packed sequence of {l} tokens")))?;
            cu.push(cu.last().copied().unwrap_or(0) + l);
        }
        Ok(Tensor::f_from_slice(&cu)?.f_to_device(q.device())?)
    };
    let (cu_q, cu_k) = (cumulative(q_lengths)?, cumulative(k_lengths)?);
    let longest = |lengths: &[i64]| lengths.iter().copied().max().unwrap_or(0);
    // The kernel takes each head's rows contiguous in d.
    let (q, k, v) = (q.f_contiguous()?, k.f_contiguous()?, v.f_contiguous()?);
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: five live tch tensors (at::Tensor*) the shim only reads; it returns a new heap tensor, or
    // null with a malloc'ed message.
    let out = unsafe { ogd_flash_varlen(q.as_ptr() as *mut _, k.as_ptr() as *mut _, v.as_ptr() as *mut _, cu_q.as_ptr() as *mut _, cu_k.as_ptr() as *mut _, longest(q_lengths), longest(k_lengths), &mut error) };
    shim_tensor(out, error).map(Some)
}

type ScaleFn = unsafe extern "C" fn(*mut torch_sys::C_tensor, *mut torch_sys::C_tensor) -> *mut c_char;

/// A shim result: the new tensor, or the shim's message as an error.
pub(crate) fn shim_tensor(out: *mut torch_sys::C_tensor, error: *mut c_char) -> Result<Tensor> {
    if out.is_null() {
        // SAFETY: on failure `error` is a NUL-terminated string from strdup.
        let msg = unsafe {
            let m = std::ffi::CStr::from_ptr(error).to_string_lossy().into_owned();
            free(error.cast());
            m
        };
        return Err(OpsError::Torch(tch::TchError::Torch(msg)));
    }
    // SAFETY: `out` is a new at::Tensor* we now own.
    Ok(unsafe { Tensor::from_ptr(out) })
}

/// The base weight of [`lora_linear`] in FP8 (`lora.fp8_base`, `crate::fp8`): `w` e4m3fn [out, in]
/// with `scale` [out] (f32, one per output row), made by `fp8::quantize_rows`, which also hands csrc
/// the CUDA kernels the node calls (before it, the node would run their composites).
#[derive(Clone, Copy)]
pub struct Fp8Weight<'a> {
    pub scale: &'a Tensor,
    pub gemms: Fp8Gemms,
}

/// Which of an FP8 weight's GEMMs run in FP8; the others are bf16 GEMMs against W dequantized.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Fp8Gemms {
    /// None: W is only stored in FP8 (its memory), x and dy stay bf16.
    None = 0,
    /// The forward's (x quantized per row).
    Forward = 1,
    /// The forward's and the input gradient's (dy times W's scales quantized per row).
    All = 2,
}

/// A frozen linear and its LoRA adapter as one autograd node (csrc/autograd.cpp `LoraLinear`):
/// `x W^T (+ bias) + scale (m(x) A^T) B^T`, m(x) = `where(keep, x, 0)` when `keep` (dropout's mask) is
/// given. Its backward adds the adapter's input gradient inside the base's GEMM (or in one masked add
/// under dropout) instead of autograd's separate sum, and gives W and the bias no gradient. With
/// `fp8`, `w` is e4m3fn and the base's GEMMs are FP8 ones.
#[allow(clippy::too_many_arguments)]
pub fn lora_linear(x: &Tensor, w: &Tensor, bias: Option<&Tensor>, a: &Tensor, b: &Tensor, keep: Option<&Tensor>, scale: f64, fp8: Option<Fp8Weight>) -> Result<Tensor> {
    let mut error: *mut c_char = std::ptr::null_mut();
    let ptr = |t: Option<&Tensor>| t.map_or(std::ptr::null_mut(), |t| t.as_ptr() as *mut _);
    // SAFETY: every non-null pointer is a live tch tensor (at::Tensor*) the shim only reads; it returns
    // a new heap tensor, or null with a malloc'ed message.
    let out = unsafe { ogd_lora_linear(ptr(Some(x)), ptr(Some(w)), ptr(bias), ptr(Some(a)), ptr(Some(b)), ptr(keep), scale, ptr(fp8.map(|f| f.scale)), fp8.map_or(0, |f| f.gemms as i32), &mut error) };
    shim_tensor(out, error)
}

/// A tensor equal to `value` whose backward hands `input` the gradient `grad * grad_output`
/// (csrc/autograd.cpp): how a kernel that computes its own gradient joins tch autograd. On CUDA `grad`
/// is scaled in place by [`scale_unless_one`] and handed on (no pass over it for loss.backward()'s
/// seed of 1), so `grad` must be the caller's own buffer, used for nothing else, and the graph
/// backpropagated through once.
pub fn attach_grad(input: &Tensor, value: &Tensor, grad: &Tensor) -> Result<Tensor> {
    install_scale_kernel();
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: the three pointers are live tch tensors (at::Tensor*); the shim only reads them and
    // returns a new heap tensor, or null with a malloc'ed message.
    let out = unsafe { ogd_attach_grad(input.as_ptr() as *mut _, value.as_ptr() as *mut _, grad.as_ptr() as *mut _, &mut error) };
    shim_tensor(out, error)
}

/// `grad *= scale` in place unless `scale` (one element, any float kind) is exactly 1: on CUDA (f32,
/// f64, bf16 contiguous `grad`) one launch of kernels/scale.cu, which reads the scalar on the device (no
/// host synchronisation) and returns at once for 1; elsewhere the same by tensor ops (the scalar read on
/// the host). Each product is the one `grad.mul(scale)` forms: the scalar rounded to grad's dtype first
/// (a 0-dim operand takes the tensor's), bf16 then multiplied in f32 and rounded once.
pub fn scale_unless_one(grad: &Tensor, scale: &Tensor) -> Result<()> {
    if scale.numel() != 1 {
        return Err(OpsError::Tensor { name: "scale", expected: "one element".into(), found: format!("{:?}", scale.size()) });
    }
    let Device::Cuda(ordinal) = grad.device() else {
        if f64::try_from(scale.f_reshape([-1])?.f_get(0)?)? != 1.0 {
            let _ = grad.shallow_clone().f_mul_(&scale.f_reshape([])?)?;
        }
        return Ok(());
    };
    let kind = grad.kind();
    let (function, scale_kind) = match kind {
        Kind::Float => ("scale_unless_one_f32", Kind::Float),
        Kind::Double => ("scale_unless_one_f64", Kind::Double),
        Kind::BFloat16 => ("scale_unless_one_bf16", Kind::Float),
        _ => return Err(OpsError::Tensor { name: "grad", expected: "f32, f64 or bf16".into(), found: format!("{kind:?}") }),
    };
    if !grad.is_contiguous() {
        return Err(OpsError::Tensor { name: "grad", expected: "contiguous".into(), found: format!("strides {:?}", grad.stride()) });
    }
    let gpu = Gpu::get(ordinal)?;
    let f = gpu.function("scale", function)?;
    let n = grad.numel() as i64;
    if n == 0 {
        return Ok(());
    }
    let mut g = crate::cuda::kernel_arg(&gpu, "grad", grad, kind)?;
    let scale = scale.f_reshape([])?.f_to_kind(kind)?.f_to_kind(scale_kind)?.f_contiguous()?;
    let mut s = crate::cuda::kernel_arg(&gpu, "scale", &scale, scale_kind)?;
    let mut n_arg = n;
    let mut params: Vec<*mut std::ffi::c_void> = vec![(&mut g as *mut u64).cast(), (&mut s as *mut u64).cast(), (&mut n_arg as *mut i64).cast()];
    let grid = grid_for(&gpu, &f, n as usize)?;
    // SAFETY: the parameters match the kernel's; grad holds n elements of `kind` and scale one of
    // `scale_kind` on this device, both the caller's live tensors.
    unsafe { launch_on_torch_stream(&f, ordinal, (grid, 1, 1), (THREADS, 1, 1), &mut params, "launching scale_unless_one") }
}

/// Hand csrc's AttachGrad [`scale_unless_one`] (once, where a CUDA driver is present; without one
/// its backward multiplies out of place).
fn install_scale_kernel() {
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        if crate::cuda::driver_present() {
            // SAFETY: a plain function pointer, valid for the program's life.
            unsafe { ogd_set_scale_kernel(scale_hook) };
        }
    });
}

unsafe extern "C" fn scale_hook(grad: *mut torch_sys::C_tensor, scale: *mut torch_sys::C_tensor) -> *mut c_char {
    let run = || -> Result<()> {
        // Borrowed, not owned: ManuallyDrop keeps tch from freeing csrc's tensors.
        // SAFETY: csrc passes live at::Tensor*.
        let (g, s) = unsafe { (std::mem::ManuallyDrop::new(Tensor::from_ptr(grad)), std::mem::ManuallyDrop::new(Tensor::from_ptr(scale))) };
        scale_unless_one(&g, &s)
    };
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(Ok(())) => std::ptr::null_mut(),
        Ok(Err(e)) => c_message(&e.to_string()),
        Err(_) => c_message("the scale kernel panicked"),
    }
}

/// `m` as csrc's hooks return a message: a malloc'ed NUL-terminated copy (csrc frees it).
pub(crate) fn c_message(m: &str) -> *mut c_char {
    let c = std::ffi::CString::new(m.replace('\0', " ")).unwrap_or_default();
    // SAFETY: a valid NUL-terminated string; strdup's copy is malloc'ed.
    unsafe { strdup(c.as_ptr()) }
}

/// [`attach_grad`] for an elementwise op of two same-shaped inputs: `partials` [2, *value.shape] holds
/// d value / d a and d value / d b; backward multiplies both by the output's gradient in one kernel.
pub fn attach_grad2(a: &Tensor, b: &Tensor, value: &Tensor, partials: &Tensor) -> Result<Tensor> {
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: the four pointers are live tch tensors (at::Tensor*); the shim only reads them and
    // returns a new heap tensor, or null with a malloc'ed message.
    let out = unsafe { ogd_attach_grad2(a.as_ptr() as *mut _, b.as_ptr() as *mut _, value.as_ptr() as *mut _, partials.as_ptr() as *mut _, &mut error) };
    shim_tensor(out, error)
}

/// Launch `f` of device `ordinal` on libtorch's current stream (`graph::current_stream`), so that the
/// launch is ordered with torch's ops and joins a CUDA graph being captured; the legacy default stream
/// (torch's own outside a capture) where the graph shim was not built. `params`: one pointer to each
/// argument's value, in the kernel's order.
///
/// # Safety
/// `params` must match `f`'s parameters, and every device buffer they name must stay allocated until
/// the launch has run (torch's caching allocator keeps a tensor's memory for its stream's later work).
pub(crate) unsafe fn launch_on_torch_stream(f: &cudarc::driver::CudaFunction, ordinal: usize, grid: (u32, u32, u32), block: (u32, u32, u32), params: &mut [*mut std::ffi::c_void], what: &'static str) -> Result<()> {
    let stream = crate::graph::current_stream(ordinal).unwrap_or(std::ptr::null_mut());
    // SAFETY: the caller's contract above.
    unsafe { cudarc::driver::result::launch_kernel(f.cu_function(), grid, block, 0, stream, params) }.map_err(OpsError::driver(what))
}

/// Threads per block of every launch.
pub(crate) const THREADS: u32 = 256;

/// Blocks of [`THREADS`] for `n` elements of kernel `f`: enough to fill the device, no more than can
/// be resident at once (at most 8 a multiprocessor, fewer where `f`'s registers allow fewer), so a
/// grid-stride kernel runs in one wave with no partly filled second one, and the per-block partial
/// sums stay few. (A fixed 8 a multiprocessor ran the worst-axis kernel, 41 registers a thread, as a
/// wave of 6 blocks a multiprocessor and a second of 2: ncu, an H200, 2026-12-25.)
pub(crate) fn grid_for(gpu: &Gpu, f: &cudarc::driver::CudaFunction, n: usize) -> Result<u32> {
    // The cap, read from the driver once a kernel (launchers run per layer and per step).
    static CAPS: OnceLock<Mutex<HashMap<usize, usize>>> = OnceLock::new();
    let key = f.cu_function() as usize;
    let cached = CAPS.get_or_init(Default::default).lock().expect("grid cap table poisoned").get(&key).copied();
    let cap = match cached {
        Some(c) => c,
        None => {
            let sms = gpu
                .context()
                .attribute(cudarc::driver::sys::CUdevice_attribute::CU_DEVICE_ATTRIBUTE_MULTIPROCESSOR_COUNT)
                .map_err(OpsError::driver("reading the multiprocessor count"))? as usize;
            let resident = f.occupancy_max_active_blocks_per_multiprocessor(THREADS, 0, None).map_err(OpsError::driver("reading a kernel's occupancy"))?.clamp(1, 8) as usize;
            let c = sms.max(1) * resident;
            CAPS.get_or_init(Default::default).lock().expect("grid cap table poisoned").insert(key, c);
            c
        }
    };
    Ok(n.div_ceil(THREADS as usize).clamp(1, cap) as u32)
}

/// The reduction ticket of each device: zeroed once; the kernel's last block resets it.
pub(crate) fn with_ticket<R>(ordinal: usize, f: impl FnOnce(&Tensor) -> Result<R>) -> Result<R> {
    static TICKETS: OnceLock<Mutex<HashMap<usize, Tensor>>> = OnceLock::new();
    let mut map = TICKETS.get_or_init(Default::default).lock().expect("ticket table poisoned");
    if let std::collections::hash_map::Entry::Vacant(e) = map.entry(ordinal) {
        e.insert(Tensor::f_zeros([1], (Kind::Int, Device::Cuda(ordinal)))?);
    }
    f(&map[&ordinal])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The CPU path of `scale_unless_one` (the GPU kernel is held to `grad.mul(scale)` by doctor's
    /// `attach-grad-scale`): 1 leaves the gradient as it is, any other scalar multiplies it as mul does,
    /// a scale of more than one element is refused; and attach_grad's backward scales by the upstream.
    #[test]
    fn scale_unless_one_multiplies_by_anything_but_one() {
        let g = Tensor::from_slice(&[1.5f32, -2.0, 0.0, 3.25]);
        let kept = g.copy();
        scale_unless_one(&kept, &Tensor::from(1.0f32)).unwrap();
        assert!(kept.equal(&g));
        let scaled = g.copy();
        scale_unless_one(&scaled, &Tensor::from_slice(&[0.37f32])).unwrap();
        assert!(scaled.equal(&(&g * Tensor::from(0.37f32))));
        let gb = (&g * 1.37).to_kind(Kind::BFloat16);
        let scaled = gb.copy();
        scale_unless_one(&scaled, &Tensor::from(0.37f32)).unwrap();
        assert!(scaled.equal(&(&gb * Tensor::from(0.37f32))), "bf16 times an f32 scalar, as mul forms it");
        let e = scale_unless_one(&g.copy(), &Tensor::from_slice(&[1.0f32, 2.0])).unwrap_err().to_string();
        assert!(e.contains("scale") && e.contains("one element"), "{e}");
        let x = Tensor::from_slice(&[0.0f32, 0.0, 0.0, 0.0]).set_requires_grad(true);
        let v = attach_grad(&x, &Tensor::from(2.0f32), &g).unwrap();
        (v * 0.5).backward();
        assert!(x.grad().equal(&(&g * Tensor::from(0.5f32))));
    }
}
