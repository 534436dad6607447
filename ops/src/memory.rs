//! GPU memory as PyTorch's caching allocator counts it (the numbers `torch.cuda.max_memory_allocated`
//! and friends report), so ogd's benchmarks and metrics compare like with like against PyTorch scripts.

use std::ffi::c_char;

use crate::{OpsError, Result};

extern "C" {
    fn ogd_cuda_memory_stats(device: i32, reset: i32, out: *mut i64, error: *mut *mut c_char) -> i32;
    fn ogd_set_deterministic(on: i32, warn_only: i32, error: *mut *mut c_char) -> i32;
    fn ogd_deterministic() -> i32;
    fn ogd_set_sdpa(flash: i32, efficient: i32, cudnn: i32, math: i32, error: *mut *mut c_char) -> i32;
    fn ogd_sdpa() -> i32;
    fn free(ptr: *mut std::ffi::c_void);
}

/// libtorch's deterministic algorithms, strict (`torch.use_deterministic_algorithms(True)`): on a GPU
/// SDPA then leaves out cuDNN attention (whose backward is nondeterministic) and runs the flash or
/// memory-efficient backward in their deterministic mode, so two runs from the same state give the
/// same gradients bit for bit; an op without a deterministic kernel is an error naming it. (With
/// `warn_only` cuDNN attention stays in and only warns: measured on an H200, 2026-12-21.) Also sets
/// `CUBLAS_WORKSPACE_CONFIG` (cuBLAS's reproducibility condition) when unset; call it before the
/// first CUDA matmul.
pub fn set_deterministic(on: bool) -> Result<()> {
    if on && std::env::var_os("CUBLAS_WORKSPACE_CONFIG").is_none() {
        std::env::set_var("CUBLAS_WORKSPACE_CONFIG", ":4096:8");
    }
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: `error` is set only on failure.
    if unsafe { ogd_set_deterministic(on as i32, 0, &mut error) } != 0 {
        return Err(OpsError::Tensor { name: "deterministic algorithms", expected: "libtorch to accept the switch".into(), found: take_error(error) });
    }
    Ok(())
}

/// Which kernels `scaled_dot_product_attention` may run (`run.attention`, the benches' `--attention`).
/// cuDNN's fused attention is planned per shape: in a run whose every sample has its own length that
/// planning is paid again and again, which a fixed-length bench never shows (an H200, 2026-12-22: the
/// pipeline's distill step 0.47 s with flash, 0.72 s under libtorch's own order, which picks cuDNN;
/// the fixed-length bench 0.221 vs 0.214 s). So ogd's default leaves cuDNN out; one named backend
/// is that backend only (an input it cannot take is an error naming why, never a silent fallback).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Attention {
    /// Flash, else memory-efficient, else the unfused math: every backend but cuDNN's.
    #[default]
    Auto,
    /// libtorch's own order over every backend, cuDNN's first on Hopper (PyTorch's default).
    All,
    /// FlashAttention-2 (`enable_flash_sdp`).
    Flash,
    /// The memory-efficient kernel (`enable_mem_efficient_sdp`; not for grouped-query attention).
    Efficient,
    /// cuDNN's fused attention (`enable_cudnn_sdp`).
    Cudnn,
    /// The unfused reference (`enable_math_sdp`).
    Math,
}

impl Attention {
    pub const ALL: [Attention; 6] = [Attention::Auto, Attention::All, Attention::Flash, Attention::Efficient, Attention::Cudnn, Attention::Math];

    pub fn name(self) -> &'static str {
        match self {
            Attention::Auto => "auto",
            Attention::All => "all",
            Attention::Flash => "flash",
            Attention::Efficient => "efficient",
            Attention::Cudnn => "cudnn",
            Attention::Math => "math",
        }
    }

    /// libtorch's (flash, efficient, cudnn, math) flags for this choice.
    fn flags(self) -> [bool; 4] {
        match self {
            Attention::Auto => [true, true, false, true],
            Attention::All => [true; 4],
            Attention::Flash => [true, false, false, false],
            Attention::Efficient => [false, true, false, false],
            Attention::Cudnn => [false, false, true, false],
            Attention::Math => [false, false, false, true],
        }
    }

    /// The process-wide switch: libtorch's SDPA flags for this choice.
    pub fn apply(self) -> Result<()> {
        let [f, e, c, m] = self.flags().map(i32::from);
        let mut error: *mut c_char = std::ptr::null_mut();
        // SAFETY: `error` is set only on failure.
        if unsafe { ogd_set_sdpa(f, e, c, m, &mut error) } != 0 {
            return Err(OpsError::Tensor { name: "attention backends", expected: "libtorch to accept the switch".into(), found: take_error(error) });
        }
        Ok(())
    }

    /// `f` with this choice in force, libtorch's flags as they were put back after however `f` ends:
    /// for a phase of fixed shapes (a batch-1 prediction, a captured graph) that takes cuDNN's
    /// attention where the training step keeps it out.
    pub fn scoped<T>(self, f: impl FnOnce() -> T) -> Result<T> {
        // SAFETY: reads flags of libtorch's global context.
        let before = unsafe { ogd_sdpa() };
        self.apply()?;
        let out = f();
        let mut error: *mut c_char = std::ptr::null_mut();
        // SAFETY: `error` is set only on failure; the bits are current()'s order (flash, efficient, cudnn, math).
        if unsafe { ogd_set_sdpa(before & 1, (before >> 1) & 1, (before >> 2) & 1, (before >> 3) & 1, &mut error) } != 0 {
            return Err(OpsError::Tensor { name: "attention backends", expected: "libtorch to take its flags back".into(), found: take_error(error) });
        }
        Ok(out)
    }

    /// What libtorch has enabled now, when it is one of these choices.
    pub fn current() -> Option<Attention> {
        // SAFETY: reads flags of libtorch's global context.
        let bits = unsafe { ogd_sdpa() };
        Attention::ALL.into_iter().find(|a| a.flags().iter().enumerate().fold(0, |acc, (i, &on)| acc | (i32::from(on) << i)) == bits)
    }
}

