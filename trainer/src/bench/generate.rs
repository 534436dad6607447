//! `ogd bench generate`: greedy generation of the InternVL3-8B-shaped student (random bf16 weights,
//! LoRA r=16 merged into them, as `ogd serve` and `ogd reason` run a trained adapter), a prompt of
//! 5 tiles + 100 text tokens, 300 new tokens, at several batch sizes, by each decode path
//! (`ogd_models::decode`): prefill time, ms per new token, tokens/s, peak memory, and the memory
//! bound of a decode step (weights + KV cache read once, at the card's measured copy bandwidth).
//! Every path's tokens are compared with the plain loop's. The PyTorch equivalent is
//! scripts/reference/bench_generate_hf.py (transformers' `generate`, same shapes, same card).

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{ensure, Context};
use ogd_checkpoints::weights::{Source, Weights};
use ogd_models::decode::{Decode, DecodeStats};
use ogd_models::internvl::{InternVl, InternVlConfig, Layout};
use ogd_models::lora::{LoraConfig, Targets};
use ogd_models::qwen2::Sampling;
use tch::{Device, Kind, Tensor};

#[derive(clap::Args, Debug)]
pub struct GenerateBenchArgs {
    #[arg(long, default_value_t = 5)]
    pub tiles: i64,
    /// Text tokens after the images.
    #[arg(long, default_value_t = 100)]
    pub text: i64,
    /// New tokens per prompt (greedy; no stop token, so every prompt runs to the end).
    #[arg(long, default_value_t = 300)]
    pub new: usize,
    /// Batch sizes (prompts decoded together).
    #[arg(long, value_delimiter = ',', default_values_t = vec![1usize, 8, 32, 64])]
    pub batches: Vec<usize>,
    /// Decode paths to time: plain, static, graph, fused.
    #[arg(long, value_delimiter = ',', default_values_t = vec!["plain".to_string(), "static".to_string(), "graph".to_string(), "fused".to_string()])]
    pub paths: Vec<String>,
    /// The leading new tokens each path must share with the plain loop (0: compare none).
    #[arg(long, default_value_t = 64)]
    pub check: usize,
    /// LoRA rank of the adapter merged into the weights (0: none).
    #[arg(long, default_value_t = 16)]
    pub lora_r: i64,
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// After the rows, one more generation at the first batch size by the last path, its fourth
    /// decode step alone inside the CUDA profiler's range (`ncu --profile-from-start off`: one step's
    /// kernels, a graph's nodes one by one; gpu-check's `profile-generate`).
    #[arg(long)]
    pub profile_step: bool,
    #[command(flatten)]
    pub student: StudentArgs,
}

/// The random student `ogd bench generate` and `ogd bench serve` build, and where.
#[derive(clap::Args, Debug)]
pub struct StudentArgs {
    /// Override the number of LLM layers (quick runs).
    #[arg(long)]
    pub layers: Option<i64>,
    /// An InternVL config.json instead of InternVL3-8B's (the original layout is built).
    #[arg(long)]
    pub model_config: Option<PathBuf>,
    /// cuda measures; cpu only smoke-tests the code path and the report (use a tiny --model-config).
    #[arg(long, value_enum, default_value = "cuda")]
    pub device: crate::config::DeviceChoice,
    /// Weights and activations: bf16 (the default on CUDA) or f32 (the default on the CPU). f32 on a
    /// GPU tells a fast path's rounding (bf16 argmax ties of a random model) from a wrong result.
    #[arg(long, value_enum)]
    pub dtype: Option<crate::forward::Dtype>,
    /// Every RMSNorm as libtorch's fused `rms_norm` (`run.fused_norm = true`; the default on CUDA):
    /// fewer kernels a decode step.
    #[arg(long, conflicts_with = "unfused_norm")]
    pub fused_norm: bool,
    /// Every RMSNorm op by op (`run.fused_norm = false`; the default on the CPU).
    #[arg(long)]
    pub unfused_norm: bool,
    #[command(flatten)]
    pub decode_kernels: crate::config::DecodeKernelArgs,
}

