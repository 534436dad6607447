//! LoRA on chosen linear layers, in PEFT's format.
//!
//! y = W x + b + scaling * B(A(dropout(x))), scaling = alpha / r (alpha / sqrt(r) with rslora);
//! A [r, in], B [out, r]. Targets are matched by module path as PEFT does: a list entry matches a path
//! equal to it or ending in "." + it; a single string is a full regex. An unmatched target is an error.
//! Adapters are saved as `adapter_config.json` + `adapter_model.safetensors` with the keys
//! `base_model.model.<module path>.lora_{A,B}.weight`, so `PeftModel.from_pretrained` loads them, and
//! PEFT's own adapters load here.

use std::collections::{BTreeMap, HashMap};
use std::path::Path;

use ogd_checkpoints::safetensors::{save, Checkpoint};
use ogd_ops::rng::Key;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::nn::Linear;
use crate::{ModelError, Result};

pub use crate::adapter::{current_dropout_keys, dropout_scope, dropout_scope_rows, row_scope, without_dropout, Lora};

/// Target modules: PEFT's `target_modules`, a list of names or one regex.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum Targets {
    Names(Vec<String>),
    Regex(String),
}

impl Targets {
    pub fn matches(&self, path: &str) -> Result<bool> {
        Ok(match self {
            Targets::Names(names) => names.iter().any(|n| path == n || path.ends_with(&format!(".{n}"))),
            Targets::Regex(re) => {
                let re = regex::Regex::new(&format!("^(?:{re})$")).map_err(|e| ModelError::Input(format!("target_modules regex {re:?}: {e}")))?;
                re.is_match(path)
            }
        })
    }
}

/// The adapter's settings (PEFT's adapter_config.json fields that ogd uses).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct LoraConfig {
    pub r: i64,
    pub lora_alpha: f64,
    #[serde(default)]
    pub lora_dropout: f64,
    #[serde(default)]
    pub use_rslora: bool,
    pub target_modules: Targets,
}

impl LoraConfig {
    pub fn scaling(&self) -> f64 {
        if self.use_rslora { self.lora_alpha / (self.r as f64).sqrt() } else { self.lora_alpha / self.r as f64 }
    }
}

/// Models whose linear layers can carry adapters, each named by its PEFT module path.
pub trait LoraTargets {
    fn linears_mut(&mut self) -> Vec<(String, &mut Linear)>;
}

/// Put fresh adapters (A Kaiming-uniform as nn.Linear initialises, B zero: a no-op until trained) on
/// every matching linear. Returns the adapted paths; no match at all is an error.
/// A is keyed by (seed, module path): the same seed gives the same adapters whatever the order.
pub fn apply(model: &mut impl LoraTargets, cfg: &LoraConfig, seed: i64) -> Result<Vec<String>> {
    let mut adapted = Vec::new();
    for (path, lin) in model.linears_mut() {
        if !cfg.target_modules.matches(&path)? {
            continue;
        }
        let (out, inp) = (lin.weight.size()[0], lin.weight.size()[1]);
        let opts = (lin.weight.kind(), lin.weight.device());
        let bound = 1.0 / (inp as f64).sqrt(); // kaiming_uniform(a = sqrt(5)) on [r, in]
        let a = ogd_ops::rng::uniform_range(Key::new(seed as u64).fold_str(&path), &[cfg.r, inp], -bound, bound, opts.0, opts.1)?.set_requires_grad(true);
        let b = Tensor::f_zeros([out, cfg.r], opts)?.set_requires_grad(true);
        lin.lora = Some(Lora::new(a, b, cfg.scaling(), cfg.lora_dropout, &path, true));
        adapted.push(path);
    }
    if adapted.is_empty() {
        return Err(ModelError::Input(format!("LoRA target_modules {:?} match no linear layer", cfg.target_modules)));
    }
    Ok(adapted)
}

