//! `ogd forward`: run a model on saved inputs and save its hidden states and logits.

use std::path::{Path, PathBuf};
use std::sync::Arc;

use anyhow::{bail, Context};
use ogd_checkpoints::safetensors::{save, Checkpoint};
use ogd_checkpoints::weights::{Source, Weights};
use ogd_models::internvl::InternVl;
use ogd_models::qwen2::{Qwen2, Qwen2Config};

#[allow(clippy::large_enum_variant)] // one per process
pub enum Model {
    Qwen2(Qwen2),
    InternVl(InternVl),
}
use tch::{Device, Kind};

#[derive(clap::Args, Debug)]
pub struct ForwardArgs {
    /// Model folder: config.json and safetensors (one file, or shards with the index).
    #[arg(long)]
    pub model: PathBuf,
    /// A PEFT LoRA adapter folder (adapter_config.json + adapter_model.safetensors) to apply.
    #[arg(long)]
    pub adapter: Option<PathBuf>,
    /// safetensors with `input_ids` [B, S] int64, and for InternVL optionally `pixel_values` [N, 3, 448, 448].
    #[arg(long)]
    pub input: PathBuf,
    /// safetensors to write: `last_hidden_state` [B, S, H] (after the final norm) and `logits` [B, S, V], f32.
    #[arg(long)]
    pub out: PathBuf,
    #[arg(long, value_enum, default_value = "f32")]
    pub dtype: Dtype,
    #[arg(long, value_enum, default_value = "cpu")]
    pub device: crate::config::DeviceChoice,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum Dtype {
    F32,
    Bf16,
}

impl Dtype {
    /// `choice`'s kind, else bf16 on a GPU and f32 on the CPU (what a served or benched model runs in).
    pub fn or_default_for(choice: Option<Dtype>, device: Device) -> Kind {
        match choice {
            Some(d) => d.kind(),
            None if device.is_cuda() => Kind::BFloat16,
            None => Kind::Float,
        }
    }

    pub fn kind(self) -> Kind {
        match self {
            Dtype::F32 => Kind::Float,
            Dtype::Bf16 => Kind::BFloat16,
        }
    }
}

impl Model {
    /// A model folder by its config's architecture: Qwen2ForCausalLM, or InternVL in either flavour
    /// and any layout. `skeleton`: the module tree only, every tensor a broadcast zero (`ogd export`).
    pub fn open(dir: &Path, kind: Kind, device: Device, skeleton: bool) -> anyhow::Result<(Model, Arc<Checkpoint>)> {
        let config_path = dir.join("config.json");
        let config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&config_path).with_context(|| format!("reading {}", config_path.display()))?)
            .with_context(|| format!("{}: not JSON", config_path.display()))?;
        let arch = config["architectures"][0].as_str().unwrap_or("").to_string();
        Ok(match arch.as_str() {
            "Qwen2ForCausalLM" => {
                let cfg = Qwen2Config::from_file(&config_path)?;
                let ckpt = Arc::new(Checkpoint::open(dir)?);
                let w = Weights::new(Source::Checkpoint(ckpt.clone()), kind, device);
                let m = Qwen2::new(&if skeleton { w.skeleton() } else { w }, &cfg)?;
                (Model::Qwen2(m), ckpt)
            }
            "InternVLChatModel" | "InternVLForConditionalGeneration" => {
                let (m, ckpt) = if skeleton { InternVl::skeleton(dir, kind)? } else { InternVl::load(dir, kind, device)? };
                tracing::info!(layout = ?m.layout, "InternVL checkpoint");
                (Model::InternVl(m), ckpt)
            }
            other => bail!("{}: architecture {other:?}: expected Qwen2ForCausalLM, InternVLChatModel or InternVLForConditionalGeneration", config_path.display()),
        })
    }

    pub fn vocab_size(&self) -> i64 {
        match self {
            Model::Qwen2(m) => m.cfg.vocab_size,
            Model::InternVl(m) => m.cfg.llm.vocab_size,
        }
    }

    /// Apply a PEFT adapter folder: every tensor must find its layer and shape.
    pub fn load_adapter(&mut self, dir: &Path) -> anyhow::Result<ogd_models::lora::LoraConfig> {
        match self {
            Model::Qwen2(m) => ogd_models::lora::load_peft(m, dir),
            Model::InternVl(m) => ogd_models::lora::load_peft(m, dir),
        }
        .with_context(|| format!("loading the adapter {}", dir.display()))
    }

    /// Each adapter by the stored name of the weight it adapts.
    pub fn adapters_by_weight_key(&mut self) -> anyhow::Result<std::collections::BTreeMap<String, ogd_models::lora::MergeDelta>> {
        Ok(match self {
            Model::Qwen2(m) => ogd_models::lora::by_weight_key(m),
            Model::InternVl(m) => ogd_models::lora::by_weight_key(m),
        }?)
    }
}

pub fn run(a: &ForwardArgs) -> anyhow::Result<()> {
    let _span = tracing::info_span!("forward", model = %a.model.display()).entered();
    let kind = match a.dtype {
        Dtype::F32 => Kind::Float,
        Dtype::Bf16 => Kind::BFloat16,
    };
    let device = a.device.resolve("--device")?;
    let (model, ckpt) = Model::open(&a.model, kind, device, false)?;
    let vocab = model.vocab_size();
    let mut model = model;
    if let Some(dir) = &a.adapter {
        let cfg = model.load_adapter(dir)?;
        tracing::info!(r = cfg.r, alpha = cfg.lora_alpha, "LoRA adapter {}", dir.display());
    }
    let unused = ckpt.unused();
    if !unused.is_empty() {
        tracing::warn!("{} checkpoint tensors unused, e.g. {}", unused.len(), unused[0]);
    }
    let input = Checkpoint::open(&a.input)?;
    let shape = input.shape("input_ids").with_context(|| format!("{}: no `input_ids` tensor", a.input.display()))?;
    anyhow::ensure!(shape.len() == 2, "{}: `input_ids` has shape {shape:?}, expected [B, S]", a.input.display());
    let ids = input.load("input_ids", Kind::Int64, device)?;
    let max = i64::try_from(ids.max())?;
    anyhow::ensure!(max < vocab && i64::try_from(ids.min())? >= 0, "{}: token ids must be in [0, {vocab}), found up to {max}", a.input.display());
    let pixels = if input.contains("pixel_values") { Some(input.load("pixel_values", kind, device)?) } else { None };
    let (h, logits) = tch::no_grad(|| match &model {
        Model::Qwen2(m) => m.forward(&ids),
        Model::InternVl(m) => m.forward(&ids, pixels.as_ref()),
    })
    .with_context(|| format!("running {}", a.model.display()))?;
    let (h, logits) = (h.to_kind(Kind::Float), logits.to_kind(Kind::Float));
    save(&a.out, &[("last_hidden_state", &h), ("logits", &logits)], None)?;
    tracing::info!(batch = shape[0], seq = shape[1], "wrote {}", a.out.display());
    Ok(())
}
