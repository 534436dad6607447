//! FP8 (e4m3fn) for frozen weights: LoRA training's base weights (`lora.fp8_base`) and layers that take
//! no gradient at all ([`frozen_linear`]: the frozen vision tower, `decoder.fp8_vision`): the weights stored
//! with one scale per output row, the activations (and, optionally, the input gradients) quantized per
//! row on the fly, the GEMMs cuBLAS's FP8 ones with both scales in the epilogue (Hopper runs them at
//! twice bf16's rate). The autograd node is csrc `LoraLinear` ([`crate::kernels::lora_linear`] with a
//! weight scale); this module holds the three operations it calls, each our kernel on CUDA
//! (kernels/fp8.cu) and csrc's tensor-op composite elsewhere, the kernels written to equal them bit for bit
//! (doctor's `fp8-linear` compares them; its one GPU run found the quantizer's row scale rounded
//! differently, since fixed and not rerun): the row-wise
//! quantizer (one read of each row, a byte written per element), the weight's transpose for the input
//! gradient's FP8 GEMM (cuBLAS's takes K-major operands only) and its dequantization for the bf16 one.
//!
//! Quantization of a row v: amax = max |v| (at least 1e-12), q = e4m3(clamp(v * (448 / amax), +-448)),
//! scale = amax / 448, so that v ~= q * scale with e4m3's 3 mantissa bits (a relative error of at most
//! 2^-4 for each element above the subnormals).

use std::ffi::c_char;
use std::sync::Once;

use tch::{Device, Kind, Tensor};

use crate::{OpsError, Result};

extern "C" {
    fn ogd_set_fp8_kernel(op: i32, f: KernelFn);
    fn ogd_fp8_op(op: i32, a: *mut torch_sys::C_tensor, b: *mut torch_sys::C_tensor, composite: i32, out1: *mut *mut torch_sys::C_tensor, out2: *mut *mut torch_sys::C_tensor, error: *mut *mut c_char) -> i32;
    fn free(ptr: *mut std::ffi::c_void);
}

type KernelFn = unsafe extern "C" fn(*mut torch_sys::C_tensor, *mut torch_sys::C_tensor, *mut *mut torch_sys::C_tensor, *mut *mut torch_sys::C_tensor) -> *mut c_char;

/// The largest magnitude of e4m3fn: what each row's amax maps to.
pub const E4M3_MAX: f64 = 448.0;

/// csrc's FP8 operations, by their number there.
#[derive(Clone, Copy)]
enum Op {
    QuantizeRows = 0,
    Transpose = 1,
    DequantizeRows = 2,
}

/// `x` [rows, cols] quantized per row (times `col_scale` [cols], f32, when given): (q e4m3fn [rows,
/// cols], scale f32 [rows]). The kernel on CUDA bf16, else the composite.
pub fn quantize_rows(x: &Tensor, col_scale: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
    check_rows(x, col_scale)?;
    let (q, s) = call(Op::QuantizeRows, x, col_scale, false)?;
    Ok((q, s.ok_or_else(|| missing("quantize_rows"))?))
}

/// [`quantize_rows`] by the tensor ops on any device: the CPU path and the kernel's reference.
pub fn quantize_rows_composite(x: &Tensor, col_scale: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
    check_rows(x, col_scale)?;
    let (q, s) = call(Op::QuantizeRows, x, col_scale, true)?;
    Ok((q, s.ok_or_else(|| missing("quantize_rows"))?))
}

/// q * scale (per row) in `kind`: the weight an FP8 layer stands for (the kernel on CUDA, in bf16).
pub fn dequantize(q: &Tensor, scale: &Tensor, kind: Kind) -> Result<Tensor> {
    Ok(call(Op::DequantizeRows, q, Some(scale), false)?.0.f_to_kind(kind)?)
}

/// [`dequantize`] by the tensor ops (f32, then `kind`).
pub fn dequantize_composite(q: &Tensor, scale: &Tensor, kind: Kind) -> Result<Tensor> {
    Ok(call(Op::DequantizeRows, q, Some(scale), true)?.0.f_to_kind(kind)?)
}

