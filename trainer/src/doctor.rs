//! `ogd doctor`: what a run depends on, each line OK / MISSING / FAILED with the reason.
//!
//! The GPU checks prove the stack works together, not just that libraries load: our NVRTC kernel writes
//! into a tch CUDA tensor and a tch op reads the result without a sync (shared context and stream); a
//! cuBLAS matmul is checked against the CPU; a one-rank NCCL communicator all-reduces a tch tensor; the ZeRO-3 layer store, its layers
//! gathered by that communicator, gives the resident layer loop's output exactly. Each GPU path with a
//! CPU twin is run against it: the worst-axis kernel against its f64 reference (loss and gradient), the
//! host-offload layer store against resident layers (bit for bit), the optimizer offload's pinned link
//! against the same AdamW with the model on the host (bit for bit), continuous batching's graphed step
//! against its eager step (token for token). `scripts/gpu-check.sh` runs
//! `ogd doctor --gpu` first.

use std::fmt::Write as _;
use std::path::PathBuf;
use std::process::ExitCode;

use ogd_ops::cuda;
use ogd_parallel::World;
use serde::Serialize;
use tch::{Device, Kind, Tensor};

#[derive(clap::Args, Debug)]
pub struct DoctorArgs {
    /// Require the GPU path (CUDA driver and device, libtorch CUDA, NVRTC, cuBLAS, NCCL).
    #[arg(long)]
    pub gpu: bool,
    /// Require MPI (a multi-node or `mpirun` job).
    #[arg(long)]
    pub mpi: bool,
    /// One JSON object per rank on stdout instead of the table.
    #[arg(long)]
    pub json: bool,
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "UPPERCASE")]
enum Status {
    Ok,
    Missing,
    Failed,
}

#[derive(Debug, Serialize)]
struct Check {
    name: &'static str,
    status: Status,
    detail: String,
    /// Whether the requested mode needs this check to be OK.
    required: bool,
}

#[derive(Serialize)]
struct Report {
    rank: usize,
    world_size: usize,
    launcher: &'static str,
    checks: Vec<Check>,
}

enum Need {
    Always,
    Gpu,
    Mpi,
}

struct Checks {
    gpu: bool,
    mpi: bool,
    list: Vec<Check>,
}

impl Checks {
    fn push(&mut self, name: &'static str, need: Need, result: Result<String, (Status, String)>) {
        let required = match need {
            Need::Always => true,
            Need::Gpu => self.gpu,
            Need::Mpi => self.mpi,
        };
        let (status, detail) = match result {
            Ok(d) => (Status::Ok, d),
            Err((s, d)) => (s, d),
        };
        self.list.push(Check { name, status, detail, required });
    }
}

fn missing(d: impl Into<String>) -> (Status, String) {
    (Status::Missing, d.into())
}

fn failed(d: impl std::fmt::Display) -> (Status, String) {
    (Status::Failed, d.to_string())
}

pub fn run(args: &DoctorArgs) -> anyhow::Result<ExitCode> {
    let mut checks = Checks { gpu: args.gpu, mpi: args.mpi, list: Vec::new() };

    // MPI first: it decides the rank this report speaks for.
    // The MPI group lives until the report is printed; dropping it runs MPI_Finalize.
    let (mpi_group, mpi_rank, mpi_result) = mpi_check();
    let world = World::from_env();
    let (rank, world_size, launcher) = match (&world, mpi_rank) {
        (_, Some((r, n))) => (r, n, world.as_ref().map(|w| w.launcher.name()).unwrap_or("MPI")),
        (Ok(w), None) => (w.rank, w.world_size, w.launcher.name()),
        (Err(_), None) => (0, 1, "unknown"),
    };
    checks.push("mpi", Need::Mpi, mpi_result);
    checks.push(
        "launcher",
        Need::Always,
        world.map(|w| format!("{} (rank {} of {}, local rank {})", w.launcher.name(), w.rank, w.world_size, w.local_rank)).map_err(failed),
    );

    checks.push("libtorch", Need::Always, libtorch_check());
    checks.push("cpu-matmul", Need::Always, cpu_matmul_check());
    checks.push("host", Need::Always, Ok(host_summary()));

    let driver = driver_check();
    let have_device = driver.as_ref().is_ok_and(|(n, _)| *n > 0);
    checks.push("cuda-driver", Need::Gpu, driver.map(|(_, d)| d));
    let torch_cuda = torch_cuda_check();
    let torch_cuda_ok = torch_cuda.is_ok();
    checks.push("libtorch-cuda", Need::Gpu, torch_cuda);

    let gpu_ready = have_device && torch_cuda_ok;
    let skip = || missing("needs a CUDA device and CUDA-enabled libtorch (see above)");
    checks.push("nvrtc-kernel", Need::Gpu, if gpu_ready { nvrtc_kernel_check() } else { Err(skip()) });
    checks.push("dropout-kernel", Need::Gpu, if gpu_ready { dropout_kernel_check() } else { Err(skip()) });
    checks.push("cublas-matmul", Need::Gpu, if gpu_ready { cublas_check() } else { Err(skip()) });
    checks.push("nccl", Need::Gpu, if gpu_ready { nccl_check() } else { Err(nccl_without_gpu()) });
    checks.push("zero3-nccl", Need::Gpu, if gpu_ready { zero3_nccl_check() } else { Err(skip()) });
    checks.push("worst-axis-kernel", Need::Gpu, if gpu_ready { worst_axis_kernel_check() } else { Err(skip()) });
    checks.push("swiglu-kernel", Need::Gpu, if gpu_ready { swiglu_kernel_check() } else { Err(skip()) });
    checks.push("rms-norm-kernel", Need::Gpu, if gpu_ready { rms_norm_kernel_check() } else { Err(skip()) });
    checks.push("attach-grad-scale", Need::Gpu, if gpu_ready { attach_grad_scale_check() } else { Err(skip()) });
    checks.push("rope-kv-kernel", Need::Gpu, if gpu_ready { rope_kv_kernel_check() } else { Err(skip()) });
    checks.push("decode-attention-kernel", Need::Gpu, if gpu_ready { decode_attention_kernel_check() } else { Err(skip()) });
    checks.push("decode-gemv-kernel", Need::Gpu, if gpu_ready { decode_gemv_kernel_check() } else { Err(skip()) });
    checks.push("fp8-linear", Need::Gpu, if gpu_ready { fp8_linear_check() } else { Err(skip()) });
    checks.push("rope-seq-kernel", Need::Gpu, if gpu_ready { rope_seq_check() } else { Err(skip()) });
    checks.push("rope-grad-kernel", Need::Gpu, if gpu_ready { rope_grad_check() } else { Err(skip()) });
    checks.push("packed-attention", Need::Gpu, if gpu_ready { packed_attention_check() } else { Err(skip()) });
    checks.push("decode-softmax-kernel", Need::Gpu, if gpu_ready { decode_softmax_check() } else { Err(skip()) });
    checks.push("host-offload", Need::Gpu, if gpu_ready { host_offload_check() } else { Err(skip()) });
    checks.push("host-link", Need::Gpu, if gpu_ready { host_link_check() } else { Err(skip()) });
    checks.push("batcher-graph", Need::Gpu, if gpu_ready { batcher_graph_check() } else { Err(skip()) });
    checks.push("shared-prefix", Need::Gpu, if gpu_ready { shared_prefix_check() } else { Err(skip()) });

    let report = Report { rank, world_size, launcher, checks: checks.list };
    let bad = report.checks.iter().any(|c| c.status == Status::Failed || (c.required && c.status != Status::Ok));
    let out = if args.json { serde_json::to_string(&report)? + "\n" } else { render(&report, bad) };
    // One write per rank keeps the reports of `mpirun -np N` from interleaving line by line.
    print!("{out}");
    drop(mpi_group);
    Ok(if bad { ExitCode::FAILURE } else { ExitCode::SUCCESS })
}

fn render(r: &Report, bad: bool) -> String {
    let mut s = String::new();
    let _ = writeln!(s, "ogd doctor: rank {} of {} ({})", r.rank, r.world_size, r.launcher);
    let width = r.checks.iter().map(|c| c.name.len()).max().unwrap_or(0);
    for c in &r.checks {
        let status = match c.status {
            Status::Ok => "OK",
            Status::Missing => "MISSING",
            Status::Failed => "FAILED",
        };
        let need = if c.required && c.status != Status::Ok { "  <- required" } else { "" };
        let _ = writeln!(s, "  {status:<8} {:<width$} {}{need}", c.name, c.detail);
    }
    let _ = writeln!(s, "  => {}", if bad { "NOT READY for the requested mode" } else { "ready" });
    s
}

#[cfg(feature = "mpi")]
type MpiGroup = ogd_parallel::mpi::MpiGroup;
/// Without the `mpi` feature there is no group to hold.
#[cfg(not(feature = "mpi"))]
struct MpiGroup;

type MpiCheck = (Option<MpiGroup>, Option<(usize, usize)>, Result<String, (Status, String)>);

#[cfg(feature = "mpi")]
fn mpi_check() -> MpiCheck {
    match ogd_parallel::mpi::MpiGroup::init() {
        Ok(g) => {
            let (lib, (major, minor)) = ogd_parallel::mpi::library_version();
            let (r, n) = (g.rank(), g.size());
            // Sum of ranks over the world: proves the ranks talk, not only that each one started.
            let sum = g.all_reduce_sum(&[r as f64])[0];
            let want = (n * (n - 1) / 2) as f64;
            let detail = format!("{lib} (MPI {major}.{minor}), rank {r} of {n}, all-reduce of ranks = {sum}");
            let result = if sum == want { Ok(detail) } else { Err(failed(format!("{detail}, expected {want}"))) };
            (Some(g), Some((r, n)), result)
        }
        Err(e) => (None, None, Err(failed(e))),
    }
}

#[cfg(not(feature = "mpi"))]
fn mpi_check() -> MpiCheck {
    (None, None, Err(missing("this build has no MPI (built without the `mpi` feature, for machines without an MPI runtime)")))
}

/// The libtorch this process loaded, found through /proc/self/maps, and its version file.
fn loaded_libtorch() -> Option<PathBuf> {
    let maps = std::fs::read_to_string("/proc/self/maps").ok()?;
    maps.lines()
        .filter_map(|l| l.split_whitespace().nth(5))
        .find(|p| p.ends_with("/libtorch_cpu.so"))
        .map(|p| PathBuf::from(p).parent().map(PathBuf::from).unwrap_or_default())
}

