//! The Qwen2 decoder (the LLM of InternVL3), keys as Hugging Face's `Qwen2ForCausalLM`:
//! `model.embed_tokens`, `model.layers.{i}.{input_layernorm, self_attn.{q,k,v,o}_proj,
//! post_attention_layernorm, mlp.{gate,up,down}_proj}`, `model.norm`, `lm_head` (absent when tied).
//!
//! The forward pass is split where the parallel layer loop needs it: [`Qwen2::embed`], one
//! [`DecoderLayer::forward`] per layer with the shared [`Rope`] tables, then [`Qwen2::head`].

use std::path::Path;

use ogd_checkpoints::weights::{Init, Weights};
use serde::Deserialize;
use tch::{Device, Kind, Tensor};

use crate::nn::{Linear, RmsNorm};
use crate::{ModelError, Result};

/// RoPE settings as transformers 4.5x (`rope_theta`, `rope_scaling`) or 5.x (`rope_parameters`) write them.
#[derive(Debug, Clone, Default, Deserialize, PartialEq)]
pub struct RopeParameters {
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default, alias = "type")]
    pub rope_type: Option<String>,
    #[serde(default)]
    pub factor: Option<f64>,
}

/// The LLM part of a config.json (`llm_config` / `text_config` in InternVL, the whole file for Qwen2).
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct Qwen2Config {
    pub vocab_size: i64,
    pub hidden_size: i64,
    pub intermediate_size: i64,
    pub num_hidden_layers: i64,
    pub num_attention_heads: i64,
    #[serde(default)]
    pub num_key_value_heads: Option<i64>,
    #[serde(default)]
    pub head_dim: Option<i64>,
    #[serde(default = "default_eps")]
    pub rms_norm_eps: f64,
    #[serde(default)]
    pub rope_theta: Option<f64>,
    #[serde(default)]
    pub rope_scaling: Option<RopeParameters>,
    #[serde(default)]
    pub rope_parameters: Option<RopeParameters>,
    #[serde(default = "default_max_pos")]
    pub max_position_embeddings: i64,
    #[serde(default)]
    pub tie_word_embeddings: bool,
}

fn default_eps() -> f64 {
    1e-6
}

fn default_max_pos() -> i64 {
    32768
}

impl Qwen2Config {
    pub fn from_file(path: &Path) -> Result<Qwen2Config> {
        let text = std::fs::read_to_string(path).map_err(|e| ModelError::Config { path: path.into(), message: e.to_string() })?;
        serde_json::from_str(&text).map_err(|e| ModelError::Config { path: path.into(), message: format!("not a Qwen2 config: {e}") })
    }

    pub fn kv_heads(&self) -> i64 {
        self.num_key_value_heads.unwrap_or(self.num_attention_heads)
    }

    pub fn head_dim(&self) -> i64 {
        self.head_dim.unwrap_or(self.hidden_size / self.num_attention_heads)
    }

    /// θ from either layout (10000 when neither gives it, transformers' default).
    pub fn theta(&self) -> f64 {
        self.rope_parameters.as_ref().and_then(|r| r.rope_theta).or(self.rope_theta).unwrap_or(10_000.0)
    }

    /// The dynamic-NTK factor, when RoPE scaling is `dynamic`.
    pub fn dynamic_ntk(&self) -> Option<f64> {
        [self.rope_parameters.as_ref(), self.rope_scaling.as_ref()]
            .into_iter()
            .flatten()
            .find(|r| r.rope_type.as_deref() == Some("dynamic"))
            .and_then(|r| r.factor)
    }
}

/// cos and sin tables for the positions of a forward pass.
pub struct Rope {
    /// [S, d] for positions 0..S, or [B, 1, S, d] for per-sample positions (left-padded batches).
    pub cos: Tensor,
    pub sin: Tensor,
    /// `sin` with its first half negated (rotate_half's sign folded in), for [`Rope::apply_seq`]'s
    /// roll; None where a caller builds a table without it.
    pub sin_signed: Option<Tensor>,
}

impl Rope {
    /// Positions 0..seq_len.
    pub fn new(cfg: &Qwen2Config, seq_len: i64, kind: Kind, device: Device) -> Result<Rope> {
        let pos = Tensor::f_arange(seq_len, (Kind::Float, device))?;
        Self::at(cfg, &pos, seq_len, kind)
    }

    /// As transformers computes them: inv_freq = 1 / θ^(2k/d) in f32, freqs = pos ⊗ inv_freq, emb =
    /// cat(freqs, freqs), cast to `kind` last. Dynamic NTK raises θ only when `seq_len` (the largest
    /// position + 1) exceeds max_position_embeddings. `positions`: [S] or [B, S].
    pub fn at(cfg: &Qwen2Config, positions: &Tensor, seq_len: i64, kind: Kind) -> Result<Rope> {
        let d = cfg.head_dim();
        let mut theta = cfg.theta();
        if let Some(f) = cfg.dynamic_ntk() {
            let max = cfg.max_position_embeddings as f64;
            if seq_len as f64 > max {
                theta *= (f * seq_len as f64 / max - (f - 1.0)).powf(d as f64 / (d as f64 - 2.0));
            }
        }
        let device = positions.device();
        let exponent = Tensor::f_arange_start_step(0, d, 2, (Kind::Int64, device))?.f_to_kind(Kind::Float)? / d as f64;
        let inv_freq = Tensor::f_pow_scalar(theta, &exponent)?.f_reciprocal()?;
        // pos x inv_freq (one product per element, as transformers' k=1 matmul).
        let freqs = positions.f_to_kind(Kind::Float)?.f_unsqueeze(-1)? * inv_freq;
        let emb = Tensor::f_cat(&[&freqs, &freqs], -1)?;
        let (mut cos, mut sin) = (emb.f_cos()?.f_to_kind(kind)?, emb.f_sin()?.f_to_kind(kind)?);
        let mut signed = Tensor::f_cat(&[&sin.f_narrow(-1, 0, d / 2)?.f_neg()?, &sin.f_narrow(-1, d / 2, d / 2)?], -1)?;
        if positions.dim() == 2 {
            cos = cos.f_unsqueeze(1)?;
            sin = sin.f_unsqueeze(1)?;
            signed = signed.f_unsqueeze(1)?;
        }
        Ok(Rope { cos, sin, sin_signed: Some(signed) })
    }

