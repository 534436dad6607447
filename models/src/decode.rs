//! Fast decoding: a preallocated KV cache and a decode step of fixed shape, replayed as a CUDA graph.
//!
//! The plain loop ([`Qwen2::generate_plain`]) grows every layer's cache by concatenation, builds the
//! mask and the RoPE tables anew and reads the largest position back to the host at every token, and
//! launches each of its ~1,200 ops per token from the host. Here, after the same prefill:
//! - the cache is allocated once, [B, kv heads, slots, d] per layer for the prompt width plus the new
//!   tokens, and the RoPE tables once for every position ([`Decode::Static`]);
//! - one token's step reads and writes only fixed buffers: the ids, each sample's position and the
//!   cache slot live in device tensors that the step itself advances; the new key and value are
//!   written at that slot (`index_copy_`), the mask switches the slot on (`index_fill_`), and the
//!   attention spans every slot under the mask. The query heads of one kv head attend as that many
//!   query rows of it (grouped-query attention without repeated keys);
//! - nothing in the step depends on a host value, so on CUDA it is captured once as a CUDA graph
//!   ([`Decode::Graph`], greedy decoding) and replayed per token: one launch, and the only host read
//!   is the chosen ids.
//!
//! - [`Decode::Fused`] runs the same graph with fewer, larger kernels a layer ([`FusedStep`]): a
//!   decode step at batch 1 is ~40 small kernels a layer, whose fixed cost, not the weights' bytes,
//!   set the graph's time on an H100 and an H200 (docs/benchmarks.md "Generation").
//!
//! Every path is meant to give the plain loop's tokens: the tests hold them to it on the tiny models
//! (f32, CPU), and `ogd bench generate --dtype f32` held `graph` to it at the 8B shape on an H100; in
//! bf16 the fast paths part from the plain loop on near-ties of a random model's logits
//! (docs/benchmarks.md "Generation").

use std::time::Instant;

use tch::{Device, Kind, Tensor};

use crate::layer_loop::{sweep, LayerStore};
pub use crate::qwen2::Decode;
use crate::qwen2::{attention_mask, Context, DecoderLayer, KvCache, LeftPadded, Qwen2, Rope, Sampling};
use crate::{ModelError, Result};

/// Where one generation's time went (`ogd bench generate` reports it).
#[derive(Debug, Clone, Default)]
pub struct DecodeStats {
    /// The path that ran (Graph asked for may run as Static: sampling, a CPU device, moving weights).
    pub path: Option<Decode>,
    /// Prompt embedding and the prefill up to the first token on the host.
    pub prefill_s: f64,
    /// Setting up the static buffers, and the graph's warm-up and capture.
    pub setup_s: f64,
    /// The decode steps after the first token, each ending with its ids on the host.
    pub decode_s: f64,
    /// Decode steps run after the first token.
    pub steps: usize,
    /// Cache slots per sample.
    pub slots: i64,
    /// Whether the step ran fused ([`Decode::Fused`] asked for, over weights that stay put, with every
    /// projection [`FusedStep::new`] reads merged).
    pub fused: bool,
}

/// [`Decode::Fused`]'s step, built once per generation (or running batch) over resident weights:
/// - each layer's q, k and v rows stacked into one [q + 2 kv, hidden] matrix (and their biases), so
///   the step projects with one GEMM instead of three (0.9 GB by count at InternVL3-8B's shape, 6% of
///   its weights; the peak allocated at batch 1 rose 0.38 GiB on an H200): the copy is made per call,
///   since `&Qwen2` may be merged or reloaded between calls;
/// - RoPE over q and k together by [`Rope::apply_seq`] (`x cos + roll(x, d/2) sin'`, the table's sin
///   with rotate_half's sign folded in), four kernels for both where `Rope::apply` takes five for
///   each, with the same products and sum (a sign flip is exact: the CPU tests hold it bit for bit);
/// - the key mask as an additive bias (0 / -inf, what attention makes of a boolean mask) built once
///   a step rather than by each layer's attention;
/// - the two residual adds inside o_proj's and down_proj's GEMMs (`addmm`);
/// - the kernels [`DecodeKernels`] chooses: attention, the two norms, RoPE with the cache writes;
///   SwiGLU as the model's MLPs run it (`nn::swiglu`).
pub(crate) struct FusedStep {
    qkv: Vec<(Tensor, Option<Tensor>)>,
    pub(crate) kernels: DecodeKernels,
    /// kv heads, and the query heads that share each.
    groups: (i64, i64),
}

/// Which kernels [`Decode::Fused`]'s step runs (`--decode-attention`, `--libtorch-decode-norm`,
/// `--decode-rope-ops` of `ogd serve`, `generate`, `reason` and the generation benches), for every
/// step built after [`set_decode_kernels`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct DecodeKernels {
    pub attention: DecodeAttention,
    /// The two RMSNorms of each layer by our one-block-per-row kernel (`ogd_ops::norm`, on libtorch's
    /// current stream, so inside the step's graph) instead of libtorch's `rms_norm`, whose one-row
    /// launches took 8.5 us each, 57 a token, on an H200. On by default: a token took 5.48 ms instead
    /// of 5.66 at batch 1 and 6.95 instead of 7.10 at batch 32 there (docs/benchmarks.md "Session 30").
    pub norm_kernel: bool,
    /// RoPE over q and k and the two cache writes by one kernel (`ogd_ops::decode`, on libtorch's
    /// current stream) instead of a roll, two multiplies, an add and two `index_copy` launches a layer
    /// (~25 us at batch 1 on an H200 by ncu), rounding as those ops do (doctor's `rope-kv-kernel` found
    /// them equal bit for bit on an H100). On by default: 6.40 ms a token instead of 6.73 at batch 1
    /// and 7.92 instead of 8.43 at batch 32 on an H100 (docs/benchmarks.md "Session 31").
    pub rope_kernel: bool,
    /// The step's linears (q/k/v, o, gate, up, down, the LM head) at batch 1 by ogd's matrix-vector
    /// kernel (`ogd_ops::gemv`) instead of cuBLAS's GEMMs, which read the weights at ~84% of the copy
    /// bandwidth there. On by default: with the split attention a token took 5.85 ms instead of 6.42
    /// on an H100 (1.22x the bound; session 32); at 4 samples the kernel was slower (7.63 against 6.67
    /// ms), so larger batches keep cuBLAS.
    pub gemv: bool,
    /// The GEMM attention's softmax and its rounding to bf16 by one kernel (`ogd_ops::decode::
    /// softmax_rows_bf16`) instead of libtorch's softmax and a copy, two launches a layer, whose
    /// softmax ran a warp a row at ~400 GB/s over a running batch's scores (ncu, H100, session 35).
    pub softmax_kernel: bool,
}