impl StudentArgs {
    /// The device, the kind and the student built there, with a LoRA of rank `lora_r` merged.
    pub fn build(&self, lora_r: i64) -> anyhow::Result<(Device, Kind, InternVl, InternVlConfig)> {
        let dev = self.device.resolve("--device")?;
        ogd_models::nn::set_fused_rms_norm(crate::bench::fused_choice(self.fused_norm, self.unfused_norm));
        self.decode_kernels.apply();
        let kind = crate::forward::Dtype::or_default_for(self.dtype, dev);
        let (model, cfg) = random_student(self.model_config.as_deref(), self.layers, lora_r, kind, dev)?;
        Ok((dev, kind, model, cfg))
    }
}

pub fn run(a: &GenerateBenchArgs) -> anyhow::Result<()> {
    let dev = a.student.device.resolve("--device")?;
    let paths: Vec<Decode> = a.paths.iter().map(|p| p.parse::<Decode>().map_err(|e| anyhow::anyhow!("--paths: {e}"))).collect::<anyhow::Result<_>>()?;
    ensure!(!paths.is_empty() && !a.batches.is_empty() && a.batches.iter().all(|&b| b > 0), "--paths and --batches need at least one entry each, batches > 0");
    ensure!(a.new >= 2, "--new {}: give at least 2 new tokens (one is the prefill's)", a.new);
    ensure!(!a.profile_step || (dev.is_cuda() && a.new >= 5), "--profile-step needs --device cuda and --new of at least 5 (it profiles the fourth decode step)");
    let t0 = Instant::now();
    let (_, kind, model, cfg) = a.student.build(a.lora_r)?;
    sync(dev);
    eprintln!("built the student ({} LLM layers, LoRA r={} merged) in {:.1} s", cfg.llm.num_hidden_layers, a.lora_r, t0.elapsed().as_secs_f64());

    // One prompt layout for every sample: [5 x (<img> 256 IMG_CONTEXT </img>) | text], each sample its
    // own random text and tiles.
    tch::manual_seed(3);
    let (img, vocab) = (cfg.image_token_id, cfg.llm.vocab_size);
    let (img_start, img_end) = (151_665 % vocab, 151_666 % vocab);
    let per_tile = cfg.image_tokens_per_tile();
    let side = cfg.vision.image_size.get();
    let max_batch = *a.batches.iter().max().unwrap_or(&1) as i64;
    let prompt = |k: i64| -> anyhow::Result<Vec<i64>> {
        let mut ids = Vec::new();
        for _ in 0..a.tiles {
            ids.push(img_start);
            ids.extend(std::iter::repeat_n(img, per_tile as usize));
            ids.push(img_end);
        }
        let text: Vec<i64> = Vec::try_from(Tensor::f_randint(vocab.min(150_000), [a.text], (Kind::Int64, Device::Cpu))?)?;
        ids.extend(text.into_iter().map(|t| if t == img { (t + 1 + k) % vocab.min(150_000) } else { t }));
        Ok(ids)
    };
    let prompts: Vec<Vec<i64>> = (0..max_batch).map(prompt).collect::<anyhow::Result<_>>()?;
    let pixels = (Tensor::f_randn([max_batch * a.tiles, 3, side, side], (Kind::Float, Device::Cpu))?).f_to_kind(kind)?.f_to_device(dev)?;
    let width = prompts[0].len() as i64;

    // The bound: bytes a decode step must read (every LLM weight but the embedding table, and the KV
    // cache at the mean length), at the card's copy bandwidth.
    let llm = &model.language_model;
    let weight_bytes: i64 = llm.layers.iter().flat_map(|l| l.weights()).map(|(_, t)| t.numel() as i64 * t.kind().elt_size_in_bytes() as i64).sum::<i64>()
        + llm.lm_head.as_ref().unwrap_or(&llm.embed_tokens).numel() as i64 * kind.elt_size_in_bytes() as i64;
    let kv_per_token = 2 * cfg.llm.num_hidden_layers * cfg.llm.kv_heads() * cfg.llm.head_dim() * kind.elt_size_in_bytes() as i64;
    let copy_gbs = if dev.is_cuda() { Some(copy_bandwidth(dev)?) } else { None };
    let card = super::card_name(dev)?;
    if let Some(g) = copy_gbs {
        eprintln!("copy bandwidth {g:.0} GB/s; a decode step reads {:.2} GB of weights + {:.1} KB of KV cache per token in the cache", weight_bytes as f64 / 1e9, kv_per_token as f64 / 1e3);
    }

    // A short warm-up of every path (kernels, cuBLAS handles, the allocator), untimed.
    for &p in &paths {
        generate(&model, p, &prompts[..1], &pixels, a.tiles, 4)?;
    }
    let mut rows = Vec::new();
    let mut failures = Vec::new();
    for &b in &a.batches {
        let mut plain_tokens: Option<Vec<Vec<i64>>> = None;
        for &p in &paths {
            if let Device::Cuda(d) = dev {
                ogd_ops::memory::empty_cache_and_reset_peak(d)?;
            }
            // The prefill (and its first token) alone, then the whole generation. A path that fails
            // is reported and the others still run.
            let runs = generate(&model, p, &prompts[..b], &pixels, a.tiles, 1).and_then(|(_, first)| Ok((first, generate(&model, p, &prompts[..b], &pixels, a.tiles, a.new)?)));
            let (first, (tokens, st)) = match runs {
                Ok(r) => r,
                Err(e) => {
                    eprintln!("batch {b:>3} {:<6}: FAILED: {e:#}", p.name());
                    failures.push(format!("batch {b}, {p}: {e:#}"));
                    rows.push(serde_json::json!({"path": p.name(), "batch": b, "error": format!("{e:#}")}));
                    continue;
                }
            };
            let peak = match dev {
                Device::Cuda(d) => Some(ogd_ops::memory::gib(ogd_ops::memory::cuda_memory(d)?.peak_allocated)),
                _ => None,
            };
            // Per new token: every path times its decode steps after the first token (the plain loop by
            // its token callback), not a difference of two runs, which noise can make zero.
            let per_token = st.decode_s / st.steps.max(1) as f64;
            let mean_len = width as f64 + a.new as f64 / 2.0;
            let step_bytes = weight_bytes as f64 + b as f64 * mean_len * kv_per_token as f64;
            let bound_ms = copy_gbs.map(|g| step_bytes / (g * 1e9) * 1e3);
            let check = a.check.min(a.new);
            let (matches, first_diff) = match (&plain_tokens, p) {
                (_, Decode::Plain) => (None, None),
                (Some(plain), _) => {
                    let diff = first_divergence(plain, &tokens, check);
                    (Some(diff.is_none()), diff)
                }
                (None, _) => (None, None),
            };
            if p == Decode::Plain {
                plain_tokens = Some(tokens.clone());
            }
            // Where a fast path parts from the plain loop: how close the plain model's two best tokens were
            // there (a near-tie that rounding decides, or a real difference).
            let parting = match (&plain_tokens, first_diff) {
                (Some(plain), Some(k)) if p != Decode::Plain => Some(near_tie(&model, &prompts[..b], &pixels, a.tiles, plain, &tokens, k)?),
                _ => None,
            };
            if matches == Some(false) {
                failures.push(format!("batch {b}, {p}: token {} differs from the plain loop's (first {check} compared){}", first_diff.unwrap_or(0), parting.as_ref().map(|t| format!(": {}", t.said())).unwrap_or_default()));
            }
            let row = serde_json::json!({
                "path": p.name(), "ran_as": st.path.map(|d| d.name()), "fused": st.fused, "batch": b, "prompt_tokens": width, "new_tokens": a.new,
                "prefill_s": first.total_s, "setup_s": st.setup_s, "total_s": st.total_s,
                "ms_per_token": per_token * 1e3, "tokens_per_s": b as f64 / per_token,
                "bound_ms_per_token": bound_ms, "of_bound": bound_ms.map(|m| m / (per_token * 1e3)),
                "peak_allocated_gib": peak, "cache_slots": st.slots,
                "matches_plain": matches, "first_divergence": first_diff, "parting": parting.as_ref().map(|t| t.to_json()),
            });
            eprintln!(
                "batch {b:>3} {:<6} (ran {:<6}{}): prefill {:.3} s, {:.2} ms/token, {:.0} tokens/s{}, setup {:.2} s, peak {}{}",
                p.name(),
                st.path.map(|d| d.name()).unwrap_or("-"),
                if st.fused { ", fused" } else { "" },
                first.total_s,
                per_token * 1e3,
                b as f64 / per_token,
                bound_ms.map(|m| format!(" ({:.0}% of the {m:.2} ms bound)", 100.0 * m / (per_token * 1e3))).unwrap_or_default(),
                st.setup_s,
                peak.map(|g| format!("{g:.2} GiB")).unwrap_or_else(|| "-".into()),
                match matches {
                    Some(true) => format!(", first {check} tokens = plain"),
                    Some(false) => format!(", DIFFERS from plain at token {}{}", first_diff.unwrap_or(0), parting.as_ref().map(|t| format!(" ({})", t.said())).unwrap_or_default()),
                    None => String::new(),
                }
            );
            rows.push(row);
        }
    }
    if a.profile_step {
        let (b, p) = (a.batches[0], *paths.last().unwrap_or(&Decode::Fused));
        ogd_models::decode::profile_step(4);
        let run = generate(&model, p, &prompts[..b], &pixels, a.tiles, 5);
        ogd_models::decode::profile_step(0);
        run?;
        eprintln!("profiled decode step 4 of batch {b}, {} path (the CUDA profiler's range: ncu --profile-from-start off)", p.name());
    }
    let result = serde_json::json!({
        "impl": "ogd generate", "card": card, "fused_norm": ogd_models::nn::fused_rms_norm_on(dev), "decode_kernels": ogd_models::decode::decode_kernels().to_json(), "layers": cfg.llm.num_hidden_layers, "hidden": cfg.llm.hidden_size,
        "lora_r": a.lora_r, "lora": "merged", "tiles": a.tiles, "text": a.text, "prompt_tokens": width,
        "copy_gb_per_s": copy_gbs, "weight_bytes": weight_bytes, "kv_bytes_per_token": kv_per_token,
        "rows": rows, "failures": failures,
    });
    super::emit(&result, a.json.as_deref())?;
    ensure!(failures.is_empty(), "decode paths disagree with the plain loop: {}", failures.join("; "));
    Ok(())
}