fn libtorch_cuda_loaded() -> bool {
    std::fs::read_to_string("/proc/self/maps").map(|m| m.contains("/libtorch_cuda.so")).unwrap_or(false)
}

fn libtorch_version(lib_dir: &std::path::Path) -> Option<String> {
    // pip wheel: torch/version.py next to torch/lib; libtorch zip: build-version at the root.
    let root = lib_dir.parent()?;
    if let Ok(text) = std::fs::read_to_string(root.join("version.py")) {
        for line in text.lines() {
            if let Some(v) = line.strip_prefix("__version__ = ") {
                return Some(v.trim().trim_matches(|c| c == '\'' || c == '"').to_string());
            }
        }
    }
    std::fs::read_to_string(root.join("build-version")).ok().map(|s| s.trim().to_string())
}

fn libtorch_check() -> Result<String, (Status, String)> {
    let Some(dir) = loaded_libtorch() else {
        return Err(failed("libtorch_cpu.so is not mapped into this process"));
    };
    let version = libtorch_version(&dir).unwrap_or_else(|| "unknown version".into());
    let cuda = if libtorch_cuda_loaded() {
        "libtorch_cuda loaded"
    } else if dir.join("libtorch_cuda.so").exists() {
        "libtorch_cuda present but NOT loaded"
    } else {
        "CPU-only build"
    };
    let threads = tch::utils::get_num_threads();
    let detail = format!("{version} at {} ({cuda}, {threads} threads)", dir.display());
    if !version.starts_with("2.11.") {
        return Err(failed(format!("{detail}; tch 0.24 needs libtorch 2.11")));
    }
    Ok(detail)
}

/// A small f32 matmul against an f64 triple loop: libtorch computes, not only loads.
fn cpu_matmul_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        tch::manual_seed(0);
        let (m, k, n) = (33i64, 47i64, 29i64);
        let a = Tensor::f_randn([m, k], (Kind::Float, Device::Cpu))?;
        let b = Tensor::f_randn([k, n], (Kind::Float, Device::Cpu))?;
        let c = Vec::<f32>::try_from(a.f_matmul(&b)?.f_flatten(0, -1)?)?;
        let av = Vec::<f32>::try_from(a.f_flatten(0, -1)?)?;
        let bv = Vec::<f32>::try_from(b.f_flatten(0, -1)?)?;
        let (m, k, n) = (m as usize, k as usize, n as usize);
        let mut worst = 0f64;
        for i in 0..m {
            for j in 0..n {
                let r: f64 = (0..k).map(|p| av[i * k + p] as f64 * bv[p * n + j] as f64).sum();
                worst = worst.max((c[i * n + j] as f64 - r).abs() / (1.0 + r.abs()));
            }
        }
        anyhow::ensure!(worst < 1e-5, "max error {worst:.2e} against the f64 reference");
        Ok(format!("{m}x{k} @ {k}x{n} f32 matches the f64 reference (max err {worst:.1e})"))
    };
    run().map_err(failed)
}

fn host_summary() -> String {
    let cores = std::thread::available_parallelism().map(|n| n.get()).unwrap_or(0);
    let mem = |key: &str| -> Option<f64> {
        let text = std::fs::read_to_string("/proc/meminfo").ok()?;
        let line = text.lines().find(|l| l.starts_with(key))?;
        let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
        Some(kb / (1024.0 * 1024.0))
    };
    match (mem("MemTotal:"), mem("MemAvailable:")) {
        (Some(t), Some(a)) => format!("{cores} cores, {t:.1} GiB memory ({a:.1} GiB available)"),
        _ => format!("{cores} cores"),
    }
}

/// (number of devices, description).
fn driver_check() -> Result<(usize, String), (Status, String)> {
    if !cuda::driver_present() {
        return Err(missing("libcuda.so not found: no NVIDIA driver on this machine"));
    }
    let (major, minor) = cuda::driver_version().map_err(failed)?;
    let n = match cuda::device_count() {
        Ok(n) => n,
        Err(e) => return Err(missing(format!("driver for CUDA {major}.{minor}, but no device: {e}"))),
    };
    if n == 0 {
        return Err(missing(format!("driver for CUDA {major}.{minor}, but no device")));
    }
    let mut devices = Vec::new();
    for i in 0..n {
        let gpu = cuda::Gpu::get(i).map_err(failed)?;
        let ctx = gpu.context();
        let name = ctx.name().unwrap_or_else(|_| "?".into());
        let mem = ctx.total_mem().unwrap_or(0) as f64 / (1u64 << 30) as f64;
        let (cc_major, cc_minor) = ctx.compute_capability().unwrap_or((0, 0));
        devices.push(format!("[{i}] {name}, {mem:.1} GiB, sm_{cc_major}{cc_minor}"));
    }
    Ok((n, format!("CUDA {major}.{minor} driver, {n} device(s): {}", devices.join("; "))))
}

fn torch_cuda_check() -> Result<String, (Status, String)> {
    if !libtorch_cuda_loaded() {
        return Err(missing("libtorch_cuda.so is not loaded (CPU-only libtorch, or a binary linked without --no-as-needed)"));
    }
    if !tch::Cuda::is_available() {
        return Err(missing("libtorch_cuda is loaded, but CUDA is not available to it (no driver or no device)"));
    }
    Ok(format!(
        "{} device(s), cuDNN {}, CUDA runtime {}",
        tch::Cuda::device_count(),
        tch::utils::version_cudnn(),
        tch::utils::version_cudart()
    ))
}

/// Our kernel writes into a tch tensor; a tch op then reads it on the same stream with no sync.
fn nvrtc_kernel_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let n = (1usize << 20) + 3; // not a multiple of the block size: the tail must be written too
        let dev = Device::Cuda(0);
        let mut t = Tensor::f_full([n as i64], f64::NAN, (Kind::Float, dev))?;
        cuda::probe_fill(&mut t, 0.25, 1.0)?;
        let doubled = t.f_mul_scalar(2.0)?; // ordered after the kernel by the shared stream
        let got = Vec::<f32>::try_from(doubled.f_to_device(Device::Cpu)?)?;
        let want = cuda::probe_fill_cpu(n, 0.25, 1.0);
        let wrong = got.iter().zip(&want).filter(|(g, w)| **g != 2.0 * **w).count();
        anyhow::ensure!(wrong == 0, "{wrong} of {n} values differ from 2 x (0.25 i + 1)");
        let arch = cuda::Gpu::get(0)?.context().compute_capability()?;
        Ok(format!(
            "ogd_probe_fill compiled for compute_{}{}, wrote {n} values into a tch tensor; tch read them on the same stream: all equal",
            arch.0, arch.1
        ))
    };
    run().map_err(failed)
}

/// The keyed dropout mask of kernels/keyed.cu equals the tensor-op composite it replaces, bit for bit,
/// at low indices and past 2^32 (where the key's high word mixes in); and how much faster it is.
fn dropout_kernel_check() -> Result<String, (Status, String)> {
    use ogd_ops::rng::{keep_mask, keep_mask_composite, Key};
    let run = || -> anyhow::Result<String> {
        let dev = Device::Cuda(0);
        let timed = |f: &dyn Fn() -> Result<Tensor, tch::TchError>| -> anyhow::Result<(Tensor, f64)> {
            let _ = f()?; // compiles the kernel, warms the allocator
            tch::Cuda::synchronize(0);
            let t0 = std::time::Instant::now();
            let t = f()?;
            tch::Cuda::synchronize(0);
            Ok((t, t0.elapsed().as_secs_f64()))
        };
        let (n, key) = ((1i64 << 26) + 3, Key::new(7).fold(3));
        let (kernel, tk) = timed(&|| keep_mask(key, 0, n, 0.05, dev))?;
        let (composite, tc) = timed(&|| keep_mask_composite(key, 0, n, 0.05, dev))?;
        anyhow::ensure!(kernel.equal(&composite), "the kernel's mask differs from the composite's at indices [0, {n})");
        let high = (1i64 << 32) - 4096;
        let k = keep_mask(Key(u64::MAX), high, 8192, 0.5, dev)?;
        anyhow::ensure!(k.equal(&keep_mask_composite(Key(u64::MAX), high, 8192, 0.5, dev)?), "the masks differ across index 2^32");
        let kept = f64::try_from(kernel.f_to_kind(Kind::Float)?.f_mean(Kind::Float)?)?;
        Ok(format!(
            "keyed_keep_mask equals the tensor-op mask on {n} elements and across index 2^32 (kept {kept:.4} at p 0.05); {:.2} ms vs {:.2} ms ({:.0}x)",
            tk * 1e3,
            tc * 1e3,
            tc / tk
        ))
    };
    run().map_err(failed)
}

fn cublas_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        tch::manual_seed(1);
        let a = Tensor::f_randn([512, 384], (Kind::Float, Device::Cpu))?;
        let b = Tensor::f_randn([384, 640], (Kind::Float, Device::Cpu))?;
        let cpu = a.f_matmul(&b)?;
        let gpu = a.f_to_device(Device::Cuda(0))?.f_matmul(&b.f_to_device(Device::Cuda(0))?)?.f_to_device(Device::Cpu)?;
        let rel = f64::try_from((&gpu - &cpu).f_norm()?)? / f64::try_from(cpu.f_norm()?)?;
        anyhow::ensure!(rel < 1e-4, "relative error {rel:.2e} between CUDA and CPU (TF32 on?)");
        Ok(format!("512x384 @ 384x640 f32 on CUDA equals the CPU result (rel err {rel:.1e})"))
    };
    run().map_err(failed)
}

fn nccl_without_gpu() -> (Status, String) {
    if cuda::nccl_present() {
        match ogd_parallel::nccl::version() {
            Ok(v) => missing(format!("NCCL {v} loads, but needs a CUDA device for a communicator")),
            Err(e) => failed(e),
        }
    } else {
        missing("libnccl.so not found, and no CUDA device")
    }
}

