//! `ogd bench ...`: GPU benchmarks, each beside its reference in the same process and on the same card.

mod adamw;
mod decoder;
mod distill;
mod generate;
mod model;
mod serve;
mod waits;

use std::time::Instant;

use anyhow::{ensure, Context};
use ogd_ops::cuda::Gpu;
use ogd_ops::rfs::{self, RaterSet, RfsFrame, Trajectory, STEPS};
use ogd_ops::worst_axis::{self, Axes, WorstAxisConfig};
use tch::{Device, Kind, Tensor};

pub use crate::breakdown::{card_name, phase_breakdown, PhaseFlops};

#[derive(clap::Subcommand, Debug)]
pub enum BenchCommand {
    /// Worst-axis loss (forward + backward) and RFS: our CUDA kernels against the tch composite.
    Loss(LossBenchArgs),
    /// A Qwen2 decoder (default Qwen2.5-7B's) with LoRA: forward + backward through the checkpointed
    /// layer loop, random bf16 weights; tokens/s, MFU and peak memory (compare: bench_model_hf.py).
    Model(model::ModelBenchArgs),
    /// One distillation step of an InternVL3-8B-shaped student (5 tiles + 400 text tokens, teacher
    /// hidden 8192, LoRA r=16): checks the chunked loss in bf16, then tokens/s, MFU, peak memory
    /// (compare: bench_distill_hf.py).
    Distill(distill::DistillBenchArgs),
    /// The RealNum decoder at InternVL3-1B's shape: latency at batch 1, then the train-decoder step
    /// (beside scripts/reference/bench_decoder_hf.py).
    Decoder(decoder::DecoderBenchArgs),
    /// Greedy generation of the InternVL3-8B-shaped student (5 tiles + 100 text tokens, 300 new
    /// tokens) at batch 1, 8, 32, 64 by each decode path: prefill, ms per token, tokens/s, peak
    /// memory, the memory bound, and each path's tokens against the plain loop's (compare:
    /// bench_generate_hf.py).
    Generate(generate::GenerateBenchArgs),
    /// `ogd serve` under load: the InternVL3-8B-shaped student behind the server in this process,
    /// N streaming clients with prompts of mixed lengths; first-token latency (p50, p99) against an
    /// idle server's and new tokens/s, static or continuous batching.
    Serve(serve::ServeBenchArgs),
    /// The optimizer-offload step on the host: ogd's one-pass threaded AdamW beside libtorch's AdamW
    /// and the tch composite (CPU; elements/s and the distance from torch's parameters).
    Adamw(adamw::AdamWBenchArgs),
    /// Decode + 5-camera preprocessing throughput on one CPU core (frames/s), by stage.
    Data(DataBenchArgs),
}

#[derive(clap::Args, Debug)]
pub struct DataBenchArgs {
    /// TFRecord files or globs; without them, synthetic frames at the real cameras' size are made first.
    pub files: Vec<String>,
    /// Frames to synthesise when no files are given.
    #[arg(long, default_value_t = 12)]
    pub frames: u64,
    #[arg(long, default_value_t = 972)]
    pub width: u32,
    #[arg(long, default_value_t = 1079)]
    pub height: u32,
    /// InternVL dynamic tiling instead of one tile per camera.
    #[arg(long)]
    pub dynamic: bool,
}

