//! `ogd bench decoder`: the RealNum-Decoder at InternVL3-1B's shape (random weights, bf16): the
//! latency of one prediction at batch 1 (5 camera tiles + the prompt's text, then [STATE] and
//! [ACTION], 20 waypoints; the paper reports 76.5 ms on A6000s), then the throughput of the real
//! training step of `ogd train-decoder` (`DecoderStage::loss` under the worst-axis loss, the LLM and
//! head trained, `FlatAdamW`). The PyTorch equivalent is scripts/reference/bench_decoder_hf.py.
//! Under `ogd launch --nproc N` the step runs on N ranks, each with its share of `--batch`, at the
//! ZeRO stage of `--job` (2: optimizer state partitioned, gradients reduce-scattered).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{ensure, Context};
use ogd_checkpoints::weights::{Source, Weights};
use ogd_data::inputs::ModelInputs;
use ogd_data::sample::DecoderSample;
use ogd_models::internvl::{InternVl, InternVlConfig, Layout};
use ogd_models::realnum::{RealNumConfig, RealNumDecoder};
use tch::{Device, Kind, Tensor};

use crate::config::DecoderJob;
use crate::train::decoder::DecoderStage;
use crate::train::Stage;

/// InternVL3-1B in the original layout (spec internvl3.md 2.1-2.4): InternVL3-8B's vision tower
/// (InternViT-300M) with Qwen2.5-0.5B as the LLM.
fn internvl3_1b() -> anyhow::Result<serde_json::Value> {
    let mut v: serde_json::Value = serde_json::from_str(super::distill::INTERNVL3_8B)?;
    v["llm_config"] = serde_json::json!({"vocab_size": 151674, "hidden_size": 896, "intermediate_size": 4864, "num_hidden_layers": 24,
        "num_attention_heads": 14, "num_key_value_heads": 2, "rms_norm_eps": 1e-6, "rope_theta": 1000000.0,
        "rope_scaling": {"type": "dynamic", "factor": 2.0}, "max_position_embeddings": 32768, "tie_word_embeddings": false});
    Ok(v)
}

#[derive(clap::Args, Debug)]
pub struct DecoderBenchArgs {
    /// An InternVL config.json instead of InternVL3-1B's (the original layout is built).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// realnum/config.json of the head; default: ogd's default head.
    #[arg(long)]
    pub head_config: Option<PathBuf>,
    #[arg(long, default_value_t = 5)]
    pub tiles: i64,
    /// Text tokens of the prompt besides the image tokens (question + reasoning).
    #[arg(long, default_value_t = 400)]
    pub text: i64,
    /// Timed predictions and training steps (after warm-up); medians are reported.
    #[arg(long, default_value_t = 10)]
    pub iters: usize,
    /// After the timed predictions and steps, this many more of each with every phase timed (host
    /// inputs, vision, each layer's attention / MLP / norms, the backward, the optimizer): where the
    /// batch-1 latency and the training step go (`latency_breakdown`, `breakdown`). 0: none.
    #[arg(long, default_value_t = 0)]
    pub phases: usize,
    /// Also time the batch-1 prediction replayed from a CUDA graph (`DecoderStage::graphed`: one
    /// launch for vision, the layers and the GRU), beside the eager one, and check it gives the
    /// eager waypoints (`graph_latency_ms`, `graph_max_abs_diff_m`). CUDA only.
    #[arg(long)]
    pub graph: bool,
    /// The prediction's pixels to the card through a host copy of their own first (the way before
    /// 2026-12-25), not read in place: the comparison.
    #[arg(long)]
    pub copy_pixels: bool,
    /// The frozen vision tower's linears as FP8 GEMMs (`decoder.fp8_vision`), after one bf16
    /// prediction that the report holds them to: the image tokens' relative error
    /// (`fp8_vision_image_rel_err`) and the waypoints' largest difference (`fp8_vision_waypoints_max_diff_m`).
    #[arg(long)]
    pub fp8_vision: bool,
    /// The attention kernels the graphed prediction (--graph) is captured with, as
    /// `decoder.graph_attention` (default: the job's, "all"); the eager one and the step keep --attention.
    #[arg(long)]
    pub graph_attention: Option<ogd_ops::memory::Attention>,
    /// After the timed predictions, one more (the graphed one with --graph) inside the CUDA profiler's
    /// capture range (`ncu --profile-from-start off --graph-profiling node`): the prediction kernel by kernel.
    #[arg(long)]
    pub profile_prediction: bool,
    /// A decoder job (`ogd train-decoder --config`) whose parallel and optimizer settings the step
    /// uses: ZeRO stage, optimizer offload, reduce bucket size, AdamW's settings.
    #[arg(long)]
    pub job: Option<PathBuf>,
    /// Frames per optimizer step (accumulated over micro-batches), split over the ranks.
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Frames per forward (`parallel.train_micro_batch_size_per_gpu`: one right-padded batch).
    /// Default: the job's (1 without `--job`).
    #[arg(long)]
    pub micro_batch: Option<usize>,
    /// The step's LLM without activation checkpointing (`decoder.checkpoint_activations = false`):
    /// no recompute, every layer's activations kept.
    #[arg(long)]
    pub no_checkpointing: bool,
    /// With the optimizer on the host (a `--job` with `offload_optimizer`): AdamW after the step's
    /// backward, the next forward waiting for all of it, instead of layer by layer behind that
    /// forward (what `ogd train-decoder` does): the comparison.
    #[arg(long)]
    pub sync_adamw: bool,
    /// Threads of the host AdamW (optimizer offload); default: torch's intra-op count (the cores).
    #[arg(long)]
    pub adamw_threads: Option<usize>,
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// cuda measures; cpu only smoke-tests the code path and the report (use a tiny --config).
    #[arg(long, value_enum, default_value = "cuda")]
    pub device: crate::config::DeviceChoice,
    #[command(flatten)]
    pub kernels: super::KernelArgs,
}

