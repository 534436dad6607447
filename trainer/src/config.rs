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

pub use ogd_parallel::ZeroStage;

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

/// The settings of a DeepSpeed config JSON (`--deepspeed ds_config.json`) as ogd keys and TOML values:
/// `train_batch_size`, `train_micro_batch_size_per_gpu`, `gradient_accumulation_steps` and
/// `zero_optimization.{stage, offload_optimizer, offload_param}.{device, pin_memory}`, `bf16.enabled`
/// into `parallel.*`; `gradient_clipping` into `optimizer.grad_clip`; `optimizer` (type Adam or AdamW)
/// `params.{lr, betas, eps, weight_decay}` into `optimizer.*`. Any other field, and the Hugging Face
/// Trainer's "auto", is an error that names it: a setting ogd would silently ignore is a different run.
pub fn deepspeed_settings(path: &Path) -> Result<Vec<(String, String)>, ConfigError> {
    let text = std::fs::read_to_string(path).map_err(|source| ConfigError::Read { path: path.into(), source })?;
    let v: serde_json::Value = serde_json::from_str(&text).map_err(|e| ConfigError::Syntax { path: path.into(), message: format!("not valid JSON: {e}") })?;
    let bad = |key: &str, message: String| ConfigError::Invalid { origin: Origin::File(path.into()), key: key.into(), message };
    let literal = |key: &str, v: &serde_json::Value| -> Result<String, ConfigError> {
        match v {
            serde_json::Value::String(s) if s == "auto" => Err(bad(key, "\"auto\" is filled in by the Hugging Face Trainer; ogd needs the value".into())),
            serde_json::Value::String(s) => Ok(format!("{s:?}")),
            serde_json::Value::Number(_) | serde_json::Value::Bool(_) => Ok(v.to_string()),
            serde_json::Value::Array(a) if a.iter().all(|x| x.is_number()) => Ok(v.to_string()),
            other => Err(bad(key, format!("{other}: expected a number, boolean or string"))),
        }
    };
    let obj = |key: &str, v: &'_ serde_json::Value| -> Result<serde_json::Map<String, serde_json::Value>, ConfigError> {
        v.as_object().cloned().ok_or_else(|| bad(key, format!("{v}: expected an object")))
    };
    let mut out = Vec::new();
    for (k, val) in obj("(top level)", &v)? {
        match k.as_str() {
            "train_batch_size" | "train_micro_batch_size_per_gpu" | "gradient_accumulation_steps" => out.push((format!("parallel.{k}"), literal(&k, &val)?)),
            "gradient_clipping" => out.push(("optimizer.grad_clip".into(), literal(&k, &val)?)),
            "bf16" => {
                for (f, x) in obj(&k, &val)? {
                    match f.as_str() {
                        "enabled" => out.push(("parallel.bf16.enabled".into(), literal("bf16.enabled", &x)?)),
                        _ => return Err(bad(&format!("bf16.{f}"), "not supported by ogd".into())),
                    }
                }
            }
            "zero_optimization" => {
                for (f, x) in obj(&k, &val)? {
                    let key = format!("zero_optimization.{f}");
                    match f.as_str() {
                        "stage" | "reduce_bucket_size" => out.push((format!("parallel.{key}"), literal(&key, &x)?)),
                        "offload_optimizer" | "offload_param" => {
                            for (g, y) in obj(&key, &x)? {
                                let key = format!("{key}.{g}");
                                match g.as_str() {
                                    "device" | "pin_memory" => out.push((format!("parallel.{key}"), literal(&key, &y)?)),
                                    _ => return Err(bad(&key, "not supported by ogd (it takes device and pin_memory)".into())),
                                }
                            }
                        }
                        _ => return Err(bad(&key, "not supported by ogd (zero_optimization takes stage, reduce_bucket_size, offload_optimizer, offload_param)".into())),
                    }
                }
            }
            "optimizer" => {
                for (f, x) in obj(&k, &val)? {
                    match f.as_str() {
                        "type" => {
                            let t = x.as_str().unwrap_or_default();
                            if !matches!(t.to_ascii_lowercase().as_str(), "adam" | "adamw") {
                                return Err(bad("optimizer.type", format!("{x}: ogd trains with AdamW")));
                            }
                        }
                        "params" => {
                            for (g, y) in obj("optimizer.params", &x)? {
                                let key = format!("optimizer.params.{g}");
                                match g.as_str() {
                                    "lr" | "betas" | "eps" | "weight_decay" => out.push((format!("optimizer.{g}"), literal(&key, &y)?)),
                                    _ => return Err(bad(&key, "not supported by ogd (AdamW takes lr, betas, eps, weight_decay)".into())),
                                }
                            }
                        }
                        _ => return Err(bad(&format!("optimizer.{f}"), "not supported by ogd".into())),
                    }
                }
            }
            _ => return Err(bad(&k, "not supported by ogd (see docs/config.md, \"DeepSpeed config files\")".into())),
        }
    }
    Ok(out)
}