/// What one timed generation gave.
#[derive(Default)]
struct Timed {
    total_s: f64,
    setup_s: f64,
    decode_s: f64,
    steps: usize,
    slots: i64,
    path: Option<Decode>,
    fused: bool,
}

/// Greedy generation of `prompts` (each with `tiles` tiles of `pixels`) by `path`, synchronised.
fn generate(model: &InternVl, path: Decode, prompts: &[Vec<i64>], pixels: &Tensor, tiles: i64, new: usize) -> anyhow::Result<(Vec<Vec<i64>>, Timed)> {
    let dev = pixels.device();
    let px = pixels.f_narrow(0, 0, prompts.len() as i64 * tiles)?;
    let mut st = DecodeStats::default();
    sync(dev);
    let t = Instant::now();
    let out = tch::no_grad(|| {
        ogd_models::decode::generate(&model.language_model, path, &mut ogd_models::layer_loop::Resident, prompts, new, -1, Sampling::Greedy, &|ids| model.embed(ids, Some(&px)), &mut |_, _| true, Some(&mut st))
    })?;
    sync(dev);
    let total_s = t.elapsed().as_secs_f64();
    Ok((out, Timed { total_s, setup_s: st.setup_s, decode_s: st.decode_s, steps: st.steps, slots: st.slots, path: st.path, fused: st.fused }))
}

