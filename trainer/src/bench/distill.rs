//! `ogd bench distill`: one distillation step of an InternVL3-8B-shaped student (random weights;
//! 5 camera tiles + text, the loss over the reasoning tokens) against a teacher of hidden size 8192,
//! LoRA r=16 on all LLM linears, bf16: the real `Student::loss` and `FlatAdamW` of `ogd distill`.
//! First it checks the chunked loss against the whole-logits one in bf16 on the GPU. The PyTorch
//! equivalent is scripts/reference/bench_distill_hf.py (same shapes, same card, same job). Under
//! `ogd launch --nproc N` it runs on N ranks, each with its share of `--batch`, at the job's ZeRO stage.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{ensure, Context};
use ogd_checkpoints::weights::{Source, Weights};
use ogd_data::inputs::ModelInputs;
use ogd_data::sample::StudentSample;
use ogd_data::teacher_cache::TeacherSample;
use ogd_models::internvl::{InternVl, InternVlConfig, Layout};
use ogd_models::layer_loop::LayerStore;
use ogd_ops::distill::{chunked_vs_naive, DistillWeights};
use tch::{Device, Kind, Tensor};

use crate::config::{DistillJob, TrainMode};
use crate::train::student::{Item, Student};

/// InternVL3-8B in the original layout (spec internvl3.md 2.1-2.4), without the tokenizer's ids.
pub const INTERNVL3_8B: &str = r#"{"architectures": ["InternVLChatModel"], "downsample_ratio": 0.5, "select_layer": -1,
 "image_token_id": 151667,
 "vision_config": {"hidden_size": 1024, "num_hidden_layers": 24, "num_attention_heads": 16, "intermediate_size": 4096,
   "qkv_bias": true, "qk_normalization": false, "norm_type": "layer_norm", "layer_norm_eps": 1e-6,
   "image_size": 448, "patch_size": 14, "hidden_act": "gelu"},
 "llm_config": {"vocab_size": 151674, "hidden_size": 3584, "intermediate_size": 18944, "num_hidden_layers": 28,
   "num_attention_heads": 28, "num_key_value_heads": 4, "rms_norm_eps": 1e-6, "rope_theta": 1000000.0,
   "rope_scaling": {"type": "dynamic", "factor": 2.0}, "max_position_embeddings": 32768}}"#;

#[derive(clap::Args, Debug)]
pub struct DistillBenchArgs {
    /// Override the number of LLM layers (quick runs).
    #[arg(long)]
    pub layers: Option<i64>,
    #[arg(long, default_value_t = 5)]
    pub tiles: i64,
    /// Text tokens around the images; the last `reasoning` of them carry the loss.
    #[arg(long, default_value_t = 400)]
    pub text: i64,
    #[arg(long, default_value_t = 300)]
    pub reasoning: i64,
    #[arg(long, default_value_t = 8192)]
    pub teacher_hidden: i64,
    /// Samples per optimizer step (accumulated over micro-batches).
    #[arg(long, default_value_t = 1)]
    pub batch: usize,
    /// Samples per forward (`parallel.train_micro_batch_size_per_gpu`, packed into one [B, T] batch):
    /// larger GEMMs, fewer launches per sample. Default: the job's (1 without `--config`).
    #[arg(long)]
    pub micro_batch: Option<usize>,
    #[arg(long, default_value_t = 1024)]
    pub chunk: i64,
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Keep all activations instead of recomputing each layer in backward.
    #[arg(long)]
    pub no_checkpointing: bool,
    /// Selective recompute: only the first N LLM layers are recomputed in backward, the rest keep
    /// their activations (`distill.recompute_layers`; also over `--config`).
    #[arg(long)]
    pub recompute_layers: Option<usize>,
    /// After the timed steps, this many more with every phase timed at synchronised edges (vision,
    /// layers' attention / MLP / norms / LoRA, loss, recompute, backward, optimizer): where the step's
    /// time goes, against the card's peak (docs/benchmarks.md). 0: none.
    #[arg(long, default_value_t = 0)]
    pub phases: usize,
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// An InternVL config.json instead of InternVL3-8B's (the original layout is built).
    #[arg(long)]
    pub model_config: Option<PathBuf>,
    /// A distill job file (as `ogd distill --config`) whose `[parallel]`, `[lora]` and `[distill]`
    /// settings the step runs with, e.g. jobs/distill-8b-debug.toml (the one-GPU debug mode, both CPU
    /// offloads); `--chunk` and `--no-checkpointing` then come from it. With `offload_param` the report
    /// adds the weight bytes streamed per step, the measured pinned host-to-device bandwidth and the
    /// tokens/s bound they set. The model's shape stays the bench's.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Step AdamW on the host before the next step (not behind its forward): to measure what the
    /// overlap saves.
    #[arg(long)]
    pub sync_adamw: bool,
    /// cuda measures; cpu only smoke-tests the code path and the report (use a tiny --config).
    #[arg(long, value_enum, default_value = "cuda")]
    pub device: crate::config::DeviceChoice,
    /// The weights' and activations' dtype: f32 is the reference the bf16 step's (and FP8's) losses
    /// are measured against (no TF32), not a speed setting.
    #[arg(long, value_enum, default_value = "bf16")]
    pub dtype: crate::forward::Dtype,
    #[command(flatten)]
    pub kernels: super::KernelArgs,
}