/// Whether each adapter of `model` adds its delta inside B's GEMM ([`Lora::fused_add`], the default)
/// or as separate passes (`lora.fused_add = false`, `--unfused-lora`: the comparison).
pub fn set_fused_add(model: &mut impl LoraTargets, on: bool) {
    for (_, lin) in model.linears_mut() {
        if let Some(l) = lin.lora.as_mut() {
            l.fused_add = on;
        }
    }
}

/// Whether each adapted frozen linear runs with its adapter as one autograd node
/// ([`Lora::fused_backward`], `lora.fused_backward`, `--fused-lora-backward`).
pub fn set_fused_backward(model: &mut impl LoraTargets, on: bool) {
    for (_, lin) in model.linears_mut() {
        if let Some(l) = lin.lora.as_mut() {
            l.fused_backward = on;
        }
    }
}

/// FP8 for the adapted layers' frozen weights (`lora.fp8_base`): off (bf16, the default); `weights`:
/// the weights stored e4m3fn with one scale per output row (half their memory), every GEMM a bf16
/// one against the weight dequantized; `forward`: the forward GEMMs FP8 (x quantized per row); `all`:
/// the input gradient's GEMM FP8 as well.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Fp8Base {
    #[default]
    Off,
    Weights,
    Forward,
    All,
}

impl Fp8Base {
    /// Which GEMMs run in FP8 (for a mode other than off).
    fn gemms(self) -> ogd_ops::kernels::Fp8Gemms {
        use ogd_ops::kernels::Fp8Gemms;
        match self {
            Fp8Base::Off | Fp8Base::Weights => Fp8Gemms::None,
            Fp8Base::Forward => Fp8Gemms::Forward,
            Fp8Base::All => Fp8Gemms::All,
        }
    }

    pub fn name(self) -> &'static str {
        match self {
            Fp8Base::Off => "off",
            Fp8Base::Weights => "weights",
            Fp8Base::Forward => "forward",
            Fp8Base::All => "all",
        }
    }
}

impl std::str::FromStr for Fp8Base {
    type Err = String;
    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s {
            "off" => Ok(Fp8Base::Off),
            "weights" => Ok(Fp8Base::Weights),
            "forward" => Ok(Fp8Base::Forward),
            "all" => Ok(Fp8Base::All),
            _ => Err(format!("{s:?}: expected off, weights, forward or all")),
        }
    }
}

/// Store the frozen weight of every adapted layer that `modules` names (`lora.fp8_modules`: PEFT module
/// paths, as target_modules matches them) as FP8 per `mode` (nothing for `off`); the others stay as
/// they are, and layers already FP8 keep their weight (their GEMMs follow `mode`). Each adapter must
/// run as one node (`set_fused_backward(true)` first: the FP8 GEMMs live there), and each weight's two
/// sides be multiples of 16 (cuBLAS's FP8 GEMM); else an error naming the layer, before any weight is
/// changed; so too when `modules` names no adapted layer. Returns how many layers are FP8.
pub fn set_fp8_base(model: &mut impl LoraTargets, mode: Fp8Base, modules: &Targets) -> Result<usize> {
    if mode == Fp8Base::Off {
        return Ok(0);
    }
    let mut linears = model.linears_mut();
    linears.retain(|(_, lin)| lin.lora.as_ref().is_some_and(|l| !l.merged));
    let adapted = linears.len();
    let mut named = Vec::with_capacity(adapted);
    for (path, lin) in linears {
        if modules.matches(&path).map_err(|e| ModelError::Input(format!("lora.fp8_modules: {e}")))? {
            named.push((path, lin));
        }
    }
    if named.is_empty() {
        let given = match modules {
            Targets::Names(n) => format!("{n:?}"),
            Targets::Regex(r) => format!("{r:?}"),
        };
        return Err(ModelError::Input(format!("lora.fp8_modules {given} names none of the {adapted} adapted layers (PEFT module paths such as `...layers.0.mlp.gate_proj`, or names such as \"gate_proj\")")));
    }
    let mut linears = named;
    for (path, lin) in &linears {
        let l = lin.lora.as_ref().expect("kept adapted layers only");
        let size = lin.weight.size();
        if !l.fused_backward {
            return Err(ModelError::Input(format!("lora.fp8_base = \"{}\": layer `{path}` runs by autograd's composite (lora.fused_backward = false); FP8 weights need the one-node path", mode.name())));
        }
        if l.base_fp8.is_none() && (size.len() != 2 || size.iter().any(|d| d % 16 != 0) || !matches!(lin.weight.kind(), Kind::BFloat16 | Kind::Float) || (lin.weight.device().is_cuda() && lin.weight.kind() != Kind::BFloat16)) {
            return Err(ModelError::Input(format!("lora.fp8_base = \"{}\": layer `{path}` has a {:?} {:?} weight; FP8 needs both sides multiples of 16 and bf16 (f32 too off CUDA)", mode.name(), lin.weight.kind(), size)));
        }
    }
    tch::no_grad(|| -> Result<usize> {
        for (_, lin) in linears.iter_mut() {
            let l = lin.lora.as_mut().expect("kept adapted layers only");
            match &mut l.base_fp8 {
                Some(f) => f.gemms = mode.gemms(),
                None => {
                    let (q, scale) = ogd_ops::fp8::quantize_rows(&lin.weight, None)?;
                    lin.weight = q;
                    l.base_fp8 = Some(crate::adapter::BaseFp8 { scale, gemms: mode.gemms() });
                }
            }
        }
        Ok(linears.len())
    })
}