/// An FP8 [rows, cols] matrix transposed, contiguous (the kernel on CUDA; `composite`: libtorch's copy).
pub fn transpose(q: &Tensor, composite: bool) -> Result<Tensor> {
    Ok(call(Op::Transpose, q, None, composite)?.0)
}

/// x [..., in] times a frozen FP8 weight w_q [out, in] (e4m3fn, scale w_s [out] f32) transposed,
/// plus `bias` [out]: y [..., out] in x's dtype. x is quantized per row ([`quantize_rows`]) and the
/// product is cuBLAS's FP8 GEMM with both scales in its epilogue on CUDA (bf16 x); elsewhere the same
/// products in f32 (e4m3 values multiply exactly there), scaled, rounded once: the CPU twin. For
/// layers that take no gradient (the frozen vision tower, `decoder.fp8_vision`): nothing here is
/// differentiable.
pub fn frozen_linear(x: &Tensor, w_q: &Tensor, w_s: &Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    let (out, input) = match w_q.size()[..] {
        [o, i] if w_q.kind() == Kind::Float8e4m3fn => (o, i),
        _ => return Err(OpsError::Tensor { name: "w_q", expected: "an e4m3fn [out, in] weight".into(), found: format!("{:?} {:?}", w_q.kind(), w_q.size()) }),
    };
    if w_s.size() != [out] || w_s.kind() != Kind::Float {
        return Err(OpsError::Tensor { name: "w_s", expected: format!("[{out}] f32"), found: format!("{:?} {:?}", w_s.size(), w_s.kind()) });
    }
    let mut shape = x.size();
    if shape.last() != Some(&input) {
        return Err(OpsError::Tensor { name: "x", expected: format!("[..., {input}]"), found: format!("{shape:?}") });
    }
    let kind = x.kind();
    let x2 = x.f_reshape([-1, input])?;
    let y = if x.device().is_cuda() {
        if kind != Kind::BFloat16 {
            return Err(OpsError::Tensor { name: "x", expected: "bf16 on CUDA (the FP8 GEMM's row-wise scales give bf16)".into(), found: format!("{kind:?}") });
        }
        let (x_q, x_s) = quantize_rows(&x2, None)?;
        let mut y = x_q.f_internal_scaled_mm(&w_q.f_tr()?, &x_s.f_view([-1, 1])?, &w_s.f_view([1, -1])?, None::<&Tensor>, None::<&Tensor>, Kind::BFloat16, false)?;
        match bias {
            Some(b) => y.f_add_(b)?,
            None => y,
        }
    } else {
        let (x_q, x_s) = quantize_rows_composite(&x2, None)?;
        let y = x_q.f_to_kind(Kind::Float)?.f_mm(&w_q.f_to_kind(Kind::Float)?.f_tr()?)?.f_mul(&x_s.f_view([-1, 1])?)?.f_mul(&w_s.f_view([1, -1])?)?.f_to_kind(kind)?;
        match bias {
            Some(b) => y.f_add(b)?,
            None => y,
        }
    };
    *shape.last_mut().expect("checked above") = out;
    Ok(y.f_view(shape.as_slice())?)
}

fn missing(op: &str) -> OpsError {
    OpsError::Tensor { name: "fp8", expected: format!("two outputs from {op}"), found: "one".into() }
}

fn check_rows(x: &Tensor, col_scale: Option<&Tensor>) -> Result<()> {
    let size = x.size();
    if size.len() != 2 {
        return Err(OpsError::Tensor { name: "x", expected: "[rows, cols]".into(), found: format!("{size:?}") });
    }
    if let Some(c) = col_scale {
        if c.size() != [size[1]] || c.kind() != Kind::Float {
            return Err(OpsError::Tensor { name: "col_scale", expected: format!("[{}] f32", size[1]), found: format!("{:?} {:?}", c.size(), c.kind()) });
        }
    }
    Ok(())
}

