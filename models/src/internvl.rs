//! InternVL: `vision_model` (InternViT) + `mlp1` (projector) + `language_model` (Qwen2), mounted under
//! those prefixes of the original module tree. Image embeddings replace the `<IMG_CONTEXT>` positions of
//! the token embeddings, tile by tile, and the count must match.
//!
//! Both flavours of config.json (InternVLChatModel; InternVLForConditionalGeneration) and the three key
//! layouts on disk (original; Hugging Face hub / transformers 5; Hugging Face in-memory, transformers
//! 4.52-4.57) are read; the layout is detected from the checkpoint's keys and handled by one renamer.

use std::path::Path;
use std::sync::Arc;

use ogd_checkpoints::safetensors::Checkpoint;
use ogd_checkpoints::weights::{Renamer, Source, Weights};
use tch::{Device, Kind, Tensor};

use crate::intern_vit::{pixel_shuffle, InternVit, Projector, VisionConfig};
use crate::qwen2::{Qwen2, Qwen2Config};
use crate::{ModelError, Result};

/// The `<IMG_CONTEXT>` id of the InternVL3 tokenizer.
pub const IMG_CONTEXT: i64 = 151667;

/// How the checkpoint names its tensors.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Layout {
    /// OpenGVLab InternVLChatModel: `vision_model.*`, `mlp1.*`, `language_model.{model,lm_head}.*`.
    Original,
    /// Hugging Face, as the hub files and transformers 5 write them: `vision_tower.*`,
    /// `multi_modal_projector.*`, `language_model.model.*`, `language_model.lm_head.weight`.
    HfHub,
    /// Hugging Face in-memory names (transformers 4.52-4.57): `model.vision_tower.*`,
    /// `model.multi_modal_projector.*`, `model.language_model.*`, `lm_head.weight`.
    HfInMemory,
}

impl Layout {
    pub fn detect(ckpt: &Checkpoint) -> Option<Layout> {
        if ckpt.contains("vision_model.embeddings.class_embedding") {
            Some(Layout::Original)
        } else if ckpt.contains("vision_tower.embeddings.cls_token") {
            Some(Layout::HfHub)
        } else if ckpt.contains("model.vision_tower.embeddings.cls_token") {
            Some(Layout::HfInMemory)
        } else {
            None
        }
    }

    /// Module-tree (original) name -> stored name.
    pub fn renamer(self) -> Renamer {
        match self {
            Layout::Original => Arc::new(|k: &str| k.to_string()),
            Layout::HfHub => Arc::new(|k: &str| hf_name(k, "", "language_model.model.", "language_model.lm_head.")),
            Layout::HfInMemory => Arc::new(|k: &str| hf_name(k, "model.", "model.language_model.", "lm_head.")),
        }
    }
}

fn hf_name(k: &str, top: &str, llm: &str, head: &str) -> String {
    if let Some(rest) = k.strip_prefix("language_model.model.") {
        return format!("{llm}{rest}");
    }
    if let Some(rest) = k.strip_prefix("language_model.lm_head.") {
        return format!("{head}{rest}");
    }
    if let Some(rest) = k.strip_prefix("mlp1.") {
        let (idx, leaf) = rest.split_once('.').unwrap_or((rest, ""));
        let module = match idx {
            "0" => "layer_norm",
            "1" => "linear_1",
            "3" => "linear_2",
            other => other,
        };
        return format!("{top}multi_modal_projector.{module}.{leaf}");
    }
    if let Some(rest) = k.strip_prefix("vision_model.") {
        let mut n = rest.to_string();
        for (a, b) in [
            ("embeddings.class_embedding", "embeddings.cls_token"),
            ("embeddings.patch_embedding.", "embeddings.patch_embeddings.projection."),
            ("embeddings.position_embedding", "embeddings.position_embeddings"),
            ("encoder.layers.", "encoder.layer."),
            (".norm1.", ".layernorm_before."),
            (".norm2.", ".layernorm_after."),
            (".attn.proj.", ".attention.projection_layer."),
            (".attn.", ".attention."),
        ] {
            n = n.replace(a, b);
        }
        if let Some(stem) = n.strip_suffix(".ls1") {
            n = format!("{stem}.lambda_1");
        } else if let Some(stem) = n.strip_suffix(".ls2") {
            n = format!("{stem}.lambda_2");
        }
        return format!("{top}vision_tower.{n}");
    }
    k.to_string()
}