/// Add (or subtract) scaling * B A into each adapted weight.
pub fn merge(model: &mut impl LoraTargets, merge: bool) -> Result<()> {
    tch::no_grad(|| -> Result<()> {
        for (_, lin) in model.linears_mut() {
            if let Some(l) = lin.lora.as_mut() {
                if l.merged != merge {
                    let delta = l.b.f_matmul(&l.a)? * l.scaling;
                    let w = if merge { &lin.weight + delta } else { &lin.weight - delta };
                    lin.weight = w;
                    l.merged = merge;
                }
            }
        }
        Ok(())
    })
}

/// Every adapter by the stored name of the weight it adapts (`Linear::key`): what merging into a
/// checkpoint on disk needs, tensor by tensor, without the base model in memory.
pub fn by_weight_key(model: &mut impl LoraTargets) -> Result<BTreeMap<String, MergeDelta>> {
    let mut out = BTreeMap::new();
    for (path, lin) in model.linears_mut() {
        if let Some(l) = &lin.lora {
            if lin.key.is_empty() {
                return Err(ModelError::Input(format!("adapter `{path}`: its layer was not read from a checkpoint, so there is no stored weight to merge into")));
            }
            out.insert(lin.key.clone(), MergeDelta { path, a: l.a.detach(), b: l.b.detach(), scaling: l.scaling });
        }
    }
    Ok(out)
}

/// One adapter to merge into a stored weight.
pub struct MergeDelta {
    pub path: String,
    pub a: Tensor,
    pub b: Tensor,
    pub scaling: f64,
}

impl MergeDelta {
    /// `weight + scaling * B A`, summed in f32 and returned in the weight's dtype (as PEFT's merge adds
    /// the delta into the weight).
    pub fn merge(&self, weight: &Tensor) -> Result<Tensor> {
        let delta = self.b.f_to_kind(Kind::Float)?.f_matmul(&self.a.f_to_kind(Kind::Float)?)? * self.scaling;
        if delta.size() != weight.size() {
            return Err(ModelError::Input(format!("adapter `{}`: B A is {:?}, its weight {:?}", self.path, delta.size(), weight.size())));
        }
        Ok((weight.f_to_kind(Kind::Float)? + delta).f_to_kind(weight.kind())?)
    }
}

/// Dropout on (training) or off (evaluation) in every adapter.
pub fn set_training(model: &mut impl LoraTargets, training: bool) {
    for (_, lin) in model.linears_mut() {
        if let Some(l) = lin.lora.as_mut() {
            l.training = training;
        }
    }
}