/// The chunked loss against whole logits in bf16 on `dev` with the real vocabulary (ops'
/// `chunked_vs_naive`), at 64-token chunks and at `chunk`: the worst distance from whole bf16 logits,
/// and the first quantity where chunking cost accuracy (`Agreement::ok`), if any.
fn check_chunked(dev: Device, hs: i64, ht: i64, vocab: i64, n: i64, chunk: i64) -> anyhow::Result<(f64, Option<String>)> {
    let (mut worst, mut failed): (f64, Option<String>) = (0.0, None);
    for (c, agree) in chunked_vs_naive(dev, Kind::BFloat16, hs, ht, vocab, n, &[64, chunk])? {
        for a in agree {
            println!(
                "chunked vs whole logits (bf16, {n} tokens x {vocab}, chunk {c}): {} rel err {:.2e} (vs f32: chunked {:.2e}, whole {:.2e})",
                a.name, a.vs_whole, a.chunked_vs_f32, a.whole_vs_f32
            );
            worst = worst.max(a.vs_whole);
            if !a.ok() && failed.is_none() {
                failed = Some(format!("{} at chunk {c}: {:.2e} from whole bf16 logits, {:.2e} from f32 where whole bf16 logits are {:.2e}", a.name, a.vs_whole, a.chunked_vs_f32, a.whole_vs_f32));
            }
        }
    }
    Ok((worst, failed))
}