    /// x [B, heads, S, d] rotated: x cos + rotate_half(x) sin, rotate_half([a, b]) = [-b, a].
    pub(crate) fn apply(&self, x: &Tensor) -> Result<Tensor> {
        let d = x.size()[3];
        let (a, b) = (x.f_narrow(-1, 0, d / 2)?, x.f_narrow(-1, d / 2, d / 2)?);
        let rotated = Tensor::f_cat(&[&b.f_neg()?, &a], -1)?;
        Ok(x * &self.cos + rotated * &self.sin)
    }

    /// [`Rope::apply`] on the projections' own layout, x [B, S, heads, d] (contiguous, before the
    /// transpose for attention): `x cos + roll(x, d/2) sin'`, sin' = [`Rope::sin_signed`]. The same
    /// products and sum (negating a factor is exact), so the same values and gradients bit for bit, in
    /// four kernels each way where rotate_half's narrow / neg / cat take about five forward and ten
    /// backward.
    pub(crate) fn apply_seq(&self, x: &Tensor) -> Result<Tensor> {
        let d = x.size()[3];
        let signed = self.sin_signed.as_ref().ok_or_else(|| ModelError::Input("a RoPE table without its signed sin".into()))?;
        // Without a gradient to keep (inference: prefill, the decoder's prediction), one kernel on CUDA
        // with these very roundings (`nn::set_fused_rope_seq`).
        if crate::nn::fused_rope_seq_on(x.device()) {
            if let Some(y) = ogd_ops::rope::apply_seq(x, &self.cos, signed)? {
                return Ok(y);
            }
        }
        // With one (the training steps), one autograd node of a kernel each way, the same bits
        // (`nn::set_fused_rope_grad`).
        if x.requires_grad() && crate::nn::fused_rope_grad_on(x.device()) && x.size()[3] % 2 == 0 {
            return Ok(ogd_ops::rope::apply_seq_grad(x, &self.cos, signed, false)?);
        }
        // [S, d] -> [S, 1, d]; [B, 1, S, d] -> [B, S, 1, d]: broadcast over the heads.
        let seq = |t: &Tensor| -> Result<Tensor> { Ok(if t.dim() == 2 { t.f_unsqueeze(1)? } else { t.f_transpose(1, 2)? }) };
        Ok(x * seq(&self.cos)? + x.f_roll([d / 2].as_slice(), [-1i64].as_slice())? * seq(signed)?)
    }
}

static ROPE_BY_ROLL: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Whether attention rotates q and k by [`Rope::apply_seq`]'s roll (the default) or by
/// [`Rope::apply`]'s rotate_half (`--rope-rotate-half` of the benches: the same bits, more kernels).
pub fn set_rope_by_roll(on: bool) {
    ROPE_BY_ROLL.store(on, std::sync::atomic::Ordering::Relaxed);
}

static PACKED_VARLEN: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(true);

/// Whether sequences packed into one row ([`Context::packed`]) attend in one variable-length
/// FlashAttention launch where it applies (the default: CUDA, bf16 or f16, no gradient) or by one
/// attention call each (`false`: the comparison; the only way elsewhere).
pub fn set_packed_varlen(on: bool) {
    PACKED_VARLEN.store(on, std::sync::atomic::Ordering::Relaxed);
}

/// Keys and values of the positions seen so far, per layer ([B, kv heads, T, d] each). Kept outside
/// the modules, so a forward needs no `&mut` model.
#[derive(Default)]
pub struct KvCache {
    pub layers: Vec<Option<(Tensor, Tensor)>>,
}

/// What a cached forward attends to: the cache, and a mask [B, 1, S, T] (true = attend), or causal.
pub struct Context<'a> {
    pub rope: &'a Rope,
    pub mask: Option<&'a Tensor>,
    /// Several sequences packed into one row (x [1, T], T their lengths' sum, no cache before them):
    /// each attends causally within itself. Prompts of mixed lengths prefilled together without the
    /// left padding (and the masked attention) a batch of them would take.
    pub packed: Option<&'a [i64]>,
    /// With `packed`: each sequence's keys (and values) gathered from the packed tokens' own, a
    /// prefix several prompts share prefilled once as a sequence of its own ([`SharedKeys`]).
    pub shared: Option<&'a SharedKeys>,
}

/// The keys of packed sequences whose prompts begin with a prefix prefilled once (a sequence of
/// its own in the packing, or keys the cache holds before the packed tokens): sequence i attends to
/// `lengths[i]` keys, those at `index`'s next `lengths[i]` entries (the prefix's, then its own), its
/// queries their last.
pub struct SharedKeys {
    /// [Σ lengths] int64 positions in the cache's keys followed by the packed row's.
    pub index: Tensor,
    pub lengths: Vec<i64>,
}

impl<'a> Context<'a> {
    /// Causal attention, or attention under `mask`, after what the cache holds.
    pub fn new(rope: &'a Rope, mask: Option<&'a Tensor>) -> Context<'a> {
        Context { rope, mask, packed: None, shared: None }
    }
}