/// The ZeRO-3 store over a one-rank NCCL communicator (each layer all-gathered by NCCL on fetch, on the
/// gather stream, freed on release) against resident layers ([`store_matches_resident`]).
fn zero3_nccl_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let layers = store_matches_resident("ZeRO-3", |model| {
            let dp = std::rc::Rc::new(ogd_parallel::data_parallel::DataParallel::nccl_one_rank(0)?);
            Ok(Box::new(ogd_parallel::zero3::ShardedLayers::new(model, dp, Device::Cuda(0))?))
        })?;
        Ok(format!("ZeRO-3 store, {layers} layers all-gathered by one-rank NCCL on the gather stream, prefetched: forward, backward and forward again equal the resident loop exactly (bf16)"))
    };
    run().map_err(failed)
}

/// The host-offload store (`offload_param`: layers in pinned host memory, each fetched to the card on
/// the copy stream for its turn) against resident layers ([`store_matches_resident`]).
fn host_offload_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let layers = store_matches_resident("host-offload", |model| Ok(Box::new(ogd_parallel::offload::HostOffload::new(model, Device::Cuda(0))?)))?;
        Ok(format!("host-offload store, {layers} layers in pinned host memory fetched per layer on the copy stream: forward, backward and forward again equal the resident loop exactly (bf16)"))
    };
    run().map_err(failed)
}

/// A small random Qwen2 in bf16 on GPU 0 through the layer loop (forward, the backward's recompute down
/// the stack, forward again: the store's next layer is queued in both directions) with its layers
/// resident, then in the store `make` builds: bit-identical, as a store only moves bytes. The layer count.
fn store_matches_resident(name: &str, make: impl FnOnce(&ogd_models::qwen2::Qwen2) -> anyhow::Result<Box<dyn ogd_models::layer_loop::LayerStore>>) -> anyhow::Result<usize> {
    use ogd_models::layer_loop::{self, Resident};
    let dev = Device::Cuda(0);
    let model = small_qwen2(dev)?;
    let ids = Tensor::f_arange(64i64, (Kind::Int64, dev))?.f_view([2, 32])?;
    let x = tch::no_grad(|| model.embed(&ids))?;
    let pass = |store: &mut dyn layer_loop::LayerStore| -> anyhow::Result<[Tensor; 3]> {
        let (out, saved) = layer_loop::forward(&model, store, &x)?;
        let g = layer_loop::backward(&model, store, &saved, &out.f_ones_like()?)?;
        let (again, _) = layer_loop::forward(&model, store, &x)?;
        Ok([out, g, again])
    };
    let resident = pass(&mut Resident)?;
    // Built after the resident pass: the offload store moves the layers off the card.
    let mut store = make(&model)?;
    let stored = pass(store.as_mut())?;
    for (what, a, b) in [("forward", &stored[0], &resident[0]), ("backward", &stored[1], &resident[1]), ("second forward", &stored[2], &resident[2])] {
        let diff = f64::try_from((a.f_to_kind(Kind::Float)? - b.f_to_kind(Kind::Float)?).f_abs()?.f_max()?)?;
        anyhow::ensure!(diff == 0.0, "the {name} layer loop's {what} differs from the resident one by up to {diff}");
    }
    Ok(model.layers.len())
}

/// The optimizer offload on a GPU model: gradients summed on the card and landed in pinned memory,
/// AdamW on the host, parameters sent back through pinned memory (`ogd_parallel::host_link`). Three
/// steps equal the same optimizer with the model on the host, bit for bit (the same host kernel on the
/// same gradients: w exactly, from d(sum(p * w))/dp).
fn host_link_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        use ogd_parallel::optimizer::{AdamWConfig, FlatAdamW};
        let cfg = AdamWConfig { betas: [0.9, 0.99], eps: 1e-8, weight_decay: 0.01, grad_clip: Some(1.0) };
        let shapes: [&[i64]; 3] = [&[257, 33], &[1_000_003], &[5]];
        let fresh = |dev: Device| -> anyhow::Result<Vec<(String, Tensor)>> {
            shapes.iter().enumerate().map(|(i, s)| Ok((format!("p{i}"), ogd_ops::rng::normal(ogd_ops::rng::Key::new(i as u64), s, Kind::Float, Device::Cpu)?.f_to_device(dev)?.set_requires_grad(true)))).collect()
        };
        let steps = |dev: Device| -> anyhow::Result<(Vec<Tensor>, Vec<f64>)> {
            let params = fresh(dev)?;
            let mut opt = FlatAdamW::new(params.iter().map(|(n, t)| (n.clone(), t.shallow_clone())).collect(), &cfg, Device::Cpu)?;
            let mut norms = Vec::new();
            for t in 0..3u64 {
                for (k, (_, p)) in params.iter().enumerate() {
                    let w = ogd_ops::rng::normal(ogd_ops::rng::Key::new(100 + t).fold(k as u64), &p.size(), Kind::Float, Device::Cpu)?.f_to_device(dev)?;
                    (p * w).f_sum(Kind::Float)?.backward();
                }
                opt.accumulate()?;
                norms.push(opt.clip()?);
                opt.step(1e-2)?;
            }
            opt.finish()?;
            Ok((params.into_iter().map(|(_, t)| t.to_device(Device::Cpu)).collect(), norms))
        };
        let (linked, linked_norms) = steps(Device::Cuda(0))?;
        let (host, host_norms) = steps(Device::Cpu)?;
        for (k, (a, b)) in linked.iter().zip(&host).enumerate() {
            anyhow::ensure!(a.equal(b), "p{k} after 3 offloaded steps differs from the host-only optimizer's");
        }
        anyhow::ensure!(linked_norms.iter().zip(&host_norms).all(|(a, b)| (a - b).abs() <= 1e-6 * b), "gradient norms {linked_norms:?} vs {host_norms:?}");
        let n: i64 = shapes.iter().map(|s| s.iter().product::<i64>()).sum();
        Ok(format!("optimizer offload: {n} f32 values, gradients landed and parameters sent back through pinned memory, 3 clipped AdamW steps equal the host-only optimizer exactly"))
    };
    run().map_err(failed)
}

/// The worst-axis loss kernel on 1,031 random frames (f32 and f64; ego and path axes) against the
/// f64 CPU reference `worst_axis_cpu`: loss and gradient within 1e-5 relative (f32) / 1e-12 (f64).
fn worst_axis_kernel_check() -> Result<String, (Status, String)> {
    use ogd_ops::worst_axis::{tensor_to_trajectories, worst_axis_cpu, worst_axis_cuda_raw, Axes, WorstAxisConfig};
    let run = || -> anyhow::Result<String> {
        let b = 1031i64;
        let key = ogd_ops::rng::Key::new(11);
        let pred = ogd_ops::rng::normal(key.fold(0), &[b, 20, 2], Kind::Double, Device::Cpu)?.f_mul_scalar(3.0)?;
        let target = ogd_ops::rng::normal(key.fold(1), &[b, 20, 2], Kind::Double, Device::Cpu)?.f_mul_scalar(3.0)?.f_cumsum(1, Kind::Double)?;
        let speed = ogd_ops::rng::normal(key.fold(2), &[b], Kind::Double, Device::Cpu)?.f_abs()?.f_mul_scalar(10.0)?;
        let mut worst = 0f64;
        // Both f32 forms (a point and two points a thread), each on aligned inputs and on inputs one
        // point off 16-byte alignment (the element-at-a-time path).
        let cases = [(Axes::Ego, 1, 0), (Axes::Path, 1, 0), (Axes::Ego, 2, 0), (Axes::Path, 2, 0), (Axes::Path, 2, 1), (Axes::Path, 1, 1)];
        for (axes, per, offset) in cases {
            ogd_ops::worst_axis::set_points_per_thread(per);
            let cfg = WorstAxisConfig { axes, ..Default::default() };
            for (kind, tol) in [(Kind::Float, 1e-5), (Kind::Double, 1e-12)] {
                // The reference sees the inputs as the kernel does (rounded to `kind`), so the gap is
                // the kernel's arithmetic alone.
                let rounded = |t: &Tensor| t.f_to_kind(kind).and_then(|t| t.f_to_kind(Kind::Double));
                let (want_loss, want_grad) = worst_axis_cpu(&cfg, &tensor_to_trajectories(&rounded(&pred)?)?, &tensor_to_trajectories(&rounded(&target)?)?, &Vec::<f64>::try_from(&rounded(&speed)?)?);
                let want_grad: Vec<f64> = want_grad.iter().flatten().flatten().copied().collect();
                // `offset` points into a longer buffer: the same values, their address 8 (f32) bytes further.
                let on = |t: &Tensor, off: i64| -> Result<Tensor, tch::TchError> {
                    let flat = t.f_to_kind(kind)?.f_to_device(Device::Cuda(0))?.f_flatten(0, -1)?;
                    let n = flat.size()[0];
                    let padded = Tensor::f_cat(&[flat.f_narrow(0, 0, 2 * off)?, flat.shallow_clone()], 0)?;
                    padded.f_narrow(0, 2 * off, n)?.f_view(t.size().as_slice())
                };
                let (loss, grad) = worst_axis_cuda_raw(&cfg, &on(&pred, offset)?, &on(&target, offset)?, &on(&speed, 0)?)?;
                let loss = f64::try_from(loss.f_to_kind(Kind::Double)?)?;
                let grad = Vec::<f64>::try_from(grad.f_to_kind(Kind::Double)?.f_to_device(Device::Cpu)?.f_flatten(0, -1)?)?;
                let rel = (loss - want_loss).abs() / want_loss.abs().max(1e-30);
                let scale = want_grad.iter().fold(0f64, |m, g| m.max(g.abs()));
                let grad_gap = grad.iter().zip(&want_grad).fold(0f64, |m, (g, w)| m.max((g - w).abs())) / scale;
                anyhow::ensure!(rel <= tol && grad_gap <= tol, "{axes:?} axes, {kind:?}, {per} point(s) a thread, offset {offset}: loss {loss} vs {want_loss} (rel {rel:.1e}), gradient gap {grad_gap:.1e} of its largest value; tolerance {tol:.0e}");
                worst = worst.max(rel).max(if kind == Kind::Float { grad_gap } else { 0.0 });
            }
        }
        Ok(format!("worst-axis kernel on {b} frames (ego and path axes, f32 and f64; f32 one and two points a thread, aligned and not): loss and gradient equal the f64 CPU reference (f32 worst gap {worst:.1e})"))
    };
    // Each form set for its cases, the default back whatever they found.
    let default_per = ogd_ops::worst_axis::points_per_thread();
    let found = run();
    ogd_ops::worst_axis::set_points_per_thread(default_per);
    found.map_err(failed)
}