/// Where a fast path's tokens first differ from the plain loop's: the sample, the token, and the plain
/// model's two best logits there (one forward over the prompt and the plain tokens before it).
struct Parting {
    sample: usize,
    token: usize,
    top: f64,
    gap: f64,
    /// How far below the top the fast path's token scored under the plain model.
    fast_gap: f64,
    fast_took_second: bool,
    /// How far below the top the plain loop's own token scored in that forward (the forward over
    /// the whole sequence need not round as the loop's cached steps do: on an H100 the fast path's
    /// token was this forward's top where the loop's was not).
    plain_gap: f64,
}

impl Parting {
    fn said(&self) -> String {
        let took = match (self.fast_gap == 0.0, self.fast_took_second) {
            (true, false) => "the top one",
            (_, true) => "the second",
            _ => "another token",
        };
        format!(
            "sample {}: the plain model's two best logits there {:.4} apart, {:.3}% of the top; the fast path took {took}, {:.4} below the top; the plain loop's token {:.4} below it",
            self.sample,
            self.gap,
            100.0 * self.gap / self.top.abs().max(1e-12),
            self.fast_gap,
            self.plain_gap
        )
    }

    fn to_json(&self) -> serde_json::Value {
        serde_json::json!({"sample": self.sample, "token": self.token, "plain_top_logit": self.top, "plain_top2_gap": self.gap, "fast_token_gap": self.fast_gap, "fast_took_second": self.fast_took_second, "plain_token_gap": self.plain_gap})
    }
}