pub struct Attention {
    pub q_proj: Linear,
    pub k_proj: Linear,
    pub v_proj: Linear,
    pub o_proj: Linear,
    pub(crate) heads: i64,
    pub(crate) kv_heads: i64,
    pub(crate) head_dim: i64,
}

impl Attention {
    fn new(w: &Weights, cfg: &Qwen2Config) -> Result<Attention> {
        let (h, d, nh, nkv) = (cfg.hidden_size, cfg.head_dim(), cfg.num_attention_heads, cfg.kv_heads());
        Ok(Attention {
            q_proj: Linear::new(&w.pp("q_proj"), h, nh * d, true)?,
            k_proj: Linear::new(&w.pp("k_proj"), h, nkv * d, true)?,
            v_proj: Linear::new(&w.pp("v_proj"), h, nkv * d, true)?,
            o_proj: Linear::new(&w.pp("o_proj"), nh * d, h, false)?,
            heads: nh,
            kv_heads: nkv,
            head_dim: d,
        })
    }

    /// Self-attention of x [B, S, H] through scaled_dot_product_attention (fused kernels on CUDA):
    /// causal without a mask; with `cache`, the new keys and values are appended to it first.
    fn forward(&self, x: &Tensor, ctx: &Context, cache: Option<&mut Option<(Tensor, Tensor)>>) -> Result<Tensor> {
        let (b, s) = (x.size()[0], x.size()[1]);
        let a = self.attend(&self.q_proj.forward(x)?, &self.k_proj.forward(x)?, &self.v_proj.forward(x)?, b, s, ctx, cache)?;
        self.o_proj.forward(&a)
    }

    /// [`Attention::forward`] from the projections q, k, v of S tokens a row (B rows; any layout of
    /// B x S rows of features) up to o_proj: [B, S, heads x d].
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn attend(&self, q: &Tensor, k: &Tensor, v: &Tensor, b: i64, s: i64, ctx: &Context, cache: Option<&mut Option<(Tensor, Tensor)>>) -> Result<Tensor> {
        // RoPE on the projections' [B, S, heads, d] layout (contiguous: one roll, no copy), then the
        // transpose attention takes; or rotate_half after it ([`set_rope_by_roll`]: the comparison).
        let heads = |t: Tensor, n: i64| -> Result<Tensor> { Ok(t.f_view([b, s, n, self.head_dim])?) };
        let rotate = |t: Tensor| -> Result<Tensor> {
            if ROPE_BY_ROLL.load(std::sync::atomic::Ordering::Relaxed) {
                Ok(ctx.rope.apply_seq(&t)?.f_transpose(1, 2)?)
            } else {
                ctx.rope.apply(&t.f_transpose(1, 2)?)
            }
        };
        let q = rotate(heads(q.shallow_clone(), self.heads)?)?;
        let mut k = rotate(heads(k.shallow_clone(), self.kv_heads)?)?;
        let mut v = heads(v.shallow_clone(), self.kv_heads)?.f_transpose(1, 2)?;
        let before = cache.as_ref().and_then(|c| c.as_ref()).map(|(pk, pv)| (pk.shallow_clone(), pv.shallow_clone()));
        if let Some((pk, pv)) = before {
            k = Tensor::f_cat(&[&pk, &k], 2)?;
            v = Tensor::f_cat(&[&pv, &v], 2)?;
        }
        // Packed with shared keys: the cache's keys (a held prefix) and the packed tokens', gathered
        // into each sequence's own, a token's heads at a time in the projections' [1, T, kv, d]
        // layout (rows, not strided columns; the transpose back is a view the kernel takes as is).
        if let (Some(shared), Some(_)) = (ctx.shared, ctx.packed) {
            k = k.f_transpose(1, 2)?.f_index_select(1, &shared.index)?.f_transpose(1, 2)?;
            v = v.f_transpose(1, 2)?.f_index_select(1, &shared.index)?.f_transpose(1, 2)?;
        }
        if let Some(cache) = cache {
            *cache = Some((k.shallow_clone(), v.shallow_clone()));
        }
        let gqa = self.kv_heads != self.heads;
        let a = match ctx.packed {
            Some(lengths) => {
                let total: i64 = lengths.iter().sum();
                let k_lengths = ctx.shared.map_or(lengths, |sh| sh.lengths.as_slice());
                let keys: i64 = k_lengths.iter().sum();
                if b != 1 || total != s || k.size()[2] != keys || k_lengths.len() != lengths.len() || lengths.iter().zip(k_lengths).any(|(&l, &lk)| l < 1 || lk < l) {
                    return Err(crate::ModelError::Input(format!("packed sequences of lengths {lengths:?} (keys {k_lengths:?}) over {b} rows of {s} tokens (and {} keys): expected one row of exactly their tokens, none cached before", k.size()[2])));
                }
                // [total, heads, d] views of the rotated projections (their own layout before the
                // transposes above) for the one-launch kernel.
                let flat = |t: &Tensor| -> Result<Tensor> { Ok(t.f_transpose(1, 2)?.f_squeeze_dim(0)?) };
                if PACKED_VARLEN.load(std::sync::atomic::Ordering::Relaxed) {
                    if let Some(o) = ogd_ops::kernels::flash_varlen_kv(&flat(&q)?, &flat(&k)?, &flat(&v)?, lengths, k_lengths)? {
                        return Ok(o.f_reshape([b, s, self.heads * self.head_dim])?);
                    }
                }
                let mut parts = Vec::with_capacity(lengths.len());
                let (mut at, mut key_at) = (0, 0);
                for (&l, &lk) in lengths.iter().zip(k_lengths) {
                    let (pq, pk, pv) = (q.f_narrow(2, at, l)?, k.f_narrow(2, key_at, lk)?, v.f_narrow(2, key_at, lk)?);
                    parts.push(if lk == l {
                        Tensor::f_scaled_dot_product_attention(&pq, &pk, &pv, None::<&Tensor>, 0.0, true, None, gqa)?
                    } else {
                        // Queries are the last l of lk tokens: query i sees keys up to lk - l + i.
                        let device = q.device();
                        let rows = Tensor::f_arange(l, (Kind::Int64, device))?.f_add_scalar(lk - l)?.f_unsqueeze(1)?;
                        let mask = Tensor::f_arange(lk, (Kind::Int64, device))?.f_unsqueeze(0)?.f_le_tensor(&rows)?;
                        Tensor::f_scaled_dot_product_attention(&pq, &pk, &pv, Some(&mask), 0.0, false, None, gqa)?
                    });
                    at += l;
                    key_at += lk;
                }
                Tensor::f_cat(&parts, 2)?
            }
            None => Tensor::f_scaled_dot_product_attention(&q, &k, &v, ctx.mask, 0.0, ctx.mask.is_none(), None, gqa)?,
        };
        Ok(a.f_transpose(1, 2)?.f_reshape([b, s, self.heads * self.head_dim])?)
    }
}