/// The in-place scale of a kernel's own gradient in backward (kernels/scale.cu, `attach_grad`): for
/// f32, f64 and bf16 and the scalars 1, 0.37 and -2.5, the result equals `grad.mul(scale)` bit for bit;
/// through autograd the input's gradient equals the kernel's times the upstream scalar (1 and 0.37),
/// and a second backward through the same node is refused.
fn attach_grad_scale_check() -> Result<String, (Status, String)> {
    use ogd_ops::kernels::{attach_grad, scale_unless_one};
    let run = || -> anyhow::Result<String> {
        let dev = Device::Cuda(0);
        let key = ogd_ops::rng::Key::new(31);
        for (i, kind) in [Kind::Float, Kind::Double, Kind::BFloat16].into_iter().enumerate() {
            let g = ogd_ops::rng::normal(key.fold(i as u64), &[1031], Kind::Float, Device::Cpu)?.f_to_kind(kind)?.f_to_device(dev)?;
            for s in [1.0, 0.37, -2.5] {
                // The scalar as a loss's upstream gradient is: f32, f64 for f64.
                let scale = Tensor::f_from_slice(&[s])?.f_to_kind(if kind == Kind::Double { Kind::Double } else { Kind::Float })?.f_to_device(dev)?;
                let got = g.f_detach_copy()?;
                scale_unless_one(&got, &scale)?;
                let want = g.f_mul(&scale.f_reshape([])?)?;
                anyhow::ensure!(got.equal(&want), "{kind:?} times {s}: the kernel's product is not grad.mul(scale)'s");
            }
        }
        let grad = ogd_ops::rng::normal(key.fold(9), &[4, 257], Kind::Float, dev)?;
        for s in [1.0, 0.37] {
            let x = Tensor::f_zeros([4, 257], (Kind::Float, dev))?.set_requires_grad(true);
            let v = attach_grad(&x, &Tensor::f_ones([], (Kind::Float, dev))?, &grad.f_detach_copy()?)?;
            let got = Tensor::f_run_backward(&[&v.f_mul_scalar(s)?], &[&x], false, false)?;
            let want = grad.f_mul(&Tensor::f_from_slice(&[s as f32])?.f_to_device(dev)?.f_reshape([])?)?;
            anyhow::ensure!(got[0].equal(&want), "through autograd, upstream {s}: the input's gradient is not the kernel's times it");
        }
        let x = Tensor::f_zeros([4, 257], (Kind::Float, dev))?.set_requires_grad(true);
        let v = attach_grad(&x, &Tensor::f_ones([], (Kind::Float, dev))?, &grad.f_detach_copy()?)?;
        let _ = Tensor::f_run_backward(&[&v], &[&x], true, false)?;
        let again = Tensor::f_run_backward(&[&v], &[&x], false, false);
        anyhow::ensure!(again.as_ref().is_err_and(|e| e.to_string().contains("second backward")), "a second backward through the node was not refused: {:?}", again.map(|_| ()));
        Ok("a kernel's gradient scaled in place equals grad.mul(scale) bit for bit (f32, f64, bf16; 1, 0.37, -2.5); through autograd it is the kernel's times the upstream (1, 0.37); a second backward is refused".into())
    };
    run().map_err(failed)
}

/// The SwiGLU kernel (kernels/swiglu.cu) against its composite on the same GPU inputs, f32 and bf16,
/// on the 16-byte path ([4, 4096]), the one-at-a-time path (an odd count) and a misaligned view:
/// h and both partials within 1e-6 relative (f32) / one bf16 rounding; and its gradients through
/// the op against autograd's `silu(g) * u` (f32, 1e-5).
fn swiglu_kernel_check() -> Result<String, (Status, String)> {
    use ogd_ops::swiglu::{swiglu, swiglu_composite, swiglu_parts};
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(12);
        let dev = Device::Cuda(0);
        let gap = |a: &Tensor, b: &Tensor| -> anyhow::Result<f64> {
            let (a, b) = (a.f_to_kind(Kind::Double)?, b.f_to_kind(Kind::Double)?);
            Ok(f64::try_from((&a - &b).f_abs()?.f_max()?)? / f64::try_from(b.f_abs()?.f_max()?)?.max(1e-30))
        };
        let mut worst = [0f64; 2];
        for (shape, offset) in [(vec![4i64, 4096], 0i64), (vec![3, 1031], 0), (vec![2, 4096], 1)] {
            let n: i64 = shape.iter().product();
            for (i, (kind, tol)) in [(Kind::Float, 1e-6), (Kind::BFloat16, 8e-3)].into_iter().enumerate() {
                let draw = |k: u64| -> anyhow::Result<Tensor> {
                    let t = ogd_ops::rng::normal(key.fold(k), &[n + offset], Kind::Float, Device::Cpu)?.f_mul_scalar(3.0)?.f_to_kind(kind)?.f_to_device(dev)?;
                    Ok(t.f_narrow(0, offset, n)?.f_view(shape.as_slice())?)
                };
                let (g, u) = (draw(0)?, draw(1)?);
                let (h, p) = swiglu_parts(&g, &u)?;
                let (want_h, want_p) = swiglu_composite(&g, &u)?;
                let (gh, gp) = (gap(&h, &want_h)?, gap(&p, &want_p)?);
                anyhow::ensure!(gh <= tol && gp <= tol, "{kind:?} {shape:?} (offset {offset}): h {gh:.1e}, partials {gp:.1e} of the largest; tolerance {tol:.0e}");
                worst[i] = worst[i].max(gh).max(gp);
            }
        }
        let g = ogd_ops::rng::normal(key.fold(5), &[64, 1000], Kind::Float, dev)?.f_mul_scalar(3.0)?.set_requires_grad(true);
        let u = ogd_ops::rng::normal(key.fold(6), &[64, 1000], Kind::Float, dev)?.set_requires_grad(true);
        let dy = ogd_ops::rng::normal(key.fold(7), &[64, 1000], Kind::Float, dev)?;
        let grads = |fused: bool| -> anyhow::Result<(Tensor, Tensor)> {
            let h = if fused { swiglu(&g, &u)? } else { g.f_silu()?.f_mul(&u)? };
            h.f_mul(&dy)?.f_sum(Kind::Float)?.backward();
            let out = (g.grad().f_detach_copy()?, u.grad().f_detach_copy()?);
            g.shallow_clone().zero_grad();
            u.shallow_clone().zero_grad();
            Ok(out)
        };
        let ((dg, du), (want_dg, want_du)) = (grads(true)?, grads(false)?);
        let (gdg, gdu) = (gap(&dg, &want_dg)?, gap(&du, &want_du)?);
        anyhow::ensure!(gdg <= 1e-5 && gdu <= 1e-5, "gradients against autograd's silu(g) * u: dg {gdg:.1e}, du {gdu:.1e} of the largest; tolerance 1e-5");
        Ok(format!("SwiGLU kernel equals its composite (f32 worst {:.1e}, bf16 {:.1e}; vector, scalar and misaligned paths); gradients equal autograd's (dg {gdg:.1e}, du {gdu:.1e})", worst[0], worst[1]))
    };
    run().map_err(failed)
}

/// The fused decode step's split attention kernel (`--decode-attention split`, kernels/decode.cu)
/// against the same attention in f32 tensor ops, at InternVL3-8B's heads (4 kv heads of 7 query rows,
/// d 128) over 1,696 slots, batch 1 and 32, each sample's valid slots starting and ending at its own
/// place (as a running batch leaves them: whole 64-slot chunks masked out before and after, which the
/// kernel skips): within a bf16 rounding of the largest value.
fn decode_attention_kernel_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(16);
        let dev = Device::Cuda(0);
        let (kvh, g, d, slots) = (4i64, 7i64, 128i64, 1696i64);
        let mut worst = 0f64;
        for b in [1i64, 32] {
            let bh = b * kvh;
            let draw = |k: u64, shape: &[i64]| -> anyhow::Result<Tensor> { Ok(ogd_ops::rng::normal(key.fold(k), shape, Kind::Float, dev)?.f_to_kind(Kind::BFloat16)?) };
            let (q, k, v) = (draw(b as u64, &[bh, g, d])?, draw(100 + b as u64, &[bh, slots, d])?, draw(200 + b as u64, &[bh, slots, d])?);
            // Sample i's valid slots: [37 i, 1,000 + 20 i) (the rest -inf), as a running batch leaves them.
            let column = Tensor::f_arange(slots, (Kind::Int64, dev))?.f_unsqueeze(0)?;
            let sample = Tensor::f_arange(b, (Kind::Int64, dev))?.f_unsqueeze(1)?;
            let valid = column.f_lt_tensor(&sample.f_mul_scalar(20)?.f_add_scalar(1000)?)?.f_logical_and(&column.f_ge_tensor(&sample.f_mul_scalar(37)?)?)?;
            let mask = Tensor::f_zeros([b, slots], (Kind::Float, dev))?.f_masked_fill(&valid.f_logical_not()?, f64::NEG_INFINITY)?;
            let mask = mask.f_view([b, 1, 1, slots])?.f_expand([b, kvh, g, slots], false)?.f_contiguous()?.f_view([bh, g, slots])?;
            let ours = ogd_ops::decode::attend_split(&q, &k, &v, &mask)?.ok_or_else(|| anyhow::anyhow!("the split kernel did not apply to bf16 CUDA tensors"))?;
            let f = |t: &Tensor| t.f_to_kind(Kind::Float);
            let scores = f(&q)?.f_bmm(&f(&k)?.f_transpose(1, 2)?)?.f_mul_scalar(1.0 / (d as f64).sqrt())?.f_add(&mask)?;
            let want = scores.f_softmax(-1, Kind::Float)?.f_bmm(&f(&v)?)?;
            let gap = f64::try_from((f(&ours)? - &want).f_abs()?.f_max()?)? / f64::try_from(want.f_abs()?.f_max()?)?;
            anyhow::ensure!(gap <= 8e-3, "batch {b}: {gap:.1e} of the largest value from the f32 attention; tolerance 8e-3");
            worst = worst.max(gap);
        }
        Ok(format!("split decode attention kernel equals the f32 attention within {worst:.1e} of the largest value (batch 1 and 32, InternVL3-8B's heads, 1,696 slots, masked chunks before and after each sample's)"))
    };
    run().map_err(failed)
}