/// Read `path` (or start from the defaults), apply `deepspeed`'s settings (a DeepSpeed config JSON,
/// [`deepspeed_settings`]) and then `overrides`, deserialize and validate.
pub fn load<T: DeserializeOwned + Validate>(path: Option<&Path>, deepspeed: Option<&Path>, overrides: &[String]) -> Result<T, ConfigError> {
    let mut table = match path {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(|source| ConfigError::Read { path: p.into(), source })?;
            text.parse::<toml::Table>().map_err(|e| ConfigError::Syntax { path: p.into(), message: e.to_string() })?
        }
        None => toml::Table::new(),
    };
    let mut set_keys = Vec::new();
    if let Some(ds) = deepspeed {
        for (key, value) in deepspeed_settings(ds)? {
            let key = apply_override(&mut table, &format!("{key}={value}"))?;
            set_keys.push((key, Origin::File(ds.into())));
        }
    }
    for arg in overrides {
        let key = apply_override(&mut table, arg)?;
        set_keys.push((key, Origin::Override(arg.clone())));
    }
    let file_origin = path.map(|p| Origin::File(p.into())).unwrap_or(Origin::Defaults);
    // The override that set a key (or a table above it) is the origin of an error at that key.
    let origin_of = |key: &str| -> Origin {
        set_keys
            .iter()
            .rev()
            .find(|(k, _)| key == k || key.starts_with(&format!("{k}.")))
            .map(|(_, o)| o.clone())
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
    /// CPU threads for tensor math on each rank; none = this machine's cores shared among its ranks.
    /// Always set explicitly (never left to MKL's dynamic choice): float sums depend on the thread
    /// count, and a resume must compute in the order the run started with.
    pub threads: Option<usize>,
    /// Where a run starts: "auto" (the newest checkpoint of the run folder whose files match their
    /// checksums, else from scratch), "never" (from scratch, as --restart), or a checkpoint folder.
    pub resume: String,
    /// Checkpoints kept in `<run>/checkpoints/`: the newest N ...
    pub keep_last_n: usize,
    /// ... and every one whose step is a multiple of this (0: none).
    pub keep_every_n_steps: u64,
    /// Also save when this many minutes have passed since the last save (0: by steps only).
    pub save_every_minutes: f64,
    /// libtorch's deterministic algorithms, strict, on a GPU (no cuDNN attention; the flash backward
    /// without atomics), so that a run and its resume compute alike; an op with no deterministic kernel
    /// is an error. Off: the GPU's run-to-run differences (~1e-3 relative in a loss after a few steps).
    pub deterministic: bool,
    /// The kernels attention may run: "auto" (flash, else memory-efficient, else math: all but
    /// cuDNN's, which plans its kernels per shape and so pays again for every sample's length),
    /// "all" (libtorch's own order, cuDNN first), or only "flash", "efficient", "cudnn" or "math" (an
    /// input that backend cannot take is an error).
    pub attention: ogd_ops::memory::Attention,
    /// The kernels of the vision tower's attention on CUDA, named as `attention`: "all" (libtorch's
    /// order, cuDNN's first on Hopper) by default, since every tile has the same 1,025 tokens and a
    /// shape-planned kernel then plans once.
    pub vision_attention: ogd_ops::memory::Attention,
    /// Every RMSNorm as libtorch's fused `rms_norm` (one kernel each way on CUDA) instead of Qwen2's
    /// op-by-op formula (about eight kernels), which transformers matches bit for bit; fused, bf16
    /// outputs may differ from it in the last bit (the weight is applied before the rounding). Unset:
    /// fused on CUDA, op by op on the CPU (`ogd_models::nn::set_fused_rms_norm`).
    pub fused_norm: Option<bool>,
    /// Qwen2's MLPs run SwiGLU as one kernel that also writes its gradient's two partials
    /// (`ogd_ops::swiglu`; backward one multiply) instead of autograd's silu and mul (five kernels, three
    /// saved tensors); h rounded once, so bf16 values may differ from transformers' in the last bit.
    /// Unset: fused on CUDA, autograd's ops on the CPU (`ogd_models::nn::set_fused_swiglu`).
    pub fused_swiglu: Option<bool>,
    /// Time this many steps phase by phase (each edge synchronised, so they run slower), after the
    /// first step of the process: the table in the log and `phases.json` in the run folder. 0: none.
    pub phases: u64,
}

/// The norms' kernel a run asks for: `fused_norm` as set; unset, the device's default, except that a
/// deterministic run keeps the op-by-op norm, every kernel of which is deterministic (the fused
/// kernel's backward has not been run under libtorch's strict determinism yet).
pub fn norm_kernel(fused_norm: Option<bool>, deterministic: bool) -> Option<bool> {
    fused_norm.or(deterministic.then_some(false))
}

impl Default for RunConfig {
    fn default() -> Self {
        RunConfig {
            name: "run".into(),
            out_dir: "runs".into(),
            seed: 0,
            device: DeviceChoice::Auto,
            threads: None,
            resume: "auto".into(),
            keep_last_n: 2,
            keep_every_n_steps: 0,
            save_every_minutes: 0.0,
            deterministic: false,
            attention: ogd_ops::memory::Attention::Auto,
            vision_attention: ogd_ops::memory::Attention::All,
            fused_norm: None,
            fused_swiglu: None,
            phases: 0,
        }
    }
}

impl RunConfig {
    pub fn dir(&self) -> PathBuf {
        self.out_dir.join(&self.name)
    }
}

/// The fused decode step's kernels (`ogd_models::decode::DecodeKernels`), for every command that
/// decodes: `ogd serve`, `generate`, `reason`, `bench generate|serve`.
#[derive(clap::Args, Debug, Clone)]
pub struct DecodeKernelArgs {
    /// How the fused step attends over the cache: auto (split up to 8 samples a step, gemm beyond:
    /// each where it measured faster), gemm (two batched GEMMs and a softmax, spread over the cache's
    /// slots), split (ogd's split-over-slots kernel, two launches) or sdpa (libtorch's kernel, which
    /// at batch 1 runs on a few SMs).
    #[arg(long, default_value = "auto")]
    pub decode_attention: ogd_models::decode::DecodeAttention,
    /// The fused step's RMSNorms by libtorch's rms_norm instead of ogd's one-block-per-row kernel
    /// (the default; on libtorch's stream, inside the graph): the comparison.
    #[arg(long)]
    pub libtorch_decode_norm: bool,
    /// The fused step's RoPE and cache writes by libtorch's ops (a roll, two multiplies, an add, two
    /// index_copy) instead of ogd's one kernel (the default; the same bits): the comparison.
    #[arg(long)]
    pub decode_rope_ops: bool,
    /// The fused step's linears by cuBLAS's GEMMs at batch 1 too, instead of ogd's matrix-vector
    /// kernel (the default there): the comparison.
    #[arg(long)]
    pub decode_cublas: bool,
    /// The fused step's attention softmax by libtorch's softmax and a copy to bf16 instead of ogd's
    /// one kernel (the default; within a bf16 rounding): the comparison.
    #[arg(long)]
    pub decode_softmax_ops: bool,
}

impl DecodeKernelArgs {
    /// Set them for every fused step built after this; returns what was set.
    pub fn apply(&self) -> ogd_models::decode::DecodeKernels {
        let k = ogd_models::decode::DecodeKernels { attention: self.decode_attention, norm_kernel: !self.libtorch_decode_norm, rope_kernel: !self.decode_rope_ops, gemv: !self.decode_cublas, softmax_kernel: !self.decode_softmax_ops };
        ogd_models::decode::set_decode_kernels(k);
        k
    }
}

/// Where compute runs: a job's `run.device` and every command's `--device` (one type, one resolver).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum DeviceChoice {
    /// CUDA when a device is visible, else the CPU.
    Auto,
    Cpu,
    Cuda,
}

impl DeviceChoice {
    /// The tch device; `cuda` where no CUDA device is usable is an error naming `key` (the flag or
    /// the config key it came from).
    pub fn resolve(self, key: &str) -> anyhow::Result<tch::Device> {
        Ok(match self {
            DeviceChoice::Cpu => tch::Device::Cpu,
            DeviceChoice::Cuda => {
                anyhow::ensure!(tch::Cuda::is_available(), "{key} cuda: no CUDA device is usable (ogd doctor --gpu says why; cpu runs on the CPU)");
                tch::Device::Cuda(0)
            }
            DeviceChoice::Auto => tch::Device::cuda_if_available(),
        })
    }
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
    /// Seconds a rank waits for another in a collective (and for all to connect) before it fails,
    /// naming that rank (`ogd launch` / torchrun-style ranks; under mpirun, mpirun ends the job).
    pub timeout_s: u64,
    /// GPU memory a rank may use, in GiB (a number, or a string such as "24GiB", "24 GB", "900MiB").
    /// With `offload_param`: after the first step (all layers streamed) the layers that fit in what
    /// the step's peak left of the budget stay on the card, spread evenly, the rest keep streaming.
    pub gpu_memory_budget: Option<MemoryBudget>,
}

