//! ogd-models: the networks of the paper as plain tch module trees loaded by Hugging Face key names.
//!
//! [`qwen2`]: the Qwen2 decoder (GQA, RoPE, RMSNorm, q/k/v bias) whose layers [`layer_loop`] runs one
//! by one, so the parallel crate can drive them (fetch a layer's weights, run it, release them);
//! [`decode`]: fast generation (a static KV cache, the decode step as a CUDA graph); [`batcher`]:
//! continuous batching over that cache (requests join and leave at token boundaries);
//! [`intern_vit`] and [`internvl`]: the vision tower, the projector and their composition; [`lora`]:
//! adapters in PEFT's format (one adapter and its dropout: [`adapter`]); [`realnum`]: the RealNum-Decoder (state CNN, action query, waypoint GRU)
//! over an InternVL backbone. Model files hold only the math: sharding, offload and checkpointing are
//! applied from outside.

pub mod adapter;
pub mod batcher;
pub mod decode;
pub mod intern_vit;
pub mod internvl;
pub mod layer_loop;
pub mod lora;
pub mod nn;
pub mod qwen2;
pub mod realnum;

#[cfg(test)]
pub(crate) mod test_util {
    /// A model fixture of tests/fixtures/models (made by scripts/reference/tiny_models.py).
    pub fn fixture(name: &str) -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/models").join(name)
    }

    /// A tiny Qwen2 fixture (f32, CPU).
    pub fn tiny_qwen2(name: &str) -> crate::qwen2::Qwen2 {
        use ogd_checkpoints::weights::{Source, Weights};
        let dir = fixture(name);
        let cfg = crate::qwen2::Qwen2Config::from_file(&dir.join("config.json")).unwrap();
        let ckpt = std::sync::Arc::new(ogd_checkpoints::safetensors::Checkpoint::open(&dir.join("model.safetensors")).unwrap());
        crate::qwen2::Qwen2::new(&Weights::new(Source::Checkpoint(ckpt), tch::Kind::Float, tch::Device::Cpu), &cfg).unwrap()
    }

    /// ||a - b|| / ||b||.
    pub fn rel_err(a: &tch::Tensor, b: &tch::Tensor) -> f64 {
        f64::try_from((a - b).norm()).unwrap() / f64::try_from(b.norm()).unwrap()
    }
}

#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    #[error("{path}: {message}")]
    Config { path: std::path::PathBuf, message: String },
    #[error("{0}")]
    Input(String),
    #[error(transparent)]
    Checkpoint(#[from] ogd_checkpoints::CheckpointError),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
    /// CUDA graphs and kernels (`ogd_ops`).
    #[error(transparent)]
    Ops(#[from] ogd_ops::OpsError),
    /// A layer store (offload, ZeRO-3) could not fetch or release a layer.
    #[error("layer store, layer {layer}: {message}")]
    Store { layer: usize, message: String },
}

pub type Result<T, E = ModelError> = std::result::Result<T, E>;