/// What InternVL needs from either config flavour.
#[derive(Debug, Clone, PartialEq)]
pub struct InternVlConfig {
    pub vision: VisionConfig,
    pub llm: Qwen2Config,
    pub downsample_ratio: f64,
    pub image_token_id: i64,
    /// Which vision layer's output feeds the projector (-1: the last).
    pub select_layer: i64,
}

impl InternVlConfig {
    /// `<IMG_CONTEXT>` tokens per image tile: the patch grid after pixel shuffle (256 for 448 / 14).
    pub fn image_tokens_per_tile(&self) -> i64 {
        let grid = self.vision.image_size.get() / self.vision.patch_size.get();
        ((grid * grid) as f64 * self.downsample_ratio * self.downsample_ratio) as i64
    }

    pub fn from_file(path: &Path) -> Result<InternVlConfig> {
        let bad = |m: String| ModelError::Config { path: path.into(), message: m };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(format!("not JSON: {e}")))?;
        Self::from_value(&v, path)
    }

    /// A config.json already parsed (`path` names it in errors).
    pub fn from_value(v: &serde_json::Value, path: &Path) -> Result<InternVlConfig> {
        let bad = |m: String| ModelError::Config { path: path.into(), message: m };
        let (vision_key, llm_key) = if v.get("llm_config").is_some() { ("vision_config", "llm_config") } else { ("vision_config", "text_config") };
        let vision: VisionConfig = serde_json::from_value(v[vision_key].clone()).map_err(|e| bad(format!("`{vision_key}`: {e}")))?;
        let mut llm: Qwen2Config = serde_json::from_value(v[llm_key].clone()).map_err(|e| bad(format!("`{llm_key}`: {e}")))?;
        if llm_key == "text_config" {
            // HF ties by the top-level flag, which InternVLConfig defaults to true.
            llm.tie_word_embeddings = v["tie_word_embeddings"].as_bool().unwrap_or(true);
        } else {
            llm.tie_word_embeddings = false; // InternVLChatConfig forces untied
        }
        let select_layer = v.get("select_layer").or_else(|| v.get("vision_feature_layer")).and_then(|x| x.as_i64()).unwrap_or(-1);
        if select_layer != -1 {
            return Err(bad(format!("select_layer {select_layer}: only the last vision layer (-1) is supported")));
        }
        let downsample_ratio = v["downsample_ratio"].as_f64().unwrap_or(0.5);
        if downsample_ratio != 0.5 {
            return Err(bad(format!("downsample_ratio {downsample_ratio}: only 0.5 (pixel shuffle v2) is supported")));
        }
        Ok(InternVlConfig { vision, llm, downsample_ratio, image_token_id: v["image_token_id"].as_i64().unwrap_or(IMG_CONTEXT), select_layer })
    }
}

pub struct InternVl {
    pub cfg: InternVlConfig,
    pub layout: Layout,
    pub vision_model: InternVit,
    pub mlp1: Projector,
    pub language_model: Qwen2,
    /// Every tensor by module-tree name (handles), as [`InternVl::load`] read them; empty otherwise.
    pub named: Vec<(String, Tensor)>,
}

impl InternVl {
    /// Load a model folder (config.json + safetensors) in any layout.
    pub fn load(dir: &Path, kind: Kind, device: Device) -> Result<(InternVl, Arc<Checkpoint>)> {
        Self::load_with(dir, kind, device, None)
    }