/// Bytes of memory, read from GiB (a number) or a string with a unit (B, KB/KiB, MB/MiB, GB/GiB;
/// the decimal and binary units are the same here: 1 GB = 1 GiB, as GPU memory is counted).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct MemoryBudget(pub u64);

impl MemoryBudget {
    pub fn parse(text: &str) -> Result<MemoryBudget, String> {
        let t = text.trim();
        let split = t.find(|c: char| !(c.is_ascii_digit() || c == '.')).unwrap_or(t.len());
        let (num, unit) = (t[..split].trim(), t[split..].trim().to_ascii_lowercase());
        let value: f64 = num.parse().map_err(|_| format!("{text:?}: expected a size such as 24 (GiB), \"24GiB\" or \"900MiB\""))?;
        let scale = match unit.as_str() {
            "" | "g" | "gb" | "gib" => 1u64 << 30,
            "m" | "mb" | "mib" => 1 << 20,
            "k" | "kb" | "kib" => 1 << 10,
            "b" => 1,
            _ => return Err(format!("{text:?}: unknown unit {unit:?} (expected GiB, MiB, KiB or B)")),
        };
        if !(value.is_finite() && value > 0.0) {
            return Err(format!("{text:?}: expected a size > 0"));
        }
        Ok(MemoryBudget((value * scale as f64) as u64))
    }
}

impl<'de> Deserialize<'de> for MemoryBudget {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        #[derive(Deserialize)]
        #[serde(untagged)]
        enum Raw {
            Number(f64),
            Text(String),
        }
        match Raw::deserialize(d)? {
            Raw::Number(g) => MemoryBudget::parse(&g.to_string()),
            Raw::Text(t) => MemoryBudget::parse(&t),
        }
        .map_err(serde::de::Error::custom)
    }
}

impl Default for ParallelConfig {
    fn default() -> Self {
        ParallelConfig {
            train_batch_size: 8,
            train_micro_batch_size_per_gpu: 1,
            gradient_accumulation_steps: None,
            zero_optimization: ZeroConfig::default(),
            bf16: Bf16Config::default(),
            timeout_s: 600,
            gpu_memory_budget: None,
        }
    }
}

impl ParallelConfig {
    pub fn timeout(&self) -> std::time::Duration {
        std::time::Duration::from_secs(self.timeout_s.max(1))
    }
}

impl ParallelConfig {
    /// Micro-batches per optimizer step on each rank, for `world_size` ranks.
    pub fn accumulation_steps(&self, world_size: u32) -> Result<u32, (String, String)> {
        let per_step = self.train_micro_batch_size_per_gpu * world_size;
        if per_step == 0 || !self.train_batch_size.is_multiple_of(per_step) {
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
    /// 0: replicate everything; 1: partition the optimizer state; 2: and reduce-scatter the
    /// gradients; 3: and partition the frozen layer weights (the student).
    pub stage: ZeroStage,
    pub offload_optimizer: Offload,
    pub offload_param: Offload,
    /// Gradient values per reduction call (DeepSpeed's name and default, 5e8): the all-reduce or
    /// reduce-scatter of the flat gradient goes in buckets of this many values, which bounds the
    /// transports' staging copies (a fully trained 1B decoder has 4 GB of f32 gradients).
    pub reduce_bucket_size: BucketSize,
}

impl Default for ZeroConfig {
    fn default() -> Self {
        ZeroConfig { stage: ZeroStage::Replicated, offload_optimizer: Offload::default(), offload_param: Offload::default(), reduce_bucket_size: BucketSize(500_000_000) }
    }
}

/// A count of values, written as an integer or as DeepSpeed JSON writes it (`5e8`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub struct BucketSize(pub u64);

impl<'de> Deserialize<'de> for BucketSize {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        let v = f64::deserialize(d)?;
        if !(v.is_finite() && v >= 1.0 && v.fract() == 0.0 && v <= 1e15) {
            return Err(serde::de::Error::custom(format!("{v}: expected a whole number of values, at least 1 (e.g. 5e8)")));
        }
        Ok(BucketSize(v as u64))
    }
}

impl ZeroConfig {
    /// How the engine spreads the model and optimizer (`ogd_parallel::plan`): built here only.
    pub fn plan(&self) -> ogd_parallel::Plan {
        ogd_parallel::Plan {
            stage: self.stage,
            offload_param: self.offload_param.device == OffloadDevice::Cpu,
            offload_optimizer: self.offload_optimizer.device == OffloadDevice::Cpu,
            reduce_bucket: self.reduce_bucket_size.0,
        }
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
        if self.run.threads == Some(0) {
            return Err(("run.threads".into(), "0: expected at least 1 (or leave it out for this machine's cores)".into()));
        }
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
        if self.run.keep_last_n == 0 {
            return Err(("run.keep_last_n".into(), "0: expected at least 1 (the checkpoint just saved)".into()));
        }
        if !(self.run.save_every_minutes.is_finite() && self.run.save_every_minutes >= 0.0) {
            return Err(("run.save_every_minutes".into(), format!("{}: expected minutes >= 0 (0: by steps only)", self.run.save_every_minutes)));
        }
        if self.run.resume.is_empty() {
            return Err(("run.resume".into(), "\"\": expected \"auto\", \"never\" or a checkpoint folder".into()));
        }
        if self.run.name.is_empty() || self.run.name.contains('/') {
            return Err(("run.name".into(), format!("{:?}: expected a non-empty name without '/'", self.run.name)));
        }
        if self.parallel.train_micro_batch_size_per_gpu == 0 {
            return Err(("parallel.train_micro_batch_size_per_gpu".into(), "0: expected at least 1".into()));
        }
        // Offloaded buffers are always page-locked for a GPU (pageable copies block the host at every
        // copy: docs/benchmarks.md); accepting `false` would run otherwise than the file says.
        let z = &self.parallel.zero_optimization;
        for (name, o) in [("offload_optimizer", &z.offload_optimizer), ("offload_param", &z.offload_param)] {
            if !o.pin_memory {
                return Err((format!("parallel.zero_optimization.{name}.pin_memory"), "false: not supported (what ogd copies between host and GPU goes through pinned memory; leave it out or set true)".into()));
            }
        }
        // The world size is only known at launch; one rank must at least divide the batch.
        self.parallel.accumulation_steps(1).map(|_| ())
    }
}

// ---------------------------------------------------------------------------------------------
// The distillation stage (sft, cache-teacher, distill share one job file).

/// `[model]`: the student (or, in sft mode, the model being fine-tuned) and the teacher.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelConfig {
    /// Student model folder (config.json + safetensors; tokenizer.json unless `tokenizer` is set).
    pub student: PathBuf,
    /// Teacher model folder, for cache-teacher.
    pub teacher: Option<PathBuf>,
    /// A PEFT adapter applied to the teacher (e.g. the one an sft run saved).
    pub teacher_adapter: Option<PathBuf>,
    /// tokenizer.json; default: the student folder's.
    pub tokenizer: Option<PathBuf>,
}