pub fn run(a: &DistillBenchArgs) -> anyhow::Result<()> {
    // Under `ogd launch --nproc N` (or mpirun) the step runs on N ranks, each on its own card and its
    // share of the batch, with the job's ZeRO stage; alone, on one.
    let world = ogd_parallel::World::from_env()?;
    let switches = a.kernels.apply(a.device.resolve("--device")?)?;
    let job = bench_job(a)?;
    let dp = std::rc::Rc::new(ogd_parallel::data_parallel::DataParallel::new(&world, a.device.resolve("--device")?, job.parallel.timeout())?);
    let (dev, ranks) = (dp.device, dp.world_size);
    ensure!(a.batch % ranks == 0, "--batch {} over {ranks} ranks: give a multiple of the rank count (every rank takes as many samples)", a.batch);
    let mb = a.micro_batch.unwrap_or(job.parallel.train_micro_batch_size_per_gpu as usize);
    ensure!(mb >= 1, "--micro-batch must be at least 1 sample");
    let kind = a.dtype.kind();
    ensure!(kind == Kind::BFloat16 || a.kernels.fp8_base == ogd_models::lora::Fp8Base::Off, "--fp8-base quantizes bf16 weights: it does not go with --dtype f32");
    let mut v: serde_json::Value = match &a.model_config {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?).with_context(|| format!("{}: not JSON", p.display()))?,
        None => serde_json::from_str(INTERNVL3_8B)?,
    };
    if let Some(l) = a.layers {
        v["llm_config"]["num_hidden_layers"] = l.into();
    }
    let source = a.model_config.clone().unwrap_or_else(|| "the built-in InternVL3-8B config".into());
    let cfg = InternVlConfig::from_value(&v, &source)?;

    let (worst, failed) = check_chunked(dev, cfg.llm.hidden_size, a.teacher_hidden, cfg.llm.vocab_size, a.reasoning, job.distill.chunk_tokens)?;
    if let Some(f) = failed {
        anyhow::bail!("the chunked loss is less accurate than whole logits in bf16: {f}");
    }

    let spread = job.parallel.zero_optimization.plan();
    let offload_param = spread.offload_param;
    ensure!(!(offload_param && !dev.is_cuda()), "offload_param keeps the layers in pinned host memory for a GPU: it needs --device cuda");
    let t0 = Instant::now();
    let w = Weights::new(Source::Random { seed: 0, std: 0.02 }, kind, dev).with_renamer(Layout::Original.renamer());
    let model = InternVl::new(&w, cfg.clone(), Layout::Original).context("building the random InternVL3-8B")?;
    let stage = spread.stage.number();
    // ZeRO-3 partitions the layers over the ranks (each rank built the same seeded model).
    let mut student = Student::new(&job, model, Some(a.teacher_hidden), kind, dev, Some(&dp), None)?;
    let offload_opt = spread.offload_optimizer;
    let mut opt = spread.optimizer(student.parameters(), &(&job.optimizer).into(), dev, &dp)?;
    // On the host, AdamW runs behind the next step's forward, as in `ogd distill`.
    if !a.sync_adamw {
        student.overlap_updates(&mut opt);
    }
    let overlapped = opt.overlaps();
    if let Device::Cuda(d) = dev {
        tch::Cuda::synchronize(d as i64);
    }
    eprintln!(
        "built the student ({} LLM layers{}{}), {:.1} M trainable, in {:.1} s",
        cfg.llm.num_hidden_layers,
        if offload_param { ", layer weights in pinned host memory" } else { "" },
        if overlapped { ", AdamW on the host behind the next forward" } else if offload_opt { ", AdamW on the host" } else { "" },
        opt.numel() as f64 / 1e6,
        t0.elapsed().as_secs_f64()
    );

    // One synthetic sample: [text | 5 x (<img> 256 IMG_CONTEXT </img>) | text], the loss on the last
    // `reasoning` tokens.
    tch::manual_seed(3);
    let img = cfg.image_token_id;
    let vocab = cfg.llm.vocab_size;
    // Text ids below 150,000 (InternVL3's special tokens lie above), never the image token.
    let text = |n: i64| -> anyhow::Result<Vec<i64>> {
        let ids: Vec<i64> = Vec::try_from(Tensor::f_randint(vocab.min(150_000), [n], (Kind::Int64, Device::Cpu))?)?;
        Ok(ids.into_iter().map(|t| if t == img { (t + 1) % vocab.min(150_000) } else { t }).collect())
    };
    let (img_start, img_end) = (151_665 % vocab, 151_666 % vocab); // <img>, </img> in InternVL3's vocabulary
    let per_tile = cfg.image_tokens_per_tile();
    let side = cfg.vision.image_size.get();
    let lead = (a.text - a.reasoning).max(1);
    let mut ids = text(lead)?;
    for _ in 0..a.tiles {
        ids.push(img_start);
        ids.extend(std::iter::repeat_n(img, per_tile as usize));
        ids.push(img_end);
    }
    let answer = text(a.reasoning)?;
    let pixels: Vec<f32> = Vec::try_from(Tensor::randn([a.tiles * 3 * side * side], (Kind::Float, Device::Cpu)))?;
    // Sample k's teacher states keyed by k, so a rank draws the same ones for it on any rank layout.
    let item = |k: usize| -> anyhow::Result<Item> {
        Ok(Item {
            sample: StudentSample {
                id: "bench".into(),
                inputs: ModelInputs { name: "bench".into(), pixel_values: pixels.clone(), tiles_per_camera: vec![1; a.tiles as usize], past: [[0.0; 6]; 16], intent: ogd_data::frame::Intent::GoStraight, future: None, raters: vec![] },
                prompt_ids: ids.clone(),
                answer_ids: answer.clone(),
            },
            teacher: Some(TeacherSample {
                id: "bench".into(),
                tokens: Tensor::from_slice(&answer),
                hidden: ogd_ops::rng::normal(ogd_ops::rng::Key::new(3).fold(k as u64), &[a.reasoning, a.teacher_hidden], kind, Device::Cpu)?,
                top_k: None,
            }),
        })
    };
    // This rank's samples of the global batch (all of it on one rank), by their global index.
    let items: Vec<(usize, Item)> = dp.share(a.batch).map(|k| Ok((k, item(k)?))).collect::<anyhow::Result<_>>()?;
    let seq = (ids.len() + answer.len()) as i64;
    let trainable = opt.numel();
    let mut iteration = 0u64;
    student.store.borrow_mut().time_stalls();
    let mut waits = super::waits::Waits::default();
    let mut step = || -> anyhow::Result<f64> {
        waits.step(Some(&student.store), |waits| {
            // The mean over the global batch's loss tokens (every sample has as many).
            let n = items.iter().map(|(_, i)| i.loss_tokens()).sum::<usize>() * ranks;
            let mut loss = 0.0;
            iteration += 1;
            for group in items.chunks(mb) {
                // LoRA dropout (a job's lora.dropout) keyed by step and sample, as `ogd distill` keys it.
                let keys = group.iter().map(|(k, _)| ogd_ops::rng::Key::new(job.run.seed).fold(iteration).fold(*k as u64)).collect();
                let group: Vec<&Item> = group.iter().map(|(_, it)| it).collect();
                loss += ogd_models::lora::dropout_scope_rows(keys, || student.loss(&group, n as f64, true))?.total;
                opt.accumulate()?;
            }
            ogd_ops::phases::phase("optimizer", || -> anyhow::Result<()> {
                waits.reduce(spread.optimizer_device(dev), || Ok(opt.reduce_gradients(&dp)?))?;
                opt.clip()?;
                opt.step(5e-5)?;
                Ok(())
            })?;
            Ok(dp.all_reduce_f64(&[loss])?[0])
        })
    };
    let report = super::StepReport {
        name: match (offload_param, job.distill.checkpoint_activations, job.distill.recompute_layers) {
            (true, _, _) => "ogd distill step (debug mode: CPU offload)",
            (false, false, _) => "ogd distill step (no recompute)",
            (false, true, None) => "ogd distill step (checkpointed)",
            (false, true, Some(_)) => "ogd distill step (selective recompute)",
        },
        layers: cfg.llm.num_hidden_layers,
        hidden: cfg.llm.hidden_size,
        batch: a.batch as i64,
        seq,
        lora_r: job.lora.r,
        trainable,
        flops: super::model::step_flops(&cfg.llm, a.batch as i64, seq) + vision_flops(&cfg, a.tiles * a.batch as i64),
    };
    // `parallel.gpu_memory_budget`, as `ogd distill` applies it: one step with every layer streamed,
    // then the layers that fit in what its peak left of the budget stay on the card.
    let mut kept = 0;
    if let (Some(b), Device::Cuda(d)) = (job.parallel.gpu_memory_budget, dev) {
        ogd_ops::memory::empty_cache_and_reset_peak(d)?;
        step()?;
        kept = crate::train::fit_budget(b.0, d, |spare| Ok(student.store.borrow_mut().keep_resident(spare)?))?;
    }
    // Streamed layers cross to the card twice per micro-batch (forward, and the backward's recompute),
    // which bounds the step at bytes / bandwidth.
    // Per rank (each rank has its own link to the host): its share of the batch.
    let streamed = 2 * (a.batch / ranks).div_ceil(mb) as u64 * student.store.borrow().streamed_bytes_per_pass();
    let extra = serde_json::json!({"micro_batch": mb, "dtype": format!("{kind:?}"), "chunked_vs_naive_rel_err": worst, "offload_param": offload_param, "offload_optimizer": offload_opt, "adamw_overlapped": overlapped, "kept_layers": kept, "ranks": ranks, "zero_stage": stage, "recompute_layers": job.distill.recompute_layers});
    let h2d = if offload_param { Some(pinned_h2d_gbps(dev)?) } else { None };
    let mut result = super::measure_steps(&report, dev, a.iters, extra, &mut step)?;
    super::merge(&mut result, switches);
    if a.phases > 0 {
        let (tokens, n) = ((a.batch as i64 * seq) as f64, (a.batch as i64 * a.reasoning) as f64);
        // The head's logits over the loss tokens, forward and input gradient.
        let loss = 4.0 * n * (cfg.llm.hidden_size * cfg.llm.vocab_size) as f64;
        let b = super::phase_breakdown(dev, a.phases, super::PhaseFlops::qwen2(&cfg.llm, tokens, seq as f64, loss), &mut step)?;
        result.as_object_mut().context("the report is an object")?.insert("breakdown".into(), b);
    }
    if a.kernels.profile_step {
        super::profile_step(dev, &mut step)?;
    }
    drop(step);
    waits.add_to(&mut result, a.iters)?;
    if let (Some(gbps), true) = (h2d, streamed > 0) {
        // The bound: tokens per step over the time the streamed bytes take at the measured bandwidth.
        let bound = (a.batch as i64 * seq) as f64 / (streamed as f64 / (gbps * 1e9));
        let tps = result["tokens_per_s"].as_f64().unwrap_or(0.0);
        let o = result.as_object_mut().context("the report is an object")?;
        o.insert("streamed_gb_per_step".into(), (streamed as f64 / 1e9).into());
        o.insert("pinned_h2d_gb_per_s".into(), gbps.into());
        o.insert("h2d_bound_tokens_per_s".into(), bound.into());
        o.insert("of_h2d_bound".into(), (tps / bound).into());
    }
    super::gather_rank_peaks(&mut result, &dp)?;
    if !dp.is_main() {
        return Ok(());
    }
    super::emit(&result, a.json.as_deref())
}