    /// [`InternVl::load`] with the LLM's decoder layers as skeletons (names and shapes checked,
    /// no memory): for ZeRO-3, where each rank then reads only its slice of every layer from the
    /// returned checkpoint ([`InternVl::layer_key`] names the stored tensors).
    pub fn load_without_layers(dir: &Path, kind: Kind, device: Device) -> Result<(InternVl, Arc<Checkpoint>)> {
        Self::load_with(dir, kind, device, Some(Self::LAYERS))
    }

    /// Where the LLM's decoder layers sit in the module tree.
    const LAYERS: &'static str = "language_model.model.layers.";

    /// The stored name of weight `name` of LLM layer `i` (a name of `DecoderLayer::weights`).
    pub fn layer_key(&self, i: usize, name: &str) -> String {
        self.layout.renamer()(&format!("{}{i}.{name}", Self::LAYERS))
    }

    /// The module tree of a model folder without its memory ([`Weights::skeleton`]): every name and
    /// shape checked, every tensor a broadcast zero of `kind`.
    pub fn skeleton(dir: &Path, kind: Kind) -> Result<(InternVl, Arc<Checkpoint>)> {
        Self::load_with(dir, kind, Device::Cpu, Some(""))
    }

    /// `skeleton`: the module-tree prefix whose tensors come as skeletons ("" for all).
    fn load_with(dir: &Path, kind: Kind, device: Device, skeleton: Option<&str>) -> Result<(InternVl, Arc<Checkpoint>)> {
        let cfg = InternVlConfig::from_file(&dir.join("config.json"))?;
        let ckpt = Arc::new(Checkpoint::open(dir)?);
        let layout = Layout::detect(&ckpt).ok_or_else(|| ModelError::Config {
            path: dir.into(),
            message: "no vision tower found: expected vision_model.embeddings.class_embedding, vision_tower.embeddings.cls_token or model.vision_tower.embeddings.cls_token".into(),
        })?;
        let w = Weights::new(Source::Checkpoint(ckpt.clone()), kind, device).with_renamer(layout.renamer());
        let (w, rec) = match skeleton {
            Some(prefix) => w.skeleton_under(prefix),
            None => w,
        }
        .recording();
        let mut model = Self::new(&w, cfg, layout)?;
        model.named = std::mem::take(&mut *rec.lock().expect("recorder poisoned"));
        Ok((model, ckpt))
    }

    /// The vision tower's and the projector's tensors by module-tree name (`vision_model.*`, `mlp1.*`),
    /// as handles sharing the model's: what `decoder.train_vision` trains. Known for a model from
    /// [`InternVl::load`].
    pub fn vision_parameters(&self) -> Result<Vec<(String, Tensor)>> {
        if self.named.is_empty() {
            return Err(ModelError::Input("the vision tower's tensor names are known only for a model loaded from a folder (InternVl::load)".into()));
        }
        Ok(self.named.iter().filter(|(n, _)| n.starts_with("vision_model.") || n.starts_with("mlp1.")).map(|(n, t)| (n.clone(), t.shallow_clone())).collect())
    }

    /// Build from `w` at the root of the original module tree.
    pub fn new(w: &Weights, cfg: InternVlConfig, layout: Layout) -> Result<InternVl> {
        let vision_model = InternVit::new(&w.pp("vision_model"), &cfg.vision)?;
        let mlp1 = Projector::new(&w.pp("mlp1"), 4 * cfg.vision.hidden_size, cfg.llm.hidden_size)?;
        let language_model = Qwen2::new(&w.pp("language_model"), &cfg.llm)?;
        Ok(InternVl { cfg, layout, vision_model, mlp1, language_model, named: Vec::new() })
    }

    /// Image embeddings [N, 256, H] of tiles [N, 3, 448, 448].
    pub fn image_embeddings(&self, pixel_values: &Tensor) -> Result<Tensor> {
        let f = self.vision_model.forward(pixel_values)?;
        let (n, s, c) = (f.size()[0], f.size()[1] - 1, f.size()[2]);
        let side = (s as f64).sqrt() as i64;
        let f = f.f_narrow(1, 1, s)?.f_reshape([n, side, side, c])?; // drop CLS
        let f = pixel_shuffle(&f)?.f_reshape([n, s / 4, 4 * c])?;
        self.mlp1.forward(&f)
    }