impl Default for ModelConfig {
    fn default() -> Self {
        ModelConfig { student: "runs/tiny/student-init".into(), teacher: None, teacher_adapter: None, tokenizer: None }
    }
}

/// The seven linears of every LLM layer and nothing in the vision tower, in both InternVL layouts
/// (`language_model.model.layers...`, `model.language_model.layers...`): the paper's student. Plain
/// names such as "q_proj" would also match the vision tower's q_proj in the Hugging Face layout, as
/// in PEFT.
pub const LLM_LINEARS: &str = r".*language_model.*\.(q_proj|k_proj|v_proj|o_proj|gate_proj|up_proj|down_proj)";

/// `[lora]`: PEFT's LoraConfig fields.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoraSection {
    pub r: i64,
    pub alpha: f64,
    pub dropout: f64,
    pub use_rslora: bool,
    /// Names (`["q_proj", "v_proj"]`) or one regex string, as PEFT's target_modules.
    pub target_modules: ogd_models::lora::Targets,
    /// Add each adapter's delta inside its B GEMM (one pass over the layer's output) rather than as a
    /// scale and an add over it; false: the separate passes (the same math, rounded in more steps).
    pub fused_add: bool,
    /// Each adapted frozen linear and its adapter as one autograd node (`ogd_ops::kernels::lora_linear`):
    /// the adapter's input gradient summed inside the base's GEMM, not in a pass of autograd's own. On by
    /// default (measured faster on an H200: docs/benchmarks.md "Session 30"); false: autograd's composite.
    pub fused_backward: bool,
    /// FP8 (e4m3, one scale per output row) for the adapted layers' frozen weights, which halves their
    /// memory and runs their GEMMs at Hopper's FP8 rate: "off" (the default: bf16), "forward" (the
    /// forward GEMMs FP8, the input gradient in bf16 against the weight dequantized) or "all" (the
    /// input gradient's GEMM FP8 too). Needs fused_backward and the layers resident. An approximation
    /// of the bf16 weights: check the run's losses against bf16 before relying on it (docs/config.md).
    pub fp8_base: ogd_models::lora::Fp8Base,
    /// Which adapted layers fp8_base applies to, as target_modules names them (a list of names such as
    /// ["gate_proj", "up_proj"], or one regex over the PEFT module paths); the others stay bf16. Every
    /// adapted layer by default. A lever on FP8's error: the fewer GEMMs quantized, the nearer bf16.
    pub fp8_modules: ogd_models::lora::Targets,
}

/// `lora.fp8_modules`' default: every adapted layer.
pub const EVERY_ADAPTED_LAYER: &str = ".*";

impl Default for LoraSection {
    fn default() -> Self {
        LoraSection { r: 16, alpha: 32.0, dropout: 0.05, use_rslora: false, target_modules: ogd_models::lora::Targets::Regex(LLM_LINEARS.into()), fused_add: true, fused_backward: true, fp8_base: ogd_models::lora::Fp8Base::Off, fp8_modules: ogd_models::lora::Targets::Regex(EVERY_ADAPTED_LAYER.into()) }
    }
}

/// `[data]`: the reasoning set and how frames become inputs.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DataSection {
    /// The reasoning set (JSON lines from `ogd data reflect`); frames are read from the shards it names.
    pub reasoning: PathBuf,
    /// Share of frames held out for evaluation, chosen by a hash of the frame name (stable).
    pub eval_fraction: f64,
    /// Cameras in prompt order.
    pub cameras: Vec<String>,
    /// InternVL dynamic tiling instead of one 448 tile per camera.
    pub dynamic_tiles: bool,
    pub max_tiles: u32,
    /// Samples prepared ahead by the loader thread.
    pub prefetch: usize,
}

impl Default for DataSection {
    fn default() -> Self {
        DataSection {
            reasoning: "runs/tiny/reasoning.jsonl".into(),
            eval_fraction: 0.1,
            cameras: ["FRONT", "FRONT_LEFT", "FRONT_RIGHT", "SIDE_LEFT", "SIDE_RIGHT"].iter().map(|s| s.to_string()).collect(),
            dynamic_tiles: false,
            max_tiles: 12,
            prefetch: 4,
        }
    }
}

#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainMode {
    /// Hard labels from the reasoning set, no teacher (to train a tiny teacher first).
    Sft,
    /// Against the teacher cache.
    Distill,
}

/// `[distill]`: the loss and the loop's cadence.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistillSection {
    pub mode: TrainMode,
    /// The teacher cache (written by cache-teacher, read by distill).
    pub cache: PathBuf,
    pub weights: ogd_ops::distill::DistillWeights,
    /// Tokens per logits chunk.
    pub chunk_tokens: i64,
    /// Keep only layer inputs and recompute each layer in backward (false: keep every activation,
    /// faster when they fit).
    pub checkpoint_activations: bool,
    /// Selective recompute (Megatron's `recompute_num_layers`): with `checkpoint_activations`, only
    /// the first N LLM layers keep just their inputs and are recomputed in backward; the others keep
    /// every activation (memory for time). Unset: all of them. Needs the layers resident (no
    /// `offload_param`, ZeRO stage below 3).
    pub recompute_layers: Option<usize>,
    /// Evaluate on the held-out frames every N optimizer steps (0: only at the end).
    pub eval_every: u64,
    /// Save a resumable checkpoint every N optimizer steps (0: only at the end).
    pub save_every: u64,
    /// Held-out frames whose greedy reasoning is compared with the reference at the end (0: none).
    pub generate_eval: usize,
    pub max_new_tokens: usize,
}

impl Default for DistillSection {
    fn default() -> Self {
        DistillSection {
            mode: TrainMode::Distill,
            cache: "runs/tiny/teacher-cache".into(),
            weights: Default::default(),
            chunk_tokens: 1024,
            checkpoint_activations: true,
            recompute_layers: None,
            eval_every: 0,
            save_every: 0,
            generate_eval: 0,
            max_new_tokens: 256,
        }
    }
}

/// `[cache]`: what cache-teacher stores.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct CacheSection {
    pub hidden_dtype: ogd_data::teacher_cache::HiddenDtype,
    /// Top-k logits per token (0: none; the KL term needs them).
    pub top_k: i64,
    /// Tokens per shard (about 5 MB per 300 tokens at hidden 8192 in bf16).
    pub shard_tokens: i64,
}

impl Default for CacheSection {
    fn default() -> Self {
        CacheSection { hidden_dtype: Default::default(), top_k: 0, shard_tokens: 65_536 }
    }
}

