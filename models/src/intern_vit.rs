//! InternViT, in both styles: 300M (LayerNorm, qkv bias) and 6B (RMSNorm, qk-norm over the full width),
//! with layer-scale and no final norm. Names follow the original OpenGVLab module tree
//! (`vision_model.embeddings.*`, `vision_model.encoder.layers.{i}.{norm1, attn.qkv, attn.proj, ls1, ...}`);
//! the Hugging Face layout is read through the renamer of `internvl`. A fused `attn.qkv` is split into
//! its [q; k; v] row blocks; separate `attn.{q,k,v}_proj` are read as they are.

use ogd_checkpoints::weights::{Init, Weights};
use serde::Deserialize;
use tch::Tensor;

use crate::nn::{Linear, RmsNorm};
use crate::Result;

/// The vision part of either flavour's config (`vision_config`), with both spellings of each field.
#[derive(Debug, Clone, Deserialize, PartialEq)]
pub struct VisionConfig {
    pub hidden_size: i64,
    pub num_hidden_layers: i64,
    pub num_attention_heads: i64,
    pub intermediate_size: i64,
    #[serde(default = "layer_norm")]
    pub norm_type: String,
    #[serde(default = "eps")]
    pub layer_norm_eps: f64,
    #[serde(default, alias = "use_qk_norm")]
    pub qk_normalization: bool,
    #[serde(default, alias = "attention_bias")]
    pub qkv_bias: bool,
    #[serde(default = "patch")]
    pub patch_size: PatchSize,
    #[serde(default = "image")]
    pub image_size: PatchSize,
}

/// 14 or [14, 14].
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(untagged)]
pub enum PatchSize {
    One(i64),
    Two([i64; 2]),
}

impl PatchSize {
    pub fn get(self) -> i64 {
        match self {
            PatchSize::One(v) => v,
            PatchSize::Two([v, _]) => v,
        }
    }
}

fn layer_norm() -> String {
    "layer_norm".into()
}
fn eps() -> f64 {
    1e-6
}
fn patch() -> PatchSize {
    PatchSize::One(14)
}
fn image() -> PatchSize {
    PatchSize::One(448)
}

/// LayerNorm (with bias) or RMSNorm, as `norm_type` says.
pub enum Norm {
    Layer { weight: Tensor, bias: Tensor, eps: f64 },
    Rms(RmsNorm),
}

impl Norm {
    pub fn new(w: &Weights, dim: i64, cfg: &VisionConfig) -> Result<Norm> {
        Ok(if cfg.norm_type == "rms_norm" {
            Norm::Rms(RmsNorm::new(w, dim, cfg.layer_norm_eps)?)
        } else {
            Norm::Layer { weight: w.get("weight", &[dim], Init::Ones)?, bias: w.get("bias", &[dim], Init::Zeros)?, eps: cfg.layer_norm_eps }
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        match self {
            Norm::Layer { weight, bias, eps } => Ok(x.f_layer_norm([*weight.size().last().unwrap()].as_slice(), Some(weight), Some(bias), *eps, false)?),
            Norm::Rms(n) => n.forward(x),
        }
    }
}

/// The query/key/value projections as the checkpoint stores them: one fused `qkv` (original layout,
/// rows [q; k; v]) or three (Hugging Face layout). Kept as stored so that LoRA adapters map 1:1 onto
/// PEFT's modules in either layout.
pub enum Qkv {
    Fused(Linear),
    Split { q: Linear, k: Linear, v: Linear },
}

pub struct VisionAttention {
    pub qkv: Qkv,
    pub q_norm: Option<RmsNorm>,
    pub k_norm: Option<RmsNorm>,
    pub proj: Linear,
    heads: i64,
}

impl VisionAttention {
    fn new(w: &Weights, cfg: &VisionConfig) -> Result<VisionAttention> {
        let c = cfg.hidden_size;
        let qkv = if w.contains("qkv.weight") {
            let bias = cfg.qkv_bias || w.contains("qkv.bias");
            Qkv::Fused(Linear::new(&w.pp("qkv"), c, 3 * c, bias)?)
        } else {
            let bias = cfg.qkv_bias || w.contains("q_proj.bias");
            Qkv::Split { q: Linear::new(&w.pp("q_proj"), c, c, bias)?, k: Linear::new(&w.pp("k_proj"), c, c, bias)?, v: Linear::new(&w.pp("v_proj"), c, c, bias)? }
        };
        let (q_norm, k_norm) = if cfg.qk_normalization {
            (Some(RmsNorm::new(&w.pp("q_norm"), c, cfg.layer_norm_eps)?), Some(RmsNorm::new(&w.pp("k_norm"), c, cfg.layer_norm_eps)?))
        } else {
            (None, None)
        };
        Ok(VisionAttention { qkv, q_norm, k_norm, proj: Linear::new(&w.pp("proj"), c, c, true)?, heads: cfg.num_attention_heads })
    }

    /// Bidirectional attention of x [N, S, C].
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, s, c) = (x.size()[0], x.size()[1], x.size()[2]);
        let d = c / self.heads;
        let (mut q, mut k, v) = match &self.qkv {
            Qkv::Fused(l) => {
                let y = l.forward(x)?;
                (y.f_narrow(2, 0, c)?, y.f_narrow(2, c, c)?, y.f_narrow(2, 2 * c, c)?)
            }
            Qkv::Split { q, k, v } => (q.forward(x)?, k.forward(x)?, v.forward(x)?),
        };
        // qk-norm over the full width, before the head split.
        if let (Some(qn), Some(kn)) = (&self.q_norm, &self.k_norm) {
            q = qn.forward(&q)?;
            k = kn.forward(&k)?;
        }
        let split = |t: Tensor| -> Result<Tensor> { Ok(t.f_view([n, s, self.heads, d])?.f_transpose(1, 2)?) };
        let a = Tensor::f_scaled_dot_product_attention(&split(q)?, &split(k)?, &split(v)?, None::<Tensor>, 0.0, false, None, false)?;
        self.proj.forward(&a.f_transpose(1, 2)?.f_reshape([n, s, c])?)
    }
}