impl DecodeKernels {
    pub const DEFAULT: DecodeKernels = DecodeKernels { attention: DecodeAttention::Auto, norm_kernel: true, rope_kernel: true, gemv: true, softmax_kernel: true };

    /// The report's fields (`ogd bench generate|serve`).
    pub fn to_json(self) -> serde_json::Value {
        serde_json::json!({"attention": self.attention.name(), "norm_kernel": self.norm_kernel, "rope_kernel": self.rope_kernel, "gemv": self.gemv, "softmax_kernel": self.softmax_kernel})
    }
}

impl Default for DecodeKernels {
    fn default() -> Self {
        DecodeKernels::DEFAULT
    }
}

static DECODE_KERNELS: std::sync::RwLock<DecodeKernels> = std::sync::RwLock::new(DecodeKernels::DEFAULT);

/// The process's [`DecodeKernels`] (the binary sets them from its flags before building anything).
pub fn set_decode_kernels(k: DecodeKernels) {
    *DECODE_KERNELS.write().unwrap_or_else(|e| e.into_inner()) = k;
}

/// See [`set_decode_kernels`].
pub fn decode_kernels() -> DecodeKernels {
    *DECODE_KERNELS.read().unwrap_or_else(|e| e.into_inner())
}

/// How [`Decode::Fused`]'s step attends over the cache (`--decode-attention`).
/// libtorch's attention kernel parallelises over (sample, kv head, 64-query tile), so one sample's
/// step runs on 4 of the card's 132 SMs for InternVL3-8B's 4 kv heads and walks all of the cache's
/// slots in each: 77 us a layer on an H200, 26% of the step (docs/benchmarks.md "Session 30").
/// [`DecodeAttention::Gemm`] attends by two batched GEMMs instead (the scores, in f32, with the scale
/// and the additive mask in the first GEMM's epilogue; a softmax in f32; the values), which cuBLAS
/// spreads over the slots: on an H200 a token took 5.65 ms instead of 7.30 at batch 1 and 7.10 instead
/// of 7.86 at batch 32. [`DecodeAttention::Split`], ogd's kernel, is faster still up to 8 samples and
/// slower at 32 (an H100, session 32: 6.42 against 6.60 ms at 1, 6.67 against 6.78 at 4, 6.99 against
/// 7.08 at 8, 8.56 against 8.13 at 32), so the default, [`DecodeAttention::Auto`], takes each where it
/// measured faster.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum DecodeAttention {
    /// Split up to [`SPLIT_UP_TO`] samples a step, the GEMMs beyond.
    #[default]
    Auto,
    /// Two batched GEMMs and a softmax.
    Gemm,
    /// libtorch's `scaled_dot_product_attention`: the comparison.
    Sdpa,
    /// Split over the cache's slots by our kernel (flash-decoding, `ogd_ops::decode::attend_split`):
    /// two launches a layer where the GEMMs take four; the GEMMs where it does not apply (off CUDA).
    Split,
}

/// The most samples a step attends by the split kernel under [`DecodeAttention::Auto`].
pub const SPLIT_UP_TO: i64 = 8;

impl std::str::FromStr for DecodeAttention {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "auto" => Ok(DecodeAttention::Auto),
            "sdpa" => Ok(DecodeAttention::Sdpa),
            "gemm" => Ok(DecodeAttention::Gemm),
            "split" => Ok(DecodeAttention::Split),
            other => Err(format!("unknown decode attention {other:?}: expected auto, gemm, split or sdpa")),
        }
    }
}

impl DecodeAttention {
    pub fn name(self) -> &'static str {
        match self {
            DecodeAttention::Auto => "auto",
            DecodeAttention::Sdpa => "sdpa",
            DecodeAttention::Gemm => "gemm",
            DecodeAttention::Split => "split",
        }
    }

    /// Whether a step of `batch` samples attends by the split kernel.
    pub fn splits(self, batch: i64) -> bool {
        self == DecodeAttention::Split || (self == DecodeAttention::Auto && batch <= SPLIT_UP_TO)
    }
}

impl FusedStep {
    /// None when a q, k, v, o or down projection carries an unmerged adapter, or o or down a bias (the
    /// fused step reads their weights directly, so the delta must be in them, and adds no bias).
    pub(crate) fn new(model: &Qwen2) -> Result<Option<FusedStep>> {
        let unmerged = |l: &crate::nn::Linear| l.lora.as_ref().is_some_and(|a| !a.merged);
        let read_raw = |l: &DecoderLayer| [&l.self_attn.q_proj, &l.self_attn.k_proj, &l.self_attn.v_proj, &l.self_attn.o_proj, &l.mlp.down_proj].into_iter().any(unmerged);
        if model.layers.iter().any(|l| read_raw(l) || l.self_attn.o_proj.bias.is_some() || l.mlp.down_proj.bias.is_some()) {
            return Ok(None);
        }
        let qkv = model
            .layers
            .iter()
            .map(|l| -> Result<(Tensor, Option<Tensor>)> {
                let a = &l.self_attn;
                let w = Tensor::f_cat(&[&a.q_proj.weight, &a.k_proj.weight, &a.v_proj.weight], 0)?;
                let b = match (&a.q_proj.bias, &a.k_proj.bias, &a.v_proj.bias) {
                    (Some(q), Some(k), Some(v)) => Some(Tensor::f_cat(&[q, k, v], 0)?),
                    (None, None, None) => None,
                    _ => return Err(ModelError::Input("q, k and v projections with and without biases cannot be fused".into())),
                };
                Ok((w, b))
            })
            .collect::<Result<Vec<_>>>()?;
        let groups = (model.cfg.kv_heads(), model.cfg.num_attention_heads / model.cfg.kv_heads());
        Ok(Some(FusedStep { qkv, kernels: decode_kernels(), groups }))
    }

    /// `norm` of `x` as this step runs it.
    fn norm(&self, norm: &crate::nn::RmsNorm, x: &Tensor) -> Result<Tensor> {
        if self.kernels.norm_kernel {
            return Ok(ogd_ops::norm::rms_norm_rows(x, &norm.weight, norm.eps)?);
        }
        norm.forward(x)
    }