    /// Token embeddings with the image embeddings written over the `<IMG_CONTEXT>` positions.
    pub fn embed(&self, input_ids: &Tensor, pixel_values: Option<&Tensor>) -> Result<Tensor> {
        let embeds = self.language_model.embed(input_ids)?;
        let mask = input_ids.f_eq(self.cfg.image_token_id)?;
        let n_tokens = i64::try_from(mask.f_sum(Kind::Int64)?)?;
        let Some(pixels) = pixel_values else {
            if n_tokens > 0 {
                return Err(ModelError::Input(format!("{n_tokens} <IMG_CONTEXT> tokens but no pixel_values")));
            }
            return Ok(embeds);
        };
        let img = ogd_ops::phases::phase("vision", || self.image_embeddings(&pixels.f_to_kind(embeds.kind())?))?;
        let h = embeds.size()[2];
        let img = img.f_reshape([-1, h])?;
        if img.size()[0] != n_tokens {
            return Err(ModelError::Input(format!(
                "{n_tokens} <IMG_CONTEXT> tokens for {} image embeddings ({} tiles x {})",
                img.size()[0],
                pixels.size()[0],
                self.cfg.image_tokens_per_tile()
            )));
        }
        // Row-major (batch, seq) order of the mask matches the tile order of the embeddings.
        Ok(embeds.f_masked_scatter(&mask.f_unsqueeze(-1)?.f_expand_as(&embeds)?, &img)?)
    }

    /// [`Self::embed`] with the `<IMG_CONTEXT>` tokens at `positions` [n] in every sample (the tiles'
    /// embeddings in order, n per sample): no count read back to the host and no mask, so it can be
    /// captured as a CUDA graph. The caller has checked the positions against the ids (an eager
    /// [`Self::embed`] of the same layout does).
    pub fn embed_at(&self, input_ids: &Tensor, pixel_values: &Tensor, positions: &Tensor) -> Result<Tensor> {
        let embeds = self.language_model.embed(input_ids)?;
        let (b, h) = (embeds.size()[0], embeds.size()[2]);
        let img = ogd_ops::phases::phase("vision", || self.image_embeddings(&pixel_values.f_to_kind(embeds.kind())?))?;
        Ok(embeds.f_index_copy(1, positions, &img.f_reshape([b, -1, h])?)?)
    }

    /// (last_hidden_state after the final norm, logits).
    pub fn forward(&self, input_ids: &Tensor, pixel_values: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
        self.language_model.forward_embeds(&self.embed(input_ids, pixel_values)?)
    }

    /// Batched decoding after prompts that contain images: `pixel_values` holds the tiles of every
    /// prompt's `<IMG_CONTEXT>` runs, in prompt order; they are embedded into the prefill once, and
    /// the KV cache carries them from there (as `Qwen2::generate`, stopping at `stop`).
    pub fn generate(&self, prompts: &[Vec<i64>], pixel_values: Option<&Tensor>, max_new: usize, stop: i64, sampling: crate::qwen2::Sampling) -> Result<Vec<Vec<i64>>> {
        self.language_model.generate_embedded(prompts, max_new, stop, sampling, &|ids| self.embed(ids, pixel_values))
    }

    /// [`Self::generate`] handing each token to `on_token(sample, token)` as it comes (`false` ends
    /// that sample): what `ogd serve` streams.
    pub fn generate_streaming(&self, prompts: &[Vec<i64>], pixel_values: Option<&Tensor>, max_new: usize, stop: i64, sampling: crate::qwen2::Sampling, on_token: &mut dyn FnMut(usize, i64) -> bool) -> Result<Vec<Vec<i64>>> {
        self.language_model.generate_streaming(&mut crate::layer_loop::Resident, prompts, max_new, stop, sampling, &|ids| self.embed(ids, pixel_values), on_token)
    }
}