/// The job the step runs with: the bench's defaults, or `--config`'s parallel, LoRA and distill settings.
fn bench_job(a: &DistillBenchArgs) -> anyhow::Result<DistillJob> {
    let mut job = match &a.config {
        Some(p) => crate::config::load::<DistillJob>(Some(p), None, &[]).with_context(|| format!("reading the job {}", p.display()))?,
        None => {
            let mut j = DistillJob::default();
            j.distill.chunk_tokens = a.chunk;
            j.distill.checkpoint_activations = !a.no_checkpointing;
            j.distill.weights = DistillWeights { logit: 1.0, kl: 0.0, embed: 1.0, temperature: 1.0 };
            j.lora.dropout = 0.0;
            j
        }
    };
    job.distill.mode = TrainMode::Distill;
    if a.kernels.unfused_lora {
        job.lora.fused_add = false;
    }
    if !a.kernels.fused_lora_backward() {
        job.lora.fused_backward = false;
    }
    job.lora.fp8_base = a.kernels.fp8_base;
    job.lora.fp8_modules = a.kernels.fp8_modules();
    if a.recompute_layers.is_some() {
        job.distill.recompute_layers = a.recompute_layers;
        crate::config::Validate::validate(&job).map_err(|(key, message)| anyhow::anyhow!("--recompute-layers: {key} {message}"))?;
    }
    job.optimizer.lr = 5e-5;
    Ok(job)
}