pub struct Mlp {
    pub gate_proj: Linear,
    pub up_proj: Linear,
    pub down_proj: Linear,
}

impl Mlp {
    fn new(w: &Weights, cfg: &Qwen2Config) -> Result<Mlp> {
        let (h, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(Mlp { gate_proj: Linear::new(&w.pp("gate_proj"), h, i, false)?, up_proj: Linear::new(&w.pp("up_proj"), h, i, false)?, down_proj: Linear::new(&w.pp("down_proj"), i, h, false)? })
    }

    pub(crate) fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.down_proj.forward(&crate::nn::swiglu(&self.gate_proj.forward(x)?, &self.up_proj.forward(x)?)?)
    }
}

pub struct DecoderLayer {
    pub input_layernorm: RmsNorm,
    pub self_attn: Attention,
    pub post_attention_layernorm: RmsNorm,
    pub mlp: Mlp,
}

impl DecoderLayer {
    pub fn new(w: &Weights, cfg: &Qwen2Config) -> Result<DecoderLayer> {
        Ok(DecoderLayer {
            input_layernorm: RmsNorm::new(&w.pp("input_layernorm"), cfg.hidden_size, cfg.rms_norm_eps)?,
            self_attn: Attention::new(&w.pp("self_attn"), cfg)?,
            post_attention_layernorm: RmsNorm::new(&w.pp("post_attention_layernorm"), cfg.hidden_size, cfg.rms_norm_eps)?,
            mlp: Mlp::new(&w.pp("mlp"), cfg)?,
        })
    }

    /// The frozen weights (norms, linear weights and biases) by name under the layer, as handles
    /// sharing this layer's tensors.
    pub fn weights(&self) -> Vec<(String, Tensor)> {
        let a = &self.self_attn;
        let m = &self.mlp;
        let mut out = vec![
            ("input_layernorm.weight".to_string(), self.input_layernorm.weight.shallow_clone()),
            ("post_attention_layernorm.weight".to_string(), self.post_attention_layernorm.weight.shallow_clone()),
        ];
        let linears = [("self_attn.q_proj", &a.q_proj), ("self_attn.k_proj", &a.k_proj), ("self_attn.v_proj", &a.v_proj), ("self_attn.o_proj", &a.o_proj), ("mlp.gate_proj", &m.gate_proj), ("mlp.up_proj", &m.up_proj), ("mlp.down_proj", &m.down_proj)];
        for (name, l) in linears {
            out.push((format!("{name}.weight"), l.weight.shallow_clone()));
            if let Some(b) = &l.bias {
                out.push((format!("{name}.bias"), b.shallow_clone()));
            }
        }
        out
    }

    /// x [B, S, H] -> [B, S, H].
    pub fn forward(&self, x: &Tensor, rope: &Rope) -> Result<Tensor> {
        self.forward_cached(x, &Context::new(rope, None), None)
    }

    /// The same, reading and extending this layer's `cache`.
    pub fn forward_cached(&self, x: &Tensor, ctx: &Context, cache: Option<&mut Option<(Tensor, Tensor)>>) -> Result<Tensor> {
        use ogd_ops::phases::phase;
        let a = self.input_layernorm.forward(x)?;
        let h = x + phase("attention", || self.self_attn.forward(&a, ctx, cache))?;
        let m = self.post_attention_layernorm.forward(&h)?;
        Ok(&h + phase("mlp", || self.mlp.forward(&m))?)
    }
}

/// How a decoder generates.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Decode {
    /// The plain KV-cache loop.
    #[default]
    Plain,
    /// The preallocated cache and the fixed-shape step, launched op by op.
    Static,
    /// The same step captured as a CUDA graph and replayed per token (CUDA, greedy; otherwise
    /// [`Decode::Static`]).
    Graph,
    /// [`Decode::Graph`] with fewer, larger kernels in the step (`crate::decode::FusedStep`): q, k
    /// and v projected by one GEMM, RoPE over q and k in one pass, the key mask made additive once a
    /// step instead of by every layer, the residuals added in o's and down's GEMMs. Unfused where the
    /// weights move or carry unmerged adapters.
    Fused,
}

impl Decode {
    pub const ALL: [Decode; 4] = [Decode::Plain, Decode::Static, Decode::Graph, Decode::Fused];

    pub fn name(self) -> &'static str {
        match self {
            Decode::Plain => "plain",
            Decode::Static => "static",
            Decode::Graph => "graph",
            Decode::Fused => "fused",
        }
    }
}

