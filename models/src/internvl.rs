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
    pub fn from_file(path: &Path) -> Result<InternVlConfig> {
        let bad = |m: String| ModelError::Config { path: path.into(), message: m };
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| bad(format!("not JSON: {e}")))?;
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
}

impl InternVl {
    /// Load a model folder (config.json + safetensors) in any layout.
    pub fn load(dir: &Path, kind: Kind, device: Device) -> Result<(InternVl, Arc<Checkpoint>)> {
        let cfg = InternVlConfig::from_file(&dir.join("config.json"))?;
        let ckpt = Arc::new(Checkpoint::open(dir)?);
        let layout = Layout::detect(&ckpt).ok_or_else(|| ModelError::Config {
            path: dir.into(),
            message: "no vision tower found: expected vision_model.embeddings.class_embedding, vision_tower.embeddings.cls_token or model.vision_tower.embeddings.cls_token".into(),
        })?;
        let w = Weights::new(Source::Checkpoint(ckpt.clone()), kind, device).with_renamer(layout.renamer());
        Ok((Self::new(&w, cfg, layout)?, ckpt))
    }

    /// Build from `w` at the root of the original module tree.
    pub fn new(w: &Weights, cfg: InternVlConfig, layout: Layout) -> Result<InternVl> {
        let vision_model = InternVit::new(&w.pp("vision_model"), &cfg.vision)?;
        let mlp1 = Projector::new(&w.pp("mlp1"), 4 * cfg.vision.hidden_size, cfg.llm.hidden_size)?;
        let language_model = Qwen2::new(&w.pp("language_model"), &cfg.llm)?;
        Ok(InternVl { cfg, layout, vision_model, mlp1, language_model })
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
        let img = self.image_embeddings(&pixels.f_to_kind(embeds.kind())?)?;
        let h = embeds.size()[2];
        let img = img.f_reshape([-1, h])?;
        if img.size()[0] != n_tokens {
            return Err(ModelError::Input(format!(
                "{n_tokens} <IMG_CONTEXT> tokens for {} image embeddings ({} tiles x 256)",
                img.size()[0],
                pixels.size()[0]
            )));
        }
        // Row-major (batch, seq) order of the mask matches the tile order of the embeddings.
        Ok(embeds.f_masked_scatter(&mask.f_unsqueeze(-1)?.f_expand_as(&embeds)?, &img)?)
    }

    /// (last_hidden_state after the final norm, logits).
    pub fn forward(&self, input_ids: &Tensor, pixel_values: Option<&Tensor>) -> Result<(Tensor, Tensor)> {
        self.language_model.forward_embeds(&self.embed(input_ids, pixel_values)?)
    }
}

impl crate::lora::LoraTargets for InternVl {
    /// The LLM's linears, named as the PEFT wrapper of this flavour names them:
    /// `language_model.model.layers.{i}...` (original) or `model.language_model.layers.{i}...` (HF).
    fn linears_mut(&mut self) -> Vec<(String, &mut crate::nn::Linear)> {
        let prefix = match self.layout {
            Layout::Original => "language_model.model.",
            Layout::HfHub | Layout::HfInMemory => "model.language_model.",
        };
        self.language_model.linears_under(prefix)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    use crate::test_util::{fixture, rel_err};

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