/// A distillation job file: the shared sections and the stage's own.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DistillJob {
    pub run: RunConfig,
    pub optimizer: OptimizerConfig,
    pub schedule: ScheduleConfig,
    pub parallel: ParallelConfig,
    pub model: ModelConfig,
    pub lora: LoraSection,
    pub data: DataSection,
    pub distill: DistillSection,
    pub cache: CacheSection,
}

impl DistillJob {
    /// The shared sections, for their checks.
    pub fn job(&self) -> JobConfig {
        JobConfig { run: self.run.clone(), optimizer: self.optimizer.clone(), schedule: self.schedule.clone(), parallel: self.parallel.clone() }
    }
}

impl Validate for DistillJob {
    fn validate(&self) -> Result<(), (String, String)> {
        self.job().validate()?;
        if self.lora.r < 1 {
            return Err(("lora.r".into(), format!("{}: expected at least 1", self.lora.r)));
        }
        if !(0.0..1.0).contains(&self.lora.dropout) {
            return Err(("lora.dropout".into(), format!("{}: expected a number in [0, 1)", self.lora.dropout)));
        }
        if !(0.0..1.0).contains(&self.data.eval_fraction) {
            return Err(("data.eval_fraction".into(), format!("{}: expected a number in [0, 1)", self.data.eval_fraction)));
        }
        for (i, c) in self.data.cameras.iter().enumerate() {
            if ogd_data::frame::CameraName::parse(c).is_none() {
                return Err((format!("data.cameras[{i}]"), format!("{c:?}: expected FRONT, FRONT_LEFT, FRONT_RIGHT, SIDE_LEFT, SIDE_RIGHT, REAR_LEFT, REAR or REAR_RIGHT")));
            }
        }
        if self.distill.chunk_tokens < 1 {
            return Err(("distill.chunk_tokens".into(), format!("{}: expected at least 1", self.distill.chunk_tokens)));
        }
        let w = &self.distill.weights;
        for (k, v) in [("logit", w.logit), ("kl", w.kl), ("embed", w.embed)] {
            if !(v.is_finite() && v >= 0.0) {
                return Err((format!("distill.weights.{k}"), format!("{v}: expected a finite number >= 0")));
            }
        }
        if !(w.temperature.is_finite() && w.temperature > 0.0) {
            return Err(("distill.weights.temperature".into(), format!("{}: expected > 0", w.temperature)));
        }
        if w.kl > 0.0 && self.cache.top_k == 0 && self.distill.mode == TrainMode::Distill {
            return Err(("distill.weights.kl".into(), "the KL term needs cached top-k logits: set cache.top_k > 0 (and cache the teacher with it)".into()));
        }
        if self.parallel.gpu_memory_budget.is_some() && self.parallel.zero_optimization.offload_param.device != OffloadDevice::Cpu {
            return Err(("parallel.gpu_memory_budget".into(), "chooses which offloaded layers stay on the card: it needs parallel.zero_optimization.offload_param.device = \"cpu\"".into()));
        }
        let moves_layers = self.parallel.zero_optimization.offload_param.device == OffloadDevice::Cpu || self.parallel.zero_optimization.stage.partitions_weights();
        match &self.lora.fp8_modules {
            ogd_models::lora::Targets::Names(n) if n.is_empty() => return Err(("lora.fp8_modules".into(), "an empty list: expected module names such as [\"gate_proj\", \"up_proj\"], or a regex".into())),
            t => {
                t.matches("").map_err(|e| ("lora.fp8_modules".to_string(), e.to_string()))?;
            }
        }
        if self.lora.fp8_base != ogd_models::lora::Fp8Base::Off {
            if !self.lora.fused_backward {
                return Err(("lora.fp8_base".into(), format!("\"{}\" needs lora.fused_backward = true (the one-node path runs the FP8 GEMMs)", self.lora.fp8_base.name())));
            }
            if moves_layers {
                return Err(("lora.fp8_base".into(), format!("\"{}\" needs the layers resident: not with parallel.zero_optimization.offload_param or stage = 3", self.lora.fp8_base.name())));
            }
        }
        if moves_layers && self.distill.recompute_layers.is_some() {
            return Err(("distill.recompute_layers".into(), "needs the layers resident: not with parallel.zero_optimization.offload_param or stage = 3 (a layer that keeps its activations keeps its weights too)".into()));
        }
        if self.distill.recompute_layers.is_some() && !self.distill.checkpoint_activations {
            return Err(("distill.recompute_layers".into(), "chooses which checkpointed layers are recomputed: it needs distill.checkpoint_activations = true".into()));
        }
        if self.parallel.zero_optimization.offload_param.device == OffloadDevice::Cpu {
            if !self.distill.checkpoint_activations {
                return Err(("distill.checkpoint_activations".into(), "false does not go with parallel.zero_optimization.offload_param (offloaded layers run through the checkpointed layer loop)".into()));
            }
            if self.distill.generate_eval > 0 {
                return Err(("distill.generate_eval".into(), "greedy evaluation needs the weights resident; set it to 0 with parallel.zero_optimization.offload_param".into()));
            }
        }
        if self.parallel.zero_optimization.stage.partitions_weights() {
            if !self.distill.checkpoint_activations {
                return Err(("distill.checkpoint_activations".into(), "false does not go with parallel.zero_optimization.stage = 3 (partitioned layers are gathered by the checkpointed layer loop)".into()));
            }
            if self.distill.generate_eval > 0 {
                return Err(("distill.generate_eval".into(), "greedy evaluation needs the weights whole on one rank; set it to 0 with parallel.zero_optimization.stage = 3".into()));
            }
            if self.parallel.zero_optimization.offload_param.device == OffloadDevice::Cpu {
                return Err(("parallel.zero_optimization.offload_param".into(), "offloading partitioned weights (stage 3 + offload_param) is not implemented: use one of the two".into()));
            }
        }
        if self.cache.top_k < 0 || self.cache.shard_tokens < 1 {
            return Err(("cache".into(), "top_k must be >= 0 and shard_tokens >= 1".into()));
        }
        Ok(())
    }
}

// ---------------------------------------------------------------------------------------------
// The RealNum-Decoder stage (train-decoder).

/// `[model]` of the decoder job.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecoderModelSection {
    /// Decoder folder: an InternVL backbone with `realnum/` beside it (`ogd model init-decoder`).
    pub decoder: PathBuf,
    /// tokenizer.json; default: the decoder folder's.
    pub tokenizer: Option<PathBuf>,
}

impl Default for DecoderModelSection {
    fn default() -> Self {
        DecoderModelSection { decoder: "runs/tiny/decoder-init".into(), tokenizer: None }
    }
}