    /// `x` [rows, k] W^T (+ bias) (+ residual [rows, n]) as this step runs its linears: ogd's
    /// matrix-vector kernel at one row with [`DecodeKernels::gemv`], else libtorch's GEMMs (`addmm`
    /// into the residual or bias).
    fn linear(&self, x: &Tensor, w: &Tensor, bias: Option<&Tensor>, residual: Option<&Tensor>) -> Result<Tensor> {
        Ok(if self.kernels.gemv && x.size().first() == Some(&1) { ogd_ops::gemv::linear(x, w, bias, residual)? } else { ogd_ops::gemv::linear_composite(x, w, bias, residual)? })
    }

    /// The LM head's logits [B, 1, vocab] of the last layer's `h` [B, 1, hidden], as `Qwen2::head`.
    pub(crate) fn head(&self, model: &Qwen2, h: &Tensor) -> Result<Tensor> {
        let b = h.size()[0];
        Ok(model.head_by(h, |n, w| Ok(self.linear(&n.f_reshape([b, -1])?, w, None, None)?.f_view([b, 1, -1])?))?.1)
    }

    /// Whether the step attends by GEMMs or the split kernel ([`DecodeAttention`]), which both take
    /// the mask additive in f32, laid out as the scores.
    pub(crate) fn attends_by_gemm(&self) -> bool {
        self.kernels.attention != DecodeAttention::Sdpa
    }

    /// The step's RoPE at `positions` [B] ([B, 1, 1, d]): cos, and the signed sin when fused.
    pub(crate) fn rope(fused: Option<&FusedStep>, table: &Rope, positions: &Tensor) -> Result<Rope> {
        let (b, d) = (positions.size()[0], table.cos.size()[1]);
        let at = |t: &Tensor| -> Result<Tensor> { Ok(t.f_index_select(0, positions)?.f_view([b, 1, 1, d])?) };
        // The signed sin only for the fused step's roll (`Rope::apply_seq`): the graph path's step stays as it was.
        let sin_signed = match (fused, &table.sin_signed) {
            (Some(_), Some(s)) => Some(at(s)?),
            _ => None,
        };
        Ok(Rope { cos: at(&table.cos)?, sin: at(&table.sin)?, sin_signed })
    }

    /// The step's key mask from `key_valid` [B, slots]: boolean [B, 1, 1, slots], or additive when
    /// fused; attending by GEMMs, additive in f32 and laid out as the scores, [B x kv heads, group, slots]
    /// (the first GEMM adds it in its epilogue).
    pub(crate) fn mask(fused: Option<&FusedStep>, key_valid: &Tensor, kind: Kind) -> Result<Tensor> {
        let (b, slots) = (key_valid.size()[0], key_valid.size()[1]);
        let mask = key_valid.f_view([b, 1, 1, slots])?;
        let additive = |kind: Kind| -> Result<Tensor> { Ok(Tensor::f_zeros([b, 1, 1, slots], (kind, key_valid.device()))?.f_masked_fill(&mask.f_logical_not()?, f64::NEG_INFINITY)?) };
        match fused {
            None => Ok(mask),
            Some(f) if f.attends_by_gemm() => {
                let (kvh, g) = f.groups;
                Ok(additive(Kind::Float)?.f_expand([b, kvh, g, slots], false)?.f_contiguous()?.f_view([b * kvh, g, slots])?)
            }
            Some(_) => additive(kind),
        }
    }

    /// Layer `i`'s stacked q, k, v weight and bias.
    pub(crate) fn layer(&self, i: usize) -> &(Tensor, Option<Tensor>) {
        &self.qkv[i]
    }
}

/// The generation entry points: the plain loop ([`Qwen2::generate_plain`]) or a fast path, as the
/// model's `decode` setting says.
impl Qwen2 {
    /// Decode after each prompt until `stop` or `max_new` tokens, batched: prompts are left-padded,
    /// each sample's positions count its own tokens, and a KV cache makes every step one token long.
    /// Returns the new tokens of each prompt, the stop token included.
    pub fn generate(&self, prompts: &[Vec<i64>], max_new: usize, stop: i64, sampling: Sampling) -> Result<Vec<Vec<i64>>> {
        self.generate_embedded(prompts, max_new, stop, sampling, &|ids| self.embed(ids))
    }

    /// [`Self::generate`] with the prompt embedded by `embed_prompt` (the left-padded ids [B, W] ->
    /// [B, W, H]): how InternVL writes image embeddings into the prefill. Later steps embed tokens.
    pub fn generate_embedded(&self, prompts: &[Vec<i64>], max_new: usize, stop: i64, sampling: Sampling, embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>) -> Result<Vec<Vec<i64>>> {
        self.generate_with(&mut crate::layer_loop::Resident, prompts, max_new, stop, sampling, embed_prompt)
    }

    /// [`Self::generate_embedded`] with the layer weights served by `store` (offloaded or sharded).
    pub fn generate_with(&self, store: &mut dyn crate::layer_loop::LayerStore, prompts: &[Vec<i64>], max_new: usize, stop: i64, sampling: Sampling, embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>) -> Result<Vec<Vec<i64>>> {
        self.generate_streaming(store, prompts, max_new, stop, sampling, embed_prompt, &mut |_, _| true)
    }

    /// [`Self::generate_with`] that hands each new token to `on_token(sample, token)` as it is chosen
    /// (a server streams them); `false` ends that sample there (a stop string, a client gone).
    #[allow(clippy::too_many_arguments)]
    pub fn generate_streaming(
        &self,
        store: &mut dyn crate::layer_loop::LayerStore,
        prompts: &[Vec<i64>],
        max_new: usize,
        stop: i64,
        sampling: Sampling,
        embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>,
        on_token: &mut dyn FnMut(usize, i64) -> bool,
    ) -> Result<Vec<Vec<i64>>> {
        if prompts.is_empty() {
            return Ok(Vec::new());
        }
        match self.decode {
            Decode::Plain => self.generate_plain(store, prompts, max_new, stop, sampling, embed_prompt, on_token),
            path => generate(self, path, store, prompts, max_new, stop, sampling, embed_prompt, on_token, None),
        }
    }
}