/// The decode step's matrix-vector kernel (`ogd_ops::gemv`, the default at batch 1): within a bf16 rounding of
/// the f32 product at InternVL3-8B's linears (q/k/v with its bias, down with the residual, an odd
/// width), 1, 3 and 4 rows; more rows fall back to cuBLAS (bit for bit its GEMM); and the time of one
/// gate-sized product against cuBLAS's.
fn decode_gemv_kernel_check() -> Result<String, (Status, String)> {
    use ogd_ops::gemv::{linear, linear_composite};
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(17);
        let dev = Device::Cuda(0);
        let draw = |k: u64, shape: &[i64]| -> anyhow::Result<Tensor> { Ok(ogd_ops::rng::normal(key.fold(k), shape, Kind::Float, dev)?.f_to_kind(Kind::BFloat16)?) };
        let f = |t: &Tensor| t.f_to_kind(Kind::Float);
        let mut worst = 0f64;
        for (i, (n, k, bias, residual)) in [(4608i64, 3584i64, true, false), (3584, 18944, false, true), (1001, 3584, true, true), (151674, 3584, false, false)].into_iter().enumerate() {
            let w = draw(10 + i as u64, &[n, k])?;
            let b = if bias { Some(draw(20 + i as u64, &[n])?) } else { None };
            for m in [1i64, 3, 4, 5] {
                let x = draw(30 + (i as u64) * 8 + m as u64, &[m, k])?;
                let r = if residual { Some(draw(40 + (i as u64) * 8 + m as u64, &[m, n])?) } else { None };
                let ours = linear(&x, &w, b.as_ref(), r.as_ref())?;
                if m > ogd_ops::gemv::MAX_ROWS {
                    anyhow::ensure!(ours.equal(&linear_composite(&x, &w, b.as_ref(), r.as_ref())?), "{m} rows: not cuBLAS's GEMM, where the kernel does not apply");
                    continue;
                }
                let mut want = f(&x)?.f_mm(&f(&w)?.f_tr()?)?;
                if let Some(b) = &b {
                    want = want.f_add(&f(b)?)?;
                }
                if let Some(r) = &r {
                    want = want.f_add(&f(r)?)?;
                }
                let gap = f64::try_from((f(&ours)? - &want).f_abs()?.f_max()?)? / f64::try_from(want.f_abs()?.f_max()?)?;
                anyhow::ensure!(gap <= 8e-3, "{m} x {k} times {n} x {k} (bias {bias}, residual {residual}): {gap:.1e} of the largest value from the f32 product; tolerance 8e-3");
                worst = worst.max(gap);
            }
        }
        // One gate-sized product at batch 1, 200 times each way.
        let (x, w) = (draw(90, &[1, 3584])?, draw(91, &[18944, 3584])?);
        let time = |ours: bool| -> anyhow::Result<f64> {
            let once = || if ours { linear(&x, &w, None, None) } else { linear_composite(&x, &w, None, None) };
            let _ = once()?;
            tch::Cuda::synchronize(0);
            let t = std::time::Instant::now();
            for _ in 0..200 {
                let _ = once()?;
            }
            tch::Cuda::synchronize(0);
            Ok(t.elapsed().as_secs_f64() / 200.0 * 1e6)
        };
        let (ours, cublas) = (time(true)?, time(false)?);
        let gbs = |us: f64| (18944.0 * 3584.0 * 2.0) / (us * 1e-6) / 1e9;
        Ok(format!("matrix-vector kernel within {worst:.1e} of the largest value of the f32 product (1, 3, 4 rows; q/k/v, down with the residual, an odd width, the LM head; 5 rows fall back to cuBLAS); 1 x 3584 times 18944 x 3584: {ours:.1} us ({:.0} GB/s) against cuBLAS's {cublas:.1} us ({:.0} GB/s), eager launches", gbs(ours), gbs(cublas)))
    };
    run().map_err(failed)
}

/// The FP8 frozen-weight path (`lora.fp8_base`): the row quantizer's, transpose's and dequantizer's
/// kernels (kernels/fp8.cu) equal their composites bit for bit (InternVL3-8B's widths, with and without
/// a column scale, the vector and one-at-a-time paths, tiles cut by the edges); the LoRA node with an e4m3 weight (cuBLAS's FP8 GEMMs) equals the f32 GEMMs
/// of its quantized operands within a bf16 rounding (output and dx, FP8 and bf16 input gradients);
/// and its distance from the bf16 layer is reported (e4m3's rounding, a few percent).
fn fp8_linear_check() -> Result<String, (Status, String)> {
    use ogd_ops::fp8::{dequantize, quantize_rows, quantize_rows_composite};
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(15);
        let dev = Device::Cuda(0);
        for (rows, cols, offset, col) in [(64i64, 3584i64, 0i64, false), (16, 18944, 0, true), (100, 1000, 3, true), (3, 1003, 0, false), (3584, 512, 0, false)] {
            let n = rows * cols;
            let x = ogd_ops::rng::normal(key.fold(cols as u64), &[n + offset], Kind::Float, Device::Cpu)?.f_to_kind(Kind::BFloat16)?.f_to_device(dev)?.f_narrow(0, offset, n)?.f_view([rows, cols])?;
            let c = if col { Some(ogd_ops::rng::normal(key.fold(7), &[cols], Kind::Float, dev)?.f_abs()?.f_add_scalar(0.1)?) } else { None };
            let ((q, s), (wq, ws)) = (quantize_rows(&x, c.as_ref())?, quantize_rows_composite(&x, c.as_ref())?);
            let bytes = |t: &Tensor| t.f_view_dtype(Kind::Uint8);
            let q_off = i64::try_from(bytes(&q)?.f_ne_tensor(&bytes(&wq)?)?.f_sum(Kind::Int64)?)?;
            let s_off = i64::try_from(s.f_ne_tensor(&ws)?.f_sum(Kind::Int64)?)?;
            anyhow::ensure!(q_off == 0 && s_off == 0, "quantizer {rows} x {cols} (offset {offset}, column scale {col}): {q_off} values and {s_off} row scales differ from its composite");
            if cols % 4 == 0 {
                anyhow::ensure!(bytes(&ogd_ops::fp8::transpose(&q, false)?)?.equal(&bytes(&ogd_ops::fp8::transpose(&q, true)?)?), "transpose of {rows} x {cols}: the kernel differs from libtorch's copy");
            }
            anyhow::ensure!(ogd_ops::fp8::dequantize(&q, &s, Kind::BFloat16)?.equal(&ogd_ops::fp8::dequantize_composite(&q, &s, Kind::BFloat16)?), "dequantize of {rows} x {cols}: the kernel differs from its composite");
        }
        let gap = |a: &Tensor, b: &Tensor| -> anyhow::Result<f64> {
            let (a, b) = (a.f_to_kind(Kind::Double)?, b.f_to_kind(Kind::Double)?);
            Ok(f64::try_from((&a - &b).f_abs()?.f_max()?)? / f64::try_from(b.f_abs()?.f_max()?)?.max(1e-30))
        };
        let (m, k, nout, r) = (512i64, 3584i64, 1024i64, 16i64);
        let bf = |t: Tensor| t.f_to_kind(Kind::BFloat16);
        let x = bf(ogd_ops::rng::normal(key.fold(1), &[m, k], Kind::Float, dev)?)?.set_requires_grad(true);
        let w = bf(ogd_ops::rng::normal(key.fold(2), &[nout, k], Kind::Float, dev)?.f_mul_scalar(0.02)?)?;
        let a = bf(ogd_ops::rng::normal(key.fold(3), &[r, k], Kind::Float, dev)?.f_mul_scalar(0.02)?)?.set_requires_grad(true);
        let b = bf(ogd_ops::rng::normal(key.fold(4), &[nout, r], Kind::Float, dev)?.f_mul_scalar(0.02)?)?.set_requires_grad(true);
        let dy = bf(ogd_ops::rng::normal(key.fold(5), &[m, nout], Kind::Float, dev)?)?;
        let (wq, ws) = quantize_rows(&w, None)?;
        let node = |fp8: Option<ogd_ops::kernels::Fp8Weight>| -> anyhow::Result<(Tensor, Tensor)> {
            let y = ogd_ops::kernels::lora_linear(&x, if fp8.is_some() { &wq } else { &w }, None, &a, &b, None, 0.5, fp8)?;
            y.f_to_kind(Kind::Float)?.f_mul(&dy.f_to_kind(Kind::Float)?)?.f_sum(Kind::Float)?.backward();
            let out = (y.f_detach_copy()?, x.grad().f_detach_copy()?);
            for t in [&x, &a, &b] {
                t.shallow_clone().zero_grad();
            }
            Ok(out)
        };
        let (y16, dx16) = node(None)?;
        let f = |t: &Tensor| t.f_to_kind(Kind::Float);
        let (xq, xs) = quantize_rows(&x.f_detach()?, None)?;
        let wd = dequantize(&wq, &ws, Kind::Float)?;
        let lora_y = f(&x)?.f_matmul(&f(&a)?.f_tr()?)?.f_matmul(&f(&b)?.f_tr()?)?.f_mul_scalar(0.5)?;
        let want_y = dequantize(&xq, &xs, Kind::Float)?.f_matmul(&wd.f_tr()?)?.f_add(&lora_y)?;
        let lora_dx = f(&dy)?.f_matmul(&f(&b)?)?.f_matmul(&f(&a)?)?.f_mul_scalar(0.5)?;
        let mut said = Vec::new();
        use ogd_ops::kernels::Fp8Gemms;
        for gemms in [Fp8Gemms::All, Fp8Gemms::Forward, Fp8Gemms::None] {
            let (y, dx) = node(Some(ogd_ops::kernels::Fp8Weight { scale: &ws, gemms }))?;
            let want_y = if gemms == Fp8Gemms::None { f(&x)?.f_matmul(&wd.f_tr()?)?.f_add(&lora_y)? } else { want_y.shallow_clone() };
            let base_dx = if gemms == Fp8Gemms::All {
                let (dq, ds) = quantize_rows(&dy, Some(&ws))?;
                dequantize(&dq, &ds, Kind::Float)?.f_matmul(&f(&wq)?)?
            } else {
                f(&dy)?.f_matmul(&wd)?
            };
            let want_dx = base_dx.f_add(&lora_dx)?;
            let (gy, gdx) = (gap(&y, &want_y)?, gap(&dx, &want_dx)?);
            anyhow::ensure!(gy <= 8e-3 && gdx <= 8e-3, "FP8 node ({gemms:?} GEMMs FP8) against the GEMMs of its quantized operands: output {gy:.1e}, dx {gdx:.1e} of the largest; tolerance 8e-3");
            said.push(format!("{}: output {:.1e}, dx {:.1e} from the bf16 layer", match gemms { Fp8Gemms::All => "all", Fp8Gemms::Forward => "forward", Fp8Gemms::None => "weights" }, gap(&y, &y16)?, gap(&dx, &dx16)?));
        }
        // The frozen FP8 linear (the vision tower's, decoder.fp8_vision): cuBLAS's FP8 GEMM with a bias
        // over a 3-d input, against its CPU twin on the same operands (both f32 products rounded once).
        let (xv, wv, bv) = (bf(ogd_ops::rng::normal(key.fold(6), &[5, 205, 1024], Kind::Float, dev)?)?, bf(ogd_ops::rng::normal(key.fold(7), &[4096, 1024], Kind::Float, dev)?.f_mul_scalar(0.02)?)?, bf(ogd_ops::rng::normal(key.fold(8), &[4096], Kind::Float, dev)?)?);
        let (vq, vs) = quantize_rows(&wv, None)?;
        let on_card = ogd_ops::fp8::frozen_linear(&xv, &vq, &vs, Some(&bv))?;
        let cpu = |t: &Tensor| t.f_to_device(Device::Cpu);
        let twin = ogd_ops::fp8::frozen_linear(&cpu(&xv)?, &cpu(&vq)?, &cpu(&vs)?, Some(&cpu(&bv)?))?;
        let g = gap(&cpu(&on_card)?, &twin)?;
        anyhow::ensure!(on_card.size() == [5, 205, 4096] && g <= 8e-3, "frozen FP8 linear {:?}: {g:.1e} of the largest from its CPU twin; tolerance 8e-3", on_card.size());
        said.push(format!("frozen linear {g:.1e} from its CPU twin, {:.1e} from the bf16 one", gap(&on_card, &xv.f_linear(&wv, Some(&bv))?)?));
        Ok(format!("FP8 quantizer, transpose and dequantizer kernels equal their composites bit for bit; the FP8 LoRA node equals the GEMMs of its quantized operands (within a bf16 rounding); {}", said.join("; ")))
    };
    run().map_err(failed)
}