impl std::str::FromStr for Attention {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        Attention::ALL.into_iter().find(|a| a.name() == s).ok_or_else(|| format!("{s:?} is not an attention backend (expected one of auto, all, flash, efficient, cudnn, math)"))
    }
}

/// The message of a failed shim call (strdup'ed there), freed.
fn take_error(error: *mut c_char) -> String {
    // SAFETY: on failure `error` is a NUL-terminated string from strdup.
    unsafe {
        let m = std::ffi::CStr::from_ptr(error).to_string_lossy().into_owned();
        free(error.cast());
        m
    }
}

/// Whether libtorch's deterministic algorithms are on.
pub fn deterministic() -> bool {
    // SAFETY: reads a flag of libtorch's global context.
    unsafe { ogd_deterministic() != 0 }
}

/// Bytes held by tensors (`allocated`) and by the allocator's cache (`reserved`) on one device.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
pub struct MemoryStats {
    pub allocated: u64,
    pub peak_allocated: u64,
    pub reserved: u64,
    pub peak_reserved: u64,
}

/// `reset`: first return the cached free blocks to the driver and start a new peak.
fn call(device: usize, reset: bool) -> Result<MemoryStats> {
    let mut out = [0i64; 4];
    let mut error: *mut c_char = std::ptr::null_mut();
    // SAFETY: `out` has the four slots the shim writes; `error` is set only on failure.
    let rc = unsafe { ogd_cuda_memory_stats(device as i32, reset as i32, out.as_mut_ptr(), &mut error) };
    if rc != 0 {
        return Err(OpsError::CudaUnavailable(format!("no CUDA allocator statistics: {}", take_error(error))));
    }
    let b = |v: i64| v.max(0) as u64;
    Ok(MemoryStats { allocated: b(out[0]), peak_allocated: b(out[1]), reserved: b(out[2]), peak_reserved: b(out[3]) })
}

/// The counters of CUDA device `device` now.
pub fn cuda_memory(device: usize) -> Result<MemoryStats> {
    call(device, false)
}

/// Return the allocator's cached free blocks to the driver (`torch.cuda.empty_cache`), then start a
/// new peak: what a benchmark does after building a model it has since moved off the device.
pub fn empty_cache_and_reset_peak(device: usize) -> Result<MemoryStats> {
    call(device, true)
}

/// Bytes as GiB, for reports.
pub fn gib(bytes: u64) -> f64 {
    bytes as f64 / (1u64 << 30) as f64
}

#[cfg(test)]
mod tests {
    #[test]
    fn the_attention_switch_reaches_libtorch_and_sdpa_obeys_it() {
        use tch::{Kind, Tensor};
        let q = Tensor::randn([1, 2, 8, 16], (Kind::Float, tch::Device::Cpu));
        let sdpa = || Tensor::f_scaled_dot_product_attention(&q, &q, &q, None::<&Tensor>, 0.0, true, None, false);
        let reference = sdpa().unwrap();
        assert_eq!(super::Attention::current(), Some(super::Attention::All), "libtorch's default: every backend");
        super::Attention::Math.apply().unwrap();
        assert_eq!(super::Attention::current(), Some(super::Attention::Math));
        let math = sdpa().unwrap();
        assert!(math.allclose(&reference, 1e-5, 1e-6, false));
        // No CPU kernel is cuDNN's: with only it allowed SDPA must refuse, not fall back silently.
        super::Attention::Cudnn.apply().unwrap();
        assert!(sdpa().is_err(), "cuDNN-only attention on the CPU must be an error");
        super::Attention::Auto.apply().unwrap();
        assert_eq!(super::Attention::current(), Some(super::Attention::Auto));
        assert!(sdpa().unwrap().allclose(&reference, 1e-5, 1e-6, false), "ogd's default on the CPU: libtorch's CPU kernels as before");
        super::Attention::All.apply().unwrap();
        assert_eq!("flash".parse::<super::Attention>(), Ok(super::Attention::Flash));
        assert!("fa3".parse::<super::Attention>().unwrap_err().contains("expected one of"));
    }

    #[test]
    fn the_deterministic_switch_reaches_libtorch() {
        assert!(!super::deterministic());
        super::set_deterministic(true).unwrap();
        assert!(super::deterministic());
        assert_eq!(std::env::var("CUBLAS_WORKSPACE_CONFIG").as_deref(), Ok(":4096:8"));
        super::set_deterministic(false).unwrap();
        assert!(!super::deterministic());
    }
}