/// The buffers one decode step reads and advances in place.
struct Step {
    /// [B, 1] the tokens to feed.
    ids: Tensor,
    /// [B] each sample's position of those tokens.
    positions: Tensor,
    /// [1] the cache slot they are written to.
    slot: Tensor,
    /// [B, slots] true at the slots a query may attend to.
    key_valid: Tensor,
    /// [B] the tokens the step chose.
    next: Tensor,
}

impl Step {
    fn copy(&self) -> Result<Step> {
        Ok(Step { ids: self.ids.f_detach_copy()?, positions: self.positions.f_detach_copy()?, slot: self.slot.f_detach_copy()?, key_valid: self.key_valid.f_detach_copy()?, next: self.next.f_detach_copy()? })
    }

    /// Back to `from`'s values, in place (a graph keeps reading these tensors).
    fn restore(&self, from: &Step) -> Result<()> {
        for (dst, src) in [(&self.ids, &from.ids), (&self.positions, &from.positions), (&self.slot, &from.slot), (&self.key_valid, &from.key_valid), (&self.next, &from.next)] {
            dst.shallow_clone().f_copy_(src)?;
        }
        Ok(())
    }
}

static PROFILE_STEP: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);

/// Run decode step `step` (1 = the first after the prefill's token; 0: none) of every fast-path
/// generation on a GPU inside the CUDA profiler's range, alone (`ogd bench generate --profile-step`:
/// `ncu --profile-from-start off` then records one step's kernels, a graph's nodes one by one).
pub fn profile_step(step: u64) {
    PROFILE_STEP.store(step, std::sync::atomic::Ordering::Relaxed);
}

/// [`Qwen2::generate_streaming`] by `path` (not Plain): the same contract and the same tokens. With
/// `stats`, where the time went.
#[allow(clippy::too_many_arguments)]
pub fn generate(
    model: &Qwen2,
    path: Decode,
    store: &mut dyn LayerStore,
    prompts: &[Vec<i64>],
    max_new: usize,
    stop: i64,
    sampling: Sampling,
    embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>,
    on_token: &mut dyn FnMut(usize, i64) -> bool,
    stats: Option<&mut DecodeStats>,
) -> Result<Vec<Vec<i64>>> {
    let mut local = DecodeStats::default();
    let stats = stats.unwrap_or(&mut local);
    *stats = DecodeStats::default();
    let cfg = &model.cfg;
    let b = prompts.len() as i64;
    let positions_needed = prompts.iter().map(|p| p.len()).max().unwrap_or(0) as i64 + max_new as i64;
    // Dynamic NTK sets θ from the sequence length, so one table for every position would differ
    // from the plain loop's once the length passes max_position_embeddings: decode plainly there.
    if path == Decode::Plain || b == 0 || max_new == 0 || (cfg.dynamic_ntk().is_some() && positions_needed > cfg.max_position_embeddings) {
        stats.path = Some(Decode::Plain);
        // Timed by its tokens, as the fast paths: prefill up to the first token, then the steps after.
        let started = Instant::now();
        let (mut first, mut last, mut per_sample) = (None::<Instant>, None::<Instant>, vec![0usize; prompts.len()]);
        let out = model.generate_plain(store, prompts, max_new, stop, sampling, embed_prompt, &mut |i, id| {
            let now = Instant::now();
            first.get_or_insert(now);
            last = Some(now);
            per_sample[i] += 1;
            on_token(i, id)
        })?;
        if let (Some(f), Some(l)) = (first, last) {
            stats.prefill_s = (f - started).as_secs_f64();
            stats.decode_s = (l - f).as_secs_f64();
            stats.steps = per_sample.iter().max().copied().unwrap_or(0).saturating_sub(1);
        }
        return Ok(out);
    }
    let device = model.embed_tokens.device();
    let kind = model.embed_tokens.kind();
    let (n_layers, kvh, d) = (model.layers.len(), cfg.kv_heads(), cfg.head_dim());
    let started = Instant::now();

    // The prefill: the plain loop's first step, its keys and values then moved into the static cache.
    let LeftPadded { input, key_valid: valid_w, positions: pos_w } = LeftPadded::new(prompts, device)?;
    let width = input.size()[1];
    let mut cache = KvCache { layers: (0..n_layers).map(|_| None).collect() };
    let first = {
        let mask = attention_mask(&valid_w, 0, width)?;
        let max_pos = i64::try_from(pos_w.f_max()?)? + 1;
        let rope = Rope::at(cfg, &pos_w, max_pos, kind)?;
        let ctx = Context::new(&rope, Some(&mask));
        let x = embed_prompt(&input)?;
        let x = sweep(store, 0..n_layers, false, x, |i, h| model.layers[i].forward_cached(h, &ctx, Some(&mut cache.layers[i])))?;
        let (_, logits) = model.head(&x.f_narrow(1, width - 1, 1)?)?;
        sampling.pick(&logits.f_squeeze_dim(1)?, 0)?
    };
    let mut out: Vec<Vec<i64>> = vec![Vec::new(); b as usize];
    let mut done = vec![false; b as usize];
    let mut take = |next: &Tensor, out: &mut Vec<Vec<i64>>, done: &mut Vec<bool>| -> Result<bool> {
        let next_v = Vec::<i64>::try_from(next.f_to_device(Device::Cpu)?)?;
        for (i, &t) in next_v.iter().enumerate() {
            if !done[i] {
                out[i].push(t);
                done[i] = t == stop || !on_token(i, t);
            }
        }
        Ok(done.iter().all(|&d| d))
    };
    let finished = take(&first, &mut out, &mut done)?;
    stats.prefill_s = started.elapsed().as_secs_f64();
    if finished || max_new == 1 {
        stats.path = Some(path);
        return Ok(out);
    }

    let setup = Instant::now();
    // Slots for the prompt and every new token but the last (whose key nothing attends to), rounded
    // up so the mask's rows stay aligned for the fused attention kernels.
    let slots = (width + max_new as i64 + 15) / 16 * 16;
    let mut k_cache = Vec::with_capacity(n_layers);
    let mut v_cache = Vec::with_capacity(n_layers);
    for (i, layer) in cache.layers.iter_mut().enumerate() {
        let (k, v) = layer.take().ok_or_else(|| ModelError::Input(format!("the prefill left no cache for layer {i}")))?;
        for (src, dst) in [(k, &mut k_cache), (v, &mut v_cache)] {
            let full = Tensor::f_zeros([b, kvh, slots, d], (kind, device))?;
            full.f_narrow(2, 0, width)?.f_copy_(&src)?;
            dst.push(full);
        }
    }
    drop(cache);
    let key_valid = Tensor::f_zeros([b, slots], (Kind::Bool, device))?;
    key_valid.f_narrow(1, 0, width)?.f_copy_(&valid_w)?;
    let step = Step {
        ids: first.f_view([b, 1])?.f_detach_copy()?,
        positions: (pos_w.f_select(1, width - 1)? + 1).f_contiguous()?,
        slot: Tensor::f_from_slice(&[width])?.f_to_device(device)?,
        key_valid,
        next: first.f_detach_copy()?,
    };
    let table = Rope::new(cfg, positions_needed, kind, device)?;
    let weights_stay = store.streamed_bytes_per_pass() == 0 && !store.collective();
    let fused = if path == Decode::Fused && weights_stay { FusedStep::new(model)? } else { None };
    let fused = fused.as_ref();

    let mut run_step = |rng_step: u64| -> Result<()> {
        let x = model.embed(&step.ids)?;
        let rope = FusedStep::rope(fused, &table, &step.positions)?;
        let _ = step.key_valid.shallow_clone().f_index_fill_(1, &step.slot, 1)?;
        let mask = FusedStep::mask(fused, &step.key_valid, kind)?;
        let h = sweep(store, 0..n_layers, false, x, |i, h| step_layer(&model.layers[i], h, &rope, &mask, &step.slot, &k_cache[i], &v_cache[i], slots, fused.map(|f| (f, i))))?;
        let logits = match fused {
            Some(f) => f.head(model, &h)?,
            None => model.head(&h)?.1,
        };
        let next = sampling.pick(&logits.f_squeeze_dim(1)?, rng_step)?;
        step.next.shallow_clone().f_copy_(&next)?;
        step.ids.shallow_clone().f_copy_(&next.f_view([b, 1])?)?;
        let _ = step.positions.shallow_clone().f_add_scalar_(1)?;
        let _ = step.slot.shallow_clone().f_add_scalar_(1)?;
        Ok(())
    };

    // A graph replays the same ops on the same tensors: greedy only (sampling keys its noise by the
    // step on the host), and only over weights that stay put.
    let graph = match (path, device) {
        (Decode::Graph | Decode::Fused, Device::Cuda(ordinal)) if sampling == Sampling::Greedy && weights_stay => {
            let start = step.copy()?;
            let mut g = ogd_ops::graph::CudaGraph::new(ordinal)?;
            // Two eager warm-ups on the capture stream (they write slots width and width + 1, which
            // the first real steps overwrite before attending to them), then the capture.
            g.capture(2, || run_step(0).map_err(|e| ogd_ops::OpsError::Graph(format!("the decode step: {e}"))))?;
            step.restore(&start)?;
            Some(g)
        }
        _ => None,
    };
    stats.path = Some(if graph.is_some() { Decode::Graph } else { Decode::Static });
    stats.fused = fused.is_some();
    stats.slots = slots;
    stats.setup_s = setup.elapsed().as_secs_f64();

    let decode = Instant::now();
    let profiled = PROFILE_STEP.load(std::sync::atomic::Ordering::Relaxed);
    for rng_step in 1..max_new as u64 {
        let mut one = || -> Result<()> {
            match &graph {
                Some(g) => Ok(g.replay()?),
                None => run_step(rng_step),
            }
        };
        match device {
            // This step alone inside the CUDA profiler's range ([`profile_step`]), synchronised on both sides.
            Device::Cuda(ordinal) if profiled == rng_step => {
                tch::Cuda::synchronize(ordinal as i64);
                ogd_ops::cuda::Gpu::get(ordinal)?.profiled(|| -> Result<()> {
                    one()?;
                    tch::Cuda::synchronize(ordinal as i64);
                    Ok(())
                })?;
            }
            _ => one()?,
        }
        stats.steps += 1;
        if take(&step.next, &mut out, &mut done)? {
            break;
        }
    }
    stats.decode_s = decode.elapsed().as_secs_f64();
    Ok(out)
}