/// The sequence RoPE kernel (kernels/rope.cu) against the composite it stands for, x cos +
/// roll(x, d/2) sin', bit for bit in bf16: the 1B decoder's q and k (14 and 2 heads of 64, 1,692
/// tokens), the 8B's (32 and 8 of 128), per-sample tables, and a d of 24 (one element a thread).
fn rope_seq_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(17);
        let dev = Device::Cuda(0);
        let bf = |t: Tensor| t.f_to_kind(Kind::BFloat16);
        let mut said = Vec::new();
        for (b, s, heads, d, per_sample) in [(1i64, 1692i64, 14i64, 64i64, false), (1, 1692, 2, 64, false), (2, 300, 32, 128, false), (2, 77, 8, 128, true), (3, 10, 4, 24, false)] {
            let x = bf(ogd_ops::rng::normal(key.fold((s * heads + d) as u64), &[b, s, heads, d], Kind::Float, dev)?.f_mul_scalar(3.0)?)?;
            let tb = if per_sample { vec![b, 1, s, d] } else { vec![s, d] };
            let angle = ogd_ops::rng::normal(key.fold(d as u64), &tb, Kind::Float, dev)?.f_mul_scalar(4.0)?;
            let sign = Tensor::f_cat(&[Tensor::f_full([d / 2], -1.0, (Kind::Float, dev))?, Tensor::f_ones([d / 2], (Kind::Float, dev))?], 0)?;
            let (cos, sin) = (bf(angle.f_cos()?)?, bf(angle.f_sin()?.f_mul(&sign)?)?);
            let ours = ogd_ops::rope::apply_seq(&x, &cos, &sin)?.ok_or_else(|| anyhow::anyhow!("the kernel declined {b} x {s} x {heads} x {d}"))?;
            let seq = |t: &Tensor| -> anyhow::Result<Tensor> { Ok(if t.dim() == 2 { t.f_unsqueeze(1)? } else { t.f_transpose(1, 2)? }) };
            let want = (&x * seq(&cos)?) + x.f_roll([d / 2].as_slice(), [-1i64].as_slice())? * seq(&sin)?;
            let off = i64::try_from(ours.f_view_dtype(Kind::Int16)?.f_ne_tensor(&want.f_view_dtype(Kind::Int16)?)?.f_sum(Kind::Int64)?)?;
            anyhow::ensure!(off == 0, "{b} x {s} x {heads} x {d} (per-sample tables {per_sample}): {off} of {} values differ from the composite", x.numel());
            said.push(format!("{b}x{s}x{heads}x{d}"));
        }
        let grad = bf(ogd_ops::rng::normal(key.fold(1), &[1, 4, 2, 16], Kind::Float, dev)?)?.set_requires_grad(true);
        let t = bf(Tensor::f_ones([4, 16], (Kind::Float, dev))?)?;
        anyhow::ensure!(ogd_ops::rope::apply_seq(&grad, &t, &t)?.is_none(), "the kernel took a tensor that needs a gradient");
        Ok(format!("equal to the composite bit for bit at {}; declines a tensor that needs a gradient", said.join(", ")))
    };
    run().map_err(failed)
}

/// RoPE as one autograd node of our kernel each way (`ogd_ops::rope::apply_seq_grad`, the training
/// steps' path) against autograd's composite on the same bf16 inputs: values and input gradients bit
/// for bit, the upstream gradient in the transposed layout attention hands back, at the decoder's and
/// the 8B student's shapes, per-sample tables and an odd head width; and the node's own composite
/// (`composite`) equal to both.
fn rope_grad_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(23);
        let dev = Device::Cuda(0);
        let bf = |t: Tensor| t.f_to_kind(Kind::BFloat16);
        let mut said = Vec::new();
        for (b, s, heads, d, per_sample) in [(8i64, 1692i64, 14i64, 64i64, false), (8, 1692, 2, 64, false), (1, 1690, 28, 128, false), (2, 77, 4, 128, true), (3, 10, 4, 24, false)] {
            let x0 = bf(ogd_ops::rng::normal(key.fold((s * heads + d) as u64), &[b, s, heads, d], Kind::Float, dev)?.f_mul_scalar(3.0)?)?;
            let up = bf(ogd_ops::rng::normal(key.fold((s + heads * d) as u64), &[b, heads, s, d], Kind::Float, dev)?)?;
            let tb = if per_sample { vec![b, 1, s, d] } else { vec![s, d] };
            let angle = ogd_ops::rng::normal(key.fold(d as u64), &tb, Kind::Float, dev)?.f_mul_scalar(4.0)?;
            let half = angle.f_narrow(-1, 0, d / 2)?;
            let angle = Tensor::f_cat(&[&half, &half], -1)?;
            let sign = Tensor::f_cat(&[Tensor::f_full([d / 2], -1.0, (Kind::Float, dev))?, Tensor::f_ones([d / 2], (Kind::Float, dev))?], 0)?;
            let (cos, sin) = (bf(angle.f_cos()?)?, bf(angle.f_sin()?.f_mul(&sign)?)?);
            let seq = |t: &Tensor| -> anyhow::Result<Tensor> { Ok(if t.dim() == 2 { t.f_unsqueeze(1)? } else { t.f_transpose(1, 2)? }) };
            let pass = |how: u8| -> anyhow::Result<(Tensor, Tensor)> {
                let x = x0.f_detach()?.set_requires_grad(true);
                let y = match how {
                    0 => (&x * seq(&cos)?) + x.f_roll([d / 2].as_slice(), [-1i64].as_slice())? * seq(&sin)?,
                    1 => ogd_ops::rope::apply_seq_grad(&x, &cos, &sin, false)?,
                    _ => ogd_ops::rope::apply_seq_grad(&x, &cos, &sin, true)?,
                };
                y.f_transpose(1, 2)?.f_mul(&up)?.f_sum(Kind::Float)?.f_backward()?;
                Ok((y.f_detach()?, x.grad()))
            };
            let (want, ours, node_ops) = (pass(0)?, pass(1)?, pass(2)?);
            let off = |a: &Tensor, b: &Tensor| -> anyhow::Result<i64> { Ok(i64::try_from(a.f_view_dtype(Kind::Int16)?.f_ne_tensor(&b.f_view_dtype(Kind::Int16)?)?.f_sum(Kind::Int64)?)?) };
            let shape = format!("{b} x {s} x {heads} x {d} (per-sample tables {per_sample})");
            for (name, got) in [("the kernel", &ours), ("the node's composite", &node_ops)] {
                let (v, g) = (off(&got.0, &want.0)?, off(&got.1, &want.1)?);
                anyhow::ensure!(v == 0 && g == 0, "{shape}: {name}: {v} values and {g} gradients of {} differ from autograd's composite", x0.numel());
            }
            said.push(format!("{b}x{s}x{heads}x{d}"));
        }
        Ok(format!("values and input gradients equal autograd's composite bit for bit at {} (the node's composite too)", said.join(", ")))
    };
    run().map_err(failed)
}