#[derive(clap::Args, Debug)]
pub struct LossBenchArgs {
    /// Batch sizes (frames).
    #[arg(long, value_delimiter = ',', default_values_t = vec![32usize, 1024, 32768, 262144, 1048576])]
    pub sizes: Vec<usize>,
    /// Axes of the loss.
    #[arg(long, value_enum, default_value = "path")]
    pub axes: AxesArg,
    /// Timed repetitions per size (the median is reported).
    #[arg(long, default_value_t = 20)]
    pub iters: usize,
    /// Instead of timing: one forward + backward of each path at this batch inside a CUDA profiler
    /// range, for counting launches with `ncu --profile-from-start off`.
    #[arg(long, value_name = "BATCH")]
    pub profile_once: Option<usize>,
    /// The path that --profile-once profiles.
    #[arg(long, value_enum, default_value = "kernel")]
    pub profile_path: ProfilePath,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
pub enum ProfilePath {
    /// Our CUDA kernel through autograd.
    Kernel,
    /// The tch composite.
    Tch,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum AxesArg {
    Ego,
    Path,
}

pub fn run(cmd: &BenchCommand) -> anyhow::Result<()> {
    match cmd {
        BenchCommand::Loss(a) => loss(a),
        BenchCommand::Data(a) => data(a),
        BenchCommand::Model(a) => model::run(a),
        BenchCommand::Distill(a) => distill::run(a),
        BenchCommand::Decoder(a) => decoder::run(a),
        BenchCommand::Generate(a) => generate::run(a),
        BenchCommand::Serve(a) => serve::run(a),
        BenchCommand::Adamw(a) => adamw::run(a),
    }
}

/// What a training-step benchmark measured (`bench model`, `bench distill`), in the fields that
/// scripts/reference/bench_table.py reads, the same as the PyTorch scripts write.
struct StepReport<'a> {
    name: &'a str,
    layers: i64,
    hidden: i64,
    batch: i64,
    seq: i64,
    lora_r: i64,
    trainable: i64,
    /// Model FLOPs of one step (docs/benchmarks.md).
    flops: f64,
}

/// Over several ranks, every rank's peak memory into rank 0's report (only rank 0 reports).
fn gather_rank_peaks(result: &mut serde_json::Value, dp: &ogd_parallel::data_parallel::DataParallel) -> anyhow::Result<()> {
    let ranks = dp.world_size;
    if ranks == 1 {
        return Ok(());
    }
    let mut peaks = vec![0.0; 2 * ranks];
    peaks[dp.rank] = result["peak_allocated_gib"].as_f64().unwrap_or(f64::NAN);
    peaks[ranks + dp.rank] = result["peak_reserved_gib"].as_f64().unwrap_or(f64::NAN);
    let peaks = dp.all_reduce_f64(&peaks)?;
    let o = result.as_object_mut().context("the report is an object")?;
    o.insert("peak_allocated_gib_per_rank".into(), peaks[..ranks].into());
    o.insert("peak_reserved_gib_per_rank".into(), peaks[ranks..].into());
    Ok(())
}

/// A job's run-wide kernel switches (`run.attention`, `run.deterministic`), for a bench: a fixed-
/// length bench and a run of many lengths can then be compared kernel for kernel.
#[derive(clap::Args, Debug, Clone, Default)]
pub struct KernelArgs {
    /// Attention's kernels, as `run.attention`: auto (all but cuDNN), all (libtorch's order), flash,
    /// efficient, cudnn or math.
    #[arg(long, default_value = "auto")]
    pub attention: ogd_ops::memory::Attention,
    /// The vision tower's attention kernels, as `run.vision_attention` (default all: cuDNN's first on Hopper).
    #[arg(long, default_value = "all")]
    pub vision_attention: ogd_ops::memory::Attention,
    /// libtorch's deterministic algorithms, strict, as `run.deterministic`.
    #[arg(long)]
    pub deterministic: bool,
    /// LoRA's delta as separate passes over each layer's output (a scale, an add) instead of added
    /// inside B's GEMM, as `lora.fused_add = false` (with autograd's composite backward, where the
    /// add lives): the comparison for the fused add.
    #[arg(long)]
    pub unfused_lora: bool,
    /// Each adapted linear and its adapter by autograd's composite (the base's GEMM, the adapter's,
    /// autograd's sum of their input gradients), as `lora.fused_backward = false`: the comparison for
    /// the one-node default.
    #[arg(long)]
    pub unfused_lora_backward: bool,
    /// RoPE by rotate_half's narrow / neg / cat instead of the roll (the same bits): the comparison.
    #[arg(long)]
    pub rope_rotate_half: bool,
    /// Every RMSNorm as libtorch's fused `rms_norm`, as `run.fused_norm = true` (the default on CUDA).
    #[arg(long, conflicts_with = "unfused_norm")]
    pub fused_norm: bool,
    /// Every RMSNorm op by op (Qwen2's formula, transformers' rounding), as `run.fused_norm = false`
    /// (the default on the CPU).
    #[arg(long)]
    pub unfused_norm: bool,
    /// SwiGLU as one kernel with its gradient, as `run.fused_swiglu = true` (the default on CUDA).
    #[arg(long, conflicts_with = "unfused_swiglu")]
    pub fused_swiglu: bool,
    /// SwiGLU as autograd's silu and mul, as `run.fused_swiglu = false` (the default on the CPU).
    #[arg(long)]
    pub unfused_swiglu: bool,
    /// RoPE over a sequence that takes no gradient (prefill, the decoder's prediction) by the
    /// composite's four ops instead of ogd's one kernel (the default on CUDA; the same bits): the comparison.
    #[arg(long)]
    pub rope_seq_ops: bool,
    /// RoPE over a sequence that takes a gradient (the training steps) by autograd's composite ops
    /// instead of ogd's one node of a kernel each way (the default on CUDA; the same bits): the comparison.
    #[arg(long)]
    pub rope_grad_ops: bool,
    /// InternViT's layer-scaled residuals as a multiply and an add (transformers' rounding) instead of
    /// one addcmul pass (the default on CUDA): the comparison.
    #[arg(long)]
    pub unfused_layer_scale: bool,
    /// FP8 for the adapted layers' frozen weights, as `lora.fp8_base`: off (bf16), weights (stored
    /// FP8, GEMMs bf16), forward (the forward GEMMs FP8) or all (the input gradient's too). Not for
    /// `bench decoder`.
    #[arg(long, default_value = "off")]
    pub fp8_base: ogd_models::lora::Fp8Base,
    /// The adapted layers --fp8-base applies to, as `lora.fp8_modules`: module names separated by
    /// commas (e.g. gate_proj,up_proj); the others stay bf16. Every adapted layer when not given.
    #[arg(long, value_delimiter = ',')]
    pub fp8_modules: Vec<String>,
    /// After the timed steps, one more inside the CUDA profiler's capture range, for `ncu
    /// --profile-from-start off --csv --metrics gpu__time_duration.sum` (scripts/reference/
    /// kernel_table.py sums its kernels: where the step's GPU time goes, with no phase edges).
    #[arg(long)]
    pub profile_step: bool,
}

/// `--profile-step`: one more step inside the CUDA profiler's capture range, synchronised at both ends.
pub fn profile_step(dev: tch::Device, step: impl FnOnce() -> anyhow::Result<f64>) -> anyhow::Result<()> {
    let tch::Device::Cuda(d) = dev else { anyhow::bail!("--profile-step needs --device cuda (the CUDA profiler's range)") };
    tch::Cuda::synchronize(d as i64);
    ogd_ops::cuda::Gpu::get(d)?.profiled(|| -> anyhow::Result<()> {
        step()?;
        tch::Cuda::synchronize(d as i64);
        Ok(())
    })?;
    eprintln!("profiled one step (the CUDA profiler's range: ncu --profile-from-start off)");
    Ok(())
}

/// `--fused-X` / `--unfused-X` / neither (each device's default), as `run.fused_norm` and `run.fused_swiglu`.
pub fn fused_choice(fused: bool, unfused: bool) -> Option<bool> {
    match (fused, unfused) {
        (true, _) => Some(true),
        (_, true) => Some(false),
        _ => None,
    }
}

impl KernelArgs {
    /// `--fp8-modules` as `lora.fp8_modules`: the names given, or every adapted layer.
    pub fn fp8_modules(&self) -> ogd_models::lora::Targets {
        if self.fp8_modules.is_empty() {
            ogd_models::lora::Targets::Regex(crate::config::EVERY_ADAPTED_LAYER.into())
        } else {
            ogd_models::lora::Targets::Names(self.fp8_modules.clone())
        }
    }