/// One layer for one new token per sample, over the static cache of that layer; with `fused` (a
/// [`FusedStep`] and the layer's index; the step then made `rope` and `mask` by it too), q, k and v
/// by one GEMM, the attention as it says.
#[allow(clippy::too_many_arguments)]
/// `span`: the caches' first columns attended (all of them: their width); the new key and value are
/// written at `slot`, which lies within it.
#[allow(clippy::too_many_arguments)]
pub(crate) fn step_layer(l: &DecoderLayer, x: &Tensor, rope: &Rope, mask: &Tensor, slot: &Tensor, k_cache: &Tensor, v_cache: &Tensor, span: i64, fused: Option<(&FusedStep, usize)>) -> Result<Tensor> {
    let a = &l.self_attn;
    let (b, d) = (x.size()[0], a.head_dim);
    let xn = match fused {
        Some((f, _)) => f.norm(&l.input_layernorm, x)?,
        None => l.input_layernorm.forward(x)?,
    };
    let qkv = fused.map(|(f, i)| f.layer(i));
    let q = match (fused, qkv) {
        (Some((f, _)), Some((w, bias))) => {
            // [B, heads + 2 kv heads, d]: q's heads, then k's, then v's; RoPE and the cache writes by
            // `ogd_ops::decode::rope_kv` (one kernel, or the roll form's ops).
            let y = f.linear(&xn.f_reshape([b, -1])?, w, bias.as_ref(), None)?.f_view([b, a.heads + 2 * a.kv_heads, d])?;
            let signed = rope.sin_signed.as_ref().ok_or_else(|| ModelError::Input("the fused step's RoPE without its signed sin".into()))?;
            let args = ogd_ops::decode::RopeKv { y: &y, cos: &rope.cos, sin_signed: signed, slot, k_cache, v_cache, heads: a.heads, kv_heads: a.kv_heads };
            ogd_ops::decode::rope_kv(&args, f.kernels.rope_kernel)?
        }
        _ => rope_and_write(a, &a.q_proj.forward(&xn)?, &a.k_proj.forward(&xn)?, &a.v_proj.forward(&xn)?, rope, slot, k_cache, v_cache)?,
    };
    let o = if span < k_cache.size()[2] { attend_cache(a, &q, &k_cache.f_narrow(2, 0, span)?, &v_cache.f_narrow(2, 0, span)?, mask, fused)? } else { attend_cache(a, &q, k_cache, v_cache, mask, fused)? };
    if qkv.is_none() {
        let h = x + a.o_proj.forward(&o)?;
        return Ok(&h + l.mlp.forward(&l.post_attention_layernorm.forward(&h)?)?);
    }
    // Fused: each residual added inside its projection's GEMM (o_proj's, down_proj's; neither has a
    // bias, and FusedStep holds both merged), one kernel fewer each.
    let rows = |t: &Tensor| -> Result<Tensor> { Ok(t.f_reshape([b, -1])?) };
    let f = fused.map(|(f, _)| f).ok_or_else(|| ModelError::Input("the fused step's residual GEMMs without the fused step".into()))?;
    let h = f.linear(&rows(&o)?, &a.o_proj.weight, None, Some(&rows(x)?))?.f_view([b, 1, -1])?;
    let m = rows(&f.norm(&l.post_attention_layernorm, &h)?)?;
    // SwiGLU as the model's MLPs run it (`nn::swiglu`: on CUDA one kernel, on libtorch's stream), so
    // the step and the plain loop round it alike.
    let (gate, up) = (&l.mlp.gate_proj, &l.mlp.up_proj);
    let act = crate::nn::swiglu(&f.linear(&m, &gate.weight, gate.bias.as_ref(), None)?, &f.linear(&m, &up.weight, up.bias.as_ref(), None)?)?;
    Ok(f.linear(&act, &l.mlp.down_proj.weight, None, Some(&rows(&h)?))?.f_view([b, 1, -1])?)
}