/// `[decoder]`: what trains and the loop's cadence.
#[derive(Debug, Clone, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecoderSection {
    /// Train the backbone's LLM (decoder layers, final norm) and projector with the head, as the
    /// paper does (no LoRA); false trains the head (state CNN, action query, GRU) alone. The vision
    /// tower and the token embeddings stay frozen either way.
    pub train_llm: bool,
    /// Keep only layer inputs and recompute each layer in backward.
    pub checkpoint_activations: bool,
    /// Held-out loss every N optimizer steps (0: only at the end).
    pub eval_every: u64,
    /// Resumable checkpoint every N optimizer steps (0: only at the end).
    pub save_every: u64,
    /// Put each frame's reasoning in the decoder's prompt; false is the paper's Direct Prediction
    /// ablation (tiles, intent and past states only). `ogd predict` must use the value the decoder
    /// was trained with (the same job file).
    pub reasoning: bool,
    /// Fine-tune the vision tower and projector too (the paper's fine-tuned-ViT ablation); frozen by
    /// default, as the paper's main setting.
    pub train_vision: bool,
    /// The frozen vision tower's linears (qkv, proj, fc1, fc2 of every layer) stored FP8 (e4m3fn, one
    /// scale per output row) and run as FP8 GEMMs of their inputs quantized per token (Hopper runs
    /// them at twice bf16's rate): off by default; not with train_vision. It changes the image
    /// tokens by FP8's rounding: `ogd bench decoder --fp8-vision` reports how far.
    pub fp8_vision: bool,
    /// The attention kernels a prediction captured as a CUDA graph (one frame layout, replayed) is
    /// built with, as `run.attention` names them: "all" (libtorch's order, cuDNN's first on Hopper)
    /// by default, whose per-shape planning is paid once at capture (15.9 ms a prediction against
    /// 17.0 under "auto" on an H100, docs/benchmarks.md); eager predictions and the training step keep
    /// `run.attention`, where frames of many lengths would plan again and again.
    pub graph_attention: ogd_ops::memory::Attention,
    /// How the waypoints come out: "gru" (the RealNum head: [ACTION] -> GRU, worst-axis loss) or
    /// "text" (the paper's text-based waypoints ablation: the LLM writes them as tokens after
    /// [STATE], trained by cross-entropy, parsed back). `ogd predict` reads it from the same job file.
    pub waypoints: WaypointOutput,
    /// Text waypoints: at most this many tokens generated per frame.
    pub max_new_tokens: usize,
}

/// `decoder.waypoints`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WaypointOutput {
    Gru,
    Text,
}

impl Default for DecoderSection {
    fn default() -> Self {
        DecoderSection { train_llm: true, checkpoint_activations: true, eval_every: 0, save_every: 0, reasoning: true, train_vision: false, fp8_vision: false, graph_attention: ogd_ops::memory::Attention::All, waypoints: WaypointOutput::Gru, max_new_tokens: 400 }
    }
}

/// The RealNum-Decoder job (`ogd train-decoder`): the decoder regresses the 20 waypoints of each frame
/// from its tiles, past states, intent and reasoning, under the worst-axis loss; held-out frames are
/// scored with RFS and ADE before and after.
#[derive(Debug, Clone, Default, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct DecoderJob {
    pub run: RunConfig,
    pub optimizer: OptimizerConfig,
    pub schedule: ScheduleConfig,
    pub parallel: ParallelConfig,
    pub model: DecoderModelSection,
    pub data: DataSection,
    pub decoder: DecoderSection,
    /// The worst-axis loss: axes, tolerances, speed scaling (docs/losses.md).
    pub loss: ogd_ops::worst_axis::WorstAxisConfig,
}

impl DecoderJob {
    pub fn job(&self) -> JobConfig {
        JobConfig { run: self.run.clone(), optimizer: self.optimizer.clone(), schedule: self.schedule.clone(), parallel: self.parallel.clone() }
    }
}

impl Validate for DecoderJob {
    fn validate(&self) -> Result<(), (String, String)> {
        self.job().validate()?;
        if !(0.0..1.0).contains(&self.data.eval_fraction) {
            return Err(("data.eval_fraction".into(), format!("{}: expected a number in [0, 1)", self.data.eval_fraction)));
        }
        self.loss.validate("loss")?;
        let z = &self.parallel.zero_optimization;
        if self.decoder.waypoints == WaypointOutput::Text && !self.decoder.train_llm {
            return Err(("decoder.waypoints".into(), "\"text\" trains the LLM to write the waypoints: it needs decoder.train_llm = true".into()));
        }
        if self.decoder.fp8_vision && self.decoder.train_vision {
            return Err(("decoder.fp8_vision".into(), "FP8 is for the frozen vision tower: not with decoder.train_vision = true".into()));
        }
        if self.parallel.gpu_memory_budget.is_some() {
            return Err(("parallel.gpu_memory_budget".into(), "the decoder keeps its weights resident (no offload_param): leave it out".into()));
        }
        if z.stage.partitions_weights() || z.offload_param.device == OffloadDevice::Cpu {
            return Err(("parallel.zero_optimization".into(), "the decoder (1B) trains with its weights resident on every rank: stage 0, 1 or 2 (the optimizer state, and from 2 the gradients, partitioned), no offload_param".into()));
        }
        Ok(())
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
        let cfg: JobConfig = load(Some(&p), None, &["optimizer.lr=2e-4".into(), "run.device=cpu".into()]).unwrap();
        assert_eq!(cfg.optimizer.lr, 2e-4);
        assert_eq!(cfg.run.device, DeviceChoice::Cpu);
        assert_eq!(cfg.parallel.zero_optimization.stage, ZeroStage::Gradients);
        assert_eq!(cfg.optimizer.betas, [0.9, 0.999]);
    }

    /// `parallel.gpu_memory_budget`: GiB as a number or a size with a unit; bad sizes and a budget
    /// without offload_param are errors naming the key.
    #[test]
    fn memory_budgets() {
        let gib = 1u64 << 30;
        let (_d, p) = write("[parallel]\ngpu_memory_budget = 24\n[parallel.zero_optimization]\noffload_param = { device = \"cpu\" }\n");
        let job: DistillJob = load(Some(&p), None, &["distill.generate_eval=0".into()]).unwrap();
        assert_eq!(job.parallel.gpu_memory_budget, Some(MemoryBudget(24 * gib)));
        for (text, bytes) in [("24GiB", 24 * gib), ("1.5 GB", 3 * gib / 2), ("900MiB", 900 << 20), ("2048 b", 2048)] {
            assert_eq!(MemoryBudget::parse(text), Ok(MemoryBudget(bytes)), "{text}");
        }
        for bad in ["", "lots", "24 TiB", "0", "-3GiB"] {
            assert!(MemoryBudget::parse(bad).is_err(), "{bad}");
        }
        let e = load::<DistillJob>(None, None, &["parallel.gpu_memory_budget=\"24 parsecs\"".into()]).unwrap_err().to_string();
        assert!(e.contains("parallel.gpu_memory_budget") && e.contains("unknown unit"), "{e}");
        let e = load::<DistillJob>(None, None, &["parallel.gpu_memory_budget=24".into()]).unwrap_err().to_string();
        assert!(e.contains("parallel.gpu_memory_budget") && e.contains("offload_param"), "{e}");
    }