    /// `lora.fused_backward` as the flags give it: on unless `--unfused-lora-backward` or `--unfused-lora`.
    pub fn fused_lora_backward(&self) -> bool {
        !self.unfused_lora_backward && !self.unfused_lora
    }

    /// Set both before the first CUDA op; the report's fields saying so (the norms' kernel as it is
    /// on `device`, the bench's).
    pub fn apply(&self, device: tch::Device) -> anyhow::Result<serde_json::Value> {
        anyhow::ensure!(!self.profile_step || device.is_cuda(), "--profile-step needs --device cuda (the CUDA profiler's range)");
        anyhow::ensure!(self.fp8_base == ogd_models::lora::Fp8Base::Off || self.fused_lora_backward(), "--fp8-base {} needs the one-node LoRA path: not with --unfused-lora-backward or --unfused-lora", self.fp8_base.name());
        anyhow::ensure!(self.fp8_modules.is_empty() || self.fp8_base != ogd_models::lora::Fp8Base::Off, "--fp8-modules picks the layers --fp8-base applies to: give --fp8-base too");
        if self.deterministic {
            ogd_ops::memory::set_deterministic(true)?;
        }
        self.attention.apply()?;
        ogd_models::intern_vit::set_vision_attention(Some(self.vision_attention));
        ogd_models::qwen2::set_rope_by_roll(!self.rope_rotate_half);
        ogd_models::nn::set_fused_swiglu(fused_choice(self.fused_swiglu, self.unfused_swiglu));
        ogd_models::nn::set_fused_layer_scale(fused_choice(false, self.unfused_layer_scale));
        ogd_models::nn::set_fused_rope_seq(fused_choice(false, self.rope_seq_ops));
        ogd_models::nn::set_fused_rope_grad(fused_choice(false, self.rope_grad_ops));
        ogd_models::nn::set_fused_rms_norm(crate::config::norm_kernel(fused_choice(self.fused_norm, self.unfused_norm), self.deterministic));
        Ok(serde_json::json!({"attention": self.attention.name(), "vision_attention": self.vision_attention.name(), "deterministic": self.deterministic, "lora_fused_add": !self.unfused_lora, "lora_fused_backward": self.fused_lora_backward(), "fp8_base": self.fp8_base.name(), "fp8_modules": if self.fp8_modules.is_empty() { serde_json::json!("all") } else { serde_json::json!(self.fp8_modules) }, "fused_swiglu": ogd_models::nn::fused_swiglu_on(device), "rope": if self.rope_rotate_half { "rotate_half" } else { "roll" }, "fused_norm": ogd_models::nn::fused_rms_norm_on(device), "fused_layer_scale": ogd_models::nn::fused_layer_scale_on(device), "rope_seq_kernel": ogd_models::nn::fused_rope_seq_on(device), "rope_grad_kernel": ogd_models::nn::fused_rope_grad_on(device)}))
    }
}

/// `extra`'s fields into the report `result`.
pub fn merge(result: &mut serde_json::Value, extra: serde_json::Value) {
    if let (Some(o), serde_json::Value::Object(e)) = (result.as_object_mut(), extra) {
        o.extend(e);
    }
}

/// Prints a report and writes it to `json`.
fn emit(result: &serde_json::Value, json: Option<&std::path::Path>) -> anyhow::Result<()> {
    println!("{result}");
    if let Some(p) = json {
        std::fs::write(p, result.to_string()).with_context(|| format!("writing {}", p.display()))?;
    }
    Ok(())
}

/// Two warm-up steps, then `iters` synchronised ones under a fresh memory peak: the report (with
/// `extra` fields), for [`emit`] to print and write. On the CPU (`--device cpu`, a smoke test of the
/// bench's code path and report) the card is "cpu" and the memory fields are null.
fn measure_steps(r: &StepReport, dev: Device, iters: usize, extra: serde_json::Value, mut step: impl FnMut() -> anyhow::Result<f64>) -> anyhow::Result<serde_json::Value> {
    let sync = || {
        if let Device::Cuda(d) = dev {
            tch::Cuda::synchronize(d as i64);
        }
    };
    // Every step's loss, warm-up included (runs on other rank layouts are compared step by step).
    let mut losses = Vec::new();
    for _ in 0..2 {
        losses.push(step()?);
    }
    sync();
    // The peak of the timed steps alone: cached blocks from building (a model built on the card and
    // then offloaded) go back to the driver first, as bench_model_hf.py does.
    if let Device::Cuda(d) = dev {
        ogd_ops::memory::empty_cache_and_reset_peak(d)?;
    }
    let mut times = Vec::new();
    for _ in 0..iters.max(1) {
        let t = Instant::now();
        losses.push(step()?);
        sync();
        times.push(t.elapsed().as_secs_f64());
    }
    let mem = match dev {
        Device::Cuda(d) => Some(ogd_ops::memory::cuda_memory(d)?),
        _ => None,
    };
    let card = card_name(dev)?;
    times.sort_by(f64::total_cmp);
    let median = times[times.len() / 2];
    let tflops = r.flops / median / 1e12;
    // Dense bf16 peak of H100/H200 SXM, for MFU.
    let peak = (card.contains("H100") || card.contains("H200")).then_some(989.0);
    let mut result = serde_json::json!({
        "impl": r.name, "card": card, "layers": r.layers, "hidden": r.hidden, "batch": r.batch, "seq": r.seq,
        "lora_r": r.lora_r, "trainable_params": r.trainable, "flops": r.flops,
        "step_s": median, "tokens_per_s": (r.batch * r.seq) as f64 / median, "tflops": tflops,
        "mfu": peak.map(|p| tflops / p),
        "peak_allocated_gib": mem.map(|m| ogd_ops::memory::gib(m.peak_allocated)), "peak_reserved_gib": mem.map(|m| ogd_ops::memory::gib(m.peak_reserved)),
        "loss": losses[1], "losses": losses,
    });
    merge(&mut result, extra);
    Ok(result)
}

/// Random but driving-like batch on `dev`: targets integrate a random speed and curvature.
fn batch(b: usize, kind: Kind, dev: Device) -> anyhow::Result<(Tensor, Tensor, Tensor)> {
    let b = b as i64;
    let v0 = (Tensor::f_rand([b], (kind, dev))? * 14.0).f_add_scalar(0.5)?;
    let heading = (Tensor::f_randn([b, 1], (kind, dev))? * 0.03 * Tensor::f_arange_start(1, STEPS as i64 + 1, (kind, dev))?.f_unsqueeze(0)?).f_cumsum(1, kind)?;
    let step = v0.f_unsqueeze(1)? * 0.25;
    let x = (&step * heading.f_cos()?).f_cumsum(1, kind)?;
    let y = (&step * heading.f_sin()?).f_cumsum(1, kind)?;
    let target = Tensor::f_stack(&[x, y], 2)?;
    let pred = &target + Tensor::f_randn([b, STEPS as i64, 2], (kind, dev))? * 1.5;
    Ok((pred.f_contiguous()?, target.f_contiguous()?, v0))
}

fn loss(a: &LossBenchArgs) -> anyhow::Result<()> {
    ensure!(tch::Cuda::is_available(), "bench loss needs a CUDA device (ogd doctor --gpu says what is missing)");
    let gpu = Gpu::get(0).context("opening GPU 0")?;
    let dev = Device::Cuda(0);
    let cfg = WorstAxisConfig { axes: match a.axes { AxesArg::Ego => Axes::Ego, AxesArg::Path => Axes::Path }, ..Default::default() };
    tch::manual_seed(0);

    if let Some(b) = a.profile_once {
        let (pred, target, v0) = batch(b, Kind::Float, dev)?;
        let pred = pred.set_requires_grad(true);
        // Warm both paths outside the profiled range (compilation, allocator).
        for _ in 0..2 {
            let l = worst_axis::worst_axis(&cfg, &pred, &target, &v0)?;
            let _ = Tensor::f_run_backward(&[&l], &[&pred], false, false)?;
            let l = worst_axis::worst_axis_tch(&cfg, &pred, &target, &v0)?;
            let _ = Tensor::f_run_backward(&[&l], &[&pred], false, false)?;
        }
        tch::Cuda::synchronize(0);
        ogd_ops::cuda::Gpu::get(0)?.profiled(|| -> anyhow::Result<()> {
            let l = match a.profile_path {
                ProfilePath::Tch => worst_axis::worst_axis_tch(&cfg, &pred, &target, &v0)?,
                ProfilePath::Kernel => worst_axis::worst_axis(&cfg, &pred, &target, &v0)?,
            };
            let _ = Tensor::f_run_backward(&[&l], &[&pred], false, false)?;
            tch::Cuda::synchronize(0);
            Ok(())
        })?;
        println!("profiled one forward + backward of the {:?} path at batch {b}", a.profile_path);
        return Ok(());
    }

    // Correctness first: kernel against the f64 CPU reference on fresh random batches, both dtypes, from
    // one frame (one block) to 1 M frames (many blocks, the last-block reduction).
    for (kind, tol) in [(Kind::Double, 1e-9), (Kind::Float, 1e-5)] {
        for (axes, b) in [Axes::Ego, Axes::Path].into_iter().flat_map(|a| [1usize, 32, 4096, 1 << 20].map(|b| (a, b))) {
            let c = WorstAxisConfig { axes, ..cfg.clone() };
            let (pred, target, v0) = batch(b, kind, dev)?;
            let (loss, grad) = worst_axis::worst_axis_cuda_raw(&c, &pred, &target, &v0)?;
            let p = worst_axis::tensor_to_trajectories(&pred)?;
            let t = worst_axis::tensor_to_trajectories(&target)?;
            let v = Vec::<f64>::try_from(v0.f_to_device(Device::Cpu)?.f_to_kind(Kind::Double)?)?;
            let (want, want_grad) = worst_axis::worst_axis_cpu(&c, &p, &t, &v);
            let got = loss.f_double_value(&[])?;
            let g = worst_axis::tensor_to_trajectories(&grad)?;
            let gmax = want_grad.iter().flatten().flatten().fold(0f64, |m, x| m.max(x.abs()));
            let gerr = g.iter().flatten().flatten().zip(want_grad.iter().flatten().flatten()).fold(0f64, |m, (x, y)| m.max((x - y).abs())) / gmax;
            let lerr = (got - want).abs() / want.abs();
            // The same through tch autograd: the kernel's gradient attached by csrc/autograd.cpp.
            let leaf = pred.f_detach()?.set_requires_grad(true);
            let l = worst_axis::worst_axis(&c, &leaf, &target, &v0)?;
            let ag = worst_axis::tensor_to_trajectories(&Tensor::f_run_backward(&[&l], &[&leaf], false, false)?[0])?;
            let aerr = ag.iter().flatten().flatten().zip(want_grad.iter().flatten().flatten()).fold(0f64, |m, (x, y)| m.max((x - y).abs())) / gmax;
            println!(
                "check worst-axis {kind:?} {axes:?} batch {b}: loss rel err {lerr:.2e}, grad max rel err {gerr:.2e}, through autograd {aerr:.2e} (tol {tol:e})"
            );
            ensure!(lerr <= tol && gerr <= tol && aerr <= tol, "kernel disagrees with the CPU reference");
        }
    }
    let frames = random_frames(5000, 3);
    let cpu: Vec<_> = frames.iter().map(rfs::rfs_frame).collect();
    let gpu_scores = rfs::rfs_batch_cuda(&frames, 0)?;
    let worst = cpu.iter().zip(&gpu_scores).fold(0f64, |m, (c, g)| m.max((c.rfs - g.rfs).abs()));
    let inside_same = cpu.iter().zip(&gpu_scores).all(|(c, g)| c.inside == g.inside);
    println!("check rfs: 5000 frames x 3 candidates, max |gpu - cpu| = {worst:.2e}, trust regions equal: {inside_same}");
    ensure!(worst <= 1e-12 && inside_same, "RFS kernel disagrees with the CPU reference");

    // The card's copy bandwidth (bytes read + written), the ceiling of a memory-bound kernel.
    let src = Tensor::f_empty([1i64 << 28], (Kind::Float, dev))?.f_uniform_(0.0, 1.0)?;
    let mut dst = src.f_empty_like()?;
    let copy_ms = gpu.time_ms(20, || -> anyhow::Result<()> { Ok(dst.f_copy_(&src)?) })?;
    let copy_gbs = 2.0 * (1u64 << 30) as f64 / (copy_ms * 1e-3) / 1e9;
    println!("\ncopy bandwidth: {copy_gbs:.0} GB/s (1 GiB device-to-device, read + write)");

    println!("\nworst-axis loss, forward + backward, f32, axes {:?} (bytes: pred + target + speed read, grad written)", cfg.axes);
    // Each call timed alone (synchronised: the host's work per call counts while the device waits for
    // it), then queued back to back (the device's time per call, as inside a step).
    // Both forms of the f32 kernel: a waypoint a thread and two (`worst_axis::set_points_per_thread`).
    println!("{:>9} {:>3} | {:>10} {:>8} {:>6} | {:>10} {:>8} {:>6} | {:>12} {:>8} | {:>7}", "batch", "pts", "kernel ms", "GB/s", "%copy", "queued ms", "GB/s", "%copy", "tch ms", "GB/s", "speedup");
    let default_per = worst_axis::points_per_thread();
    for &b in &a.sizes {
        let (pred, target, v0) = batch(b, Kind::Float, dev)?;
        let pred = pred.set_requires_grad(true);
        let bytes = (b * (3 * STEPS * 2 + 1) * 4) as f64;
        let gbs = |ms: f64| bytes / (ms * 1e-3) / 1e9;
        let composite = gpu.time_ms(a.iters, || -> anyhow::Result<()> {
            let l = worst_axis::worst_axis_tch(&cfg, &pred, &target, &v0)?;
            let _ = Tensor::f_run_backward(&[&l], &[&pred], false, false)?;
            Ok(())
        })?;
        for per in [1, 2] {
            worst_axis::set_points_per_thread(per);
            let step = || -> anyhow::Result<()> {
                let l = worst_axis::worst_axis(&cfg, &pred, &target, &v0)?;
                let _ = Tensor::f_run_backward(&[&l], &[&pred], false, false)?;
                Ok(())
            };
            let fused = gpu.time_ms(a.iters, step)?;
            let queued = gpu.time_ms_queued(a.iters, step)?;
            println!(
                "{b:>9} {per:>3} | {fused:>10.4} {:>8.0} {:>5.0}% | {queued:>10.4} {:>8.0} {:>5.0}% | {composite:>12.4} {:>8.0} | {:>6.1}x",
                gbs(fused),
                100.0 * gbs(fused) / copy_gbs,
                gbs(queued),
                100.0 * gbs(queued) / copy_gbs,
                gbs(composite),
                composite / fused
            );
        }
    }
    worst_axis::set_points_per_thread(default_per);

    println!("\nRFS, 1 candidate, 3 raters: CUDA kernel (upload + kernel + download) against the f64 CPU reference");
    println!("{:>9} | {:>10} | {:>10} | {:>7}", "frames", "gpu ms", "cpu ms", "speedup");
    for &b in &a.sizes {
        let frames = random_frames(b, 1);
        let _ = rfs::rfs_batch_cuda(&frames[..frames.len().min(64)], 0)?;
        let t0 = Instant::now();
        let g = rfs::rfs_batch_cuda(&frames, 0)?;
        let gpu_ms = t0.elapsed().as_secs_f64() * 1e3;
        let t0 = Instant::now();
        let c: Vec<_> = frames.iter().map(rfs::rfs_frame).collect();
        let cpu_ms = t0.elapsed().as_secs_f64() * 1e3;
        ensure!(c.iter().zip(&g).all(|(c, g)| (c.rfs - g.rfs).abs() <= 1e-12), "RFS kernel disagrees at {b} frames");
        println!("{b:>9} | {gpu_ms:>10.3} | {cpu_ms:>10.3} | {:>6.1}x", cpu_ms / gpu_ms);
    }
    Ok(())
}

/// Deterministic random rated frames: raters near a curved path, candidates near the raters.
pub fn random_frames(n: usize, candidates: usize) -> Vec<RfsFrame> {
    let mut s = 0x243F6A8885A308D3u64;
    let mut rnd = move || {
        s ^= s << 13;
        s ^= s >> 7;
        s ^= s << 17;
        (s >> 11) as f64 / (1u64 << 53) as f64
    };
    (0..n)
        .map(|_| {
            let v0 = 15.0 * rnd();
            let curve = 0.1 * (rnd() - 0.5);
            let path = |speed: f64, bend: f64| -> Vec<[f64; 2]> {
                let (mut x, mut y, mut h) = (0.0, 0.0, 0.0f64);
                (0..STEPS)
                    .map(|_| {
                        h += bend;
                        x += speed * 0.25 * h.cos();
                        y += speed * 0.25 * h.sin();
                        [x, y]
                    })
                    .collect()
            };
            let raters: Vec<Vec<[f64; 2]>> = (0..3).map(|_| path(v0 * (0.7 + 0.6 * rnd()), curve * (0.5 + rnd()))).collect();
            let labels = [10.0 * rnd(), 10.0 * rnd(), 10.0 * rnd()];
            let set = RaterSet::new(&raters, &labels).expect("valid raters");
            let cands: Vec<Trajectory> = (0..candidates)
                .map(|_| {
                    let (dx, dy) = (3.0 * (rnd() - 0.5), 2.0 * (rnd() - 0.5));
                    std::array::from_fn(|k| [raters[0][k][0] + dx * k as f64 / 10.0, raters[0][k][1] + dy * k as f64 / 10.0])
                })
                .collect();
            let probs = vec![1.0 / candidates as f64; candidates];
            RfsFrame::new(cands, probs, set, v0).expect("valid frame")
        })
        .collect()
}

fn data(a: &DataBenchArgs) -> anyhow::Result<()> {
    use ogd_data::frame::E2eFrame;
    use ogd_data::inputs::InputOptions;
    use ogd_data::synth::{synth_frame, SynthOptions};
    // Records in memory first, so the timing is of decoding and preprocessing, not of the disk.
    let records: Vec<Vec<u8>> = if a.files.is_empty() {
        let opts = SynthOptions { seed: 1, width: a.width, height: a.height, jpeg_quality: 90, rated: false, world: ogd_data::synth::World::Plain };
        eprintln!("synthesising {} frames of 5 cameras at {}x{} ...", a.frames, a.width, a.height);
        (0..a.frames).map(|i| synth_frame(&opts, i).0.encode()).collect()
    } else {
        let files = ogd_data::tfrecord::expand_globs(&a.files)?;
        let mut v = Vec::new();
        ogd_data::tfrecord::for_each_record(&files, false, |_, r| {
            v.push(r.data);
            Ok(())
        })?;
        v
    };
    ensure!(!records.is_empty(), "no records");
    let mut tfrecord = ogd_data::tfrecord::TfRecordWriter::new(Vec::new());
    for r in &records {
        tfrecord.write(r)?;
    }
    let stream = tfrecord.finish()?;
    let opts = InputOptions { dynamic: a.dynamic, ..Default::default() };
    let (mut t_read, mut t_proto, mut t_jpeg, mut t_resize, mut t_norm) = (0f64, 0f64, 0f64, 0f64, 0f64);
    let mut pixels_in = 0u64;
    let mut tiles = 0usize;
    let total = Instant::now();
    let mut reader = ogd_data::tfrecord::TfRecordReader::new(&stream[..], std::path::Path::new("<memory>"));
    loop {
        let t = Instant::now();
        let Some(rec) = reader.next_record()? else { break };
        t_read += t.elapsed().as_secs_f64();
        let t = Instant::now();
        let frame = E2eFrame::decode(&rec.data).map_err(|e| anyhow::anyhow!("{e}"))?;
        t_proto += t.elapsed().as_secs_f64();
        for &cam in &opts.cameras {
            let (img, _) = frame.camera(cam).context("camera missing")?;
            let t = Instant::now();
            let rgb = ogd_data::image::decode_jpeg(&img.image, "bench")?;
            t_jpeg += t.elapsed().as_secs_f64();
            pixels_in += (rgb.width * rgb.height) as u64;
            let t = Instant::now();
            let resized = ogd_data::image::resize_for_tiles(&rgb, opts.dynamic, opts.max_tiles);
            t_resize += t.elapsed().as_secs_f64();
            let t = Instant::now();
            let (n, _) = ogd_data::image::normalise_tiles(&resized);
            t_norm += t.elapsed().as_secs_f64();
            tiles += n;
        }
    }
    let secs = total.elapsed().as_secs_f64();
    let n = records.len() as f64;
    println!("decode + 5-camera preprocessing, one thread, {} frames ({:.1} Mpixel per frame in, {:.1} tiles per frame out)", records.len(), pixels_in as f64 / n / 1e6, tiles as f64 / n);
    println!("{:>22} {:>10} {:>8}", "stage", "ms/frame", "share");
    for (name, t) in [("tfrecord read + crc", t_read), ("protobuf decode", t_proto), ("jpeg decode", t_jpeg), ("bicubic resize", t_resize), ("tiles + normalise", t_norm)] {
        println!("{name:>22} {:>10.2} {:>7.1}%", 1e3 * t / n, 100.0 * t / secs);
    }
    println!("{:>22} {:>10.2}   => {:.2} frames/s per core", "total", 1e3 * secs / n, n / secs);
    Ok(())
}