fn near_tie(model: &InternVl, prompts: &[Vec<i64>], pixels: &Tensor, tiles: i64, plain: &[Vec<i64>], fast: &[Vec<i64>], k: usize) -> anyhow::Result<Parting> {
    let sample = (0..prompts.len()).find(|&i| plain[i].get(k) != fast[i].get(k)).unwrap_or(0);
    let (dev, px) = (pixels.device(), pixels.f_narrow(0, sample as i64 * tiles, tiles)?);
    let row = |ids: &[i64]| -> anyhow::Result<Tensor> { Ok(Tensor::f_from_slice(ids)?.f_view([1, -1])?.f_to_device(dev)?) };
    // The prompt with its tiles, then the generated tokens embedded as the decode steps embed them
    // (a generated image-context id stays a token).
    let (_, logits) = tch::no_grad(|| -> anyhow::Result<(Tensor, Tensor)> {
        let mut e = model.embed(&row(&prompts[sample])?, Some(&px))?;
        let before = &plain[sample][..k.min(plain[sample].len())];
        if !before.is_empty() {
            e = Tensor::f_cat(&[&e, &model.language_model.embed(&row(before)?)?], 1)?;
        }
        Ok(model.language_model.forward_embeds(&e)?)
    })?;
    let last = logits.f_select(1, -1)?.f_squeeze_dim(0)?.f_to_kind(Kind::Float)?;
    let (vals, idx) = last.f_topk(2, -1, true, true)?;
    let (v, i): (Vec<f64>, Vec<i64>) = (Vec::try_from(vals.f_to_device(Device::Cpu)?)?, Vec::try_from(idx.f_to_device(Device::Cpu)?)?);
    let fast_token = fast[sample].get(k).copied().unwrap_or(i[0]);
    let fast_logit = last.f_double_value(&[fast_token])?;
    let plain_logit = last.f_double_value(&[plain[sample].get(k).copied().unwrap_or(i[0])])?;
    Ok(Parting { sample, token: k, top: v[0], gap: v[0] - v[1], fast_gap: v[0] - fast_logit, fast_took_second: fast_token == i[1], plain_gap: v[0] - plain_logit })
}

/// The first index below `n` where any sample's tokens differ.
fn first_divergence(a: &[Vec<i64>], b: &[Vec<i64>], n: usize) -> Option<usize> {
    (0..n).find(|&i| a.iter().zip(b).any(|(x, y)| x.get(i) != y.get(i)))
}

fn sync(dev: Device) {
    if let Device::Cuda(d) = dev {
        tch::Cuda::synchronize(d as i64);
    }
}

/// Device-to-device copy bandwidth (bytes read + written) in GB/s: the best of 10 copies of 1 GiB.
fn copy_bandwidth(dev: Device) -> anyhow::Result<f64> {
    let src = Tensor::f_empty([1i64 << 28], (Kind::Float, dev))?.f_uniform_(0.0, 1.0)?;
    let mut dst = src.f_empty_like()?;
    let mut best = f64::INFINITY;
    for _ in 0..10 {
        sync(dev);
        let t = Instant::now();
        dst.f_copy_(&src)?;
        sync(dev);
        best = best.min(t.elapsed().as_secs_f64());
    }
    Ok(2.0 * (1u64 << 30) as f64 / best / 1e9)
}