/// Pinned host-to-device bandwidth in GB/s: the best of 6 copies of 1 GiB, each timed across a sync.
fn pinned_h2d_gbps(dev: Device) -> anyhow::Result<f64> {
    let Device::Cuda(d) = dev else { anyhow::bail!("the host-to-device bandwidth needs a CUDA device") };
    let n = 1i64 << 30;
    let host = Tensor::f_empty([n], (Kind::Uint8, Device::Cpu))?.f_pin_memory(dev)?;
    let mut best = f64::INFINITY;
    for _ in 0..6 {
        tch::Cuda::synchronize(d as i64);
        let t = Instant::now();
        let on = host.f_to_device_(dev, Kind::Uint8, true, false)?;
        tch::Cuda::synchronize(d as i64);
        best = best.min(t.elapsed().as_secs_f64());
        drop(on);
    }
    Ok(n as f64 / best / 1e9)
}

/// Forward FLOPs of the frozen vision tower and projector for `tiles` tiles (no backward: frozen).
pub fn vision_flops(cfg: &InternVlConfig, tiles: i64) -> f64 {
    let v = &cfg.vision;
    let (c, i, l) = (v.hidden_size as f64, v.intermediate_size as f64, v.num_hidden_layers as f64);
    // Patches plus the class token per tile (1025 for 448 / 14), and the tile's tokens after pixel shuffle.
    let grid = (v.image_size.get() / v.patch_size.get()) as f64;
    let seq = grid * grid + 1.0;
    let tokens = seq * tiles as f64;
    let per_token = l * (2.0 * (4.0 * c * c + 2.0 * c * i)) + 2.0 * 2.0 * l * seq * c;
    let projector = 2.0 * (4.0 * c * cfg.llm.hidden_size as f64 + (cfg.llm.hidden_size * cfg.llm.hidden_size) as f64) * cfg.image_tokens_per_tile() as f64 * tiles as f64;
    tokens * per_token + projector
}