    /// `lora.fp8_base`: off by default; a mode read by name; a bad name, or FP8 without the one-node
    /// LoRA path or with the layers off the card, an error naming the key.
    #[test]
    fn fp8_base_modes_and_what_they_need() {
        use ogd_models::lora::Fp8Base;
        assert_eq!(DistillJob::default().lora.fp8_base, Fp8Base::Off);
        let job: DistillJob = load(None, None, &["lora.fp8_base=\"all\"".into()]).unwrap();
        assert_eq!(job.lora.fp8_base, Fp8Base::All);
        let job: DistillJob = load(None, None, &["lora.fp8_base=\"weights\"".into()]).unwrap();
        assert_eq!(job.lora.fp8_base, Fp8Base::Weights);
        assert_eq!(DistillJob::default().lora.fp8_modules, ogd_models::lora::Targets::Regex(".*".into()));
        let job: DistillJob = load(None, None, &["lora.fp8_base=\"all\"".into(), "lora.fp8_modules=[\"gate_proj\", \"up_proj\"]".into()]).unwrap();
        assert_eq!(job.lora.fp8_modules, ogd_models::lora::Targets::Names(vec!["gate_proj".into(), "up_proj".into()]));
        for bad in ["lora.fp8_modules=[]", "lora.fp8_modules=\"(mlp\""] {
            let e = load::<DistillJob>(None, None, &[bad.into()]).unwrap_err().to_string();
            assert!(e.contains("lora.fp8_modules"), "{bad}: {e}");
        }
        let e = load::<DistillJob>(None, None, &["lora.fp8_base=\"e5m2\"".into()]).unwrap_err().to_string();
        assert!(e.contains("lora.fp8_base"), "{e}");
        let e = load::<DistillJob>(None, None, &["lora.fp8_base=\"forward\"".into(), "lora.fused_backward=false".into()]).unwrap_err().to_string();
        assert!(e.contains("lora.fp8_base") && e.contains("fused_backward"), "{e}");
        let e = load::<DistillJob>(None, None, &["lora.fp8_base=\"all\"".into(), "parallel.zero_optimization.offload_param.device=\"cpu\"".into(), "distill.generate_eval=0".into()]).unwrap_err().to_string();
        assert!(e.contains("lora.fp8_base") && e.contains("resident"), "{e}");
    }

    #[test]
    fn unknown_key_names_file_and_key() {
        let (_d, p) = write("[optimizer]\nlrr = 1e-3\n");
        let e = load::<JobConfig>(Some(&p), None, &[]).unwrap_err().to_string();
        assert!(e.contains("job.toml") && e.contains("optimizer") && e.contains("unknown field `lrr`"), "{e}");
    }

    #[test]
    fn bad_value_names_the_override() {
        let (_d, p) = write("");
        let e = load::<JobConfig>(Some(&p), None, &["parallel.zero_optimization.stage=4".into()]).unwrap_err().to_string();
        assert!(e.starts_with("--set parallel.zero_optimization.stage=4"), "{e}");
        assert!(e.contains("expected 0, 1, 2 or 3"), "{e}");
        let e = load::<JobConfig>(None, None, &["optimizer.lr=fast".into()]).unwrap_err().to_string();
        assert!(e.contains("optimizer.lr") && e.contains("expected f64"), "{e}");
    }

    #[test]
    fn validation_errors_name_the_key() {
        let e = load::<JobConfig>(None, None, &["optimizer.lr=-1".into()]).unwrap_err().to_string();
        assert!(e.contains("`optimizer.lr`") && e.contains("> 0"), "{e}");
        let e = load::<JobConfig>(None, None, &["parallel.train_batch_size=7".into(), "parallel.train_micro_batch_size_per_gpu=2".into()])
            .unwrap_err()
            .to_string();
        assert!(e.contains("parallel.train_batch_size") && e.contains("not a multiple"), "{e}");
    }

