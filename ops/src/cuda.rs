//! CUDA through cudarc, side by side with libtorch.
//!
//! cudarc loads libcuda, libnvrtc and libnccl at run time, so one build runs on machines without CUDA;
//! but its first call into a missing library panics, so every entry point here asks
//! `is_culib_present` first and returns [`OpsError::CudaUnavailable`] instead.
//!
//! Kernels run on the context's default stream: the legacy NULL stream of the primary context, which is
//! also libtorch's default stream, so a kernel launched here is ordered with the tch ops around it and
//! needs no synchronisation. Kernel arguments are tch tensors borrowed through [`TensorSlice`].

use std::collections::HashMap;
use std::sync::{Arc, Mutex, OnceLock};

use cudarc::driver::{
    CudaContext, CudaFunction, CudaModule, CudaStream, DevicePtr, DevicePtrMut, DeviceSlice, SyncOnDrop,
};
use tch::{Device, Kind, Tensor};

use crate::{OpsError, Result};

/// One `.cu` file of ours: its source and the `extern "C"` functions it defines.
pub struct KernelSource {
    pub name: &'static str,
    pub source: &'static str,
    pub functions: &'static [&'static str],
}

/// Every kernel ogd ships. Each has a CPU reference beside its caller, and its tests run this source.
pub static KERNELS: &[KernelSource] = &[
    KernelSource { name: "probe", source: include_str!("kernels/probe.cu"), functions: &["ogd_probe_fill"] },
    KernelSource {
        name: "worst_axis",
        source: include_str!("kernels/worst_axis.cu"),
        functions: &["worst_axis_f32", "worst_axis_f32_x2", "worst_axis_f64"],
    },
    KernelSource { name: "rfs", source: include_str!("kernels/rfs.cu"), functions: &["rfs_f64"] },
    KernelSource { name: "keyed", source: include_str!("kernels/keyed.cu"), functions: &["keyed_keep_mask"] },
    KernelSource { name: "decode", source: include_str!("kernels/decode.cu"), functions: &["decode_rope_kv_bf16", "decode_rope_kv_f32", "decode_attention_split_d64", "decode_attention_split_d128", "decode_attention_combine", "decode_softmax_bf16"] },
    KernelSource { name: "gemv", source: include_str!("kernels/gemv.cu"), functions: &["gemv_bf16"] },
    KernelSource { name: "rms_norm", source: include_str!("kernels/rms_norm.cu"), functions: &["rms_norm_rows_bf16"] },
    KernelSource { name: "fp8", source: include_str!("kernels/fp8.cu"), functions: &["quantize_rows_e4m3_bf16"] },
    KernelSource { name: "swiglu", source: include_str!("kernels/swiglu.cu"), functions: &["swiglu_forward_f32", "swiglu_forward_bf16"] },
    KernelSource { name: "rope", source: include_str!("kernels/rope.cu"), functions: &["rope_seq_bf16"] },
    KernelSource { name: "scale", source: include_str!("kernels/scale.cu"), functions: &["scale_unless_one_f32", "scale_unless_one_f64", "scale_unless_one_bf16"] },
];

/// `src` compiled by NVRTC to PTX for the virtual architecture `compute_{major}{minor}`. NVRTC needs
/// no GPU, so the tests compile every kernel on machines without one.
pub fn compile(src: &KernelSource, (major, minor): (i32, i32)) -> Result<cudarc::nvrtc::Ptx> {
    if !nvrtc_present() {
        return Err(OpsError::CudaUnavailable("libnvrtc.so not found (put torch's nvidia/cu13/lib on LD_LIBRARY_PATH)".into()));
    }
    let opts = cudarc::nvrtc::CompileOptions {
        options: vec![format!("--gpu-architecture=compute_{major}{minor}"), "--std=c++17".into()],
        name: Some(format!("{}.cu", src.name)),
        ..Default::default()
    };
    cudarc::nvrtc::compile_ptx_with_opts(full_source(src), opts).map_err(|e| OpsError::Compile { kernel: src.name, message: e.to_string() })
}

/// The RFS rules every kernel is compiled with: device functions over the generated constants.
const RFS_RULES: &str = include_str!("kernels/rfs_rules.cuh");
/// bf16's conversions, for every kernel.
const BF16: &str = include_str!("kernels/bf16.cuh");
/// Reductions over a thread block, for every kernel.
const BLOCK: &str = include_str!("kernels/block.cuh");