/// The step's q [B, heads, 1, d] from one token a row's projections (q, k, v: [B, 1, *] or [B, *]),
/// RoPE applied; the row's key and value written at the write column `slot` of the caches (the
/// unfused step's way, which `ogd_ops::decode::rope_kv` does in one kernel for the fused one).
#[allow(clippy::too_many_arguments)]
pub(crate) fn rope_and_write(a: &crate::qwen2::Attention, q: &Tensor, k: &Tensor, v: &Tensor, rope: &Rope, slot: &Tensor, k_cache: &Tensor, v_cache: &Tensor) -> Result<Tensor> {
    let (b, d) = (q.size()[0], a.head_dim);
    let split = |t: &Tensor, n: i64| -> Result<Tensor> { Ok(t.f_view([b, 1, n, d])?.f_transpose(1, 2)?) };
    let q = rope.apply(&split(q, a.heads)?)?;
    let k = rope.apply(&split(k, a.kv_heads)?)?;
    let _ = k_cache.shallow_clone().f_index_copy_(2, slot, &k)?;
    let _ = v_cache.shallow_clone().f_index_copy_(2, slot, &split(v, a.kv_heads)?)?;
    Ok(q)
}

/// One token a row attending over the caches' columns under `mask` ([`FusedStep::mask`]'s form for
/// `fused`): [B, 1, heads x d], by the split kernel, two GEMMs or SDPA as the step's settings say.
pub(crate) fn attend_cache(a: &crate::qwen2::Attention, q: &Tensor, k_cache: &Tensor, v_cache: &Tensor, mask: &Tensor, fused: Option<(&FusedStep, usize)>) -> Result<Tensor> {
    let (b, d) = (q.size()[0], a.head_dim);
    // Query heads h = j * g + r share kv head j: as g query rows of head j.
    let grouped = q.f_reshape([b, a.kv_heads, a.heads / a.kv_heads, d])?;
    let o = if fused.is_some_and(|(f, _)| f.kernels.attention.splits(b)) {
        let (kvh, g, slots) = (a.kv_heads, a.heads / a.kv_heads, k_cache.size()[2]);
        let flat = |t: &Tensor, rows: i64| -> Result<Tensor> { Ok(t.f_reshape([b * kvh, rows, d])?) };
        match ogd_ops::decode::attend_split(&flat(&grouped, g)?, &flat(k_cache, slots)?, &flat(v_cache, slots)?, mask)? {
            Some(o) => o,
            None => {
                // Said once where split was asked for: the bench's report names it, not this fallback.
                static FELL_BACK: std::sync::Once = std::sync::Once::new();
                if k_cache.device().is_cuda() && fused.is_some_and(|(f, _)| f.kernels.attention == DecodeAttention::Split) {
                    FELL_BACK.call_once(|| tracing::warn!(kind = ?k_cache.kind(), g, d, slots, "--decode-attention split does not apply here (it takes bf16, d 64 or 128, at most 8 query rows a kv head, 16,384 slots): attending by GEMMs"));
                }
                attend_by_gemms(&grouped, k_cache, v_cache, mask, fused.is_some_and(|(f, _)| f.kernels.softmax_kernel))?
            }
        }
    } else if fused.is_some_and(|(f, _)| f.attends_by_gemm()) {
        attend_by_gemms(&grouped, k_cache, v_cache, mask, fused.is_some_and(|(f, _)| f.kernels.softmax_kernel))?
    } else {
        Tensor::f_scaled_dot_product_attention(&grouped, k_cache, v_cache, Some(mask), 0.0, false, None, false)?
    }
    .f_reshape([b, 1, a.heads * d])?;
    Ok(o)
}

