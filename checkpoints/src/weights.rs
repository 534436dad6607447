//! Loading by name: a path of prefixes that follows the module tree (`w.pp("model").pp(3)`), so every
//! key is the Hugging Face name with no mapping table; `get` checks the shape and names the full key.

use std::sync::Arc;

use tch::{Device, Kind, Tensor};

use ogd_ops::rng::Key;

use crate::safetensors::Checkpoint;
use crate::{CheckpointError, Result};

/// Where weights come from.
#[derive(Clone)]
pub enum Source {
    Checkpoint(Arc<Checkpoint>),
    /// Random initialisation (benchmarks, tests): N(0, std) for matrices, ones for norm weights, zeros
    /// for biases, seeded by the key so the same config gives the same model.
    Random { seed: u64, std: f64 },
}

/// Maps a module-tree name to the name a checkpoint layout stores it under (one renamer per layout,
/// instead of branches in the model code).
pub type Renamer = Arc<dyn Fn(&str) -> String + Send + Sync>;

/// A position in the module tree, with the dtype and device weights are loaded to.
#[derive(Clone)]
pub struct Weights {
    source: Source,
    prefix: String,
    rename: Option<Renamer>,
    record: Option<Recorder>,
    /// Module-tree names under this prefix come as skeletons, the rest loaded ([`Weights::skeleton_under`];
    /// "" for all: [`Weights::skeleton`]).
    skeleton_under: Option<Arc<str>>,
    pub kind: Kind,
    pub device: Device,
}

/// Every (module-tree name, tensor) handed out by a recording [`Weights`], in order, from either
/// source: how a randomly initialised model is saved as a checkpoint (`ogd model init`), and how a
/// loaded model names its tensors (the decoder's `train_vision`).
pub type Recorder = Arc<std::sync::Mutex<Vec<(String, Tensor)>>>;

/// How a randomly initialised weight is filled.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Init {
    Normal,
    Ones,
    Zeros,
}

impl Weights {
    pub fn new(source: Source, kind: Kind, device: Device) -> Weights {
        Weights { source, prefix: String::new(), rename: None, record: None, skeleton_under: None, kind, device }
    }

    /// The same weights, remembering each tensor they give out (shallow handles) in the recorder.
    pub fn recording(self) -> (Weights, Recorder) {
        let r: Recorder = Default::default();
        (Weights { record: Some(r.clone()), ..self }, r)
    }

    /// The same weights read through `rename` (module-tree name -> stored name).
    pub fn with_renamer(self, rename: Renamer) -> Weights {
        Weights { rename: Some(rename), ..self }
    }

    /// The model's structure without its memory: names and shapes are checked against the checkpoint
    /// as in a real load, but each tensor is one zero broadcast to its shape (stride 0, one element).
    /// For work that needs the module tree and not the values: which stored tensor a module reads
    /// (`ogd export` merging adapters into an 8B model while streaming the checkpoint).
    pub fn skeleton(self) -> Weights {
        self.skeleton_under("")
    }

    /// Skeletons (as [`Weights::skeleton`]) for the module-tree names that start with `prefix`, real
    /// tensors for the rest: a model whose LLM layers each ZeRO-3 rank then reads only its slice of
    /// (`ogd_parallel::zero3::ShardedLayers::from_checkpoint`), never the whole layer.
    pub fn skeleton_under(self, prefix: &str) -> Weights {
        Weights { skeleton_under: Some(prefix.into()), ..self }
    }

    /// Descend into a sub-module: `pp("layers").pp(0)`.
    pub fn pp(&self, name: impl std::fmt::Display) -> Weights {
        let prefix = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        Weights { prefix, ..self.clone() }
    }

    /// The stored key of `name` under this prefix.
    pub fn key(&self, name: &str) -> String {
        let k = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
        match &self.rename {
            Some(r) => r(&k),
            None => k,
        }
    }

    pub fn contains(&self, name: &str) -> bool {
        match &self.source {
            Source::Checkpoint(c) => c.contains(&self.key(name)),
            Source::Random { .. } => true,
        }
    }

    /// Weight `name` under this prefix, of exactly `shape`.
    pub fn get(&self, name: &str, shape: &[i64], init: Init) -> Result<Tensor> {
        let key = self.key(name);
        let t = match &self.source {
            Source::Checkpoint(c) => {
                let found = c.shape(&key).ok_or_else(|| CheckpointError::Missing { name: key.clone(), hint: String::new() })?;
                if found != shape {
                    return Err(CheckpointError::Shape { name: key.clone(), expected: shape.to_vec(), found, path: c.file_of(&key).unwrap_or(std::path::Path::new("?")).into() });
                }
                let tree = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
                if self.skeleton_under.as_deref().is_some_and(|p| tree.starts_with(p)) {
                    Tensor::f_zeros([], (self.kind, self.device))?.f_expand(shape, false)?
                } else {
                    c.load(&key, self.kind, self.device)?
                }
            }
            Source::Random { seed, std } => match init {
                Init::Ones => Tensor::f_ones(shape, (self.kind, self.device))?,
                Init::Zeros => Tensor::f_zeros(shape, (self.kind, self.device))?,
                // Keyed by the seed and the tensor's name, so the values do not depend on the
                // loading order or the thread; drawn on the target device (a 7B model in seconds).
                Init::Normal => (ogd_ops::rng::normal(Key::new(*seed).fold_str(&key), shape, Kind::Float, self.device)? * *std).f_to_kind(self.kind)?,
            },
        };
        if let Some(r) = &self.record {
            let tree = if self.prefix.is_empty() { name.to_string() } else { format!("{}.{name}", self.prefix) };
            r.lock().expect("recorder poisoned").push((tree, t.shallow_clone()));
        }
        Ok(t)
    }

    /// Like `get` when the checkpoint has the key, else None (optional biases).
    pub fn get_opt(&self, name: &str, shape: &[i64], init: Init) -> Result<Option<Tensor>> {
        if self.contains(name) { self.get(name, shape, init).map(Some) } else { Ok(None) }
    }

    /// Keys of the checkpoint never loaded (empty for random weights).
    pub fn unused(&self) -> Vec<String> {
        match &self.source {
            Source::Checkpoint(c) => c.unused(),
            Source::Random { .. } => Vec::new(),
        }
    }
}
