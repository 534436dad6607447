//! ogd-checkpoints: what goes to and comes from disk for models and runs.
//!
//! [`safetensors`]: Hugging Face checkpoints (one file or shards with `model.safetensors.index.json`),
//! memory-mapped, each tensor converted to the target dtype and device on its own (never two full
//! copies of the model in memory); [`weights`]: loading by name through prefixes that follow the module
//! tree, with the shape checked and missing or unused keys reported, or as a skeleton (shapes without
//! memory); [`safetensors::save_sharded`]: a model written as `save_pretrained` lays it out. The
//! resumable training state of a run comes next.

pub mod crc;
pub mod run;
pub mod safetensors;
pub mod weights;

use std::path::PathBuf;

#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("{path}: {source}")]
    Io { path: PathBuf, source: std::io::Error },
    #[error("{path}: {message}")]
    Format { path: PathBuf, message: String },
    #[error("checkpoint has no tensor `{name}`{hint}")]
    Missing { name: String, hint: String },
    #[error("tensor `{name}`: expected shape {expected:?}, found {found:?} in {path}")]
    Shape { name: String, expected: Vec<i64>, found: Vec<i64>, path: PathBuf },
    #[error("tensor `{name}` in {path}: dtype {dtype} is not supported")]
    Dtype { name: String, dtype: String, path: PathBuf },
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

pub type Result<T, E = CheckpointError> = std::result::Result<T, E>;
