//! `ogd bench model`: one training step's forward + backward of a Qwen2 decoder with LoRA through
//! ogd's checkpointed layer loop (random weights), for comparison with transformers + peft
//! (scripts/reference/bench_model_hf.py) on the same card in the same job.

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{ensure, Context};
use ogd_checkpoints::weights::{Source, Weights};
use ogd_models::layer_loop::{self, LayerStore, Resident};
use ogd_models::lora::{self, LoraConfig, Targets};
use ogd_models::qwen2::{Qwen2, Qwen2Config};
use ogd_parallel::offload::HostOffload;
use tch::{Device, Kind, Tensor};

/// The decoder of Qwen2.5-7B-Instruct (= the LLM of InternVL3-8B), from its config.json.
pub const QWEN25_7B: &str = r#"{"vocab_size": 152064, "hidden_size": 3584, "intermediate_size": 18944,
  "num_hidden_layers": 28, "num_attention_heads": 28, "num_key_value_heads": 4, "rms_norm_eps": 1e-6,
  "rope_theta": 1000000.0, "max_position_embeddings": 32768, "tie_word_embeddings": false}"#;

#[derive(clap::Args, Debug)]
pub struct ModelBenchArgs {
    /// A Qwen2 config.json; default: Qwen2.5-7B's decoder.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override the number of layers (quick runs).
    #[arg(long)]
    pub layers: Option<i64>,
    #[arg(long, default_value_t = 2048)]
    pub seq: i64,
    #[arg(long, default_value_t = 1)]
    pub batch: i64,
    /// LoRA rank on all seven linears of every layer (alpha = 2 r).
    #[arg(long, default_value_t = 16)]
    pub lora_r: i64,
    /// Timed steps (after two warm-up steps); the median is reported.
    #[arg(long, default_value_t = 5)]
    pub iters: usize,
    /// Keep layer weights in pinned host memory and fetch each layer for its turn (CPU offload).
    #[arg(long)]
    pub offload: bool,
    /// One autograd graph through all layers instead of the checkpointed loop (no recompute; NeMo's
    /// published LoRA setup). Needs the activations' memory.
    #[arg(long)]
    pub no_checkpointing: bool,
    /// The cross-entropy from logits made this many tokens at a time (ogd's distill loss, never the
    /// whole [tokens, vocab] logits); 0: whole f32 logits, as transformers' causal-LM loss.
    #[arg(long, default_value_t = 0)]
    pub chunk: i64,
    /// After the timed steps, this many more with every phase timed (as `ogd bench distill --phases`).
    #[arg(long, default_value_t = 0)]
    pub phases: usize,
    /// Write the result as JSON here too.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// cuda measures; cpu only smoke-tests the code path and the report (use a tiny --config).
    #[arg(long, value_enum, default_value = "cuda")]
    pub device: crate::config::DeviceChoice,
    #[command(flatten)]
    pub kernels: super::KernelArgs,
}

/// Model FLOPs of one step with a frozen base: forward 2N and input gradients 2N per token for the
/// linears (LoRA's own are negligible), plus causal attention, 2·L·S·d forward and twice that
/// backward. The recompute of checkpointing is not counted (MFU, not hardware FLOPs).
pub fn step_flops(cfg: &Qwen2Config, batch: i64, seq: i64) -> f64 {
    let (h, i, l) = (cfg.hidden_size as f64, cfg.intermediate_size as f64, cfg.num_hidden_layers as f64);
    let (q, kv) = ((cfg.num_attention_heads * cfg.head_dim()) as f64, (cfg.kv_heads() * cfg.head_dim()) as f64);
    let per_layer = h * q + 2.0 * h * kv + q * h + 3.0 * h * i;
    let linear = l * per_layer + h * cfg.vocab_size as f64;
    let tokens = (batch * seq) as f64;
    tokens * 4.0 * linear + tokens * 6.0 * l * seq as f64 * q
}