/// What NVRTC compiles for `src`: the metric's constants (generated from `metric.rs`), the device rules,
/// bf16's conversions, the block reductions, then the kernel, its line numbers kept for NVRTC's messages.
pub fn full_source(src: &KernelSource) -> String {
    format!("{}#line 1 \"rfs_rules.cuh\"\n{RFS_RULES}\n#line 1 \"bf16.cuh\"\n{BF16}\n#line 1 \"block.cuh\"\n{BLOCK}\n#line 1 \"{}.cu\"\n{}", crate::metric::cuda_header(), src.name, src.source)
}

/// Whether the CUDA driver library can be loaded (cudarc would panic on first use otherwise).
pub fn driver_present() -> bool {
    // SAFETY: only tries to dlopen the library.
    unsafe { cudarc::driver::sys::is_culib_present() }
}

/// Whether NVRTC can be loaded.
pub fn nvrtc_present() -> bool {
    // SAFETY: only tries to dlopen the library.
    unsafe { cudarc::nvrtc::sys::is_culib_present() }
}

/// Whether NCCL can be loaded (cudarc looks for `libnccl.so`, see docs/gpu.md).
pub fn nccl_present() -> bool {
    // SAFETY: only tries to dlopen the library.
    unsafe { cudarc::nccl::sys::is_culib_present() }
}

/// The driver's CUDA version as (major, minor), e.g. (13, 0).
pub fn driver_version() -> Result<(i32, i32)> {
    if !driver_present() {
        return Err(OpsError::CudaUnavailable("libcuda.so not found".into()));
    }
    cudarc::driver::result::init().map_err(OpsError::driver("initialising the driver"))?;
    let mut v = 0;
    // SAFETY: writes one int.
    unsafe { cudarc::driver::sys::cuDriverGetVersion(&mut v) }
        .result()
        .map_err(OpsError::driver("reading the driver version"))?;
    Ok((v / 1000, (v % 1000) / 10))
}

/// Number of CUDA devices the driver sees (0 when there is no driver).
pub fn device_count() -> Result<usize> {
    if !driver_present() {
        return Ok(0);
    }
    cudarc::driver::result::init().map_err(OpsError::driver("initialising the driver"))?;
    let n = CudaContext::device_count().map_err(OpsError::driver("counting devices"))?;
    Ok(n.max(0) as usize)
}

/// A device's primary context with our kernels compiled on demand.
pub struct Gpu {
    ctx: Arc<CudaContext>,
    stream: Arc<CudaStream>,
    modules: Mutex<HashMap<&'static str, Arc<CudaModule>>>,
}

impl Gpu {
    /// The process-wide handle for device `ordinal`, created on first use.
    pub fn get(ordinal: usize) -> Result<Arc<Gpu>> {
        static GPUS: OnceLock<Mutex<HashMap<usize, Arc<Gpu>>>> = OnceLock::new();
        let mut gpus = GPUS.get_or_init(Default::default).lock().expect("gpu table poisoned");
        if let Some(g) = gpus.get(&ordinal) {
            return Ok(g.clone());
        }
        if !driver_present() {
            return Err(OpsError::CudaUnavailable("libcuda.so not found".into()));
        }
        let ctx = CudaContext::new(ordinal).map_err(OpsError::driver("opening the device's primary context"))?;
        let stream = ctx.default_stream();
        let gpu = Arc::new(Gpu { ctx, stream, modules: Mutex::new(HashMap::new()) });
        gpus.insert(ordinal, gpu.clone());
        Ok(gpu)
    }

    pub fn context(&self) -> &Arc<CudaContext> {
        &self.ctx
    }

    /// libtorch's default stream, seen from cudarc.
    pub fn stream(&self) -> &Arc<CudaStream> {
        &self.stream
    }

    /// The card's name as the driver reports it ("NVIDIA H100 80GB HBM3").
    pub fn name(&self) -> Result<String> {
        self.ctx.name().map_err(OpsError::driver("reading the device name"))
    }

    pub fn ordinal(&self) -> usize {
        self.ctx.ordinal()
    }