    /// A DeepSpeed config JSON sets the parallel and optimizer keys (over the job file, under --set);
    /// an unsupported field or "auto" is an error naming the field and the file.
    #[test]
    fn deepspeed_json_sets_parallel_and_optimizer() {
        let dir = std::env::temp_dir().join(format!("ogd-ds-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let ds = dir.join("ds_config.json");
        let write_ds = |text: &str| std::fs::write(&ds, text).unwrap();
        write_ds(r#"{"train_batch_size": 16, "train_micro_batch_size_per_gpu": 2, "gradient_clipping": 0.5, "bf16": {"enabled": true},
            "zero_optimization": {"stage": 3, "reduce_bucket_size": 5e8, "offload_optimizer": {"device": "cpu", "pin_memory": true}},
            "optimizer": {"type": "AdamW", "params": {"lr": 2e-5, "betas": [0.9, 0.95], "eps": 1e-8, "weight_decay": 0.1}}}"#);
        let (_d, p) = write("[parallel]\ntrain_batch_size = 4\n");
        let job: JobConfig = load(Some(&p), Some(&ds), &["optimizer.lr=3e-5".into()]).unwrap();
        assert_eq!((job.parallel.train_batch_size, job.parallel.train_micro_batch_size_per_gpu, job.parallel.zero_optimization.stage.number()), (16, 2, 3));
        assert_eq!(job.parallel.zero_optimization.offload_optimizer.device, OffloadDevice::Cpu);
        assert_eq!(job.parallel.zero_optimization.reduce_bucket_size.0, 500_000_000);
        assert_eq!((job.optimizer.lr, job.optimizer.betas, job.optimizer.weight_decay, job.optimizer.grad_clip), (3e-5, [0.9, 0.95], 0.1, Some(0.5)));
        for (text, key) in [
            (r#"{"zero_optimization": {"stage": 2, "overlap_comm": true}}"#, "zero_optimization.overlap_comm"),
            (r#"{"fp16": {"enabled": true}}"#, "fp16"),
            (r#"{"train_batch_size": "auto"}"#, "train_batch_size"),
            (r#"{"optimizer": {"type": "Lamb"}}"#, "optimizer.type"),
        ] {
            write_ds(text);
            let e = load::<JobConfig>(None, Some(&ds), &[]).unwrap_err().to_string();
            assert!(e.contains(&format!("key `{key}`")) && e.contains("ds_config.json"), "{text}: {e}");
        }
        // A value DeepSpeed allows but ogd's checks refuse is reported against the DeepSpeed file.
        write_ds(r#"{"zero_optimization": {"stage": 4}}"#);
        let e = load::<JobConfig>(None, Some(&ds), &[]).unwrap_err().to_string();
        assert!(e.starts_with(&format!("config file {}", ds.display())) && e.contains("parallel.zero_optimization.stage"), "{e}");
        write_ds(r#"{"zero_optimization": {"reduce_bucket_size": 2.5}}"#);
        let e = load::<JobConfig>(None, Some(&ds), &[]).unwrap_err().to_string();
        assert!(e.contains("parallel.zero_optimization.reduce_bucket_size") && e.contains("whole number"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn accumulation_follows_world_size() {
        let p = ParallelConfig { train_batch_size: 128, train_micro_batch_size_per_gpu: 4, ..Default::default() };
        assert_eq!(p.accumulation_steps(2), Ok(16));
        let p = ParallelConfig { gradient_accumulation_steps: Some(8), ..p };
        assert!(p.accumulation_steps(2).unwrap_err().1.contains("disagrees"));
    }

    #[test]
    fn distill_job_sections_are_checked() {
        let job: DistillJob = load(None, None, &["lora.r=8".into(), "distill.weights.embed=0.5".into(), "cache.hidden_dtype=int8".into()]).unwrap();
        assert_eq!(job.lora.r, 8);
        assert_eq!(job.distill.weights.embed, 0.5);
        assert_eq!(job.cache.hidden_dtype, ogd_data::teacher_cache::HiddenDtype::Int8);
        let e = load::<DistillJob>(None, None, &["distill.weights.kl=0.5".into()]).unwrap_err().to_string();
        assert!(e.contains("distill.weights.kl") && e.contains("cache.top_k"), "{e}");
        let e = load::<DistillJob>(None, None, &["data.cameras=[\"FRONT\", \"ROOF\"]".into()]).unwrap_err().to_string();
        assert!(e.contains("data.cameras[1]") && e.contains("ROOF"), "{e}");
        let e = load::<DistillJob>(None, None, &["cache.hidden_dtype=fp8".into()]).unwrap_err().to_string();
        assert!(e.contains("cache.hidden_dtype"), "{e}");
        let e = load::<DistillJob>(None, None, &["distill.weigths.kl=1".into()]).unwrap_err().to_string();
        assert!(e.contains("unknown field `weigths`"), "{e}");
        // ZeRO-3 gathers layers in the checkpointed loop only, and not for greedy decoding.
        assert!(load::<DistillJob>(None, None, &["parallel.zero_optimization.stage=3".into()]).is_ok());
        let e = load::<DistillJob>(None, None, &["parallel.zero_optimization.stage=3".into(), "distill.generate_eval=2".into()]).unwrap_err().to_string();
        assert!(e.contains("distill.generate_eval") && e.contains("stage = 3"), "{e}");
        let e = load::<DistillJob>(None, None, &["parallel.zero_optimization.stage=3".into(), "distill.checkpoint_activations=false".into()]).unwrap_err().to_string();
        assert!(e.contains("distill.checkpoint_activations"), "{e}");
        // Selective recompute keeps some layers' graphs: resident layers, checkpointing on.
        assert!(load::<DistillJob>(None, None, &["distill.recompute_layers=2".into()]).is_ok());
        for bad in [["parallel.zero_optimization.stage=3", "distill.recompute_layers=2"], ["distill.checkpoint_activations=false", "distill.recompute_layers=2"]] {
            let e = load::<DistillJob>(None, None, &bad.map(String::from)).unwrap_err().to_string();
            assert!(e.contains("distill.recompute_layers"), "{bad:?}: {e}");
        }
    }

    #[test]
    fn decoder_job_sections_are_checked() {
        let job: DecoderJob = load(Some(Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../jobs/decoder-tiny.toml"))), None, &[]).unwrap();
        assert!(job.decoder.train_llm && job.loss.speed_scaling && job.decoder.save_every == 10);
        let e = load::<DecoderJob>(None, None, &["loss.floor=2".into()]).unwrap_err().to_string();
        assert!(e.contains("loss.floor") && e.contains("--set loss.floor=2"), "{e}");
        let e = load::<DecoderJob>(None, None, &["loss.axes=\"diagonal\"".into()]).unwrap_err().to_string();
        assert!(e.contains("loss.axes"), "{e}");
        let e = load::<DecoderJob>(None, None, &["parallel.zero_optimization.stage=3".into()]).unwrap_err().to_string();
        assert!(e.contains("parallel.zero_optimization") && e.contains("stage 0"), "{e}");
        assert!(load::<DecoderJob>(None, None, &["parallel.zero_optimization.stage=2".into(), "parallel.zero_optimization.offload_optimizer.device=\"cpu\"".into()]).is_ok());
        let e = load::<DecoderJob>(None, None, &["decoder.waypoints=\"text\"".into(), "decoder.train_llm=false".into()]).unwrap_err().to_string();
        assert!(e.contains("decoder.waypoints") && e.contains("train_llm"), "{e}");
        let e = load::<DecoderJob>(None, None, &["decoder.fp8_vision=true".into(), "decoder.train_vision=true".into()]).unwrap_err().to_string();
        assert!(e.contains("decoder.fp8_vision") && e.contains("train_vision"), "{e}");
        assert!(load::<DecoderJob>(None, None, &["decoder.fp8_vision=true".into()]).unwrap().decoder.fp8_vision);
        assert_eq!(DecoderJob::default().decoder.graph_attention, ogd_ops::memory::Attention::All);
        assert_eq!(load::<DecoderJob>(None, None, &["decoder.graph_attention=\"flash\"".into()]).unwrap().decoder.graph_attention, ogd_ops::memory::Attention::Flash);
        let e = load::<DecoderJob>(None, None, &["decoder.graph_attention=\"fast\"".into()]).unwrap_err().to_string();
        assert!(e.contains("decoder.graph_attention"), "{e}");
        let e = load::<DecoderJob>(None, None, &["decoder.waypoints=\"words\"".into()]).unwrap_err().to_string();
        assert!(e.contains("decoder.waypoints") && e.contains("gru"), "{e}");
        let e = load::<DecoderJob>(None, None, &["decoder.lora=true".into()]).unwrap_err().to_string();
        assert!(e.contains("decoder.lora"), "{e}");
        let e = load::<DecoderJob>(None, None, &["parallel.zero_optimization.offload_optimizer.pin_memory=false".into()]).unwrap_err().to_string();
        assert!(e.contains("parallel.zero_optimization.offload_optimizer.pin_memory") && e.contains("not supported"), "{e}");
        assert!(load::<DecoderJob>(None, None, &["parallel.zero_optimization.offload_param.pin_memory=true".into()]).is_ok());
    }

    #[test]
    fn syntax_error_names_file() {
        let (_d, p) = write("[optimizer\n");
        let e = load::<JobConfig>(Some(&p), None, &[]).unwrap_err().to_string();
        assert!(e.contains("job.toml") && e.contains("not valid TOML"), "{e}");
        assert!(matches!(load::<JobConfig>(None, None, &["novalue".into()]), Err(ConfigError::BadOverride { .. })));
        assert!(matches!(
            load::<JobConfig>(None, None, &["run.name=x".into(), "run.name.sub=1".into()]),
            Err(ConfigError::OverrideThroughValue { .. })
        ));
    }
}
