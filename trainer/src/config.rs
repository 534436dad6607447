//! Job files: TOML parsed into typed, documented sections, with command-line overrides.
//!
//! `load` reads the file, applies each `--set key.path=value` (the value is a TOML literal; bare words
//! are strings), then deserializes into the stage's config type. Every section denies unknown keys, and
//! an error names the file (or the override), the dotted key and what was expected. `validate` then
//! checks what types cannot (ranges, sums, the world size).

use std::fmt;
use std::path::{Path, PathBuf};

use serde::de::DeserializeOwned;
use serde::{Deserialize, Serialize};

/// A config error that says where: the file or the override, the key, and what was wrong.
#[derive(Debug, thiserror::Error)]
pub enum ConfigError {
    #[error("cannot read config file {path}: {source}")]
    Read { path: PathBuf, source: std::io::Error },
    #[error("config file {path}: not valid TOML: {message}")]
    Syntax { path: PathBuf, message: String },
    #[error("--set {arg:?}: expected KEY=VALUE with a dotted key, e.g. optimizer.lr=1e-4")]
    BadOverride { arg: String },
    #[error("--set {arg:?}: `{key}` is not a table, so it has no key `{rest}`")]
    OverrideThroughValue { arg: String, key: String, rest: String },
    #[error("{origin}: key `{key}`: {message}")]
    Invalid { origin: Origin, key: String, message: String },
}

/// Where a value came from.
#[derive(Debug, Clone)]
pub enum Origin {
    File(PathBuf),
    Override(String),
    Defaults,
}

impl fmt::Display for Origin {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            Origin::File(p) => write!(f, "config file {}", p.display()),
            Origin::Override(a) => write!(f, "--set {a}"),
            Origin::Defaults => write!(f, "built-in defaults"),
        }
    }
}

/// Semantic checks that follow parsing. Errors name the dotted key.
pub trait Validate {
    fn validate(&self) -> Result<(), (String, String)>;
}

/// Read `path` (or start from the defaults), apply `overrides`, deserialize and validate.
pub fn load<T: DeserializeOwned + Validate>(path: Option<&Path>, overrides: &[String]) -> Result<T, ConfigError> {
    let mut table = match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|source| ConfigError::Read { path: p.into(), source })?;
            text.parse::<toml::Table>().map_err(|e| ConfigError::Syntax { path: p.into(), message: e.to_string() })?
        }
        None => toml::Table::new(),
    };
    let mut set_keys = Vec::new();
    for arg in overrides {
        let key = apply_override(&mut table, arg)?;
        set_keys.push((key, arg.clone()));
    }
    let file_origin = path.map(|p| Origin::File(p.into())).unwrap_or(Origin::Defaults);
    // The override that set a key (or a table above it) is the origin of an error at that key.
    let origin_of = |key: &str| -> Origin {
        set_keys
            .iter()
            .rev()
            .find(|(k, _)| key == k || key.starts_with(&format!("{k}.")))
            .map(|(_, a)| Origin::Override(a.clone()))
            .unwrap_or_else(|| file_origin.clone())
    };
    let value = toml::Value::Table(table);
    let cfg: T = serde_path_to_error::deserialize(value).map_err(|e| {
        let key = e.path().to_string();
        let message = e.inner().to_string();
        ConfigError::Invalid { origin: origin_of(&key), key, message }
    })?;
    cfg.validate().map_err(|(key, message)| ConfigError::Invalid { origin: origin_of(&key), key, message })?;
    Ok(cfg)
}

/// Apply one `a.b.c=value` to `table`; returns the dotted key.
fn apply_override(table: &mut toml::Table, arg: &str) -> Result<String, ConfigError> {
    let bad = || ConfigError::BadOverride { arg: arg.to_string() };
    let (key, raw) = arg.split_once('=').ok_or_else(bad)?;
    let key = key.trim();
    let parts: Vec<&str> = key.split('.').collect();
    if key.is_empty() || parts.iter().any(|p| p.is_empty()) {
        return Err(bad());
    }
    let value = parse_value(raw.trim());
    let mut node = table;
    for (i, part) in parts[..parts.len() - 1].iter().enumerate() {
        let entry = node.entry(part.to_string()).or_insert_with(|| toml::Value::Table(toml::Table::new()));
        node = match entry {
            toml::Value::Table(t) => t,
            _ => {
                return Err(ConfigError::OverrideThroughValue {
                    arg: arg.to_string(),
                    key: parts[..=i].join("."),
                    rest: parts[i + 1..].join("."),
                })
            }
        };
    }
    node.insert(parts[parts.len() - 1].to_string(), value);
    Ok(key.to_string())
}