impl std::fmt::Display for Decode {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl std::str::FromStr for Decode {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Decode, String> {
        Decode::ALL.into_iter().find(|d| d.name() == s).ok_or_else(|| format!("unknown decode path {s:?}: expected plain, static, graph or fused"))
    }
}


pub struct Qwen2 {
    pub cfg: Qwen2Config,
    /// [V, H]
    pub embed_tokens: Tensor,
    pub layers: Vec<DecoderLayer>,
    pub norm: RmsNorm,
    /// [V, H]; None when tied to `embed_tokens`.
    pub lm_head: Option<Tensor>,
    /// How [`Self::generate_streaming`] decodes (the plain loop unless set).
    pub decode: Decode,
    /// Added to every row of logits by [`Self::head`] ([V], the logits' kind; -inf: never chosen), as
    /// OpenAI's `logit_bias`. `ogd bench serve` keeps its random 8B student to the ids the 400-token
    /// fixture tokenizer writes as text (else most of its tokens would decode to nothing, and a stream's
    /// first text would come hundreds of tokens after its first token). None: the logits as they are.
    pub logit_bias: Option<Tensor>,
}

impl Qwen2 {
    /// `w` points at the `Qwen2ForCausalLM` root (keys `model.*` and `lm_head.weight`).
    pub fn new(w: &Weights, cfg: &Qwen2Config) -> Result<Qwen2> {
        let m = w.pp("model");
        let (v, h) = (cfg.vocab_size, cfg.hidden_size);
        let embed_tokens = m.pp("embed_tokens").get("weight", &[v, h], Init::Normal)?;
        let layers = (0..cfg.num_hidden_layers).map(|i| DecoderLayer::new(&m.pp("layers").pp(i), cfg)).collect::<Result<Vec<_>>>()?;
        let norm = RmsNorm::new(&m.pp("norm"), h, cfg.rms_norm_eps)?;
        let lm_head = if cfg.tie_word_embeddings { None } else { Some(w.pp("lm_head").get("weight", &[v, h], Init::Normal)?) };
        Ok(Qwen2 { cfg: cfg.clone(), embed_tokens, layers, norm, lm_head, decode: Decode::Plain, logit_bias: None })
    }

    /// Token embeddings [B, S, H] of input_ids [B, S].
    pub fn embed(&self, input_ids: &Tensor) -> Result<Tensor> {
        Ok(Tensor::f_embedding(&self.embed_tokens, input_ids, -1, false, false)?)
    }

    /// Final norm and logits: (last_hidden_state, logits [B, S, V]).
    pub fn head(&self, h: &Tensor) -> Result<(Tensor, Tensor)> {
        self.head_by(h, |n, w| Ok(n.f_linear::<Tensor>(w, None)?))
    }

    /// [`Qwen2::head`] with the projection onto the vocabulary by `project(normed h, weight [vocab,
    /// hidden])` (the fused decode step's matrix-vector kernel): the final norm, the tied or own
    /// weight and the logit bias as the head has them.
    pub(crate) fn head_by(&self, h: &Tensor, project: impl FnOnce(&Tensor, &Tensor) -> Result<Tensor>) -> Result<(Tensor, Tensor)> {
        let h = self.norm.forward(h)?;
        let logits = project(&h, self.lm_head.as_ref().unwrap_or(&self.embed_tokens))?;
        match &self.logit_bias {
            Some(bias) => Ok((h, logits + bias)),
            None => Ok((h, logits)),
        }
    }

    /// All decoder layers over embeddings [B, S, H], as one graph (no final norm).
    pub fn body(&self, embeds: &Tensor) -> Result<Tensor> {
        crate::layer_loop::run(self, &mut crate::layer_loop::Resident, embeds)
    }

    /// The whole decoder over embeddings [B, S, H].
    pub fn forward_embeds(&self, embeds: &Tensor) -> Result<(Tensor, Tensor)> {
        self.head(&self.body(embeds)?)
    }

    pub fn forward(&self, input_ids: &Tensor) -> Result<(Tensor, Tensor)> {
        self.forward_embeds(&self.embed(input_ids)?)
    }

    /// The plain KV-cache loop: every layer's cache grows by concatenation, and the mask and the RoPE
    /// tables are built anew at every token ([`crate::decode`] is the fast path, held to this one).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn generate_plain(
        &self,
        store: &mut dyn crate::layer_loop::LayerStore,
        prompts: &[Vec<i64>],
        max_new: usize,
        stop: i64,
        sampling: Sampling,
        embed_prompt: &dyn Fn(&Tensor) -> Result<Tensor>,
        on_token: &mut dyn FnMut(usize, i64) -> bool,
    ) -> Result<Vec<Vec<i64>>> {
        let b = prompts.len() as i64;
        let device = self.embed_tokens.device();
        let LeftPadded { mut input, mut key_valid, mut positions } = LeftPadded::new(prompts, device)?;
        let mut cache = KvCache { layers: (0..self.layers.len()).map(|_| None).collect() };
        let mut out: Vec<Vec<i64>> = vec![Vec::new(); b as usize];
        let mut done = vec![false; b as usize];
        let mut past = 0i64;
        for rng_step in 0..max_new as u64 {
            let s = input.size()[1];
            let total = past + s;
            let mask = attention_mask(&key_valid, past, s)?;
            let max_pos = i64::try_from(positions.f_max()?)? + 1;
            let rope = Rope::at(&self.cfg, &positions, max_pos, self.embed_tokens.kind())?;
            let ctx = Context::new(&rope, Some(&mask));
            let x = if past == 0 { embed_prompt(&input)? } else { self.embed(&input)? };
            let x = crate::layer_loop::sweep(store, 0..self.layers.len(), false, x, |i, h| self.layers[i].forward_cached(h, &ctx, Some(&mut cache.layers[i])))?;
            let (_, logits) = self.head(&x.f_narrow(1, s - 1, 1)?)?;
            let next = sampling.pick(&logits.f_squeeze_dim(1)?, rng_step)?;
            let next_v = Vec::<i64>::try_from(next.f_to_device(Device::Cpu)?)?;
            for (i, &t) in next_v.iter().enumerate() {
                if !done[i] {
                    out[i].push(t);
                    done[i] = t == stop || !on_token(i, t);
                }
            }
            if done.iter().all(|&d| d) {
                break;
            }
            past = total;
            input = next.f_view([b, 1])?;
            positions = positions.f_narrow(1, positions.size()[1] - 1, 1)? + 1;
            key_valid = Tensor::f_cat(&[&key_valid, &Tensor::f_ones([b, 1], (Kind::Bool, device))?], 1)?;
        }
        Ok(out)
    }
}