/// The trainable tensors (A and B of every unmerged adapter), by PEFT-style path, as handles sharing
/// the model's tensors: what the optimizer updates and what gradients are read from.
pub fn parameters(model: &mut impl LoraTargets) -> Vec<(String, Tensor)> {
    let mut out = Vec::new();
    for (path, lin) in model.linears_mut() {
        if let Some(l) = lin.lora.as_ref() {
            out.push((format!("{path}.lora_A.weight"), l.a.shallow_clone()));
            out.push((format!("{path}.lora_B.weight"), l.b.shallow_clone()));
        }
    }
    out
}

const PREFIX: &str = "base_model.model.";

/// Save the adapters as PEFT does (A and B as f32 unless they are already of another float type).
pub fn save_peft(model: &mut impl LoraTargets, cfg: &LoraConfig, base_model: &str, dir: &Path) -> Result<()> {
    write_peft(&peft_tensors(model, false)?, cfg, base_model, dir)
}

/// The adapter's tensors under PEFT's names, detached; with `to_host`, copied to the host (for a
/// checkpoint written by another thread while training goes on).
pub fn peft_tensors(model: &mut impl LoraTargets, to_host: bool) -> Result<Vec<(String, Tensor)>> {
    let mut tensors: Vec<(String, Tensor)> = Vec::new();
    for (path, lin) in model.linears_mut() {
        if let Some(l) = &lin.lora {
            for (part, t) in [("lora_A", &l.a), ("lora_B", &l.b)] {
                // A copy either way (to_device to the CPU would alias a CPU run's live parameter).
                let t = match (to_host, t.device()) {
                    (false, _) => t.detach(),
                    (true, Device::Cpu) => t.f_detach_copy()?,
                    (true, _) => t.detach().f_to_device(Device::Cpu)?,
                };
                tensors.push((format!("{PREFIX}{path}.{part}.weight"), t));
            }
        }
    }
    Ok(tensors)
}

/// Write [`peft_tensors`] as a PEFT adapter folder (adapter_model.safetensors + adapter_config.json).
pub fn write_peft(tensors: &[(String, Tensor)], cfg: &LoraConfig, base_model: &str, dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| ModelError::Config { path: dir.into(), message: e.to_string() })?;
    let refs: Vec<(&str, &Tensor)> = tensors.iter().map(|(k, t)| (k.as_str(), t)).collect();
    save(&dir.join("adapter_model.safetensors"), &refs, Some(HashMap::from([("format".to_string(), "pt".to_string())])))?;
    let config = serde_json::json!({
        "peft_type": "LORA",
        "task_type": "CAUSAL_LM",
        "base_model_name_or_path": base_model,
        "r": cfg.r,
        "lora_alpha": cfg.lora_alpha,
        "lora_dropout": cfg.lora_dropout,
        "use_rslora": cfg.use_rslora,
        "target_modules": cfg.target_modules,
        "bias": "none",
        "fan_in_fan_out": false,
        "use_dora": false,
        "modules_to_save": null,
        "init_lora_weights": true,
        "inference_mode": true,
        "rank_pattern": {},
        "alpha_pattern": {},
    });
    let p = dir.join("adapter_config.json");
    std::fs::write(&p, serde_json::to_string_pretty(&config).expect("json")).map_err(|e| ModelError::Config { path: p, message: e.to_string() })?;
    Ok(())
}