/// Hand csrc's FP8 node our CUDA kernels (once, where a CUDA driver is present).
pub fn install() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if crate::cuda::driver_present() {
            // SAFETY: plain function pointers, valid for the program's life.
            unsafe {
                ogd_set_fp8_kernel(Op::QuantizeRows as i32, quantize_rows_hook);
                ogd_set_fp8_kernel(Op::Transpose as i32, transpose_hook);
                ogd_set_fp8_kernel(Op::DequantizeRows as i32, dequantize_hook);
            }
        }
    });
}

fn call(op: Op, a: &Tensor, b: Option<&Tensor>, composite: bool) -> Result<(Tensor, Option<Tensor>)> {
    install();
    let (mut o1, mut o2, mut error) = (std::ptr::null_mut(), std::ptr::null_mut(), std::ptr::null_mut());
    let b = b.map_or(std::ptr::null_mut(), |c| c.as_ptr() as *mut _);
    // SAFETY: a and b are live tch tensors the shim only reads; on success it hands back one or two new
    // heap tensors, on failure a malloc'ed message.
    let rc = unsafe { ogd_fp8_op(op as i32, a.as_ptr() as *mut _, b, composite as i32, &mut o1, &mut o2, &mut error) };
    if rc != 0 {
        // SAFETY: a NUL-terminated string from strdup.
        let msg = unsafe {
            let m = std::ffi::CStr::from_ptr(error).to_string_lossy().into_owned();
            free(error.cast());
            m
        };
        return Err(OpsError::Torch(tch::TchError::Torch(msg)));
    }
    // SAFETY: new at::Tensor* we now own (the second null where the op has one output).
    Ok(unsafe { (Tensor::from_ptr(o1), if o2.is_null() { None } else { Some(Tensor::from_ptr(o2)) }) })
}

/// One of csrc's kernel hooks around `f`: a (CUDA, 2-d, contiguous) and b (or null) borrowed; the
/// outputs handed over as new heap tensors; null, or a strdup'ed message.
unsafe fn hook(a: *mut torch_sys::C_tensor, b: *mut torch_sys::C_tensor, out1: *mut *mut torch_sys::C_tensor, out2: *mut *mut torch_sys::C_tensor, f: fn(&Tensor, Option<&Tensor>) -> Result<(Tensor, Option<Tensor>)>) -> *mut c_char {
    let run = || -> Result<()> {
        // Borrowed, not owned: ManuallyDrop keeps tch from freeing csrc's tensors.
        // SAFETY: csrc passes live at::Tensor*.
        let a = std::mem::ManuallyDrop::new(unsafe { Tensor::from_ptr(a) });
        let b = if b.is_null() { None } else { Some(std::mem::ManuallyDrop::new(unsafe { Tensor::from_ptr(b) })) };
        let (mut t1, t2) = f(&a, b.as_deref())?;
        // SAFETY: csrc takes ownership of the outputs (and deletes them).
        unsafe {
            *out1 = t1.as_mut_ptr();
            *out2 = match t2 {
                Some(mut t) => {
                    let p = t.as_mut_ptr();
                    std::mem::forget(t);
                    p
                }
                None => std::ptr::null_mut(),
            };
        }
        std::mem::forget(t1);
        Ok(())
    };
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(Ok(())) => std::ptr::null_mut(),
        Ok(Err(e)) => crate::kernels::c_message(&e.to_string()),
        Err(_) => crate::kernels::c_message("an FP8 kernel panicked"),
    }
}

unsafe extern "C" fn quantize_rows_hook(a: *mut torch_sys::C_tensor, b: *mut torch_sys::C_tensor, o1: *mut *mut torch_sys::C_tensor, o2: *mut *mut torch_sys::C_tensor) -> *mut c_char {
    // SAFETY: csrc's hook contract, passed on.
    unsafe { hook(a, b, o1, o2, |x, c| quantize_rows_cuda(x, c).map(|(q, s)| (q, Some(s)))) }
}

unsafe extern "C" fn transpose_hook(a: *mut torch_sys::C_tensor, b: *mut torch_sys::C_tensor, o1: *mut *mut torch_sys::C_tensor, o2: *mut *mut torch_sys::C_tensor) -> *mut c_char {
    // SAFETY: csrc's hook contract, passed on.
    unsafe { hook(a, b, o1, o2, |q, _| transpose_cuda(q).map(|t| (t, None))) }
}

