//! `ogd export`: what a run trained, for the Python side. `--peft`: the adapter as a PEFT folder
//! (`PeftModel.from_pretrained` loads it); `--merged`: the base model with the adapter added into its
//! weights, as Hugging Face safetensors that `from_pretrained` loads with no PEFT at all.
//!
//! The merge streams the base checkpoint tensor by tensor: the model is built as a skeleton (names and
//! shapes checked, no memory) only to learn which stored weight each adapter belongs to, so an 8B model
//! merges in the memory of one shard. Outputs are written beside their destination and renamed into
//! place when complete; an existing destination is never touched.

use std::path::{Path, PathBuf};

use anyhow::{bail, ensure, Context};
use indicatif::{ProgressBar, ProgressStyle};
use tch::{Device, Kind};

use crate::forward::Model;

#[derive(clap::Args, Debug)]
pub struct ExportArgs {
    /// What was trained: a run folder (its `final/`, else its newest sound checkpoint), a checkpoint
    /// folder (with `adapter/`; its checksums verified), or a PEFT adapter folder.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// The base model the adapter was trained on [default: the adapter's base_model_name_or_path].
    #[arg(long)]
    pub base: Option<PathBuf>,
    /// Write the adapter here as a PEFT folder (adapter_config.json + adapter_model.safetensors).
    #[arg(long, value_name = "DIR")]
    pub peft: Option<PathBuf>,
    /// Write the merged model here: the base's safetensors (sharded past --max-shard-size, with
    /// model.safetensors.index.json), its config.json and tokenizer files.
    #[arg(long, value_name = "DIR")]
    pub merged: Option<PathBuf>,
    /// The largest shard of --merged: bytes, or a number with KB, MB or GB (powers of 1000, as
    /// transformers counts).
    #[arg(long, default_value = "5GB")]
    pub max_shard_size: String,
}

/// "5GB", "200MB", "20KB", "1000" -> bytes.
fn parse_size(s: &str) -> anyhow::Result<u64> {
    let t = s.trim().to_ascii_uppercase();
    let (num, mult) = [("GB", 1_000_000_000u64), ("MB", 1_000_000), ("KB", 1_000), ("B", 1)]
        .iter()
        .find_map(|(suffix, m)| t.strip_suffix(suffix).map(|n| (n.trim().to_string(), *m)))
        .unwrap_or((t.clone(), 1));
    let n: f64 = num.parse().map_err(|_| anyhow::anyhow!("--max-shard-size {s:?}: expected bytes or a number with KB, MB or GB, e.g. 5GB"))?;
    ensure!(n > 0.0, "--max-shard-size {s:?}: must be positive");
    Ok((n * mult as f64) as u64)
}

/// The adapter folder inside what --checkpoint names, and the step it was saved at when known.
fn adapter_dir(p: &Path) -> anyhow::Result<(PathBuf, Option<u64>)> {
    // The adapter in `dir` itself, or in its adapter/ (a checkpoint, or final/), verified against its
    // manifest where it has one unless `verified` already.
    let found = |dir: &Path, verified: bool| -> anyhow::Result<Option<(PathBuf, Option<u64>)>> {
        if dir.join("adapter_config.json").exists() {
            return Ok(Some((dir.to_path_buf(), None)));
        }
        if !dir.join("adapter/adapter_config.json").exists() {
            return Ok(None);
        }
        if !verified && dir.join("manifest.json").exists() {
            ogd_checkpoints::run::RunCheckpoints::verify(dir).map_err(|e| anyhow::anyhow!("--checkpoint {}: {e}", p.display()))?;
        }
        let step = std::fs::read_to_string(dir.join("state.json")).ok().and_then(|t| serde_json::from_str::<serde_json::Value>(&t).ok()?["step"].as_u64());
        Ok(Some((dir.join("adapter"), step)))
    };
    for dir in [p.to_path_buf(), p.join("final")] {
        if let Some(hit) = found(&dir, false)? {
            return Ok(hit);
        }
    }
    // A run folder without final/: its newest checkpoint whose files match their checksums (only
    // now read, as verifying every checkpoint reads all their bytes).
    let (newest, damaged) = ogd_checkpoints::run::RunCheckpoints::new(p).newest_valid()?;
    for d in &damaged {
        tracing::warn!("checkpoint {} is damaged and was skipped: {}", d.dir.display(), d.reason);
    }
    if let Some(hit) = newest.map(|n| found(&n.1, true)).transpose()?.flatten() {
        return Ok(hit);
    }
    bail!("--checkpoint {}: no adapter found (expected adapter_config.json in it, in adapter/, final/adapter/ or in a checkpoint of checkpoints/)", p.display())
}

/// Write `dir` through `make`, into a sibling `*.partial` folder renamed into place when complete.
fn write_new(dir: &Path, flag: &str, make: impl FnOnce(&Path) -> anyhow::Result<()>) -> anyhow::Result<()> {
    ensure!(!dir.exists(), "{flag} {}: already exists; export never overwrites (remove it or choose another folder)", dir.display());
    let name = dir.file_name().with_context(|| format!("{flag} {}: not a folder name", dir.display()))?;
    let tmp = dir.with_file_name(format!("{}.partial", name.to_string_lossy()));
    let _ = std::fs::remove_dir_all(&tmp);
    std::fs::create_dir_all(&tmp).with_context(|| format!("creating {}", tmp.display()))?;
    make(&tmp)?;
    std::fs::rename(&tmp, dir).with_context(|| format!("moving {} to {}", tmp.display(), dir.display()))?;
    Ok(())
}