/// Model FLOPs of one decoder training step on `seq` tokens, the LLM trained fully: 6 x its linear
/// parameters per token (forward, input and weight gradients; no LM head: the GRU reads [ACTION]),
/// plus causal attention, 2·L·S·d forward and twice that backward. The frozen vision tower's forward
/// is added by the caller; the head's own FLOPs are negligible.
pub fn step_flops(cfg: &ogd_models::qwen2::Qwen2Config, seq: i64) -> f64 {
    let (h, i, l) = (cfg.hidden_size as f64, cfg.intermediate_size as f64, cfg.num_hidden_layers as f64);
    let (q, kv) = ((cfg.num_attention_heads * cfg.head_dim()) as f64, (cfg.kv_heads() * cfg.head_dim()) as f64);
    let linear = l * (h * q + 2.0 * h * kv + q * h + 3.0 * h * i);
    let tokens = seq as f64;
    tokens * 6.0 * linear + tokens * 6.0 * l * seq as f64 * q
}

pub fn run(a: &DecoderBenchArgs) -> anyhow::Result<()> {
    anyhow::ensure!(a.kernels.fp8_base == ogd_models::lora::Fp8Base::Off, "--fp8-base is for bench distill and bench model");
    let switches = a.kernels.apply(a.device.resolve("--device")?)?;
    // Under `ogd launch --nproc N` (or mpirun) each rank runs on its own card with its share of the batch.
    let world = ogd_parallel::World::from_env()?;
    let mut job = match &a.job {
        Some(p) => crate::config::load::<DecoderJob>(Some(p), None, &[]).with_context(|| format!("reading the job {}", p.display()))?,
        None => DecoderJob::default(),
    };
    if a.no_checkpointing {
        job.decoder.checkpoint_activations = false;
    }
    let dp = std::rc::Rc::new(ogd_parallel::data_parallel::DataParallel::new(&world, a.device.resolve("--device")?, job.parallel.timeout())?);
    let (dev, ranks) = (dp.device, dp.world_size);
    ensure!(!a.graph || dev.is_cuda(), "--graph needs --device cuda (CUDA graphs)");
    ensure!(!a.profile_prediction || dev.is_cuda(), "--profile-prediction needs --device cuda (the CUDA profiler's range)");
    crate::train::setup::set_copy_pixels(a.copy_pixels);
    ensure!(a.batch % ranks == 0, "--batch {} over {ranks} ranks: give a multiple of the rank count (every rank takes as many frames)", a.batch);
    let mb = a.micro_batch.unwrap_or(job.parallel.train_micro_batch_size_per_gpu as usize);
    ensure!(mb >= 1, "--micro-batch must be at least 1 frame");
    let kind = if dev.is_cuda() { Kind::BFloat16 } else { Kind::Float };
    let v: serde_json::Value = match &a.config {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?).with_context(|| format!("{}: not JSON", p.display()))?,
        None => internvl3_1b()?,
    };
    let source = a.config.clone().unwrap_or_else(|| "the built-in InternVL3-1B config".into());
    let cfg = InternVlConfig::from_value(&v, &source)?;
    let head_cfg = match &a.head_config {
        Some(p) => RealNumConfig::from_file(p)?,
        None => RealNumConfig::default(),
    };

    let t0 = Instant::now();
    let w = Weights::new(Source::Random { seed: 0, std: 0.02 }, kind, dev).with_renamer(Layout::Original.renamer());
    let backbone = InternVl::new(&w, cfg.clone(), Layout::Original).context("building the random InternVL backbone")?;
    // The head in the backbone's dtype, as `RealNumDecoder::load` reads it (the GRU runs in f32 anyway).
    let head = Weights::new(Source::Random { seed: 1, std: 0.02 }, kind, dev);
    let model = RealNumDecoder::new(backbone, head_cfg, &head)?;
    let mut stage = DecoderStage::new(&job, model, None)?;
    let graph_attention = a.graph_attention.unwrap_or(job.decoder.graph_attention);
    stage.set_graph_attention(graph_attention);
    let z = &job.parallel.zero_optimization;
    let spread = z.plan();
    let offload_opt = spread.offload_optimizer;
    let mut opt = spread.optimizer(stage.parameters()?, &(&job.optimizer).into(), dev, &dp)?;
    // As `ogd train-decoder`: a host AdamW steps behind the next forward, layer by layer.
    let overlapped = !a.sync_adamw && stage.overlap_updates(&mut opt);
    opt.set_host_threads(a.adamw_threads);
    let sync = || {
        if let Device::Cuda(d) = dev {
            tch::Cuda::synchronize(d as i64);
        }
    };
    sync();
    eprintln!("built the decoder ({} LLM layers), {:.1} M trainable, in {:.1} s", cfg.llm.num_hidden_layers, opt.numel() as f64 / 1e6, t0.elapsed().as_secs_f64());

    // One synthetic frame: [text | tiles x (<img> 256 IMG_CONTEXT </img>)], as the decoder's prompt.
    let img = cfg.image_token_id;
    let vocab = cfg.llm.vocab_size.min(150_000);
    let text: Vec<i64> = (0..a.text).map(|i| (i * 7919 + 13) % vocab).map(|t| if t == img { t + 1 } else { t }).collect();
    let mut ids = text;
    for _ in 0..a.tiles {
        ids.push(151_665 % cfg.llm.vocab_size);
        ids.extend(std::iter::repeat_n(img, cfg.image_tokens_per_tile() as usize));
        ids.push(151_666 % cfg.llm.vocab_size);
    }
    let side = cfg.vision.image_size.get();
    let pixels: Vec<f32> = Vec::try_from(ogd_ops::rng::normal(ogd_ops::rng::Key::new(3), &[a.tiles * 3 * side * side], Kind::Float, Device::Cpu)?)?;
    // Frame k of the global batch drives at 5 + k/2 m/s (4 Hz): any rank layout sees the same batch.
    let frame = |k: usize| -> DecoderSample {
        let v = 5.0 + 0.5 * k as f32;
        let past: [[f32; 6]; 16] = std::array::from_fn(|t| [(t as f32 - 15.0) * v / 4.0, 0.0, v, 0.0, 0.0, 0.0]);
        let future: [[f32; 2]; 20] = std::array::from_fn(|j| [v / 4.0 * (j + 1) as f32, 0.0]);
        DecoderSample {
            id: format!("bench-{k}"),
            inputs: ModelInputs { name: "bench".into(), pixel_values: pixels.clone(), tiles_per_camera: vec![1; a.tiles as usize], past, intent: ogd_data::frame::Intent::GoStraight, future: Some(future), raters: vec![] },
            prompt_ids: ids.clone(),
        }
    };
    let sample = frame(0);
    let frames: Vec<DecoderSample> = dp.share(a.batch).map(frame).collect();
    let seq = ids.len() as i64 + 2;
    // FP8 for the vision tower, held to the bf16 prediction of the same frame first.
    let fp8_vision = if a.fp8_vision && !job.decoder.fp8_vision {
        let (wp, img) = (stage.predict(&sample)?.f_to_kind(Kind::Float)?, stage.image_tokens(&sample)?.f_to_kind(Kind::Float)?);
        let n = stage.fp8_vision()?;
        let (wp8, img8) = (stage.predict(&sample)?.f_to_kind(Kind::Float)?, stage.image_tokens(&sample)?.f_to_kind(Kind::Float)?);
        let rel = f64::try_from((&img8 - &img).f_norm()?)? / f64::try_from(img.f_norm()?)?.max(1e-30);
        let diff = f64::try_from((&wp8 - &wp).f_abs()?.f_max()?)?;
        if dp.is_main() {
            println!("FP8 vision ({n} linears): image tokens within {rel:.3e} (relative) of the unquantized tower's, waypoints within {diff:.3e} m");
        }
        serde_json::json!({"fp8_vision": true, "fp8_vision_linears": n, "fp8_vision_image_rel_err": rel, "fp8_vision_waypoints_max_diff_m": diff})
    } else {
        serde_json::json!({"fp8_vision": job.decoder.fp8_vision})
    };
    let stage = stage;

    // Latency: one prediction at batch 1, end to end from the host sample to the 20 waypoints on the host.
    let predict = || -> anyhow::Result<()> {
        let wp = stage.predict(&sample)?;
        let _ = Vec::<f32>::try_from(wp.f_to_kind(Kind::Float)?.f_to_device(Device::Cpu)?.f_reshape([-1])?)?;
        Ok(())
    };
    for _ in 0..2 {
        predict()?;
    }
    let mut lat = Vec::with_capacity(a.iters);
    for _ in 0..a.iters.max(1) {
        let t = Instant::now();
        predict()?;
        lat.push(t.elapsed().as_secs_f64() * 1e3);
    }
    lat.sort_by(f64::total_cmp);
    let latency_ms = lat[lat.len() / 2];
    if dp.is_main() {
        println!("decoder inference at batch 1 ({} tiles, {seq} tokens): median {latency_ms:.2} ms over {} runs", a.tiles, lat.len());
    }
    // The same prediction replayed from a CUDA graph: latency, and its waypoints against the eager ones.
    let graphed = if a.graph {
        // The eager reference under the kernels the graph is captured with (decoder.graph_attention).
        let eager = graph_attention.scoped(|| stage.predict(&sample))??.f_to_kind(Kind::Float)?;
        let g = stage.graphed(&sample).context("capturing the batch-1 prediction as a CUDA graph")?;
        let replay = || -> anyhow::Result<Tensor> { Ok(g.predict(&sample)?.f_to_device(Device::Cpu)?) };
        for _ in 0..2 {
            let _ = replay()?;
        }
        let mut lat = Vec::with_capacity(a.iters);
        for _ in 0..a.iters.max(1) {
            let t = Instant::now();
            let _ = replay()?;
            lat.push(t.elapsed().as_secs_f64() * 1e3);
        }
        lat.sort_by(f64::total_cmp);
        let diff = f64::try_from((replay()? - eager.f_to_device(Device::Cpu)?).f_abs()?.f_max()?)?;
        let ms = lat[lat.len() / 2];
        if dp.is_main() {
            println!("decoder inference at batch 1 as a CUDA graph: median {ms:.2} ms over {} runs ({:.2}x the eager {latency_ms:.2} ms); waypoints within {diff:.2e} m of the eager ones", lat.len(), latency_ms / ms);
        }
        // The same kernels in the same order: anything past rounding is a wrong capture.
        ensure!(diff < 1e-2, "the graphed prediction's waypoints differ from the eager ones by {diff:.3e} m");
        Some((ms, diff))
    } else {
        None
    };
    if a.profile_prediction {
        match &graphed {
            Some(_) => {
                let g = stage.graphed(&sample)?;
                super::profile_step(dev, || Ok(g.predict(&sample).map(|_| 0.0)?))?;
            }
            None => super::profile_step(dev, || predict().map(|()| 0.0))?,
        }
    }
    // Where the batch-1 prediction's time goes (host inputs, vision, each layer's attention / MLP / norms).
    let latency_breakdown = if a.phases > 0 {
        let tokens = seq as f64;
        let flops = super::PhaseFlops { loss: 0.0, grad: 0.0, ..super::PhaseFlops::qwen2(&cfg.llm, tokens, tokens, 0.0) };
        Some(super::phase_breakdown(dev, a.phases, flops, || predict().map(|()| 0.0))?)
    } else {
        None
    };

    // Training: the step of `ogd train-decoder` on this rank's frames, reported like the other benches.
    let trainable = opt.numel();
    let mut waits = super::waits::Waits::default();
    // Host seconds of each step's AdamW (optimizer offload), known once the step's update is joined.
    let mut host_updates: Vec<f64> = Vec::new();
    let mut step = || -> anyhow::Result<f64> {
        waits.step(Some(&stage.store), |waits| {
            let mut loss = 0.0;
            // As the step loop: the frozen tower's work first, behind the last step's host AdamW
            // (a no-op unless the update is overlapped).
            stage.prepare(&frames.chunks(mb).map(|g| g.iter().collect()).collect::<Vec<_>>())?;
            for group in frames.chunks(mb) {
                // The mean over the global batch's frames.
                let group: Vec<&DecoderSample> = group.iter().collect();
                loss += stage.loss(&group, a.batch as f64, true)?[0];
                opt.accumulate()?;
                // An overlapped update is joined by the first accumulate after it.
                host_updates.extend(opt.last_host_update_s.take());
            }
            ogd_ops::phases::phase("optimizer", || -> anyhow::Result<()> {
                waits.reduce(spread.optimizer_device(dev), || Ok(opt.reduce_gradients(&dp)?))?;
                opt.clip()?;
                opt.step(job.optimizer.lr)?;
                Ok(())
            })?;
            host_updates.extend(opt.last_host_update_s.take());
            Ok(dp.all_reduce_f64(&[loss])?[0])
        })
    };
    let report = super::StepReport {
        name: "ogd train-decoder step",
        layers: cfg.llm.num_hidden_layers,
        hidden: cfg.llm.hidden_size,
        batch: a.batch as i64,
        seq,
        lora_r: 0,
        trainable,
        flops: (step_flops(&cfg.llm, seq) + super::distill::vision_flops(&cfg, a.tiles)) * a.batch as f64,
    };
    let extra = serde_json::json!({"micro_batch": mb, "checkpoint_activations": job.decoder.checkpoint_activations, "graph_attention": graph_attention.name(), "copy_pixels": a.copy_pixels, "latency_ms": latency_ms, "graph_latency_ms": graphed.map(|g| g.0), "graph_max_abs_diff_m": graphed.map(|g| g.1), "latency_breakdown": latency_breakdown, "tiles": a.tiles, "ranks": ranks, "zero_stage": z.stage.number(), "offload_optimizer": offload_opt});
    let mut result = super::measure_steps(&report, dev, a.iters, extra, &mut step)?;
    super::merge(&mut result, switches);
    super::merge(&mut result, fp8_vision);
    if a.phases > 0 {
        // The LLM trained fully: its backward computes input and weight gradients, twice the forward.
        // A step runs this rank's frames, each `seq` tokens (attention is per frame).
        let f = super::PhaseFlops::qwen2(&cfg.llm, (frames.len() as i64 * seq) as f64, seq as f64, 0.0);
        let flops = super::PhaseFlops { grad: 2.0 * (f.attention + f.mlp), ..f };
        let b = super::phase_breakdown(dev, a.phases, flops, &mut step)?;
        result.as_object_mut().context("the report is an object")?.insert("breakdown".into(), b);
    }
    if a.kernels.profile_step {
        super::profile_step(dev, &mut step)?;
    }
    drop(step);
    waits.add_to(&mut result, a.iters)?;
    if offload_opt {
        opt.finish()?;
        host_updates.extend(opt.last_host_update_s.take());
        let timed = &host_updates[host_updates.len().saturating_sub(a.iters.max(1))..];
        let mean = timed.iter().sum::<f64>() / timed.len().max(1) as f64;
        let o = result.as_object_mut().context("the report is an object")?;
        o.insert("adamw_overlapped".into(), overlapped.into());
        o.insert("adamw_threads".into(), a.adamw_threads.unwrap_or(tch::get_num_threads().max(1) as usize).into());
        o.insert("host_adamw_s".into(), mean.into());
    }
    super::gather_rank_peaks(&mut result, &dp)?;
    if dp.is_main() {
        super::emit(&result, a.json.as_deref())?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The built-in shape is InternVL3-1B's (spec internvl3.md 2.2-2.4), read as the loader reads it.
    #[test]
    fn the_default_shape_is_internvl3_1b() {
        let cfg = InternVlConfig::from_value(&internvl3_1b().unwrap(), std::path::Path::new("built-in")).unwrap();
        let l = &cfg.llm;
        assert_eq!((l.hidden_size, l.intermediate_size, l.num_hidden_layers, l.num_attention_heads, l.kv_heads(), l.vocab_size), (896, 4864, 24, 14, 2, 151674));
        assert_eq!((cfg.vision.hidden_size, cfg.vision.num_hidden_layers, cfg.image_tokens_per_tile()), (1024, 24, 256));
        assert!(!l.tie_word_embeddings);
    }
}