unsafe extern "C" fn dequantize_hook(a: *mut torch_sys::C_tensor, b: *mut torch_sys::C_tensor, o1: *mut *mut torch_sys::C_tensor, o2: *mut *mut torch_sys::C_tensor) -> *mut c_char {
    // SAFETY: csrc's hook contract, passed on.
    unsafe {
        hook(a, b, o1, o2, |q, s| match s {
            Some(s) => dequantize_cuda(q, s).map(|t| (t, None)),
            None => Err(OpsError::Tensor { name: "scale", expected: "the rows' scales".into(), found: "none".into() }),
        })
    }
}

/// One launch of `quantize_rows_e4m3_bf16`, one block a row, on libtorch's current stream.
fn quantize_rows_cuda(x: &Tensor, col: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
    use crate::cuda::{kernel_arg, Gpu};
    let ordinal = cuda_ordinal(x, "x")?;
    let gpu = Gpu::get(ordinal)?;
    let (rows, cols) = (x.size()[0], x.size()[1]);
    let q = Tensor::f_empty([rows, cols], (Kind::Float8e4m3fn, x.device()))?;
    let mut s = Tensor::f_empty([rows], (Kind::Float, x.device()))?;
    if rows == 0 || cols == 0 {
        return Ok((q, s.f_fill_(1e-12 / E4M3_MAX)?));
    }
    let mut px = kernel_arg(&gpu, "x", x, Kind::BFloat16)?;
    let mut pc = match col {
        Some(c) => kernel_arg(&gpu, "col_scale", c, Kind::Float)?,
        None => 0u64,
    };
    let (mut pq, mut ps) = (kernel_arg(&gpu, "q", &q, Kind::Float8e4m3fn)?, kernel_arg(&gpu, "scale", &s, Kind::Float)?);
    let vec = cols % 8 == 0 && px % 16 == 0 && pq % 8 == 0;
    let per_thread = if vec { cols / 8 } else { cols };
    let threads = ((per_thread + 31) / 32 * 32).clamp(32, 1024) as u32;
    let (mut c, mut v) = (cols as i32, vec as i32);
    let f = gpu.function("fp8", "quantize_rows_e4m3_bf16")?;
    let mut params: [*mut std::ffi::c_void; 6] = [
        (&mut px as *mut u64).cast(),
        (&mut pc as *mut u64).cast(),
        (&mut pq as *mut u64).cast(),
        (&mut ps as *mut u64).cast(),
        (&mut c as *mut i32).cast(),
        (&mut v as *mut i32).cast(),
    ];
    // SAFETY: the six parameters match the kernel's; x (and col) are the caller's live borrows, q and
    // s (returned) hold rows x cols bytes and rows floats on this device.
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, (rows as u32, 1, 1), (threads, 1, 1), &mut params, "launching quantize_rows_e4m3_bf16") }?;
    Ok((q, s))
}

fn cuda_ordinal(t: &Tensor, name: &'static str) -> Result<usize> {
    match t.device() {
        Device::Cuda(o) => Ok(o),
        d => Err(OpsError::Tensor { name, expected: "a CUDA tensor".into(), found: format!("{d:?}") }),
    }
}

/// One launch of `transpose_u8` (64 x 64 tiles) for an e4m3fn [rows, cols] matrix.
fn transpose_cuda(q: &Tensor) -> Result<Tensor> {
    use crate::cuda::{kernel_arg, Gpu};
    let ordinal = cuda_ordinal(q, "q")?;
    let gpu = Gpu::get(ordinal)?;
    let (rows, cols) = (q.size()[0], q.size()[1]);
    if rows % 4 != 0 || cols % 4 != 0 {
        return Ok(q.f_tr()?.f_contiguous()?);
    }
    let out = Tensor::f_empty([cols, rows], (Kind::Float8e4m3fn, q.device()))?;
    if rows == 0 || cols == 0 {
        return Ok(out);
    }
    let (mut pi, mut po) = (kernel_arg(&gpu, "q", q, Kind::Float8e4m3fn)?, kernel_arg(&gpu, "out", &out, Kind::Float8e4m3fn)?);
    let (mut r, mut c) = (rows as i32, cols as i32);
    let f = gpu.function("fp8", "transpose_u8")?;
    let mut params: [*mut std::ffi::c_void; 4] = [(&mut pi as *mut u64).cast(), (&mut po as *mut u64).cast(), (&mut r as *mut i32).cast(), (&mut c as *mut i32).cast()];
    let grid = ((cols as u32).div_ceil(64), (rows as u32).div_ceil(64), 1);
    // SAFETY: the four parameters match the kernel's; q (the caller's borrow) and out (returned) hold
    // rows x cols bytes on this device, both contiguous, rows and cols multiples of 4.
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, grid, (16, 16, 1), &mut params, "launching transpose_u8") }?;
    Ok(out)
}