/// The attention kernels of the tower's bidirectional attention on CUDA (`run.vision_attention`,
/// `--vision-attention`): an index into `Attention::ALL`, `u8::MAX` for the default, "all" (libtorch's
/// order, cuDNN's first on Hopper). Every tile is 1,025 tokens, so a shape-planned kernel (cuDNN's)
/// plans once, not per frame as the LLM's attention over frames of many lengths would.
static VISION_ATTENTION: std::sync::atomic::AtomicU8 = std::sync::atomic::AtomicU8::new(u8::MAX);

/// See [`VISION_ATTENTION`]; None: the default ("all").
pub fn set_vision_attention(a: Option<ogd_ops::memory::Attention>) {
    let i = a.and_then(|a| ogd_ops::memory::Attention::ALL.iter().position(|&b| b == a)).map_or(u8::MAX, |i| i as u8);
    VISION_ATTENTION.store(i, std::sync::atomic::Ordering::Relaxed);
}

/// The kernels the tower's attention on `device` runs under (None: off CUDA, libtorch's choice as set).
pub fn vision_attention(device: tch::Device) -> Option<ogd_ops::memory::Attention> {
    if !device.is_cuda() {
        return None;
    }
    let i = VISION_ATTENTION.load(std::sync::atomic::Ordering::Relaxed) as usize;
    Some(ogd_ops::memory::Attention::ALL.get(i).copied().unwrap_or(ogd_ops::memory::Attention::All))
}

pub struct VisionLayer {
    pub norm1: Norm,
    pub attn: VisionAttention,
    pub ls1: Tensor,
    pub norm2: Norm,
    pub fc1: Linear,
    pub fc2: Linear,
    pub ls2: Tensor,
}

impl VisionLayer {
    fn new(w: &Weights, cfg: &VisionConfig) -> Result<VisionLayer> {
        let (c, i) = (cfg.hidden_size, cfg.intermediate_size);
        Ok(VisionLayer {
            norm1: Norm::new(&w.pp("norm1"), c, cfg)?,
            attn: VisionAttention::new(&w.pp("attn"), cfg)?,
            ls1: w.get("ls1", &[c], Init::Ones)?,
            norm2: Norm::new(&w.pp("norm2"), c, cfg)?,
            fc1: Linear::new(&w.pp("mlp").pp("fc1"), c, i, true)?,
            fc2: Linear::new(&w.pp("mlp").pp("fc2"), i, c, true)?,
            ls2: w.get("ls2", &[c], Init::Ones)?,
        })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let x = crate::nn::add_scaled(x, &self.ls1, &self.attn.forward(&self.norm1.forward(x)?)?)?;
        let y = self.fc2.forward(&self.fc1.forward(&self.norm2.forward(&x)?)?.f_gelu("none")?)?;
        crate::nn::add_scaled(&x, &self.ls2, &y)
    }