/// Prompts of different lengths as one batch, left-padded to the longest.
pub(crate) struct LeftPadded {
    /// [B, W] token ids (pads: 0).
    pub input: Tensor,
    /// [B, W] true at real tokens.
    pub key_valid: Tensor,
    /// [B, W] position of each token among its sample's real tokens (pads: 0).
    pub positions: Tensor,
}

impl LeftPadded {
    pub(crate) fn new(prompts: &[Vec<i64>], device: Device) -> Result<LeftPadded> {
        if let Some(i) = prompts.iter().position(|p| p.is_empty()) {
            return Err(crate::ModelError::Input(format!("prompt {i} is empty")));
        }
        let b = prompts.len() as i64;
        let width = prompts.iter().map(|p| p.len()).max().unwrap_or(0) as i64;
        let (mut ids, mut valid) = (Vec::new(), Vec::new());
        for p in prompts {
            let pad = width as usize - p.len();
            ids.extend(std::iter::repeat_n(0i64, pad).chain(p.iter().copied()));
            valid.extend(std::iter::repeat_n(false, pad).chain(std::iter::repeat_n(true, p.len())));
        }
        let input = Tensor::f_from_slice(&ids)?.f_view([b, width])?.f_to_device(device)?;
        let key_valid = Tensor::f_from_slice(&valid)?.f_view([b, width])?.f_to_device(device)?;
        let positions = (key_valid.f_to_kind(Kind::Int64)?.f_cumsum(1, Kind::Int64)? - 1).f_clamp_min(0)?;
        Ok(LeftPadded { input, key_valid, positions })
    }
}

/// The mask [B, 1, S, past + S] (true = attend) of S new queries after `past` cached keys:
/// earlier real tokens; a pad query attends to itself (its output is unused). `key_valid`: [B, past + S].
pub(crate) fn attention_mask(key_valid: &Tensor, past: i64, s: i64) -> Result<Tensor> {
    let (b, total, device) = (key_valid.size()[0], past + s, key_valid.device());
    let q_idx = Tensor::f_arange_start(past, total, (Kind::Int64, device))?.f_view([1, 1, s, 1])?;
    let k_idx = Tensor::f_arange(total, (Kind::Int64, device))?.f_view([1, 1, 1, total])?;
    let causal = k_idx.f_le_tensor(&q_idx)?;
    Ok(causal.f_logical_and(&key_valid.f_view([b, 1, 1, total])?)?.f_logical_or(&k_idx.f_eq_tensor(&q_idx)?)?)
}

impl Qwen2 {
    /// The linear layers under `prefix` (the decoder body's module path, e.g. "model."), PEFT-named.
    pub fn linears_under(&mut self, prefix: &str) -> Vec<(String, &mut Linear)> {
        let mut v = Vec::with_capacity(self.layers.len() * 7);
        for (i, l) in self.layers.iter_mut().enumerate() {
            let p = format!("{prefix}layers.{i}.");
            let a = &mut l.self_attn;
            v.push((format!("{p}self_attn.q_proj"), &mut a.q_proj));
            v.push((format!("{p}self_attn.k_proj"), &mut a.k_proj));
            v.push((format!("{p}self_attn.v_proj"), &mut a.v_proj));
            v.push((format!("{p}self_attn.o_proj"), &mut a.o_proj));
            let m = &mut l.mlp;
            v.push((format!("{p}mlp.gate_proj"), &mut m.gate_proj));
            v.push((format!("{p}mlp.up_proj"), &mut m.up_proj));
            v.push((format!("{p}mlp.down_proj"), &mut m.down_proj));
        }
        v
    }
}

impl crate::lora::LoraTargets for Qwen2 {
    /// As `Qwen2ForCausalLM`: `model.layers.{i}.self_attn.q_proj`, ...
    fn linears_mut(&mut self) -> Vec<(String, &mut Linear)> {
        self.linears_under("model.")
    }
}

/// How the next token is chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Sampling {
    Greedy,
    /// Softmax(logits / temperature) over the `top_k` most likely tokens (all when None) and, of those,
    /// the smallest set whose probability reaches `top_p` (nucleus; all when None), seeded: the same
    /// seed gives the same tokens.
    Sample { temperature: f64, top_k: Option<i64>, top_p: Option<f64>, seed: u64 },
}