impl crate::lora::LoraTargets for InternVl {
    /// Every linear, named as the PEFT wrapper of this flavour names it: the LLM's
    /// (`language_model.model.layers.{i}...` original, `model.language_model.layers.{i}...` HF), then the
    /// vision tower's and the projector's (`vision_model.encoder.layers.{i}.attn.proj`, `mlp.fc1`,
    /// `attn.qkv` (fused), `mlp1.1`... original; `model.vision_tower.encoder.layer.{i}.attention.q_proj`,
    /// `...projection_layer`, `model.multi_modal_projector.linear_1`... HF).
    fn linears_mut(&mut self) -> Vec<(String, &mut crate::nn::Linear)> {
        let hf = self.layout != Layout::Original;
        let prefix = if hf { "model.language_model." } else { "language_model.model." };
        let mut v = self.language_model.linears_under(prefix);
        for (i, l) in self.vision_model.layers.iter_mut().enumerate() {
            let a = &mut l.attn;
            let p = if hf { format!("model.vision_tower.encoder.layer.{i}.attention") } else { format!("vision_model.encoder.layers.{i}.attn") };
            match &mut a.qkv {
                crate::intern_vit::Qkv::Fused(qkv) => v.push((format!("{p}.qkv"), qkv)),
                crate::intern_vit::Qkv::Split { q, k, v: vp } => {
                    v.push((format!("{p}.q_proj"), q));
                    v.push((format!("{p}.k_proj"), k));
                    v.push((format!("{p}.v_proj"), vp));
                }
            }
            v.push((if hf { format!("{p}.projection_layer") } else { format!("{p}.proj") }, &mut a.proj));
            let p = if hf { format!("model.vision_tower.encoder.layer.{i}.mlp") } else { format!("vision_model.encoder.layers.{i}.mlp") };
            v.push((format!("{p}.fc1"), &mut l.fc1));
            v.push((format!("{p}.fc2"), &mut l.fc2));
        }
        let (p1, p2) = if hf { ("model.multi_modal_projector.linear_1", "model.multi_modal_projector.linear_2") } else { ("mlp1.1", "mlp1.3") };
        v.push((p1.into(), &mut self.mlp1.linear_1));
        v.push((p2.into(), &mut self.mlp1.linear_2));
        v
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::test_util::{fixture, rel_err};

    /// The 300M fixture model (f32, CPU) and the reference's prompt with its image: (model, ids, pixels).
    fn image_prompt() -> (InternVl, Vec<i64>, Tensor) {
        let (model, _) = InternVl::load(&fixture("internvl-300m-original"), Kind::Float, Device::Cpu).unwrap();
        let r = Checkpoint::open(&fixture("internvl-300m-hub").join("reference.safetensors")).unwrap();
        let ids: Vec<i64> = Vec::try_from(r.load("input_ids", Kind::Int64, Device::Cpu).unwrap().view([-1])).unwrap();
        (model, ids, r.load("pixel_values", Kind::Float, Device::Cpu).unwrap())
    }

    /// A group joining a running batch with an image prompt between two text-only ones, prefilled
    /// packed into one row (the image's tiles spliced in where its tokens sit in the row) and
    /// left-padded: each request's greedy tokens are the ones it gets alone.
    #[test]
    fn a_group_with_an_image_joins_as_each_request_alone() {
        use crate::batcher::{Batcher, Request};
        use crate::layer_loop::Resident;
        let (model, ids, px) = image_prompt();
        let prompts = [vec![7i64, 8, 9, 10], ids.clone(), vec![11, 12]];
        let alone: Vec<Vec<i64>> = prompts
            .iter()
            .enumerate()
            .map(|(i, p)| tch::no_grad(|| model.generate(std::slice::from_ref(p), (i == 1).then_some(&px), 5, -1, crate::qwen2::Sampling::Greedy)).unwrap().remove(0))
            .collect();
        for packed in [true, false] {
            let mut b = Batcher::new(&model.language_model, 3, ids.len() as i64 + 8).unwrap();
            b.set_packed_prefill(packed);
            let reqs: Vec<Request> = prompts.iter().map(|p| Request { prompt: p.clone(), max_new: 5, stop: -1, sampling: crate::qwen2::Sampling::Greedy }).collect();
            let mut got = vec![Vec::new(); 3];
            tch::no_grad(|| {
                for t in b.admit_many(&model.language_model, &mut Resident, &reqs, &|ids| model.embed(ids, Some(&px))).unwrap() {
                    got[t.row].push(t.id);
                }
                while b.running() > 0 {
                    for t in b.step(&model.language_model, &mut Resident).unwrap() {
                        got[t.row].push(t.id);
                    }
                }
            });
            assert_eq!(got, alone, "packed prefill {packed}: the group against each request alone");
        }
    }

    /// Greedy decoding with images in the prefill (KV cache, batched with a shorter text-only prompt,
    /// so left padding is exercised) equals re-running the whole forward (checked against
    /// transformers above) and taking the argmax, token after token.
    #[test]
    fn greedy_generation_with_images_equals_full_forward() {
        let (model, ids, px) = image_prompt();
        let text_only: Vec<i64> = vec![7, 8, 9, 10];
        let got = tch::no_grad(|| model.generate(&[ids.clone(), text_only.clone()], Some(&px), 6, -1, crate::qwen2::Sampling::Greedy)).unwrap();
        for (i, (prompt, pixels)) in [(ids, Some(&px)), (text_only, None)].into_iter().enumerate() {
            let mut seq = prompt.clone();
            for _ in 0..6 {
                let t = Tensor::from_slice(&seq).view([1, -1]);
                let (_, logits) = tch::no_grad(|| model.forward(&t, pixels)).unwrap();
                seq.push(i64::try_from(logits.get(0).get(-1).argmax(0, false)).unwrap());
            }
            assert_eq!(got[i], seq[prompt.len()..], "prompt {i}");
        }
    }

    /// In the original layout the vision tower's fused qkv, proj, fc1/fc2 and the projector take
    /// adapters under the names of that module tree (the official InternVL fine-tuning targets
    /// `attn.qkv`, `attn.proj`, `mlp.fc1`, `mlp.fc2`); an adapter on the fused qkv is one A and one B
    /// over all three projections, and saved + loaded it gives the same output.
    #[test]
    fn original_layout_vision_lora() {
        use crate::lora::{apply, load_peft, save_peft, LoraConfig, LoraTargets, Targets};
        let dir = fixture("internvl-300m-original");
        let (mut m, _) = InternVl::load(&dir, Kind::Float, Device::Cpu).unwrap();
        let cfg = LoraConfig { r: 2, lora_alpha: 4.0, lora_dropout: 0.0, use_rslora: false, target_modules: Targets::Names(vec!["attn.qkv".into(), "attn.proj".into(), "fc1".into(), "mlp1.1".into()]) };
        let got = apply(&mut m, &cfg, 0).unwrap();
        assert_eq!(got, ["vision_model.encoder.layers.0.attn.qkv", "vision_model.encoder.layers.0.attn.proj", "vision_model.encoder.layers.0.mlp.fc1", "vision_model.encoder.layers.1.attn.qkv", "vision_model.encoder.layers.1.attn.proj", "vision_model.encoder.layers.1.mlp.fc1", "mlp1.1"]);
        tch::manual_seed(9);
        for (_, l) in m.linears_mut() {
            if let Some(a) = l.lora.as_mut() {
                assert_eq!(a.b.size()[0], l.weight.size()[0]);
                a.b = Tensor::randn(a.b.size(), (Kind::Float, Device::Cpu)) * 0.2;
            }
        }
        let px = Tensor::randn([1, 3, 448, 448], (Kind::Float, Device::Cpu));
        let base = {
            let (plain, _) = InternVl::load(&dir, Kind::Float, Device::Cpu).unwrap();
            tch::no_grad(|| plain.image_embeddings(&px)).unwrap()
        };
        let adapted = tch::no_grad(|| m.image_embeddings(&px)).unwrap();
        assert!(rel_err(&adapted, &base) > 1e-3, "the adapters change the image embeddings");
        let out = std::env::temp_dir().join(format!("ogd-vision-lora-{}", std::process::id()));
        save_peft(&mut m, &cfg, "tiny", &out).unwrap();
        let (mut again, _) = InternVl::load(&dir, Kind::Float, Device::Cpu).unwrap();
        load_peft(&mut again, &out).unwrap();
        let reloaded = tch::no_grad(|| again.image_embeddings(&px)).unwrap();
        assert!(rel_err(&reloaded, &adapted) < 1e-6);
        let _ = std::fs::remove_dir_all(&out);
    }

    /// Every layout and both vision styles against transformers' InternVLForConditionalGeneration (f32).
    #[test]
    fn matches_transformers_in_every_layout() {
        for (dir, reference, layout) in [
            ("internvl-300m-hub", "internvl-300m-hub", Layout::HfHub),
            ("internvl-300m-inmem", "internvl-300m-hub", Layout::HfInMemory),
            ("internvl-300m-original", "internvl-300m-hub", Layout::Original),
            ("internvl-6b-hub", "internvl-6b-hub", Layout::HfHub),
            ("internvl-6b-original", "internvl-6b-hub", Layout::Original),
        ] {
            let (model, ckpt) = InternVl::load(&fixture(dir), Kind::Float, Device::Cpu).unwrap();
            assert_eq!(model.layout, layout, "{dir}");
            let r = Checkpoint::open(&fixture(reference).join("reference.safetensors")).unwrap();
            let ids = r.load("input_ids", Kind::Int64, Device::Cpu).unwrap();
            let px = r.load("pixel_values", Kind::Float, Device::Cpu).unwrap();
            let (h, logits) = tch::no_grad(|| model.forward(&ids, Some(&px))).unwrap();
            let unused: Vec<String> = ckpt.unused().into_iter().filter(|k| !["input_ids", "pixel_values", "last_hidden_state", "logits"].contains(&k.as_str())).collect();
            assert!(unused.is_empty(), "{dir}: unused {unused:?}");
            let eh = rel_err(&h, &r.load("last_hidden_state", Kind::Float, Device::Cpu).unwrap());
            let el = rel_err(&logits, &r.load("logits", Kind::Float, Device::Cpu).unwrap());
            assert!(eh < 1e-5 && el < 1e-5, "{dir}: hidden {eh:.2e}, logits {el:.2e}");
        }
    }

    #[test]
    fn image_token_count_is_checked() {
        let (model, _) = InternVl::load(&fixture("internvl-300m-original"), Kind::Float, Device::Cpu).unwrap();
        let r = Checkpoint::open(&fixture("internvl-300m-hub").join("reference.safetensors")).unwrap();
        let ids = r.load("input_ids", Kind::Int64, Device::Cpu).unwrap();
        let px = r.load("pixel_values", Kind::Float, Device::Cpu).unwrap().narrow(0, 0, 1);
        let e = tch::no_grad(|| model.forward(&ids, Some(&px))).err().unwrap().to_string();
        assert!(e.contains("512 <IMG_CONTEXT> tokens for 256 image embeddings"), "{e}");
    }

    #[test]
    fn renamer_maps_every_part() {
        let r = Layout::HfInMemory.renamer();
        assert_eq!(r("vision_model.encoder.layers.3.attn.proj.weight"), "model.vision_tower.encoder.layer.3.attention.projection_layer.weight");
        assert_eq!(r("vision_model.encoder.layers.0.ls2"), "model.vision_tower.encoder.layer.0.lambda_2");
        assert_eq!(r("mlp1.3.bias"), "model.multi_modal_projector.linear_2.bias");
        assert_eq!(r("language_model.model.norm.weight"), "model.language_model.norm.weight");
        assert_eq!(Layout::HfHub.renamer()("language_model.lm_head.weight"), "language_model.lm_head.weight");
        assert_eq!(r("language_model.lm_head.weight"), "lm_head.weight");
    }
}