    /// The layer's linears, by their module paths under the layer.
    fn linears_mut(&mut self) -> Vec<(&'static str, &mut Linear)> {
        let mut v: Vec<(&'static str, &mut Linear)> = match &mut self.attn.qkv {
            Qkv::Fused(l) => vec![("attn.qkv", l)],
            Qkv::Split { q, k, v } => vec![("attn.q_proj", q), ("attn.k_proj", k), ("attn.v_proj", v)],
        };
        v.extend([("attn.proj", &mut self.attn.proj), ("mlp.fc1", &mut self.fc1), ("mlp.fc2", &mut self.fc2)]);
        v
    }
}

pub struct InternVit {
    pub cfg: VisionConfig,
    /// [1, 1, C]
    pub class_embedding: Tensor,
    /// Conv weight [C, 3, p, p] and bias [C].
    pub patch_embedding: Linear,
    /// [1, 1 + (image/patch)^2, C]
    pub position_embedding: Tensor,
    pub layers: Vec<VisionLayer>,
}

impl InternVit {
    /// `w` at `vision_model`.
    pub fn new(w: &Weights, cfg: &VisionConfig) -> Result<InternVit> {
        let (c, p) = (cfg.hidden_size, cfg.patch_size.get());
        let grid = cfg.image_size.get() / p;
        let e = w.pp("embeddings");
        Ok(InternVit {
            class_embedding: e.get("class_embedding", &[1, 1, c], Init::Normal)?,
            patch_embedding: Linear {
                weight: e.pp("patch_embedding").get("weight", &[c, 3, p, p], Init::Normal)?,
                key: e.pp("patch_embedding").key("weight"),
                bias: Some(e.pp("patch_embedding").get("bias", &[c], Init::Zeros)?),
                lora: None,
                fp8_scale: None,
            },
            position_embedding: e.get("position_embedding", &[1, 1 + grid * grid, c], Init::Normal)?,
            layers: (0..cfg.num_hidden_layers).map(|i| VisionLayer::new(&w.pp("encoder").pp("layers").pp(i), cfg)).collect::<Result<_>>()?,
            cfg: cfg.clone(),
        })
    }

    /// Every encoder layer's linears stored FP8 for the FP8 GEMM (`decoder.fp8_vision`: a frozen
    /// tower; [`Linear::to_fp8`]'s errors name the layer); the patch embedding stays as it is. Returns
    /// how many went FP8.
    pub fn set_fp8(&mut self) -> Result<usize> {
        let mut n = 0;
        for (i, layer) in self.layers.iter_mut().enumerate() {
            for (name, l) in layer.linears_mut() {
                l.to_fp8(&format!("vision_model.encoder.layers.{i}.{name}"))?;
                n += 1;
            }
        }
        Ok(n)
    }

    /// pixel tiles [N, 3, 448, 448] -> last layer's tokens [N, 1 + 1024, C] (CLS first).
    pub fn forward(&self, pixels: &Tensor) -> Result<Tensor> {
        let p = self.cfg.patch_size.get();
        let x = pixels.f_conv2d(&self.patch_embedding.weight, self.patch_embedding.bias.as_ref(), [p, p].as_slice(), [0i64, 0].as_slice(), [1i64, 1].as_slice(), 1)?;
        let x = x.f_flatten(2, 3)?.f_transpose(1, 2)?; // [N, 1024, C], index = row * 32 + col
        let n = x.size()[0];
        let cls = self.class_embedding.f_expand([n, 1, self.cfg.hidden_size], false)?;
        let x = Tensor::f_cat(&[&cls, &x], 1)? + &self.position_embedding;
        let layers = || self.layers.iter().try_fold(x.shallow_clone(), |x, layer| layer.forward(&x));
        // Every layer's attention under `run.vision_attention`, libtorch's flags set once a forward.
        match vision_attention(pixels.device()) {
            Some(choice) => choice.scoped(layers)?,
            None => layers(),
        }
    }
}

/// Pixel shuffle by 0.5 (ps_version v2): [N, h, w, C] -> [N, h/2, w/2, 4C], where output (i, j) holds
/// inputs (2i, 2j), (2i, 2j+1), (2i+1, 2j), (2i+1, 2j+1) in that order.
pub fn pixel_shuffle(x: &Tensor) -> Result<Tensor> {
    let s = x.size();
    let (n, h, w, c) = (s[0], s[1], s[2], s[3]);
    let x = x.f_view([n, h, w / 2, 2 * c])?.f_permute([0, 2, 1, 3])?.f_contiguous()?;
    let x = x.f_view([n, w / 2, h / 2, 4 * c])?.f_permute([0, 2, 1, 3])?.f_contiguous()?;
    Ok(x)
}