impl Sampling {
    /// Next tokens [B] from logits [B, V].
    pub(crate) fn pick(&self, logits: &Tensor, step: u64) -> Result<Tensor> {
        match *self {
            Sampling::Greedy => Ok(logits.f_argmax(-1, false)?),
            Sampling::Sample { temperature, top_k, top_p, seed } => {
                let mut l = logits.f_to_kind(Kind::Float)? / temperature.max(1e-6);
                if let Some(k) = top_k {
                    let (vals, _) = l.f_topk(k.min(l.size()[1]), -1, true, true)?;
                    let kth = vals.f_narrow(-1, vals.size()[1] - 1, 1)?;
                    l = l.f_masked_fill(&l.f_lt_tensor(&kth)?, f64::NEG_INFINITY)?;
                }
                if let Some(p) = top_p.filter(|&p| p < 1.0) {
                    // Drop a token when the tokens more likely than it already reach p (the first
                    // token always stays).
                    let (sorted, order) = l.f_sort(-1, true)?;
                    let probs = sorted.f_softmax(-1, Kind::Float)?;
                    let before = probs.f_cumsum(-1, Kind::Float)? - &probs;
                    let drop_sorted = before.f_gt(p)?;
                    let drop = drop_sorted.f_scatter(-1, &order, &drop_sorted)?;
                    l = l.f_masked_fill(&drop, f64::NEG_INFINITY)?;
                }
                // Gumbel-max: argmax(l + g) is a draw from softmax(l); g is keyed by (seed, step), so a
                // seeded run repeats on any thread and device with no global generator. One row of
                // noise for every sample: a request's draws depend on its seed and step alone, not on
                // the batch it lands in (OpenAI's `seed`).
                let g = ogd_ops::rng::gumbel(ogd_ops::rng::Key::new(seed).fold(step), &[1, l.size()[1]], l.device())?;
                Ok((l + g).f_argmax(-1, false)?)
            }
        }
    }
}

/// The Qwen2 decoder as the layer loop runs it (`layer_loop::forward`/`backward`): RoPE tables as
/// the context, one decoder layer per step. Here, beside the model, so the loop knows no model.
impl crate::layer_loop::LayerStack for Qwen2 {
    type Ctx = Rope;

    fn context(&self, x: &Tensor) -> Result<Self::Ctx> {
        Rope::new(&self.cfg, x.size()[1], x.kind(), x.device())
    }

    fn num_layers(&self) -> usize {
        self.layers.len()
    }

    fn layer(&self, i: usize, x: &Tensor, rope: &Self::Ctx) -> Result<Tensor> {
        self.layers[i].forward(x, rope)
    }