/// The InternVL3-8B-shaped student (or `model_config`'s, with `layers` LLM layers) with random
/// weights, a LoRA of rank `lora_r` merged into them when > 0 (B nonzero, so the merge changes them):
/// what `ogd bench generate` and `ogd bench serve` serve.
pub fn random_student(model_config: Option<&std::path::Path>, layers: Option<i64>, lora_r: i64, kind: Kind, dev: Device) -> anyhow::Result<(InternVl, InternVlConfig)> {
    let mut v: serde_json::Value = match &model_config {
        Some(p) => serde_json::from_str(&std::fs::read_to_string(p).with_context(|| format!("reading {}", p.display()))?).with_context(|| format!("{}: not JSON", p.display()))?,
        None => serde_json::from_str(super::distill::INTERNVL3_8B)?,
    };
    if let Some(l) = layers {
        v["llm_config"]["num_hidden_layers"] = l.into();
    }
    let source = model_config.map(|p| p.to_path_buf()).unwrap_or_else(|| "the built-in InternVL3-8B config".into());
    let cfg = InternVlConfig::from_value(&v, &source)?;
    let w = Weights::new(Source::Random { seed: 0, std: 0.02 }, kind, dev).with_renamer(Layout::Original.renamer());
    let mut model = InternVl::new(&w, cfg.clone(), Layout::Original).context("building the random InternVL3-8B")?;
    if lora_r > 0 {
        // A trained adapter is merged before serving; B is made nonzero so the merge changes the weights.
        let lcfg = LoraConfig { r: lora_r, lora_alpha: 2.0 * lora_r as f64, lora_dropout: 0.0, use_rslora: false, target_modules: Targets::Regex(r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)".into()) };
        ogd_models::lora::apply(&mut model, &lcfg, 1)?;
        tch::no_grad(|| -> anyhow::Result<()> {
            for (_, lin) in ogd_models::lora::LoraTargets::linears_mut(&mut model) {
                if let Some(l) = lin.lora.as_mut() {
                    l.b = (Tensor::f_randn(l.b.size(), (l.b.kind(), l.b.device()))? * 1e-3).set_requires_grad(false);
                }
            }
            Ok(())
        })?;
        ogd_models::lora::merge(&mut model, true)?;
        for (_, lin) in ogd_models::lora::LoraTargets::linears_mut(&mut model) {
            lin.lora = None;
        }
    }
    Ok((model, cfg))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Where a "fast" path parts from the plain loop, `near_tie` names the sample and token, reads the
    /// plain model's two best logits there, and says whether the fast token was the second of them.
    #[test]
    fn a_parting_is_measured_against_the_plain_models_two_best_tokens() {
        let config = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../jobs/tiny/student-config.json");
        let (model, cfg) = random_student(Some(&config), None, 0, Kind::Float, Device::Cpu).unwrap();
        let side = cfg.vision.image_size.get();
        let (img, vocab) = (cfg.image_token_id, cfg.llm.vocab_size);
        let per_tile = cfg.image_tokens_per_tile() as usize;
        let prompt = |t: i64| -> Vec<i64> { [vec![1], vec![img; per_tile], vec![2, img + 2 + t, img + 4, img + 8]].concat() };
        let prompts = vec![prompt(0), prompt(1)];
        let pixels = Tensor::randn([2, 3, side, side], (Kind::Float, Device::Cpu));
        let (plain, _) = generate(&model, Decode::Plain, &prompts, &pixels, 1, 4).unwrap();
        // The plain model's own ranking at token 2 of sample 1, from the same forward near_tie runs.
        let e = model.embed(&Tensor::from_slice(&prompts[1]).view([1, -1]), Some(&pixels.narrow(0, 1, 1))).unwrap();
        let e = Tensor::cat(&[e, model.language_model.embed(&Tensor::from_slice(&plain[1][..2]).view([1, -1])).unwrap()], 1);
        let (_, logits) = tch::no_grad(|| model.language_model.forward_embeds(&e)).unwrap();
        let (_, top2) = logits.select(1, -1).squeeze_dim(0).topk(2, -1, true, true);
        let (best, second) = (top2.int64_value(&[0]), top2.int64_value(&[1]));
        assert_eq!(best, plain[1][2], "the forward's best token is the plain loop's");
        let other = (0..vocab).find(|&t| t != best && t != second).unwrap();
        for (fast_token, took_second) in [(second, true), (other, false)] {
            let mut fast = plain.clone();
            fast[1][2] = fast_token;
            let t = near_tie(&model, &prompts, &pixels, 1, &plain, &fast, 2).unwrap();
            assert_eq!((t.sample, t.token), (1, 2));
            assert!(t.gap >= 0.0 && t.top.is_finite() && t.fast_gap >= t.gap, "{}", t.said());
            assert_eq!(t.fast_took_second, took_second, "{}", t.said());
            assert!(t.said().contains("sample 1") && t.to_json()["plain_top2_gap"].as_f64() == Some(t.gap));
            assert_eq!(t.plain_gap, 0.0, "the plain loop's token is this forward's best here: {}", t.said());
        }
        // The other way round: the loop's token the forward's second, the fast path's its best.
        let mut loop_second = plain.clone();
        loop_second[1][2] = second;
        let t = near_tie(&model, &prompts, &pixels, 1, &loop_second, &plain, 2).unwrap();
        assert!(t.fast_gap == 0.0 && t.plain_gap == t.gap && t.said().contains("took the top one"), "{}", t.said());
    }
}