/// One launch of `dequantize_rows_e4m3_bf16`: q [rows, cols] times its rows' scales, in bf16.
fn dequantize_cuda(q: &Tensor, scale: &Tensor) -> Result<Tensor> {
    use crate::cuda::{kernel_arg, Gpu};
    let ordinal = cuda_ordinal(q, "q")?;
    let gpu = Gpu::get(ordinal)?;
    let (rows, cols) = (q.size()[0], q.size()[1]);
    if scale.size() != [rows] {
        return Err(OpsError::Tensor { name: "scale", expected: format!("[{rows}]"), found: format!("{:?}", scale.size()) });
    }
    let scale = scale.f_contiguous()?;
    let out = Tensor::f_empty([rows, cols], (Kind::BFloat16, q.device()))?;
    let n = rows * cols;
    if n == 0 {
        return Ok(out);
    }
    let (mut pq, mut ps, mut po) = (kernel_arg(&gpu, "q", q, Kind::Float8e4m3fn)?, kernel_arg(&gpu, "scale", &scale, Kind::Float)?, kernel_arg(&gpu, "out", &out, Kind::BFloat16)?);
    let vec = cols % 8 == 0 && pq % 8 == 0 && po % 16 == 0;
    let (mut n_arg, mut c, mut v) = (n, cols as i32, vec as i32);
    let f = gpu.function("fp8", "dequantize_rows_e4m3_bf16")?;
    let mut params: [*mut std::ffi::c_void; 6] = [
        (&mut pq as *mut u64).cast(),
        (&mut ps as *mut u64).cast(),
        (&mut po as *mut u64).cast(),
        (&mut n_arg as *mut i64).cast(),
        (&mut c as *mut i32).cast(),
        (&mut v as *mut i32).cast(),
    ];
    let grid = crate::kernels::grid_for(&gpu, &f, if vec { n as usize / 8 } else { n as usize })?;
    // SAFETY: the six parameters match the kernel's; q and scale (borrows) and out (returned) hold n
    // bytes, rows floats and n bf16 on this device, contiguous.
    unsafe { crate::kernels::launch_on_torch_stream(&f, ordinal, (grid, 1, 1), (crate::kernels::THREADS, 1, 1), &mut params, "launching dequantize_rows_e4m3_bf16") }?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::rng::{normal, Key};

    /// The composite's scale is each row's amax / 448, |q| <= 448 with the row's largest at 448, and
    /// q * scale is within e4m3's rounding of v (2^-4 relative, or the subnormal step near zero).
    #[test]
    fn rows_quantize_to_within_e4m3s_rounding() {
        let x = (normal(Key::new(1), &[6, 48], Kind::Float, Device::Cpu).unwrap() * normal(Key::new(2), &[6, 1], Kind::Float, Device::Cpu).unwrap().exp()).to_kind(Kind::BFloat16);
        let col = normal(Key::new(3), &[48], Kind::Float, Device::Cpu).unwrap().abs() + 0.5;
        for c in [None, Some(&col)] {
            let (q, s) = quantize_rows(&x, c).unwrap();
            assert_eq!((q.kind(), s.size()), (Kind::Float8e4m3fn, vec![6]));
            let v = match c {
                Some(c) => x.to_kind(Kind::Float) * c,
                None => x.to_kind(Kind::Float),
            };
            let amax = v.abs().amax([-1i64].as_slice(), false);
            assert!(f64::try_from((&s * E4M3_MAX - &amax).abs().max()).unwrap() <= 1e-6 * f64::try_from(amax.max()).unwrap());
            let qf = q.to_kind(Kind::Float);
            assert_eq!(f64::try_from(qf.abs().amax([-1i64].as_slice(), false).min()).unwrap(), E4M3_MAX, "each row's largest maps to 448");
            let back = dequantize(&q, &s, Kind::Float).unwrap();
            let step = (&s * (2f64.powi(-9) * 0.5)).unsqueeze(-1);
            let bound = v.abs() * (2f64.powi(-4) + 1e-6) + step;
            assert!(bool::try_from((&back - &v).abs().le_tensor(&bound).all()).unwrap(), "within e4m3's rounding");
        }
        let (q, s) = quantize_rows(&x, None).unwrap();
        assert!(transpose(&q, false).unwrap().view_dtype(Kind::Uint8).equal(&q.view_dtype(Kind::Uint8).tr()));
        assert!(dequantize(&q, &s, Kind::Float).unwrap().equal(&(q.to_kind(Kind::Float) * s.unsqueeze(-1))));
        let zeros = Tensor::zeros([2, 16], (Kind::BFloat16, Device::Cpu));
        let (q, s) = quantize_rows(&zeros, None).unwrap();
        assert_eq!(f64::try_from(q.to_kind(Kind::Float).abs().max()).unwrap(), 0.0);
        assert!(f64::try_from(s.min()).unwrap() > 0.0, "an all-zero row keeps a positive scale");
    }

    /// The frozen FP8 linear is the product of its quantized operands (rounded once) and, on these
    /// sizes, within e4m3's rounding of the bf16 product; a weight that is not FP8 is an error.
    #[test]
    fn a_frozen_fp8_linear_is_the_product_of_its_quantized_operands() {
        let x = normal(Key::new(4), &[2, 5, 64], Kind::Float, Device::Cpu).unwrap();
        let w = normal(Key::new(5), &[32, 64], Kind::Float, Device::Cpu).unwrap() * 0.1;
        let b = normal(Key::new(6), &[32], Kind::Float, Device::Cpu).unwrap();
        let (wq, ws) = quantize_rows(&w, None).unwrap();
        let y = frozen_linear(&x, &wq, &ws, Some(&b)).unwrap();
        assert_eq!(y.size(), vec![2, 5, 32]);
        let (xq, xs) = quantize_rows_composite(&x.reshape([-1, 64]), None).unwrap();
        let want = (xq.to_kind(Kind::Float).mm(&wq.to_kind(Kind::Float).tr()) * xs.view([-1, 1]) * ws.view([1, -1]) + &b).view([2, 5, 32]);
        assert!(y.equal(&want), "the composite's products, scaled, plus the bias");
        let exact = x.linear(&w, Some(&b));
        let rel = f64::try_from((&y - &exact).norm()).unwrap() / f64::try_from((&exact - &b).norm()).unwrap();
        assert!(rel < 4e-2 && rel > 0.0, "FP8 of both operands: {rel}");
        let e = frozen_linear(&x, &w, &ws, None).unwrap_err().to_string();
        assert!(e.contains("w_q") && e.contains("e4m3fn"), "{e}");
        let e = frozen_linear(&x.narrow(2, 0, 32), &wq, &ws, None).unwrap_err().to_string();
        assert!(e.contains("[..., 64]"), "{e}");
    }

    #[test]
    fn a_wrong_shape_or_scale_is_an_error_naming_it() {
        let x = Tensor::zeros([2, 3, 4], (Kind::Float, Device::Cpu));
        assert!(quantize_rows(&x, None).unwrap_err().to_string().contains("[rows, cols]"));
        let x = Tensor::zeros([2, 4], (Kind::Float, Device::Cpu));
        let e = quantize_rows(&x, Some(&Tensor::ones([3], (Kind::Float, Device::Cpu)))).unwrap_err().to_string();
        assert!(e.contains("col_scale") && e.contains("[4] f32"), "{e}");
    }
}