/// Attention of `q` [B, kv heads, group, d] over every slot of `k` and `v` [B, kv heads, slots, d]
/// under `mask` (additive, f32, [B x kv heads, group, slots]) by two batched GEMMs
/// ([`DecodeAttention::Gemm`]): the scores q k^T / sqrt(d) + mask in f32 (bf16 products accumulated
/// and written in f32 on CUDA, as the fused attention kernels keep them), a softmax in f32, its
/// probabilities rounded to the values' dtype for the second GEMM (as those kernels do); with
/// `softmax_kernel`, the softmax and the rounding to bf16 by one kernel where it applies.
fn attend_by_gemms(q: &Tensor, k: &Tensor, v: &Tensor, mask: &Tensor, softmax_kernel: bool) -> Result<Tensor> {
    let (b, kvh, g, d) = (q.size()[0], q.size()[1], q.size()[2], q.size()[3]);
    let slots = k.size()[2];
    let kind = v.kind();
    let q3 = q.f_reshape([b * kvh, g, d])?;
    let kt = k.f_view([b * kvh, slots, d])?.f_transpose(1, 2)?;
    let scale = 1.0 / (d as f64).sqrt();
    let scores = if q.device().is_cuda() && kind != Kind::Float {
        mask.f_baddbmm_dtype(&q3, &kt, Kind::Float, 1.0, scale)?
    } else {
        // libtorch has the mixed-precision baddbmm on CUDA only.
        mask.f_baddbmm(&q3.f_to_kind(Kind::Float)?, &kt.f_to_kind(Kind::Float)?, 1.0, scale)?
    };
    let fused = if softmax_kernel && kind == Kind::BFloat16 { ogd_ops::decode::softmax_rows_bf16(&scores)? } else { None };
    let p = match fused {
        Some(p) => p,
        None => scores.f_softmax(-1, Kind::Float)?.f_to_kind(kind)?,
    };
    Ok(p.f_bmm(&v.f_view([b * kvh, slots, d])?)?.f_view([b, kvh, g, d])?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::tiny_qwen2 as tiny;


    fn run(model: &mut Qwen2, path: Decode, prompts: &[Vec<i64>], max_new: usize, stop: i64, sampling: Sampling) -> Vec<Vec<i64>> {
        model.decode = path;
        tch::no_grad(|| model.generate(prompts, max_new, stop, sampling)).unwrap()
    }

    /// The static path gives the plain loop's tokens: greedy and seeded sampling, left-padded
    /// batches, a stop token, and one prompt alone as in a batch. (Graph runs as Static on the CPU.)
    #[test]
    fn static_decoding_equals_the_plain_loop() {
        for name in ["qwen2-tiny", "qwen2-tiny-tied"] {
            let mut model = tiny(name);
            let prompts = vec![vec![5, 9, 13, 2, 7, 30, 4], vec![11, 3], vec![8, 8, 1, 40]];
            let sampled = Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: Some(0.9), seed: 7 };
            for (sampling, stop) in [(Sampling::Greedy, -1), (Sampling::Greedy, 11), (sampled, -1)] {
                let plain = run(&mut model, Decode::Plain, &prompts, 20, stop, sampling);
                for path in [Decode::Static, Decode::Graph, Decode::Fused] {
                    assert_eq!(run(&mut model, path, &prompts, 20, stop, sampling), plain, "{name} {path} {sampling:?} stop {stop}");
                }
                // The fused step attending by libtorch's kernel (the process's switch; either gives these tokens).
                set_decode_kernels(DecodeKernels { attention: DecodeAttention::Sdpa, ..DecodeKernels::DEFAULT });
                let by_sdpa = run(&mut model, Decode::Fused, &prompts, 20, stop, sampling);
                set_decode_kernels(DecodeKernels::DEFAULT);
                assert_eq!(by_sdpa, plain, "{name} fused, libtorch's attention, {sampling:?} stop {stop}");
                assert_eq!(run(&mut model, Decode::Static, &prompts[1..2], 20, stop, sampling)[0].len(), run(&mut model, Decode::Plain, &prompts[1..2], 20, stop, sampling)[0].len());
            }
            assert!(run(&mut model, Decode::Plain, &prompts, 20, -1, Sampling::Greedy).iter().all(|t| t.len() == 20), "no stop: every sample runs to max_new");
            // One and two new tokens (the prefill alone; one step).
            for n in [1, 2] {
                assert_eq!(run(&mut model, Decode::Static, &prompts, n, -1, Sampling::Greedy), run(&mut model, Decode::Plain, &prompts, n, -1, Sampling::Greedy), "{name} max_new {n}");
            }
        }
    }

    /// The fused step's parts: its RoPE (a roll under the signed sin) is `Rope::apply` bit for bit; its
    /// layer step (one GEMM for q, k, v; the additive mask; the residuals in o's and down's GEMMs)
    /// writes the same keys and values and gives the same output as the op-by-op step within 1e-5;
    /// an unmerged adapter on v_proj or on down_proj turns fusion off.
    #[test]
    fn the_fused_step_equals_the_op_by_op_step() {
        let mut model = tiny("qwen2-tiny");
        let cfg = model.cfg.clone();
        let (b, slots, d, kvh) = (3i64, 16i64, cfg.head_dim(), cfg.kv_heads());
        let table = Rope::new(&cfg, slots, Kind::Float, Device::Cpu).unwrap();
        let fused = FusedStep::new(&model).unwrap().expect("merged weights fuse");
        let positions = Tensor::from_slice(&[4i64, 9, 2]);
        let (plain_rope, fused_rope) = (FusedStep::rope(None, &table, &positions).unwrap(), FusedStep::rope(Some(&fused), &table, &positions).unwrap());
        let x = ogd_ops::rng::normal(ogd_ops::rng::Key::new(3), &[b, 1, cfg.num_attention_heads, d], Kind::Float, Device::Cpu).unwrap();
        let rolled = fused_rope.apply_seq(&x).unwrap();
        assert!(plain_rope.sin_signed.is_none(), "the graph path's step indexes no signed sin");
        assert!(rolled.equal(&plain_rope.apply(&x.transpose(1, 2)).unwrap().transpose(1, 2)), "the roll under the signed sin is rotate_half");

        let key_valid = Tensor::zeros([b, slots], (Kind::Bool, Device::Cpu));
        let _ = key_valid.narrow(1, 0, 6).fill_(1);
        let slot = Tensor::from_slice(&[6i64]);
        let _ = key_valid.shallow_clone().index_fill_(1, &slot, 1);
        let h = ogd_ops::rng::normal(ogd_ops::rng::Key::new(4), &[b, 1, cfg.hidden_size], Kind::Float, Device::Cpu).unwrap();
        let caches = || (0..2).map(|i| ogd_ops::rng::normal(ogd_ops::rng::Key::new(10 + i), &[b, kvh, slots, d], Kind::Float, Device::Cpu).unwrap()).collect::<Vec<_>>();
        let plain_kv = caches();
        let layer = &model.layers[0];
        let plain = tch::no_grad(|| step_layer(layer, &h, &plain_rope, &FusedStep::mask(None, &key_valid, Kind::Float).unwrap(), &slot, &plain_kv[0], &plain_kv[1], slots, None)).unwrap();
        let gap = |a: &Tensor, b: &Tensor| f64::try_from((a - b).abs().max()).unwrap();
        // Each way of attending: libtorch's kernel and the two GEMMs.
        let mut fused = fused;
        for (attention, norm_kernel) in [(DecodeAttention::Sdpa, false), (DecodeAttention::Gemm, false), (DecodeAttention::Gemm, true), (DecodeAttention::Split, true), (DecodeAttention::Auto, true)] {
            fused.kernels = DecodeKernels { attention, norm_kernel, rope_kernel: true, gemv: attention == DecodeAttention::Split, softmax_kernel: true };
            let fused_kv = caches();
            let mask = FusedStep::mask(Some(&fused), &key_valid, Kind::Float).unwrap();
            assert_eq!((mask.kind(), f64::try_from(mask.max()).unwrap()), (Kind::Float, 0.0), "{attention:?}: an additive mask");
            let scores_layout = vec![b * kvh, cfg.num_attention_heads / kvh, slots];
            assert_eq!(mask.size() == scores_layout, attention != DecodeAttention::Sdpa, "{attention:?}: the mask's layout {:?}", mask.size());
            let out = tch::no_grad(|| step_layer(layer, &h, &fused_rope, &mask, &slot, &fused_kv[0], &fused_kv[1], slots, Some((&fused, 0)))).unwrap();
            assert!(gap(&out, &plain) < 1e-5, "{attention:?}: output {:.1e}", gap(&out, &plain));
            for (what, p, f) in [("keys", &plain_kv[0], &fused_kv[0]), ("values", &plain_kv[1], &fused_kv[1])] {
                assert!(gap(p, f) < 1e-5, "{attention:?}: {what} {:.1e}", gap(p, f));
            }
        }
        assert!(gap(&plain_kv[0].narrow(2, 6, 1), &caches()[0].narrow(2, 6, 1)) > 1e-3, "the step wrote its keys");

        let adapt = |module: &str| -> Qwen2 {
            let mut m = tiny("qwen2-tiny");
            crate::lora::apply(&mut m, &crate::lora::LoraConfig { r: 2, lora_alpha: 4.0, lora_dropout: 0.0, use_rslora: false, target_modules: crate::lora::Targets::Regex(format!(".*{module}")) }, 1).unwrap();
            m
        };
        assert!(FusedStep::new(&adapt("down_proj")).unwrap().is_none(), "an unmerged adapter on down_proj");
        let mut merged = adapt("down_proj");
        crate::lora::merge(&mut merged, true).unwrap();
        assert!(FusedStep::new(&merged).unwrap().is_some(), "the same adapter merged");
        model = adapt("v_proj");
        assert!(FusedStep::new(&model).unwrap().is_none(), "an unmerged adapter on v_proj");
        let mut stats = DecodeStats::default();
        let prompts = vec![vec![5, 9, 13]];
        let out = tch::no_grad(|| generate(&model, Decode::Fused, &mut crate::layer_loop::Resident, &prompts, 6, -1, Sampling::Greedy, &|ids| model.embed(ids), &mut |_, _| true, Some(&mut stats))).unwrap();
        assert!(!stats.fused);
        assert_eq!(out, run(&mut model, Decode::Plain, &prompts, 6, -1, Sampling::Greedy));
    }

    /// A logit bias keeps every path to the ids it allows (what `ogd bench serve` gives its random model).
    #[test]
    fn a_logit_bias_keeps_generation_to_its_ids() {
        let mut model = tiny("qwen2-tiny");
        let v = model.cfg.vocab_size;
        let bias = Tensor::full([v], f64::NEG_INFINITY, (Kind::Float, Device::Cpu));
        let _ = bias.shallow_clone().index_fill_(0, &Tensor::from_slice(&[3i64, 7, 11]), 0.0);
        model.logit_bias = Some(bias);
        let prompts = vec![vec![5, 9, 13, 2], vec![8, 1]];
        let plain = run(&mut model, Decode::Plain, &prompts, 10, -1, Sampling::Greedy);
        assert!(plain.iter().flatten().all(|t| [3, 7, 11].contains(t)), "{plain:?}");
        for path in [Decode::Static, Decode::Fused] {
            assert_eq!(run(&mut model, path, &prompts, 10, -1, Sampling::Greedy), plain, "{path}");
        }
    }

    /// The fast path reports what ran and where the time went; streaming can end a sample early.
    #[test]
    fn stats_and_streaming() {
        let mut model = tiny("qwen2-tiny");
        model.decode = Decode::Graph;
        let prompts = vec![vec![5, 9, 13], vec![11, 3, 2, 2, 9]];
        let mut stats = DecodeStats::default();
        let mut seen = vec![0usize; 2];
        let out = tch::no_grad(|| {
            generate(&model, Decode::Graph, &mut crate::layer_loop::Resident, &prompts, 12, -1, Sampling::Greedy, &|ids| model.embed(ids), &mut |i, _| {
                seen[i] += 1;
                !(i == 0 && seen[0] == 3)
            }, Some(&mut stats))
        })
        .unwrap();
        assert_eq!(stats.path, Some(Decode::Static), "no graphs on the CPU");
        assert_eq!((out[0].len(), out[1].len()), (3, 12));
        assert_eq!(stats.steps, 11);
        assert_eq!(stats.slots, 32, "5 + 12 rounded up to 16");
        assert!(stats.prefill_s > 0.0 && stats.decode_s > 0.0);
        model.decode = Decode::Plain;
        let plain = tch::no_grad(|| model.generate(&prompts, 12, -1, Sampling::Greedy)).unwrap();
        assert_eq!(out[0], plain[0][..3].to_vec());
        assert_eq!(out[1], plain[1]);
        // The plain loop is timed the same way, by its tokens.
        let mut plain_stats = DecodeStats::default();
        let again = tch::no_grad(|| generate(&model, Decode::Plain, &mut crate::layer_loop::Resident, &prompts, 12, -1, Sampling::Greedy, &|ids| model.embed(ids), &mut |_, _| true, Some(&mut plain_stats))).unwrap();
        assert_eq!(again, plain);
        assert_eq!((plain_stats.path, plain_stats.steps), (Some(Decode::Plain), 11));
        assert!(plain_stats.prefill_s > 0.0 && plain_stats.decode_s > 0.0, "{plain_stats:?}");
        assert_eq!("graph".parse::<Decode>().unwrap(), Decode::Graph);
        assert!("fast".parse::<Decode>().unwrap_err().contains("plain, static, graph or fused"));
    }
}