pub fn run(a: &ExportArgs) -> anyhow::Result<()> {
    let _span = tracing::info_span!("export", checkpoint = %a.checkpoint.display()).entered();
    ensure!(a.peft.is_some() || a.merged.is_some(), "nothing to export: give --peft DIR, --merged DIR or both");
    let max_shard = parse_size(&a.max_shard_size)?;
    let (adapter, step) = adapter_dir(&a.checkpoint)?;
    let config_path = adapter.join("adapter_config.json");
    let mut adapter_config: serde_json::Value = serde_json::from_str(&std::fs::read_to_string(&config_path).with_context(|| format!("reading {}", config_path.display()))?)
        .with_context(|| format!("{}: not JSON", config_path.display()))?;
    let base = match &a.base {
        Some(b) => b.clone(),
        None => {
            let b = adapter_config["base_model_name_or_path"].as_str().unwrap_or("");
            ensure!(!b.is_empty() && Path::new(b).join("config.json").exists(),
                "{}: base_model_name_or_path {b:?} is not a model folder here; pass --base DIR", config_path.display());
            PathBuf::from(b)
        }
    };
    tracing::info!(step = ?step, "adapter {} on base {}", adapter.display(), base.display());
    // The skeleton in f32: the adapter is read in f32 and the merge is summed in f32.
    let (mut model, ckpt) = Model::open(&base, Kind::Float, Device::Cpu, true).with_context(|| format!("--base {}", base.display()))?;
    let lora = model.load_adapter(&adapter)?;
    let deltas = model.adapters_by_weight_key()?;
    tracing::info!(r = lora.r, alpha = lora.lora_alpha, layers = deltas.len(), "adapter checked against the base");

    if let Some(out) = &a.peft {
        write_new(out, "--peft", |tmp| {
            std::fs::copy(adapter.join("adapter_model.safetensors"), tmp.join("adapter_model.safetensors")).with_context(|| format!("copying {}", adapter.display()))?;
            // Point PEFT at the base this adapter was checked against.
            let abs = std::fs::canonicalize(&base).unwrap_or(base.clone());
            adapter_config["base_model_name_or_path"] = abs.to_string_lossy().into_owned().into();
            std::fs::write(tmp.join("adapter_config.json"), serde_json::to_string_pretty(&adapter_config)?)?;
            Ok(())
        })?;
        println!("PEFT adapter: {}", out.display());
    }

    if let Some(out) = &a.merged {
        let names: Vec<(String, u64)> = ckpt.names().map(|n| (n.to_string(), ckpt.bytes(n).unwrap_or(0))).collect();
        for key in deltas.keys() {
            ensure!(ckpt.contains(key), "{}: the adapter's weight `{key}` is not stored in the base", base.display());
        }
        let bar = ProgressBar::new(names.len() as u64);
        bar.set_style(ProgressStyle::with_template("merging [{bar:30}] {pos}/{len} tensors eta {eta}").expect("template").progress_chars("=> "));
        let mut files = Vec::new();
        write_new(out, "--merged", |tmp| {
            files = ogd_checkpoints::safetensors::save_sharded(
                tmp,
                &names,
                max_shard,
                |name| {
                    let kind = ckpt.kind(name).ok_or_else(|| ogd_checkpoints::CheckpointError::Missing { name: name.into(), hint: " (a dtype tch cannot hold)".into() })?;
                    let w = ckpt.load(name, kind, Device::Cpu)?;
                    match deltas.get(name) {
                        Some(d) => d.merge(&w).map_err(|e| ogd_checkpoints::CheckpointError::Format { path: adapter.clone(), message: e.to_string() }),
                        None => Ok(w),
                    }
                },
                |_| bar.inc(1),
            )?;
            // config.json, tokenizer and generation files: everything of the base but its weights.
            for entry in std::fs::read_dir(&base).with_context(|| format!("reading {}", base.display()))? {
                let p = entry?.path();
                let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
                if p.is_file() && !name.ends_with(".safetensors") && name != "model.safetensors.index.json" {
                    std::fs::copy(&p, tmp.join(&name)).with_context(|| format!("copying {}", p.display()))?;
                }
            }
            Ok(())
        })?;
        bar.finish_and_clear();
        println!("merged model: {} ({} adapted weights, {} tensors in {} file(s))", out.display(), deltas.len(), names.len(), files.len());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn shard_sizes_parse_as_transformers_writes_them() {
        assert_eq!(parse_size("5GB").unwrap(), 5_000_000_000);
        assert_eq!(parse_size("20kb").unwrap(), 20_000);
        assert_eq!(parse_size("1.5MB").unwrap(), 1_500_000);
        assert_eq!(parse_size("1000").unwrap(), 1000);
        assert!(parse_size("big").unwrap_err().to_string().contains("--max-shard-size"));
        assert!(parse_size("0GB").is_err());
    }
}