/// A TOML literal (`1e-4`, `true`, `[1, 2]`, `"x"`), or else the text as a string (`cpu`).
fn parse_value(raw: &str) -> toml::Value {
    format!("v = {raw}")
        .parse::<toml::Table>()
        .ok()
        .and_then(|mut t| t.remove("v"))
        .unwrap_or_else(|| toml::Value::String(raw.to_string()))
}

// ---------------------------------------------------------------------------------------------
// Sections shared by every training stage.

/// `[run]`: where a run lives and what makes it repeatable.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct RunConfig {
    /// Run name; the run folder is `out_dir/name`.
    pub name: String,
    /// Parent folder of run folders.
    pub out_dir: PathBuf,
    /// Seed of every random choice (init, data order, dropout).
    pub seed: u64,
    /// Where compute runs.
    pub device: DeviceChoice,
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig { name: "run".into(), out_dir: "runs".into(), seed: 0, device: DeviceChoice::Auto }
    }
}

impl RunConfig {
    #[allow(dead_code)] // the training stages open it
    pub fn dir(&self) -> PathBuf {
        self.out_dir.join(&self.name)
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// CUDA when a device is visible, else the CPU.
    Auto,
    Cpu,
    Cuda,
}

/// `[optimizer]`: AdamW.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimizerConfig {
    pub lr: f64,
    pub betas: [f64; 2],
    pub eps: f64,
    pub weight_decay: f64,
    /// Clip the global gradient norm to this; none to disable.
    pub grad_clip: Option<f64>,
}

impl Default for OptimizerConfig {
    fn default() -> Self {
        OptimizerConfig { lr: 5e-5, betas: [0.9, 0.999], eps: 1e-8, weight_decay: 0.0, grad_clip: Some(1.0) }
    }
}

/// `[schedule]`: linear warm-up, then decay to `min_lr_ratio * lr`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ScheduleConfig {
    pub epochs: u32,
    /// Stop after this many optimizer steps, if set (overrides epochs).
    pub max_steps: Option<u64>,
    pub warmup_steps: u64,
    pub decay: Decay,
    pub min_lr_ratio: f64,
}

impl Default for ScheduleConfig {
    fn default() -> Self {
        ScheduleConfig { epochs: 1, max_steps: None, warmup_steps: 0, decay: Decay::Cosine, min_lr_ratio: 0.0 }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Decay {
    Constant,
    Linear,
    Cosine,
}

/// `[parallel]`: batch layout and ZeRO, with DeepSpeed's names.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ParallelConfig {
    /// Global batch per optimizer step (samples over all ranks and accumulation steps).
    pub train_batch_size: u32,
    pub train_micro_batch_size_per_gpu: u32,
    /// Derived from the two above and the world size when not set; checked when set.
    pub gradient_accumulation_steps: Option<u32>,
    pub zero_optimization: ZeroConfig,
    pub bf16: Bf16Config,
}

impl Default for ParallelConfig {
    fn default() -> Self {
        ParallelConfig {
            train_batch_size: 8,
            train_micro_batch_size_per_gpu: 1,
            gradient_accumulation_steps: None,
            zero_optimization: ZeroConfig::default(),
            bf16: Bf16Config::default(),
        }
    }
}

impl ParallelConfig {
    /// Micro-batches per optimizer step on each rank, for `world_size` ranks.
    pub fn accumulation_steps(&self, world_size: u32) -> Result<u32, (String, String)> {
        let per_step = self.train_micro_batch_size_per_gpu * world_size;
        if per_step == 0 || self.train_batch_size % per_step != 0 {
            return Err((
                "parallel.train_batch_size".into(),
                format!(
                    "{} is not a multiple of train_micro_batch_size_per_gpu ({}) x world size ({world_size})",
                    self.train_batch_size, self.train_micro_batch_size_per_gpu
                ),
            ));
        }
        let derived = self.train_batch_size / per_step;
        match self.gradient_accumulation_steps {
            Some(g) if g != derived => Err((
                "parallel.gradient_accumulation_steps".into(),
                format!(
                    "{g} disagrees with train_batch_size / (micro batch x world size) = {} / ({} x {world_size}) = {derived}",
                    self.train_batch_size, self.train_micro_batch_size_per_gpu
                ),
            )),
            _ => Ok(derived),
        }
    }
}

/// `[parallel.zero_optimization]`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ZeroConfig {
    /// 0: replicate everything; 1: shard optimizer state; 2: and gradients; 3: and parameters.
    pub stage: ZeroStage,
    pub offload_optimizer: Offload,
    pub offload_param: Offload,
}