pub fn run(a: &ModelBenchArgs) -> anyhow::Result<()> {
    let switches = a.kernels.apply(a.device.resolve("--device")?)?;
    let dev = a.device.resolve("--device")?;
    ensure!(!(a.offload && dev == Device::Cpu), "--offload keeps the layers in pinned host memory for a GPU: it needs --device cuda");
    ensure!(!(a.offload && a.no_checkpointing), "--offload streams each layer for its turn and recomputes it in backward: leave out --no-checkpointing");
    ensure!(a.chunk >= 0, "--chunk must be 0 (whole logits) or a token count");
    let mut cfg: Qwen2Config = match &a.config {
        Some(p) => Qwen2Config::from_file(p)?,
        None => serde_json::from_str(QWEN25_7B)?,
    };
    if let Some(l) = a.layers {
        cfg.num_hidden_layers = l;
    }
    let t0 = Instant::now();
    let w = Weights::new(Source::Random { seed: 0, std: 0.02 }, Kind::BFloat16, dev);
    let mut model = Qwen2::new(&w, &cfg).context("building the random decoder")?;
    let targets = ["q_proj", "k_proj", "v_proj", "o_proj", "gate_proj", "up_proj", "down_proj"];
    let lcfg = LoraConfig { r: a.lora_r, lora_alpha: 2.0 * a.lora_r as f64, lora_dropout: 0.0, use_rslora: false, target_modules: Targets::Names(targets.iter().map(|s| s.to_string()).collect()) };
    lora::apply(&mut model, &lcfg, 0)?;
    lora::set_fused_add(&mut model, !a.kernels.unfused_lora);
    lora::set_fused_backward(&mut model, a.kernels.fused_lora_backward());
    ensure!(!a.offload || a.kernels.fp8_base == lora::Fp8Base::Off, "--fp8-base needs the layers resident: not with --offload");
    lora::set_fp8_base(&mut model, a.kernels.fp8_base, &a.kernels.fp8_modules()).context("--fp8-base")?;
    let trainable: i64 = lora::parameters(&mut model).iter().map(|(_, t)| t.numel() as i64).sum();
    let mut offload = if a.offload { Some(HostOffload::new(&model, dev)?) } else { None };
    if dev.is_cuda() {
        tch::Cuda::synchronize(0);
    }
    eprintln!("built {} layers, LoRA r={} ({:.1} M trainable) in {:.1} s", cfg.num_hidden_layers, a.lora_r, trainable as f64 / 1e6, t0.elapsed().as_secs_f64());

    tch::manual_seed(1);
    let ids = Tensor::f_randint(cfg.vocab_size, [a.batch, a.seq], (Kind::Int64, dev))?;
    let step = |model: &mut Qwen2, store: &mut dyn LayerStore| -> anyhow::Result<f64> {
        use ogd_ops::phases::phase;
        let embeds = phase("embed", || tch::no_grad(|| model.embed(&ids)))?;
        let (out, saved) = phase("forward", || -> anyhow::Result<_> {
            Ok(if a.no_checkpointing { (layer_loop::run(&*model, store, &embeds)?, None) } else { layer_loop::forward(&*model, store, &embeds).map(|(o, s)| (o, Some(s)))? })
        })?;
        let (v, s) = (cfg.vocab_size, a.seq);
        let labels = ids.f_narrow(1, 1, s - 1)?.f_reshape([-1])?;
        let loss = phase("loss", || -> anyhow::Result<Tensor> { Ok(if a.chunk > 0 {
            // Next-token cross-entropy through ogd's chunked distill loss (the logit term alone).
            let h = model.norm.forward(&out)?.f_narrow(1, 0, s - 1)?.f_reshape([-1, cfg.hidden_size])?;
            let head = model.lm_head.as_ref().unwrap_or(&model.embed_tokens);
            let targets = ogd_ops::distill::TeacherTargets { tokens: &labels, hidden: None, top_k: None };
            let weights = ogd_ops::distill::DistillWeights { logit: 1.0, kl: 0.0, embed: 0.0, temperature: 1.0 };
            ogd_ops::distill::distill_loss(&h, head, None, &targets, &weights, a.chunk, labels.numel() as f64)?.total
        } else {
            // Next-token cross-entropy in f32, as transformers' causal LM loss.
            let (_, logits) = model.head(&out)?;
            let pred = logits.f_narrow(1, 0, s - 1)?.f_to_kind(Kind::Float)?.f_reshape([-1, v])?;
            pred.f_cross_entropy_loss::<Tensor>(&labels, None, tch::Reduction::Mean, -100, 0.0)?
        }) })?;
        phase("backward", || loss.backward());
        if let Some(saved) = &saved {
            let _grad_at_embeddings = phase("backward", || layer_loop::backward(&*model, store, saved, &out.grad()))?;
        }
        for (_, mut p) in lora::parameters(model) {
            p.zero_grad();
        }
        Ok(f64::try_from(&loss)?)
    };
    let store: &mut dyn LayerStore = match offload.as_mut() {
        Some(o) => o,
        None => &mut Resident,
    };
    let report = super::StepReport {
        name: match (a.offload, a.no_checkpointing, a.chunk > 0) {
            (true, _, false) => "ogd (layer loop, CPU offload)",
            (true, _, true) => "ogd (layer loop, CPU offload, chunked loss)",
            (false, false, false) => "ogd (layer loop)",
            (false, false, true) => "ogd (layer loop, chunked loss)",
            (false, true, false) => "ogd (no recompute)",
            (false, true, true) => "ogd (no recompute, chunked loss)",
        },
        layers: cfg.num_hidden_layers,
        hidden: cfg.hidden_size,
        batch: a.batch,
        seq: a.seq,
        lora_r: a.lora_r,
        trainable,
        flops: step_flops(&cfg, a.batch, a.seq),
    };
    let mut result = super::measure_steps(&report, dev, a.iters, switches, || step(&mut model, store))?;
    if a.phases > 0 {
        let tokens = (a.batch * a.seq) as f64;
        let loss = 4.0 * tokens * (cfg.hidden_size * cfg.vocab_size) as f64;
        let b = super::phase_breakdown(dev, a.phases, super::PhaseFlops::qwen2(&cfg, tokens, a.seq as f64, loss), || step(&mut model, store))?;
        result.as_object_mut().context("the report is an object")?.insert("breakdown".into(), b);
    }
    if a.kernels.profile_step {
        super::profile_step(dev, || step(&mut model, store))?;
    }
    super::emit(&result, a.json.as_deref())?;
    Ok(())
}