/// `mlp1`: LayerNorm(4C, eps 1e-5) -> Linear(4C, H) -> GELU -> Linear(H, H).
pub struct Projector {
    pub norm_weight: Tensor,
    pub norm_bias: Tensor,
    pub linear_1: Linear,
    pub linear_2: Linear,
}

impl Projector {
    pub fn new(w: &Weights, in_dim: i64, hidden: i64) -> Result<Projector> {
        Ok(Projector {
            norm_weight: w.pp(0).get("weight", &[in_dim], Init::Ones)?,
            norm_bias: w.pp(0).get("bias", &[in_dim], Init::Zeros)?,
            linear_1: Linear::new(&w.pp(1), in_dim, hidden, true)?,
            linear_2: Linear::new(&w.pp(3), hidden, hidden, true)?,
        })
    }

    pub fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let d = *x.size().last().unwrap();
        let y = x.f_layer_norm([d].as_slice(), Some(&self.norm_weight), Some(&self.norm_bias), 1e-5, false)?;
        self.linear_2.forward(&self.linear_1.forward(&y)?.f_gelu("none")?)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Kind;

    /// `set_fp8`: every encoder layer's four linears go e4m3fn, the tower's output moves by FP8's
    /// rounding and no more; a layer that trains is refused, by name.
    #[test]
    fn an_fp8_tower_is_the_bf16_one_within_fp8s_rounding() {
        use ogd_checkpoints::weights::Source;
        let cfg: VisionConfig = serde_json::from_value(serde_json::json!({"hidden_size": 32, "num_hidden_layers": 2, "num_attention_heads": 2, "intermediate_size": 64, "qkv_bias": true, "image_size": 56, "patch_size": 14})).unwrap();
        let w = Weights::new(Source::Random { seed: 5, std: 0.1 }, Kind::Float, tch::Device::Cpu);
        let mut vit = InternVit::new(&w, &cfg).unwrap();
        let px = ogd_ops::rng::normal(ogd_ops::rng::Key::new(9), &[2, 3, 56, 56], Kind::Float, tch::Device::Cpu).unwrap();
        let before = vit.forward(&px).unwrap();
        assert_eq!(vit.set_fp8().unwrap(), 8);
        for layer in vit.layers.iter_mut() {
            assert!(layer.linears_mut().iter().all(|(_, l)| l.weight.kind() == Kind::Float8e4m3fn && l.fp8_scale.is_some()));
        }
        let after = vit.forward(&px).unwrap();
        let rel = f64::try_from((&after - &before).norm()).unwrap() / f64::try_from(before.norm()).unwrap();
        assert!(rel > 0.0 && rel < 5e-2, "{rel}");
        let mut trains = VisionLayer::new(&w.pp("encoder").pp("layers").pp(0), &cfg).unwrap();
        let _ = trains.fc1.weight.set_requires_grad(true);
        let e = trains.fc1.to_fp8("vision_model.encoder.layers.0.mlp.fc1").unwrap_err().to_string();
        assert!(e.contains("mlp.fc1") && e.contains("frozen"), "{e}");
    }

    /// The closed form of the spec: out[n, i, j, (2s+t)C + c] = in[n, 2i+s, 2j+t, c].
    #[test]
    fn pixel_shuffle_closed_form() {
        let (n, h, w, c) = (2, 4, 6, 3);
        let x = Tensor::arange(n * h * w * c, (Kind::Float, tch::Device::Cpu)).view([n, h, w, c]);
        let y = pixel_shuffle(&x).unwrap();
        assert_eq!(y.size(), vec![n, h / 2, w / 2, 4 * c]);
        for b in 0..n {
            for i in 0..h / 2 {
                for j in 0..w / 2 {
                    for s in 0..2 {
                        for t in 0..2 {
                            for ch in 0..c {
                                let got = y.double_value(&[b, i, j, (2 * s + t) * c + ch]);
                                let want = x.double_value(&[b, 2 * i + s, 2 * j + t, ch]);
                                assert_eq!(got, want);
                            }
                        }
                    }
                }
            }
        }
    }
}