    /// A timing event recorded now on torch's stream: `a.elapsed_ms(&b)` of two is the device time
    /// between them (the benches' timers).
    pub fn timed_event(&self) -> Result<cudarc::driver::CudaEvent> {
        self.stream.record_event(Some(cudarc::driver::sys::CUevent_flags::CU_EVENT_DEFAULT)).map_err(OpsError::driver("recording a timing event"))
    }

    /// Device time of `f` in milliseconds: the median of `iters` runs after 3 warm-up runs (kernel
    /// compilation, the allocator), each between two timing events on torch's stream.
    pub fn time_ms<E: From<OpsError>>(&self, iters: usize, mut f: impl FnMut() -> std::result::Result<(), E>) -> std::result::Result<f64, E> {
        for _ in 0..3 {
            f()?;
        }
        let mut times = Vec::with_capacity(iters.max(1));
        for _ in 0..iters.max(1) {
            let start = self.timed_event()?;
            f()?;
            let end = self.timed_event()?;
            end.synchronize().map_err(OpsError::driver("waiting for a timing event"))?;
            times.push(start.elapsed_ms(&end).map_err(OpsError::driver("reading a timing event"))? as f64);
        }
        times.sort_by(|a, b| a.total_cmp(b));
        Ok(times[times.len() / 2])
    }

    /// Milliseconds per call of `f` (after 3 warm-up calls) with `iters` calls queued back to back
    /// between two events, no synchronisation between them: the device's time per call once the host
    /// runs ahead, as inside a training step (where [`Gpu::time_ms`], synchronised per call, counts
    /// the host's work per call too when the device waits for it).
    pub fn time_ms_queued<E: From<OpsError>>(&self, iters: usize, mut f: impl FnMut() -> std::result::Result<(), E>) -> std::result::Result<f64, E> {
        for _ in 0..3 {
            f()?;
        }
        let iters = iters.max(1);
        let start = self.timed_event()?;
        for _ in 0..iters {
            f()?;
        }
        let end = self.timed_event()?;
        end.synchronize().map_err(OpsError::driver("waiting for a timing event"))?;
        Ok(start.elapsed_ms(&end).map_err(OpsError::driver("reading a timing event"))? as f64 / iters as f64)
    }

    /// Run `f` inside the profiler's capture range (`ncu --profile-from-start off` and `nsys
    /// --capture-range=cudaProfilerApi` record only this).
    pub fn profiled<T, E: From<OpsError>>(&self, f: impl FnOnce() -> std::result::Result<T, E>) -> std::result::Result<T, E> {
        // SAFETY: profiler range markers on the current context; no memory is touched.
        unsafe { cudarc::driver::sys::cuProfilerStart() }.result().map_err(OpsError::driver("starting the profiler range"))?;
        let out = f();
        unsafe { cudarc::driver::sys::cuProfilerStop() }.result().map_err(OpsError::driver("stopping the profiler range"))?;
        out
    }

    /// `extern "C"` function `function` of kernel source `kernel`, compiling it for this device first.
    pub fn function(&self, kernel: &'static str, function: &'static str) -> Result<CudaFunction> {
        let module = {
            let mut modules = self.modules.lock().expect("module table poisoned");
            match modules.get(kernel) {
                Some(m) => m.clone(),
                None => {
                    let src = KERNELS.iter().find(|k| k.name == kernel).ok_or(OpsError::UnknownKernel(kernel))?;
                    let arch =
                        self.ctx.compute_capability().map_err(OpsError::driver("reading the compute capability"))?;
                    let ptx = compile(src, arch)?;
                    let m = self.ctx.load_module(ptx).map_err(OpsError::driver("loading a compiled module"))?;
                    modules.insert(kernel, m.clone());
                    m
                }
            }
        };
        module.load_function(function).map_err(OpsError::driver("finding a kernel function"))
    }
}

