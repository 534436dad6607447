//! FP8 (e4m3fn) for the frozen base weights of LoRA training (`lora.fp8_base`): the weights stored
//! with one scale per output row, the activations (and, optionally, the input gradients) quantized per
//! row on the fly, the GEMMs cuBLAS's FP8 ones with both scales in the epilogue (Hopper runs them at
//! twice bf16's rate). The autograd node is csrc `LoraLinear` ([`crate::kernels::lora_linear`] with a
//! weight scale); this module holds the row-wise quantizer it calls: our kernel on CUDA bf16
//! (kernels/fp8.cu, one read of each row, a byte written per element), else the tensor-op composite,
//! which the kernel equals bit for bit.
//!
//! Quantization of a row v: amax = max |v| (at least 1e-12), q = e4m3(clamp(v * (448 / amax), +-448)),
//! scale = amax / 448, so that v ~= q * scale with e4m3's 3 mantissa bits (a relative error of at most
//! 2^-4 for each element above the subnormals).

use std::ffi::c_char;
use std::sync::Once;

use tch::{Device, Kind, Tensor};

use crate::{OpsError, Result};

extern "C" {
    fn ogd_set_fp8_quantizer(f: QuantizeRowsFn);
    fn ogd_fp8_quantize_rows(x: *mut torch_sys::C_tensor, col: *mut torch_sys::C_tensor, composite: i32, q: *mut *mut torch_sys::C_tensor, scale: *mut *mut torch_sys::C_tensor, error: *mut *mut c_char) -> i32;
    fn strdup(s: *const c_char) -> *mut c_char;
    fn free(ptr: *mut std::ffi::c_void);
}

type QuantizeRowsFn = unsafe extern "C" fn(*mut torch_sys::C_tensor, *mut torch_sys::C_tensor, *mut *mut torch_sys::C_tensor, *mut *mut torch_sys::C_tensor) -> *mut c_char;

/// The largest magnitude of e4m3fn: what each row's amax maps to.
pub const E4M3_MAX: f64 = 448.0;

/// `x` [rows, cols] quantized per row (times `col_scale` [cols], f32, when given): (q e4m3fn [rows,
/// cols], scale f32 [rows]). The kernel on CUDA bf16, else the composite.
pub fn quantize_rows(x: &Tensor, col_scale: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
    install();
    call(x, col_scale, false)
}

/// [`quantize_rows`] by the tensor ops on any device: the CPU path and the kernel's reference.
pub fn quantize_rows_composite(x: &Tensor, col_scale: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
    call(x, col_scale, true)
}

/// q * scale (per row) in `kind`: the weight an FP8 layer stands for.
pub fn dequantize(q: &Tensor, scale: &Tensor, kind: Kind) -> Result<Tensor> {
    Ok(q.f_to_kind(Kind::Float)?.f_mul(&scale.f_unsqueeze(-1)?)?.f_to_kind(kind)?)
}

/// Hand csrc's FP8 node our CUDA quantizer (once, where a CUDA driver is present).
pub fn install() {
    static ONCE: Once = Once::new();
    ONCE.call_once(|| {
        if crate::cuda::driver_present() {
            // SAFETY: a plain function pointer, valid for the program's life.
            unsafe { ogd_set_fp8_quantizer(quantize_rows_callback) }
        }
    });
}

fn call(x: &Tensor, col_scale: Option<&Tensor>, composite: bool) -> Result<(Tensor, Tensor)> {
    let size = x.size();
    if size.len() != 2 {
        return Err(OpsError::Tensor { name: "x", expected: "[rows, cols]".into(), found: format!("{size:?}") });
    }
    if let Some(c) = col_scale {
        if c.size() != [size[1]] || c.kind() != Kind::Float {
            return Err(OpsError::Tensor { name: "col_scale", expected: format!("[{}] f32", size[1]), found: format!("{:?} {:?}", c.size(), c.kind()) });
        }
    }
    let (mut q, mut s, mut error) = (std::ptr::null_mut(), std::ptr::null_mut(), std::ptr::null_mut());
    let col = col_scale.map_or(std::ptr::null_mut(), |c| c.as_ptr() as *mut _);
    // SAFETY: x and col are live tch tensors the shim only reads; on success it hands back two new heap
    // tensors, on failure a malloc'ed message.
    let rc = unsafe { ogd_fp8_quantize_rows(x.as_ptr() as *mut _, col, composite as i32, &mut q, &mut s, &mut error) };
    if rc != 0 {
        // SAFETY: a NUL-terminated string from strdup.
        let msg = unsafe {
            let m = std::ffi::CStr::from_ptr(error).to_string_lossy().into_owned();
            free(error.cast());
            m
        };
        return Err(OpsError::Torch(tch::TchError::Torch(msg)));
    }
    // SAFETY: two new at::Tensor* we now own.
    Ok(unsafe { (Tensor::from_ptr(q), Tensor::from_ptr(s)) })
}

/// csrc's quantizer hook: x (bf16, CUDA, 2-d, contiguous) and col (null or f32) borrowed; q and the
/// scale handed over as new heap tensors; null, or a strdup'ed message.
unsafe extern "C" fn quantize_rows_callback(x: *mut torch_sys::C_tensor, col: *mut torch_sys::C_tensor, q: *mut *mut torch_sys::C_tensor, scale: *mut *mut torch_sys::C_tensor) -> *mut c_char {
    let run = || -> Result<()> {
        // Borrowed, not owned: ManuallyDrop keeps tch from freeing csrc's tensors.
        // SAFETY: csrc passes live at::Tensor*.
        let x = std::mem::ManuallyDrop::new(unsafe { Tensor::from_ptr(x) });
        let col = if col.is_null() { None } else { Some(std::mem::ManuallyDrop::new(unsafe { Tensor::from_ptr(col) })) };
        let (mut qt, mut st) = quantize_rows_cuda(&x, col.as_deref())?;
        // SAFETY: csrc takes ownership of both (and deletes them).
        unsafe {
            *q = qt.as_mut_ptr();
            *scale = st.as_mut_ptr();
        }
        std::mem::forget(qt);
        std::mem::forget(st);
        Ok(())
    };
    match std::panic::catch_unwind(std::panic::AssertUnwindSafe(run)) {
        Ok(Ok(())) => std::ptr::null_mut(),
        Ok(Err(e)) => c_message(&e.to_string()),
        Err(_) => c_message("the FP8 quantizer panicked"),
    }
}

fn c_message(m: &str) -> *mut c_char {
    let c = std::ffi::CString::new(m.replace('\0', " ")).unwrap_or_default();
    // SAFETY: a valid NUL-terminated string; the copy is malloc'ed, as csrc frees it.
    unsafe { strdup(c.as_ptr()) }
}

/// One launch of `quantize_rows_e4m3_bf16`, one block a row, on libtorch's current stream.
fn quantize_rows_cuda(x: &Tensor, col: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
    use crate::cuda::{kernel_arg, Gpu};
    let Device::Cuda(ordinal) = x.device() else {
        return Err(OpsError::Tensor { name: "x", expected: "a CUDA tensor".into(), found: format!("{:?}", x.device()) });
    };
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
        let zeros = Tensor::zeros([2, 16], (Kind::BFloat16, Device::Cpu));
        let (q, s) = quantize_rows(&zeros, None).unwrap();
        assert_eq!(f64::try_from(q.to_kind(Kind::Float).abs().max()).unwrap(), 0.0);
        assert!(f64::try_from(s.min()).unwrap() > 0.0, "an all-zero row keeps a positive scale");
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
