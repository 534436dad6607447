//! `ogd model init-decoder`: a RealNum-Decoder folder from a backbone folder and a fresh head.
//! `ogd model init`: a randomly initialised model folder (config.json + model.safetensors, and the
//! tokenizer when given) from a config, in the layout the config's architecture implies; it loads
//! through the same code as a downloaded checkpoint. Used for the tiny pipeline and for tests.

use std::path::PathBuf;

use anyhow::{bail, Context};
use ogd_checkpoints::safetensors::save;
use ogd_checkpoints::weights::{Source, Weights};
use ogd_models::internvl::{InternVl, InternVlConfig, Layout};
use ogd_models::qwen2::{Qwen2, Qwen2Config};
use tch::{Device, Kind};

#[derive(clap::Subcommand, Debug)]
pub enum ModelCommand {
    /// Write a model with random weights (N(0, std) matrices, unit norms) for a config.json.
    Init(InitArgs),
    /// Make a RealNum-Decoder folder from an InternVL backbone folder (e.g. InternVL3-1B): its files
    /// plus a freshly initialised head in realnum/.
    InitDecoder(InitDecoderArgs),
}

#[derive(clap::Args, Debug)]
pub struct InitDecoderArgs {
    /// InternVL model folder (config.json + safetensors, any layout; tokenizer.json is copied too).
    #[arg(long)]
    pub backbone: PathBuf,
    /// Output folder (created; an existing realnum/ there is an error).
    #[arg(long)]
    pub out: PathBuf,
    /// realnum/config.json to use (state CNN channels, GRU size, scales); default: the built-in sizes.
    #[arg(long)]
    pub head_config: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: i64,
}

#[derive(clap::Args, Debug)]
pub struct InitArgs {
    /// config.json of an InternVLChatModel or a Qwen2ForCausalLM.
    #[arg(long)]
    pub config: PathBuf,
    /// Output folder (created; an existing model.safetensors there is an error).
    #[arg(long)]
    pub out: PathBuf,
    /// Copy this tokenizer.json into the folder.
    #[arg(long)]
    pub tokenizer: Option<PathBuf>,
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[arg(long, default_value_t = 0.02)]
    pub std: f64,
    /// The weights' dtype in model.safetensors: bf16 as released checkpoints are (half the bytes:
    /// an 8B model in 16 GB), f32 for the exact CPU tests. Matrices are drawn in f32 either way.
    #[arg(long, value_enum, default_value_t = crate::forward::Dtype::F32)]
    pub dtype: crate::forward::Dtype,
}

pub fn run(cmd: &ModelCommand) -> anyhow::Result<()> {
    match cmd {
        ModelCommand::Init(a) => init(a),
        ModelCommand::InitDecoder(a) => init_decoder(a),
    }
}

fn init_decoder(a: &InitDecoderArgs) -> anyhow::Result<()> {
    use ogd_models::realnum::{fresh_head, save_head, RealNumConfig, RealNumDecoder};
    if a.out.join("realnum").exists() {
        bail!("{} exists: choose another --out or delete it", a.out.join("realnum").display());
    }
    let cfg = match &a.head_config {
        Some(p) => RealNumConfig::from_file(p)?,
        None => RealNumConfig::default(),
    };
    let backbone = InternVlConfig::from_file(&a.backbone.join("config.json")).with_context(|| format!("--backbone {}", a.backbone.display()))?;
    let head = fresh_head(&cfg, backbone.llm.hidden_size, a.seed)?;
    // The backbone's files as they are (no re-encoding): config, weights, tokenizer.
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let mut copied = 0;
    for e in std::fs::read_dir(&a.backbone).with_context(|| format!("reading {}", a.backbone.display()))? {
        let p = e?.path();
        let name = p.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        if p.is_file() && (name.ends_with(".safetensors") || name.ends_with(".json")) {
            std::fs::copy(&p, a.out.join(&name)).with_context(|| format!("copying {}", p.display()))?;
            copied += 1;
        }
    }
    save_head(&a.out, &cfg, &head)?;
    // It must load as a decoder: check now rather than at the first training step.
    let (m, _) = RealNumDecoder::load(&a.out, Kind::Float, Device::Cpu).with_context(|| format!("loading the new decoder {}", a.out.display()))?;
    let params: i64 = m.head_parameters().iter().map(|(_, t)| t.numel() as i64).sum();
    tracing::info!(files = copied, head_params = params, "wrote the decoder {}", a.out.display());
    Ok(())
}

fn init(a: &InitArgs) -> anyhow::Result<()> {
    let weights_path = a.out.join("model.safetensors");
    if weights_path.exists() {
        bail!("{} exists: choose another --out or delete it", weights_path.display());
    }
    let text = std::fs::read_to_string(&a.config).with_context(|| format!("reading {}", a.config.display()))?;
    let v: serde_json::Value = serde_json::from_str(&text).with_context(|| format!("{}: not JSON", a.config.display()))?;
    let arch = v["architectures"][0].as_str().unwrap_or("").to_string();
    let (w, rec) = Weights::new(Source::Random { seed: a.seed, std: a.std }, a.dtype.kind(), Device::Cpu).recording();
    match arch.as_str() {
        "InternVLChatModel" => {
            let cfg = InternVlConfig::from_file(&a.config)?;
            InternVl::new(&w.with_renamer(Layout::Original.renamer()), cfg, Layout::Original)?;
        }
        "Qwen2ForCausalLM" => {
            Qwen2::new(&w, &Qwen2Config::from_file(&a.config)?)?;
        }
        other => bail!("{}: architecture {other:?}: `model init` makes InternVLChatModel or Qwen2ForCausalLM", a.config.display()),
    }
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    let tensors = std::mem::take(&mut *rec.lock().expect("recorder"));
    let refs: Vec<(&str, &tch::Tensor)> = tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
    save(&weights_path, &refs, None)?;
    std::fs::write(a.out.join("config.json"), text).with_context(|| format!("writing {}/config.json", a.out.display()))?;
    if let Some(t) = &a.tokenizer {
        std::fs::copy(t, a.out.join("tokenizer.json")).with_context(|| format!("copying {}", t.display()))?;
    }
    let params: i64 = tensors.iter().map(|(_, t)| t.numel() as i64).sum();
    tracing::info!(tensors = tensors.len(), params, "wrote {}", a.out.display());
    Ok(())
}