/// The device address of `tensor` (named `name` in errors) for a kernel argument, checked to be a
/// contiguous `kind` tensor on `gpu`; the caller keeps `tensor` alive past the launch's queueing on
/// torch's stream (the untyped [`TensorSlice`], which checks through it, for element types cudarc
/// does not name, as bf16).
pub fn kernel_arg(gpu: &Gpu, name: &'static str, tensor: &Tensor, kind: Kind) -> Result<u64> {
    let want = Device::Cuda(gpu.ordinal());
    if tensor.device() != want {
        return Err(OpsError::Tensor { name, expected: format!("{want:?}"), found: format!("{:?}", tensor.device()) });
    }
    if tensor.kind() != kind {
        return Err(OpsError::Tensor { name, expected: format!("{kind:?}"), found: format!("{:?}", tensor.kind()) });
    }
    if !tensor.is_contiguous() {
        return Err(OpsError::Tensor { name, expected: "a contiguous tensor".into(), found: "strided".into() });
    }
    Ok(tensor.data_ptr() as u64)
}

/// A tch CUDA tensor borrowed as cudarc device memory, for kernel arguments and NCCL buffers.
///
/// Holds the tensor borrow for its lifetime, so torch cannot free the memory under a launch that is
/// still being scheduled. Work is issued on `stream`, which must be torch's current stream (the default
/// stream here) for the ordering to hold.
pub struct TensorSlice<'a, T> {
    tensor: &'a Tensor,
    ptr: u64,
    len: usize,
    stream: Arc<CudaStream>,
    _elem: std::marker::PhantomData<T>,
}

impl<'a, T: tch::kind::Element> TensorSlice<'a, T> {
    /// Borrow `tensor` (named `name` in errors): it must be contiguous, of element type `T`, on `gpu`.
    pub fn new(gpu: &Gpu, name: &'static str, tensor: &'a Tensor) -> Result<Self> {
        Ok(TensorSlice {
            tensor,
            ptr: kernel_arg(gpu, name, tensor, T::KIND)?,
            len: tensor.numel(),
            stream: gpu.stream.clone(),
            _elem: std::marker::PhantomData,
        })
    }

    /// The raw device address, for kernel arguments (`.arg(&slice.ptr())`).
    pub fn ptr(&self) -> u64 {
        self.ptr
    }

    pub fn tensor(&self) -> &Tensor {
        self.tensor
    }
}

impl<T> DeviceSlice<T> for TensorSlice<'_, T> {
    fn len(&self) -> usize {
        self.len
    }
    fn stream(&self) -> &Arc<CudaStream> {
        &self.stream
    }
}

impl<T> DevicePtr<T> for TensorSlice<'_, T> {
    fn device_ptr<'b>(&'b self, _stream: &'b CudaStream) -> (cudarc::driver::sys::CUdeviceptr, SyncOnDrop<'b>) {
        // Ordered by the shared stream: nothing to wait for or record.
        (self.ptr, SyncOnDrop::Record(None))
    }
}

impl<T> DevicePtrMut<T> for TensorSlice<'_, T> {
    fn device_ptr_mut<'b>(&'b mut self, _stream: &'b CudaStream) -> (cudarc::driver::sys::CUdeviceptr, SyncOnDrop<'b>) {
        (self.ptr, SyncOnDrop::Record(None))
    }
}

/// CPU reference of `ogd_probe_fill`.
pub fn probe_fill_cpu(n: usize, scale: f32, offset: f32) -> Vec<f32> {
    (0..n).map(|i| scale * i as f32 + offset).collect()
}