/// Load a PEFT adapter folder onto `model`: every adapter tensor must find its module and shape.
pub fn load_peft(model: &mut impl LoraTargets, dir: &Path) -> Result<LoraConfig> {
    let p = dir.join("adapter_config.json");
    let text = std::fs::read_to_string(&p).map_err(|e| ModelError::Config { path: p.clone(), message: e.to_string() })?;
    let raw: serde_json::Value = serde_json::from_str(&text).map_err(|e| ModelError::Config { path: p.clone(), message: e.to_string() })?;
    if raw["peft_type"] != "LORA" {
        return Err(ModelError::Config { path: p, message: format!("peft_type {}: only LORA is supported", raw["peft_type"]) });
    }
    for (key, why) in [("use_dora", "DoRA"), ("fan_in_fan_out", "fan_in_fan_out")] {
        if raw[key].as_bool() == Some(true) {
            return Err(ModelError::Config { path: p.clone(), message: format!("{why} adapters are not supported") });
        }
    }
    if raw["bias"].as_str().is_some_and(|b| b != "none") {
        return Err(ModelError::Config { path: p.clone(), message: format!("bias {}: only \"none\" is supported", raw["bias"]) });
    }
    if raw["modules_to_save"].as_array().is_some_and(|m| !m.is_empty()) {
        return Err(ModelError::Config { path: p.clone(), message: "`modules_to_save` (full copies of modules) is not supported".into() });
    }
    for key in ["rank_pattern", "alpha_pattern"] {
        if raw[key].as_object().is_some_and(|o| !o.is_empty()) {
            return Err(ModelError::Config { path: p.clone(), message: format!("`{key}` (per-module r/alpha) is not supported") });
        }
    }
    let cfg: LoraConfig = serde_json::from_value(raw).map_err(|e| ModelError::Config { path: p.clone(), message: e.to_string() })?;
    let ckpt = Checkpoint::open(&dir.join("adapter_model.safetensors"))?;
    let mut by_path: BTreeMap<String, (Option<String>, Option<String>)> = BTreeMap::new();
    for name in ckpt.names() {
        let rest = name.strip_prefix(PREFIX).ok_or_else(|| ModelError::Input(format!("adapter tensor `{name}` does not start with {PREFIX}")))?;
        let (path, which) = if let Some(p) = rest.strip_suffix(".lora_A.weight") {
            (p, 0)
        } else if let Some(p) = rest.strip_suffix(".lora_B.weight") {
            (p, 1)
        } else {
            return Err(ModelError::Input(format!("adapter tensor `{name}`: only lora_A / lora_B weights are supported")));
        };
        let e = by_path.entry(path.to_string()).or_default();
        if which == 0 { e.0 = Some(name.to_string()) } else { e.1 = Some(name.to_string()) }
    }
    let mut linears: HashMap<String, &mut Linear> = model.linears_mut().into_iter().collect();
    for (path, (a, b)) in &by_path {
        let (Some(a), Some(b)) = (a, b) else { return Err(ModelError::Input(format!("adapter for `{path}` lacks lora_A or lora_B"))) };
        let lin = linears.get_mut(path.as_str()).ok_or_else(|| ModelError::Input(format!("adapter module `{path}` is not a linear layer of this model")))?;
        let (kind, device) = (lin.weight.kind(), lin.weight.device());
        let (out, inp) = (lin.weight.size()[0], lin.weight.size()[1]);
        let a_t = ckpt.load(a, kind, device)?;
        let b_t = ckpt.load(b, kind, device)?;
        if a_t.size() != [cfg.r, inp] || b_t.size() != [out, cfg.r] {
            return Err(ModelError::Input(format!("adapter `{path}`: A {:?} and B {:?}, expected [{}, {inp}] and [{out}, {}]", a_t.size(), b_t.size(), cfg.r, cfg.r)));
        }
        lin.lora = Some(Lora::new(a_t, b_t, cfg.scaling(), cfg.lora_dropout, path, false));
    }
    Ok(cfg)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::qwen2::{Qwen2, Qwen2Config};
    use crate::test_util::{fixture, rel_err};
    use ogd_checkpoints::weights::{Source, Weights};
    use std::sync::Arc;
    use tch::{Device, Kind};

    fn tiny() -> Qwen2 {
        let dir = fixture("qwen2-tiny");
        let cfg = Qwen2Config::from_file(&dir.join("config.json")).unwrap();
        let ckpt = Arc::new(Checkpoint::open(&dir.join("model.safetensors")).unwrap());
        Qwen2::new(&Weights::new(Source::Checkpoint(ckpt), Kind::Float, Device::Cpu), &cfg).unwrap()
    }

    /// Held-out losses and reports between training steps run with the adapters in training mode and no
    /// dropout scope: `without_dropout` gives the dropout-free output there (it was an error, so any
    /// job with `lora.dropout > 0` and a held-out set failed at its first evaluation).
    #[test]
    fn without_dropout_evaluates_a_training_adapter() {
        let mut model = tiny();
        let cfg = LoraConfig { r: 4, lora_alpha: 8.0, lora_dropout: 0.3, use_rslora: false, target_modules: Targets::Names(vec!["q_proj".into()]) };
        apply(&mut model, &cfg, 1).unwrap();
        for (_, l) in model.linears_mut() {
            if let Some(a) = l.lora.as_mut() {
                a.b = Tensor::ones(a.b.size(), (Kind::Float, Device::Cpu)) * 0.1;
            }
        }
        let ids = Tensor::from_slice(&[3i64, 7, 11, 2]).view([1, 4]);
        assert!(tch::no_grad(|| model.forward(&ids)).is_err(), "training mode, no scope: an error, not silently no dropout");
        let (_, eval) = without_dropout(|| tch::no_grad(|| model.forward(&ids))).unwrap();
        set_training(&mut model, false);
        let (_, plain) = tch::no_grad(|| model.forward(&ids)).unwrap();
        assert!(eval.equal(&plain), "without_dropout = the adapter in eval mode");
        set_training(&mut model, true);
        let (_, dropped) = dropout_scope(Key::new(5), || tch::no_grad(|| model.forward(&ids))).unwrap();
        assert!(!dropped.equal(&plain), "with a scope, dropout applies");
    }

    /// `lora.fp8_modules`: only the adapted layers it names go FP8; a set naming none is an error
    /// that says so, and changes no weight.
    #[test]
    fn fp8_modules_pick_the_layers_that_go_fp8() {
        let mut model = tiny();
        let cfg = LoraConfig { r: 4, lora_alpha: 8.0, lora_dropout: 0.0, use_rslora: false, target_modules: Targets::Names(vec!["q_proj".into(), "v_proj".into(), "up_proj".into()]) };
        apply(&mut model, &cfg, 1).unwrap();
        set_fused_backward(&mut model, true);
        let e = set_fp8_base(&mut model, Fp8Base::All, &Targets::Names(vec!["down_proj".into()])).unwrap_err().to_string();
        assert!(e.contains("lora.fp8_modules") && e.contains("down_proj") && e.contains("none of the"), "{e}");
        assert!(model.linears_mut().iter().all(|(_, l)| l.weight.kind() == Kind::Float), "the failed call changed no weight");
        let layers = model.layers.len();
        assert_eq!(set_fp8_base(&mut model, Fp8Base::All, &Targets::Names(vec!["q_proj".into(), "up_proj".into()])).unwrap(), 2 * layers);
        for (path, l) in model.linears_mut() {
            let fp8 = path.ends_with("q_proj") || path.ends_with("up_proj");
            assert_eq!(l.weight.kind() == Kind::Float8e4m3fn, fp8, "{path}");
            assert_eq!(l.lora.as_ref().is_some_and(|a| a.base_fp8.is_some()), fp8, "{path}");
        }
        let e = set_fp8_base(&mut model, Fp8Base::All, &Targets::Regex("(".into())).unwrap_err().to_string();
        assert!(e.contains("lora.fp8_modules"), "{e}");
    }

    fn reference(dir: &str, key: &str) -> Tensor {
        Checkpoint::open(&fixture(dir).join("reference.safetensors")).unwrap().load(key, Kind::Float, Device::Cpu).unwrap()
    }

    fn logits(m: &Qwen2) -> Tensor {
        tch::no_grad(|| m.forward(&reference("qwen2-tiny", "input_ids").to_kind(Kind::Int64))).unwrap().1
    }

    /// PEFT's adapter (r 4, rslora, on q/v/down) gives PEFT's logits; merged and unmerged too.
    #[test]
    fn peft_adapter_loads_merges_and_unmerges() {
        let mut m = tiny();
        let base_w = m.layers[0].self_attn.q_proj.weight.copy();
        let cfg = load_peft(&mut m, &fixture("qwen2-tiny-lora")).unwrap();
        assert!(cfg.use_rslora && cfg.r == 4);
        let want = reference("qwen2-tiny-lora", "logits");
        let e = rel_err(&logits(&m), &want);
        assert!(e < 1e-5, "adapter: {e:.2e}");
        merge(&mut m, true).unwrap();
        let e = rel_err(&logits(&m), &want);
        assert!(e < 1e-5, "merged: {e:.2e}");
        merge(&mut m, false).unwrap();
        assert!(rel_err(&m.layers[0].self_attn.q_proj.weight, &base_w) < 1e-6, "unmerge restores the weight");
        assert!(rel_err(&logits(&m), &want) < 1e-5);
    }

    #[test]
    fn fresh_adapters_are_a_no_op_and_targets_must_match() {
        let mut m = tiny();
        let cfg = LoraConfig { r: 8, lora_alpha: 16.0, lora_dropout: 0.0, use_rslora: false, target_modules: Targets::Regex(r"model\.layers\.\d+\.(self_attn\.(q|k|v|o)|mlp\.(gate|up|down))_proj".into()) };
        let adapted = apply(&mut m, &cfg, 0).unwrap();
        assert_eq!(adapted.len(), 3 * 7);
        assert!(rel_err(&logits(&m), &reference("qwen2-tiny", "logits")) < 1e-6);
        let none = LoraConfig { target_modules: Targets::Names(vec!["qkv".into()]), ..cfg };
        let e = apply(&mut tiny(), &none, 0).unwrap_err().to_string();
        assert!(e.contains("match no linear layer"), "{e}");
    }

    #[test]
    fn unsupported_peft_options_are_rejected() {
        let src = fixture("qwen2-tiny-lora");
        let dir = std::env::temp_dir().join(format!("ogd-lora-opts-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        std::fs::copy(src.join("adapter_model.safetensors"), dir.join("adapter_model.safetensors")).unwrap();
        let cfg: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(src.join("adapter_config.json")).unwrap()).unwrap();
        for (key, value, says) in [("modules_to_save", serde_json::json!(["lm_head"]), "modules_to_save"), ("bias", serde_json::json!("all"), "bias"), ("use_dora", serde_json::json!(true), "DoRA")] {
            let mut c = cfg.clone();
            c[key] = value;
            std::fs::write(dir.join("adapter_config.json"), c.to_string()).unwrap();
            let e = load_peft(&mut tiny(), &dir).err().unwrap().to_string();
            assert!(e.contains("adapter_config.json") && e.contains(says), "{key}: {e}");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    /// What ogd saves, ogd loads back identically; scripts/reference/peft_fixture.py checks PEFT loads it
    /// (tests/tests/e2e/forward.rs runs that check).
    #[test]
    fn save_and_load_round_trip() {
        let mut m = tiny();
        let cfg = load_peft(&mut m, &fixture("qwen2-tiny-lora")).unwrap();
        for (_, lin) in m.linears_mut() {
            if let Some(l) = lin.lora.as_mut() {
                l.b = &l.b * 1.5 + 0.01;
            }
        }
        let dir = std::env::temp_dir().join(format!("ogd-lora-{}", std::process::id()));
        save_peft(&mut m, &cfg, "qwen2-tiny", &dir).unwrap();
        let mut m2 = tiny();
        let cfg2 = load_peft(&mut m2, &dir).unwrap();
        assert_eq!(cfg2, cfg);
        assert!(rel_err(&logits(&m2), &logits(&m)) < 1e-7);
        let _ = std::fs::remove_dir_all(&dir);
    }
}