/// The decode attention's softmax-and-round kernel (`ogd_ops::decode::softmax_rows_bf16`) against
/// libtorch's softmax then a copy to bf16, on scores as a running batch of 32 leaves them (896 rows of
/// 1,696 and 2,048 columns, each row's first columns and last ones masked to -inf; and 2,100, past
/// the values a thread holds): every probability within one bf16 rounding of libtorch's.
fn decode_softmax_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(29);
        let dev = Device::Cuda(0);
        let mut said = Vec::new();
        for cols in [1696i64, 2048, 2100] {
            let rows = 896i64;
            let x = ogd_ops::rng::normal(key.fold(cols as u64), &[rows, cols], Kind::Float, dev)?.f_mul_scalar(4.0)?;
            let column = Tensor::f_arange(cols, (Kind::Int64, dev))?.f_unsqueeze(0)?;
            let row = Tensor::f_arange(rows, (Kind::Int64, dev))?.f_unsqueeze(1)?;
            let masked = column.f_lt_tensor(&row.f_remainder(cols / 2)?)?.f_logical_or(&column.f_ge(cols - 100)?)?;
            let x = x.f_masked_fill(&masked, f64::NEG_INFINITY)?;
            let ours = ogd_ops::decode::softmax_rows_bf16(&x)?.ok_or_else(|| anyhow::anyhow!("the kernel declined {rows} x {cols}"))?.f_to_kind(Kind::Float)?;
            let want = x.f_softmax(-1, Kind::Float)?.f_to_kind(Kind::BFloat16)?.f_to_kind(Kind::Float)?;
            // One bf16 rounding: one step of bf16's 8-bit significand, up to 2^-7 of the value (the
            // kernel sums in another order than libtorch, so an f32 result by a rounding boundary
            // may land on the other bf16 value).
            let gap = (&ours - &want).f_abs()?;
            let bound = want.f_abs()?.f_mul_scalar(1.0 / 128.0)?.f_add_scalar(1e-30)?;
            let over = i64::try_from(gap.f_gt_tensor(&bound)?.f_sum(Kind::Int64)?)?;
            let differ = i64::try_from(gap.f_gt(0.0)?.f_sum(Kind::Int64)?)?;
            let zeros = i64::try_from(ours.f_eq(0.0)?.f_logical_and(&masked)?.f_sum(Kind::Int64)?)? == i64::try_from(masked.f_sum(Kind::Int64)?)?;
            anyhow::ensure!(over == 0 && zeros, "{rows} x {cols}: {over} probabilities more than a bf16 rounding from libtorch's (masked columns all 0: {zeros})");
            said.push(format!("{rows}x{cols}: {differ} of {} a rounding apart", rows * cols));
        }
        Ok(format!("softmax and bf16 rounding in one launch within a bf16 rounding of libtorch's ({})", said.join(", ")))
    };
    run().map_err(failed)
}

/// Packed prefill's attention in one variable-length FlashAttention launch (`ogd_ops::kernels::
/// flash_varlen`) against libtorch's causal attention sequence by sequence (what the switch off runs):
/// InternVL3-8B's heads (28 query, 4 key-value, d 128) over sequences of 1 to 1,500 tokens, and the
/// 1B's (14 / 2, d 64); then queries after a shared prefix (fewer queries than keys) against
/// libtorch's attention under the bottom-right causal mask; bf16.
fn packed_attention_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(23);
        let dev = Device::Cuda(0);
        let mut said = Vec::new();
        for (heads, kv, d, lengths) in [(28i64, 4i64, 128i64, vec![1i64, 17, 300, 64, 1500, 2]), (14, 2, 64, vec![1692, 40])] {
            let total: i64 = lengths.iter().sum();
            let x = |i: u64, h: i64| -> anyhow::Result<Tensor> { Ok(ogd_ops::rng::normal(key.fold(i * 7 + d as u64), &[total, h, d], Kind::Float, dev)?.f_mul_scalar(2.0)?.f_to_kind(Kind::BFloat16)?) };
            let (q, k, v) = (x(1, heads)?, x(2, kv)?, x(3, kv)?);
            let ours = tch::no_grad(|| ogd_ops::kernels::flash_varlen(&q, &k, &v, &lengths))?.ok_or_else(|| anyhow::anyhow!("the kernel declined {heads}/{kv} heads of d {d}"))?;
            let mut at = 0;
            let mut worst = 0f64;
            for &l in &lengths {
                let part = |t: &Tensor| -> anyhow::Result<Tensor> { Ok(t.f_narrow(0, at, l)?.f_transpose(0, 1)?.f_unsqueeze(0)?) };
                let (pq, pk, pv) = (part(&q)?, part(&k)?, part(&v)?);
                let want = tch::no_grad(|| Tensor::f_scaled_dot_product_attention(&pq, &pk, &pv, None::<&Tensor>, 0.0, true, None, true))?.f_squeeze_dim(0)?.f_transpose(0, 1)?;
                let got = ours.f_narrow(0, at, l)?;
                let gap = f64::try_from((got.f_to_kind(Kind::Float)? - want.f_to_kind(Kind::Float)?).f_abs()?.f_max()?)?;
                let scale = f64::try_from(want.f_to_kind(Kind::Float)?.f_abs()?.f_max()?)?.max(1e-6);
                worst = worst.max(gap / scale);
                at += l;
            }
            // FlashAttention-2 either way: the same tiles, at most a bf16 rounding apart.
            anyhow::ensure!(worst <= 8e-3, "{heads}/{kv} heads, d {d}: {worst:.2e} of the largest value from the attention sequence by sequence");
            said.push(format!("{heads}/{kv} heads d {d} over {lengths:?}: {worst:.1e}"));
        }
        // A shared prefix (the serve's group prefill): sequence i's queries are the last of its
        // keys, each attending to every key up to its own (the kernel's causal mask aligned to the
        // bottom right), against libtorch's attention under that mask.
        {
            let (heads, kv, d) = (28i64, 4i64, 128i64);
            let (q_lengths, k_lengths) = (vec![160i64, 1, 300, 17, 600], vec![160i64, 161, 460, 177, 760]);
            let (tq, tk): (i64, i64) = (q_lengths.iter().sum(), k_lengths.iter().sum());
            let x = |i: u64, n: i64, h: i64| -> anyhow::Result<Tensor> { Ok(ogd_ops::rng::normal(key.fold(i * 11 + 5), &[n, h, d], Kind::Float, dev)?.f_mul_scalar(2.0)?.f_to_kind(Kind::BFloat16)?) };
            let (q, k, v) = (x(1, tq, heads)?, x(2, tk, kv)?, x(3, tk, kv)?);
            let ours = tch::no_grad(|| ogd_ops::kernels::flash_varlen_kv(&q, &k, &v, &q_lengths, &k_lengths))?.ok_or_else(|| anyhow::anyhow!("the kernel declined queries after a prefix"))?;
            let (mut at, mut key_at, mut worst) = (0, 0, 0f64);
            for (&l, &lk) in q_lengths.iter().zip(&k_lengths) {
                let part = |t: &Tensor, from: i64, n: i64| -> anyhow::Result<Tensor> { Ok(t.f_narrow(0, from, n)?.f_transpose(0, 1)?.f_unsqueeze(0)?) };
                let (pq, pk, pv) = (part(&q, at, l)?, part(&k, key_at, lk)?, part(&v, key_at, lk)?);
                let rows = Tensor::f_arange(l, (Kind::Int64, dev))?.f_add_scalar(lk - l)?.f_unsqueeze(1)?;
                let mask = Tensor::f_arange(lk, (Kind::Int64, dev))?.f_unsqueeze(0)?.f_le_tensor(&rows)?;
                let want = tch::no_grad(|| Tensor::f_scaled_dot_product_attention(&pq, &pk, &pv, Some(&mask), 0.0, false, None, true))?.f_squeeze_dim(0)?.f_transpose(0, 1)?;
                let got = ours.f_narrow(0, at, l)?;
                let gap = f64::try_from((got.f_to_kind(Kind::Float)? - want.f_to_kind(Kind::Float)?).f_abs()?.f_max()?)?;
                let scale = f64::try_from(want.f_to_kind(Kind::Float)?.f_abs()?.f_max()?)?.max(1e-6);
                worst = worst.max(gap / scale);
                at += l;
                key_at += lk;
            }
            anyhow::ensure!(worst <= 8e-3, "queries after a shared prefix: {worst:.2e} of the largest value from libtorch's attention under the bottom-right causal mask");
            said.push(format!("queries {q_lengths:?} after prefixes (keys {k_lengths:?}): {worst:.1e}"));
        }
        Ok(format!("one variable-length launch equals causal attention sequence by sequence within a bf16 rounding ({})", said.join("; ")))
    };
    run().map_err(failed)
}

/// The decode step's RMSNorm kernel (kernels/rms_norm.cu) against libtorch's fused rms_norm on the same
/// bf16 rows: one row and 1,390 of InternVL3-8B's 3,584 (the 16-byte path), 896 (the 1B's), and 1,000
/// columns at an odd offset (one at a time); within one bf16 rounding of the largest value.
fn rms_norm_kernel_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(13);
        let dev = Device::Cuda(0);
        let mut worst = 0f64;
        for (rows, cols, offset) in [(1i64, 3584i64, 0i64), (1390, 3584, 0), (7, 896, 0), (5, 1000, 3)] {
            let n = rows * cols;
            let x = ogd_ops::rng::normal(key.fold(rows as u64), &[n + offset], Kind::Float, Device::Cpu)?.f_mul_scalar(2.0)?.f_to_kind(Kind::BFloat16)?.f_to_device(dev)?.f_narrow(0, offset, n)?.f_view([rows, cols])?;
            let w = ogd_ops::rng::normal(key.fold(99), &[cols], Kind::Float, Device::Cpu)?.f_to_kind(Kind::BFloat16)?.f_to_device(dev)?;
            let ours = ogd_ops::norm::rms_norm_rows(&x, &w, 1e-6)?.f_to_kind(Kind::Double)?;
            let want = x.f_rms_norm([cols].as_slice(), Some(&w), 1e-6)?.f_to_kind(Kind::Double)?;
            let gap = f64::try_from((&ours - &want).f_abs()?.f_max()?)? / f64::try_from(want.f_abs()?.f_max()?)?;
            anyhow::ensure!(gap <= 8e-3, "{rows} x {cols} (offset {offset}): {gap:.1e} of the largest value from libtorch's rms_norm; tolerance 8e-3");
            worst = worst.max(gap);
        }
        Ok(format!("RMSNorm kernel equals libtorch's rms_norm on bf16 rows (worst {worst:.1e} of the largest value; 16-byte and one-at-a-time paths)"))
    };
    run().map_err(failed)
}