    fn layer_weights(&self, i: usize) -> Vec<(String, Tensor)> {
        self.layers[i].weights()
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use ogd_checkpoints::safetensors::Checkpoint;
    use ogd_checkpoints::weights::Source;
    use std::sync::Arc;

    use crate::test_util::{fixture, rel_err};

    /// Against transformers' Qwen2ForCausalLM (scripts/reference/tiny_models.py), f32.
    #[test]
    fn matches_transformers_untied_and_tied() {
        for name in ["qwen2-tiny", "qwen2-tiny-tied"] {
            let dir = fixture(name);
            let cfg = Qwen2Config::from_file(&dir.join("config.json")).unwrap();
            let ckpt = Arc::new(Checkpoint::open(&dir.join("model.safetensors")).unwrap());
            let w = Weights::new(Source::Checkpoint(ckpt.clone()), Kind::Float, Device::Cpu);
            let model = Qwen2::new(&w, &cfg).unwrap();
            assert_eq!(ckpt.unused(), Vec::<String>::new(), "{name}: every key is used");
            let reference = Checkpoint::open(&dir.join("reference.safetensors")).unwrap();
            let ids = reference.load("input_ids", Kind::Int64, Device::Cpu).unwrap();
            let (h, logits) = tch::no_grad(|| model.forward(&ids)).unwrap();
            let eh = rel_err(&h, &reference.load("last_hidden_state", Kind::Float, Device::Cpu).unwrap());
            let el = rel_err(&logits, &reference.load("logits", Kind::Float, Device::Cpu).unwrap());
            assert!(eh < 1e-5 && el < 1e-5, "{name}: hidden {eh:.2e}, logits {el:.2e}");
        }
    }

    #[test]
    fn missing_and_misshaped_tensors_are_named() {
        let dir = fixture("qwen2-tiny");
        let mut cfg = Qwen2Config::from_file(&dir.join("config.json")).unwrap();
        let ckpt = Arc::new(Checkpoint::open(&dir.join("model.safetensors")).unwrap());
        cfg.intermediate_size = 100;
        let e = Qwen2::new(&Weights::new(Source::Checkpoint(ckpt.clone()), Kind::Float, Device::Cpu), &cfg).err().unwrap().to_string();
        assert!(e.contains("model.layers.0.mlp.gate_proj.weight") && e.contains("[100, 64]") && e.contains("[112, 64]"), "{e}");
        cfg.intermediate_size = 112;
        cfg.num_hidden_layers = 4;
        let e = Qwen2::new(&Weights::new(Source::Checkpoint(ckpt), Kind::Float, Device::Cpu), &cfg).err().unwrap().to_string();
        assert!(e.contains("model.layers.3.input_layernorm.weight"), "{e}");
    }

    /// Greedy decoding, batched with left padding, equals transformers' `generate`.
    #[test]
    fn greedy_generation_matches_transformers() {
        for name in ["qwen2-tiny", "qwen2-tiny-tied"] {
            let dir = fixture(name);
            let cfg = Qwen2Config::from_file(&dir.join("config.json")).unwrap();
            let ckpt = Arc::new(Checkpoint::open(&dir.join("model.safetensors")).unwrap());
            let model = Qwen2::new(&Weights::new(Source::Checkpoint(ckpt), Kind::Float, Device::Cpu), &cfg).unwrap();
            let g: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(dir.join("generate.json")).unwrap()).unwrap();
            let list = |v: &serde_json::Value| -> Vec<Vec<i64>> { v.as_array().unwrap().iter().map(|p| p.as_array().unwrap().iter().map(|t| t.as_i64().unwrap()).collect()).collect() };
            let prompts = list(&g["prompts"]);
            let got = tch::no_grad(|| model.generate(&prompts, g["max_new_tokens"].as_u64().unwrap() as usize, g["stop"].as_i64().unwrap(), Sampling::Greedy)).unwrap();
            assert_eq!(got, list(&g["greedy"]), "{name}");
            // One prompt alone decodes as it does in the batch (padding changes nothing).
            let alone = tch::no_grad(|| model.generate(&prompts[1..2], 12, 11, Sampling::Greedy)).unwrap();
            assert_eq!(alone[0], got[1]);
            let sampled = tch::no_grad(|| model.generate(&prompts, 6, 11, Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: None, seed: 3 })).unwrap();
            let again = tch::no_grad(|| model.generate(&prompts, 6, 11, Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: None, seed: 3 })).unwrap();
            assert_eq!(sampled, again, "seeded sampling is repeatable");
            // A seeded request gives the same tokens alone and as 4 copies in one batch (issue 34, 5).
            let seeded = Sampling::Sample { temperature: 0.9, top_k: None, top_p: None, seed: 11 };
            let lone = tch::no_grad(|| model.generate(&prompts[..1], 10, -1, seeded)).unwrap();
            let copies = tch::no_grad(|| model.generate(&vec![prompts[0].clone(); 4], 10, -1, seeded)).unwrap();
            assert!(copies.iter().all(|c| c == &lone[0]), "{name}: {copies:?} vs {lone:?}");
            // A nucleus too small for a second token is greedy; streaming hands over every token and
            // can end a sample early.
            let nucleus = tch::no_grad(|| model.generate(&prompts, 6, 11, Sampling::Sample { temperature: 1.0, top_k: None, top_p: Some(1e-6), seed: 5 })).unwrap();
            let greedy6 = tch::no_grad(|| model.generate(&prompts, 6, 11, Sampling::Greedy)).unwrap();
            assert_eq!(nucleus, greedy6, "{name}: top_p 1e-6 is greedy");
            let mut seen: Vec<Vec<i64>> = vec![Vec::new(); prompts.len()];
            let streamed = tch::no_grad(|| {
                model.generate_streaming(&mut crate::layer_loop::Resident, &prompts, 6, 11, Sampling::Greedy, &|ids| model.embed(ids), &mut |i, t| {
                    seen[i].push(t);
                    !(i == 0 && seen[0].len() == 2)
                })
            })
            .unwrap();
            assert_eq!(streamed, seen);
            assert_eq!(streamed[0], greedy6[0][..2].to_vec(), "sample 0 ended after two tokens");
            assert_eq!(streamed[1..], greedy6[1..]);
        }
    }

    /// RoPE by the roll on the [B, S, heads, d] layout gives rotate_half's values and gradients bit
    /// for bit, for positions 0..S and for per-sample positions (left-padded batches), f32 and bf16.
    #[test]
    fn rope_by_roll_is_rotate_half_bit_for_bit() {
        let cfg: Qwen2Config = serde_json::from_str(r#"{"vocab_size": 10, "hidden_size": 32, "intermediate_size": 8, "num_hidden_layers": 1, "num_attention_heads": 4, "num_key_value_heads": 2, "rms_norm_eps": 1e-6, "rope_theta": 10000.0, "max_position_embeddings": 64}"#).unwrap();
        for kind in [Kind::Float, Kind::BFloat16] {
            let positions = Tensor::from_slice(&[0i64, 0, 1, 2, 3, 4, 0, 1, 2, 3, 4, 5]).view([2, 6]);
            for rope in [Rope::new(&cfg, 6, kind, Device::Cpu).unwrap(), Rope::at(&cfg, &positions, 6, kind).unwrap()] {
                let x = Tensor::randn([2, 6, 4, 8], (Kind::Float, Device::Cpu)).to_kind(kind).set_requires_grad(true);
                let g = Tensor::randn([2, 6, 4, 8], (Kind::Float, Device::Cpu)).to_kind(kind);
                let run = |roll: bool| -> (Tensor, Tensor) {
                    let y = if roll { rope.apply_seq(&x).unwrap() } else { rope.apply(&x.transpose(1, 2)).unwrap().transpose(1, 2) };
                    (&y * &g).sum(Kind::Float).backward();
                    let dx = x.grad().copy();
                    x.shallow_clone().zero_grad();
                    (y.detach(), dx)
                };
                let ((y1, d1), (y2, d2)) = (run(true), run(false));
                assert!(y1.equal(&y2) && d1.equal(&d2), "{kind:?}, table {:?}", rope.cos.size());
            }
        }
    }

    #[test]
    fn both_rope_layouts_parse() {
        let v4: Qwen2Config = serde_json::from_str(r#"{"vocab_size":8,"hidden_size":8,"intermediate_size":8,"num_hidden_layers":1,"num_attention_heads":2,"rope_theta":1000000.0,"rope_scaling":{"type":"dynamic","factor":2.0}}"#).unwrap();
        let v5: Qwen2Config = serde_json::from_str(r#"{"vocab_size":8,"hidden_size":8,"intermediate_size":8,"num_hidden_layers":1,"num_attention_heads":2,"rope_parameters":{"rope_theta":1000000.0,"rope_type":"dynamic","factor":2.0}}"#).unwrap();
        for c in [&v4, &v5] {
            assert_eq!((c.theta(), c.dynamic_ntk()), (1e6, Some(2.0)));
        }
    }
}