/// Fill a contiguous f32 CUDA tensor with `scale * i + offset` by our NVRTC-compiled kernel.
pub fn probe_fill(out: &mut Tensor, scale: f32, offset: f32) -> Result<()> {
    use cudarc::driver::{LaunchConfig, PushKernelArg};
    let Device::Cuda(ordinal) = out.device() else {
        return Err(OpsError::Tensor { name: "out", expected: "a CUDA tensor".into(), found: format!("{:?}", out.device()) });
    };
    let gpu = Gpu::get(ordinal)?;
    let f = gpu.function("probe", "ogd_probe_fill")?;
    let slice = TensorSlice::<f32>::new(&gpu, "out", out)?;
    let n = i32::try_from(slice.len).map_err(|_| OpsError::Tensor {
        name: "out",
        expected: "fewer than 2^31 elements".into(),
        found: slice.len.to_string(),
    })?;
    let ptr = slice.ptr();
    let mut launch = gpu.stream().launch_builder(&f);
    launch.arg(&ptr).arg(&n).arg(&scale).arg(&offset);
    // SAFETY: the argument list matches the kernel's signature; `ptr` addresses `n` f32 that stay
    // alive (borrowed by `slice`) until the launch is queued on torch's stream.
    unsafe { launch.launch(LaunchConfig::for_num_elems(n as u32)) }.map_err(OpsError::driver("launching ogd_probe_fill"))?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// One source for the metric: the kernels take every RFS constant from the generated header, which
    /// parses back to rfs.rs's values, and hold no copy of their own (no literal of the rules, no macro
    /// or helper of the same job).
    #[test]
    fn kernels_take_the_rfs_rules_from_rfs_rs() {
        use crate::rfs::*;
        let header = cuda_header();
        let get = |name: &str| -> f64 {
            let line = header.lines().find(|l| l.starts_with(&format!("#define {name} "))).unwrap_or_else(|| panic!("no {name} in\n{header}"));
            line.rsplit(' ').next().unwrap().parse().unwrap()
        };
        assert_eq!(get("RFS_STEPS"), STEPS as f64);
        assert_eq!(get("RFS_RATERS"), RATERS as f64);
        assert_eq!([get("RFS_HORIZON_3S"), get("RFS_HORIZON_5S")], HORIZONS.map(|h| h as f64));
        assert_eq!([get("RFS_TAU_LAT_3S"), get("RFS_TAU_LAT_5S")], TAU_LAT);
        assert_eq!([get("RFS_TAU_LNG_3S"), get("RFS_TAU_LNG_5S")], TAU_LNG);
        assert_eq!(get("RFS_FLOOR"), FLOOR);
        assert_eq!(get("RFS_SCORE_BASE"), SCORE_BASE);
        assert_eq!([get("RFS_SPEED_LO"), get("RFS_SPEED_HI"), get("RFS_SCALE_MIN"), get("RFS_SCALE_MAX")], [SPEED_LO, SPEED_HI, SCALE_MIN, SCALE_MAX]);
        // (1.0 also bounds the normalised distance, and 0.5 halves the horizon sum: not checked.)
        let rules = [TAU_LAT[1], TAU_LNG[0], TAU_LNG[1], FLOOR, SCORE_BASE, SPEED_LO, SPEED_HI];
        for k in KERNELS.iter().map(|k| (k.name, k.source)).chain([("rfs_rules.cuh", RFS_RULES)]) {
            let code: String = k.1.lines().map(|l| l.split("//").next().unwrap()).collect::<Vec<_>>().join("\n");
            for v in rules {
                let lit = format!("{v:?}");
                let hit = code.match_indices(&lit).any(|(i, _)| {
                    let before = code[..i].chars().last().unwrap_or(' ');
                    let after = code[i + lit.len()..].chars().next().unwrap_or(' ');
                    !before.is_ascii_alphanumeric() && before != '.' && !after.is_ascii_digit()
                });
                assert!(!hit, "{}: literal {lit} of the metric; use the RFS_* macro from rfs.rs", k.0);
            }
            for own in ["#define STEPS 20", " speed_scale(double", "void heading"] {
                assert!(!code.contains(own), "{}: its own `{own}`; rfs_rules.cuh has the one copy", k.0);
            }
        }
        // A changed constant reaches the kernels: their full source carries the header.
        assert!(KERNELS.iter().all(|k| full_source(k).starts_with(&header)));
    }

    /// Every shipped kernel compiles for the cards ogd targets (A100, H100, B200) and defines the
    /// functions its callers load, checked where there is no GPU: NVRTC comes with torch's CUDA wheels.
    #[test]
    fn every_kernel_compiles_for_the_target_cards() {
        assert!(nvrtc_present(), "libnvrtc.so not found: scripts/bootstrap.sh puts torch's nvidia/cu13/lib on LD_LIBRARY_PATH (source .ogd/env)");
        for k in KERNELS {
            for arch in [(8, 0), (9, 0), (10, 0)] {
                let ptx = compile(k, arch).unwrap_or_else(|e| panic!("{}.cu for compute_{}{}: {e}", k.name, arch.0, arch.1)).to_src();
                assert!(ptx.contains(&format!(".target sm_{}{}", arch.0, arch.1)), "{}.cu: PTX for another target", k.name);
                for f in k.functions {
                    assert!(ptx.contains(&format!(".entry {f}(")), "{}.cu for compute_{}{}: no kernel `{f}` in the PTX", k.name, arch.0, arch.1);
                }
            }
        }
    }
}