/// The decode step's RoPE + cache-write kernel (kernels/decode.cu) against its tensor ops on the same
/// inputs, bf16 and f32, at InternVL3-8B's heads (28 q, 4 kv, d 128) and batch 1 and 3: q and both
/// caches bit for bit.
fn rope_kv_kernel_check() -> Result<String, (Status, String)> {
    use ogd_ops::decode::{rope_kv, RopeKv};
    let run = || -> anyhow::Result<String> {
        let key = ogd_ops::rng::Key::new(14);
        let dev = Device::Cuda(0);
        let (heads, kv, d, slots) = (28i64, 4i64, 128i64, 48i64);
        for kind in [Kind::BFloat16, Kind::Float] {
            for b in [1i64, 3] {
                let draw = |k: u64, shape: &[i64]| -> anyhow::Result<Tensor> { Ok(ogd_ops::rng::normal(key.fold(k), shape, Kind::Float, dev)?.f_to_kind(kind)?) };
                let (y, cos, sin) = (draw(0, &[b, heads + 2 * kv, d])?, draw(1, &[b, d])?, draw(2, &[b, d])?);
                let slot = Tensor::f_from_slice(&[17i64])?.f_to_device(dev)?;
                let caches = || -> anyhow::Result<(Tensor, Tensor)> { Ok((draw(3, &[b, kv, slots, d])?, draw(4, &[b, kv, slots, d])?)) };
                let ((k1, v1), (k2, v2)) = (caches()?, caches()?);
                let q1 = rope_kv(&RopeKv { y: &y, cos: &cos, sin_signed: &sin, slot: &slot, k_cache: &k1, v_cache: &v1, heads, kv_heads: kv }, true)?;
                let q2 = ogd_ops::decode::rope_kv_composite(&RopeKv { y: &y, cos: &cos, sin_signed: &sin, slot: &slot, k_cache: &k2, v_cache: &v2, heads, kv_heads: kv })?;
                anyhow::ensure!(q1.equal(&q2) && k1.equal(&k2) && v1.equal(&v2), "{kind:?}, batch {b}: the kernel's q / caches differ from the tensor ops' (q {}, k {}, v {})", q1.equal(&q2), k1.equal(&k2), v1.equal(&v2));
            }
        }
        Ok("RoPE + cache-write kernel equals its tensor ops bit for bit (bf16 and f32, batch 1 and 3, InternVL3-8B's heads)".into())
    };
    run().map_err(failed)
}

/// A random 3-layer Qwen2 in bf16, small enough to build in a moment.
fn small_qwen2(dev: Device) -> anyhow::Result<ogd_models::qwen2::Qwen2> {
    small_qwen2_in(dev, Kind::BFloat16)
}

fn small_qwen2_in(dev: Device, kind: Kind) -> anyhow::Result<ogd_models::qwen2::Qwen2> {
    use ogd_checkpoints::weights::{Source, Weights};
    let cfg: ogd_models::qwen2::Qwen2Config = serde_json::from_value(serde_json::json!({
        "vocab_size": 512, "hidden_size": 128, "intermediate_size": 344, "num_hidden_layers": 3,
        "num_attention_heads": 4, "num_key_value_heads": 2}))?;
    Ok(ogd_models::qwen2::Qwen2::new(&Weights::new(Source::Random { seed: 1, std: 0.05 }, kind, dev), &cfg)?)
}

/// Continuous batching's step replayed as a CUDA graph (`decode = graph`, and `fused`) against the same batch
/// stepped eagerly: five requests (greedy and seeded sampling, prompts of 3 to 40 tokens) joining a
/// running batch of 4 rows at token boundaries, the cache's columns moving both ways; every request's
/// A running batch's group prefill with its common prefix shared (the serve's default), and again
/// with that prefix held, against the group prefilled whole, in bf16 on the card (the one-launch
/// FlashAttention path with fewer queries than keys): every request's keys and values within a bf16
/// rounding, the same first tokens.
fn shared_prefix_check() -> Result<String, (Status, String)> {
    use ogd_models::batcher::Request;
    use ogd_models::qwen2::Sampling;
    let run = || -> anyhow::Result<String> {
        let model = small_qwen2_in(Device::Cuda(0), Kind::BFloat16)?;
        let prefix: Vec<i64> = (0..40).map(|t| (t * 13 + 7) % 500 + 1).collect();
        let reqs: Vec<Request> = [1usize, 30, 3, 120, 9]
            .into_iter()
            .enumerate()
            .map(|(k, len)| Request { prompt: prefix.iter().copied().chain((0..len as i64).map(|t| (t * 37 + k as i64 * 11) % 500 + 1)).collect(), max_new: 4, stop: -1, sampling: Sampling::Greedy })
            .collect();
        let (gap, [whole, shared, held], saved) = tch::no_grad(|| ogd_models::batcher::shared_prefix_gap(&model, &mut ogd_models::layer_loop::Resident, &reqs, &|ids| model.embed(ids), &[]))?;
        anyhow::ensure!(saved == [40 * 4, 40 * 5], "{saved:?} prompt tokens shared, expected the 40-token prefix for 4 of the 5 prompts, then for all 5 from the held keys");
        anyhow::ensure!(gap <= 2e-2, "keys and values {gap:.2e} of the largest value from the group prefilled whole");
        anyhow::ensure!(whole == shared && whole == held, "first tokens {shared:?} with the prefix shared, {held:?} with it held, {whole:?} prefilled whole");
        Ok(format!("a 40-token prefix shared by 5 prompts, then held for them: keys and values within {gap:.1e} of the group prefilled whole, the same first tokens"))
    };
    run().map_err(failed)
}

/// tokens equal, and the graph replayed.
fn batcher_graph_check() -> Result<String, (Status, String)> {
    use ogd_models::batcher::{Batcher, Request};
    use ogd_models::decode::Decode;
    use ogd_models::qwen2::Sampling;
    let run = || -> anyhow::Result<String> {
        let mut model = small_qwen2_in(Device::Cuda(0), Kind::Float)?;
        let sampled = |seed| Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: Some(0.9), seed };
        let reqs: Vec<Request> = [(3usize, 30usize, Sampling::Greedy), (17, 24, sampled(7)), (40, 20, Sampling::Greedy), (9, 28, sampled(3)), (5, 30, Sampling::Greedy)]
            .into_iter()
            .enumerate()
            .map(|(k, (len, max_new, sampling))| Request { prompt: (0..len as i64).map(|t| (t * 37 + k as i64 * 11) % 500 + 1).collect(), max_new, stop: -1, sampling })
            .collect();
        // `chained`: launch/collect, each step launched behind the one in flight where it can be
        // (every row greedy: here all but request 3), newcomers joining once both are collected.
        let mut go = |decode: Decode, chained: bool| -> anyhow::Result<(Vec<Vec<i64>>, usize, usize)> {
            model.decode = decode;
            let model = &model;
            let reqs: Vec<Request> = reqs.iter().enumerate().map(|(k, r)| Request { sampling: if chained && k != 3 { Sampling::Greedy } else { r.sampling }, ..r.clone() }).collect();
            let mut b = Batcher::new(model, 4, 64)?;
            let mut got = vec![Vec::new(); reqs.len()];
            let mut row_of = vec![usize::MAX; 4];
            let (mut next, mut steps, mut links) = (0, 0, 0);
            let store = &mut ogd_models::layer_loop::Resident;
            tch::no_grad(|| -> anyhow::Result<()> {
                loop {
                    if next < reqs.len() && b.has_room() && steps % 4 == 0 {
                        while b.in_flight() > 0 {
                            for t in b.collect()? {
                                got[row_of[t.row]].push(t.id);
                            }
                            steps += 1;
                        }
                        let t = b.admit(model, store, &reqs[next], &|ids| model.embed(ids))?.ok_or_else(|| anyhow::anyhow!("no free row"))?;
                        got[next].push(t.id);
                        if !t.done {
                            row_of[t.row] = next;
                        }
                        next += 1;
                    }
                    let tokens = if chained {
                        if b.in_flight() == 0 {
                            b.launch(model, store)?;
                        }
                        if b.can_chain() {
                            b.launch(model, store)?;
                            links += 1;
                        }
                        b.collect()?
                    } else {
                        b.step(model, store)?
                    };
                    for t in tokens {
                        got[row_of[t.row]].push(t.id);
                    }
                    steps += 1;
                    if next == reqs.len() && b.running() == 0 && b.in_flight() == 0 {
                        return Ok(());
                    }
                }
            })?;
            Ok((got, b.replayed, links))
        };
        let mut replays = Vec::new();
        for chained in [false, true] {
            let (eager, _, _) = go(Decode::Static, chained)?;
            // The graph of the op-by-op step, and of the fused one (q, k, v by one GEMM: f32, so the
            // tokens of this model's logits stay the eager step's).
            for decode in [Decode::Graph, Decode::Fused] {
                let (graphed, replayed, links) = go(decode, chained)?;
                let how = if chained { "chained " } else { "" };
                anyhow::ensure!(replayed > 0, "{how}{decode}: the graph was never replayed");
                anyhow::ensure!(!chained || links > 10, "{how}{decode}: only {links} steps were chained");
                for (k, (a, b)) in graphed.iter().zip(&eager).enumerate() {
                    anyhow::ensure!(a == b, "request {k}: the {how}{decode} batch gave {a:?}, the eager one {b:?}");
                }
                replays.push(if chained { format!("{decode} {replayed}, {links} chained") } else { format!("{decode} {replayed}") });
            }
        }
        Ok(format!("continuous batching, {} requests through 4 rows: the step replayed as a CUDA graph ({} times), and launched behind the one in flight, gives every request the eager step's tokens", reqs.len(), replays.join(", ")))
    };
    run().map_err(failed)
}

fn nccl_check() -> Result<String, (Status, String)> {
    let run = || -> anyhow::Result<String> {
        let v = ogd_parallel::nccl::version()?;
        let id = ogd_parallel::nccl::unique_id()?;
        let group = ogd_parallel::nccl::NcclGroup::new(0, 0, 1, id)?;
        let src = Tensor::f_arange(4099i64, (Kind::Float, Device::Cuda(0)))?.f_mul_scalar(0.5)?;
        let mut dst = Tensor::f_full([4099], f64::NAN, (Kind::Float, Device::Cuda(0)))?;
        group.all_reduce_sum_into(&src, &mut dst)?;
        let diff = f64::try_from((&dst - &src).f_abs()?.f_max()?)?;
        anyhow::ensure!(diff == 0.0, "all-reduce result differs from its input by up to {diff}");
        Ok(format!("NCCL {v}: one-rank communicator all-reduced 4099 f32 of a tch tensor into another, exact"))
    };
    run().map_err(failed)
}