impl Default for ZeroConfig {
    fn default() -> Self {
        ZeroConfig { stage: ZeroStage(0), offload_optimizer: Offload::default(), offload_param: Offload::default() }
    }
}

/// A ZeRO stage, 0 to 3.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct ZeroStage(pub u8);

impl<'de> Deserialize<'de> for ZeroStage {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = u8::deserialize(d)?;
        if v > 3 {
            return Err(serde::de::Error::custom(format!("ZeRO stage {v}: expected 0, 1, 2 or 3")));
        }
        Ok(ZeroStage(v))
    }
}

/// `{ device = "cpu", pin_memory = true }`.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Offload {
    pub device: OffloadDevice,
    pub pin_memory: bool,
}

impl Default for Offload {
    fn default() -> Self {
        Offload { device: OffloadDevice::None, pin_memory: true }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum OffloadDevice {
    None,
    Cpu,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Bf16Config {
    pub enabled: bool,
}

impl Default for Bf16Config {
    fn default() -> Self {
        Bf16Config { enabled: true }
    }
}

/// The sections every training job has; a stage's config embeds these next to its own.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct JobConfig {
    pub run: RunConfig,
    pub optimizer: OptimizerConfig,
    pub schedule: ScheduleConfig,
    pub parallel: ParallelConfig,
}

impl Validate for JobConfig {
    fn validate(&self) -> Result<(), (String, String)> {
        let positive = |key: &str, v: f64| {
            if v.is_finite() && v > 0.0 {
                Ok(())
            } else {
                Err((key.to_string(), format!("{v}: expected a finite number > 0")))
            }
        };
        positive("optimizer.lr", self.optimizer.lr)?;
        positive("optimizer.eps", self.optimizer.eps)?;
        for (i, b) in self.optimizer.betas.iter().enumerate() {
            if !(0.0..1.0).contains(b) {
                return Err((format!("optimizer.betas[{i}]"), format!("{b}: expected a number in [0, 1)")));
            }
        }
        if let Some(c) = self.optimizer.grad_clip {
            positive("optimizer.grad_clip", c)?;
        }
        if self.optimizer.weight_decay < 0.0 {
            return Err(("optimizer.weight_decay".into(), format!("{}: expected >= 0", self.optimizer.weight_decay)));
        }
        if !(0.0..=1.0).contains(&self.schedule.min_lr_ratio) {
            return Err(("schedule.min_lr_ratio".into(), format!("{}: expected a number in [0, 1]", self.schedule.min_lr_ratio)));
        }
        if self.run.name.is_empty() || self.run.name.contains('/') {
            return Err(("run.name".into(), format!("{:?}: expected a non-empty name without '/'", self.run.name)));
        }
        if self.parallel.train_micro_batch_size_per_gpu == 0 {
            return Err(("parallel.train_micro_batch_size_per_gpu".into(), "0: expected at least 1".into()));
        }
        // The world size is only known at launch; one rank must at least divide the batch.
        self.parallel.accumulation_steps(1).map(|_| ())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn write(text: &str) -> (tempdir::Dir, PathBuf) {
        let dir = tempdir::Dir::new();
        let p = dir.path().join("job.toml");
        std::fs::write(&p, text).unwrap();
        (dir, p)
    }

    /// A throwaway folder under the system temp dir (no extra crate for this).
    mod tempdir {
        pub struct Dir(std::path::PathBuf);
        impl Dir {
            pub fn new() -> Dir {
                use std::sync::atomic::{AtomicU32, Ordering};
                static N: AtomicU32 = AtomicU32::new(0);
                let p = std::env::temp_dir()
                    .join(format!("ogd-config-test-{}-{}", std::process::id(), N.fetch_add(1, Ordering::Relaxed)));
                std::fs::create_dir_all(&p).unwrap();
                Dir(p)
            }
            pub fn path(&self) -> &std::path::Path {
                &self.0
            }
        }
        impl Drop for Dir {
            fn drop(&mut self) {
                let _ = std::fs::remove_dir_all(&self.0);
            }
        }
    }

    #[test]
    fn file_and_overrides() {
        let (_d, p) = write("[optimizer]\nlr = 1e-3\n[parallel.zero_optimization]\nstage = 2\n");
        let cfg: JobConfig = load(Some(&p), &["optimizer.lr=2e-4".into(), "run.device=cpu".into()]).unwrap();
        assert_eq!(cfg.optimizer.lr, 2e-4);
        assert_eq!(cfg.run.device, DeviceChoice::Cpu);
        assert_eq!(cfg.parallel.zero_optimization.stage, ZeroStage(2));
        assert_eq!(cfg.optimizer.betas, [0.9, 0.999]);
    }

    #[test]
    fn unknown_key_names_file_and_key() {
        let (_d, p) = write("[optimizer]\nlrr = 1e-3\n");
        let e = load::<JobConfig>(Some(&p), &[]).unwrap_err().to_string();
        assert!(e.contains("job.toml") && e.contains("optimizer") && e.contains("unknown field `lrr`"), "{e}");
    }

    #[test]
    fn bad_value_names_the_override() {
        let (_d, p) = write("");
        let e = load::<JobConfig>(Some(&p), &["parallel.zero_optimization.stage=4".into()]).unwrap_err().to_string();
        assert!(e.starts_with("--set parallel.zero_optimization.stage=4"), "{e}");
        assert!(e.contains("expected 0, 1, 2 or 3"), "{e}");
        let e = load::<JobConfig>(None, &["optimizer.lr=fast".into()]).unwrap_err().to_string();
        assert!(e.contains("optimizer.lr") && e.contains("expected f64"), "{e}");
    }

    #[test]
    fn validation_errors_name_the_key() {
        let e = load::<JobConfig>(None, &["optimizer.lr=-1".into()]).unwrap_err().to_string();
        assert!(e.contains("`optimizer.lr`") && e.contains("> 0"), "{e}");
        let e = load::<JobConfig>(None, &["parallel.train_batch_size=7".into(), "parallel.train_micro_batch_size_per_gpu=2".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("parallel.train_batch_size") && e.contains("not a multiple"), "{e}");
    }

    #[test]
    fn accumulation_follows_world_size() {
        let p = ParallelConfig { train_batch_size: 128, train_micro_batch_size_per_gpu: 4, ..Default::default() };
        assert_eq!(p.accumulation_steps(2), Ok(16));
        let p = ParallelConfig { gradient_accumulation_steps: Some(8), ..p };
        assert!(p.accumulation_steps(2).unwrap_err().1.contains("disagrees"));
    }

    #[test]
    fn syntax_error_names_file() {
        let (_d, p) = write("[optimizer\n");
        let e = load::<JobConfig>(Some(&p), &[]).unwrap_err().to_string();
        assert!(e.contains("job.toml") && e.contains("not valid TOML"), "{e}");
        assert!(matches!(load::<JobConfig>(None, &["novalue".into()]), Err(ConfigError::BadOverride { .. })));
        assert!(matches!(
            load::<JobConfig>(None, &["run.name=x".into(), "run.name.sub=1".into()]),
            Err(ConfigError::OverrideThroughValue { .. })
        ));
    }
}
