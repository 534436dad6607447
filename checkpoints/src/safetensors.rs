//! Memory-mapped safetensors checkpoints.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use ::safetensors::tensor::{Dtype, SafeTensors, TensorInfo};
use tch::{Device, Kind, Tensor};

use crate::{CheckpointError, Result};

struct Shard {
    path: PathBuf,
    map: memmap2::Mmap,
    /// Where tensor data starts (8 + header length).
    data_start: usize,
}

/// A checkpoint of one or more safetensors files; tensors are read from the memory maps on demand.
pub struct Checkpoint {
    shards: Vec<Shard>,
    tensors: BTreeMap<String, (usize, TensorInfo)>,
    used: Mutex<std::collections::HashSet<String>>,
}

fn kind_of(d: Dtype) -> Option<Kind> {
    Some(match d {
        Dtype::F32 => Kind::Float,
        Dtype::F64 => Kind::Double,
        Dtype::F16 => Kind::Half,
        Dtype::BF16 => Kind::BFloat16,
        Dtype::I64 => Kind::Int64,
        Dtype::I32 => Kind::Int,
        Dtype::I16 => Kind::Int16,
        Dtype::I8 => Kind::Int8,
        Dtype::U8 => Kind::Uint8,
        Dtype::BOOL => Kind::Bool,
        _ => return None,
    })
}

impl Checkpoint {
    /// Open a folder (`model.safetensors`, or shards listed by `model.safetensors.index.json`, or else
    /// all its `*.safetensors`) or one file.
    pub fn open(path: &Path) -> Result<Checkpoint> {
        let io = |p: &Path| { let p = p.to_path_buf(); move |source| CheckpointError::Io { path: p, source } };
        let files: Vec<PathBuf> = if path.is_dir() {
            let index = path.join("model.safetensors.index.json");
            let single = path.join("model.safetensors");
            if single.exists() && !index.exists() {
                vec![single]
            } else if index.exists() {
                let text = std::fs::read_to_string(&index).map_err(io(&index))?;
                let v: serde_json::Value = serde_json::from_str(&text)
                    .map_err(|e| CheckpointError::Format { path: index.clone(), message: format!("not JSON: {e}") })?;
                let map = v["weight_map"].as_object().ok_or_else(|| CheckpointError::Format { path: index.clone(), message: "no `weight_map` object".into() })?;
                let mut files: Vec<PathBuf> = map.values().filter_map(|f| f.as_str()).map(|f| path.join(f)).collect();
                files.sort();
                files.dedup();
                files
            } else {
                let mut files: Vec<PathBuf> = std::fs::read_dir(path)
                    .map_err(io(path))?
                    .filter_map(|e| e.ok().map(|e| e.path()))
                    .filter(|p| p.extension().is_some_and(|x| x == "safetensors"))
                    .collect();
                files.sort();
                if files.is_empty() {
                    return Err(CheckpointError::Format { path: path.into(), message: "no *.safetensors file and no model.safetensors.index.json".into() });
                }
                files
            }
        } else {
            vec![path.to_path_buf()]
        };
        let mut shards = Vec::with_capacity(files.len());
        let mut tensors = BTreeMap::new();
        for (i, f) in files.iter().enumerate() {
            let file = std::fs::File::open(f).map_err(io(f))?;
            // SAFETY: the file is only read; a checkpoint changed under a running job is the user's error.
            let map = unsafe { memmap2::Mmap::map(&file) }.map_err(io(f))?;
            let (n, meta) = SafeTensors::read_metadata(&map).map_err(|e| CheckpointError::Format { path: f.clone(), message: e.to_string() })?;
            for (name, info) in meta.tensors() {
                if let Some((other, _)) = tensors.insert(name.clone(), (i, info.clone())) {
                    return Err(CheckpointError::Format { path: f.clone(), message: format!("tensor `{name}` also in {}", files[other].display()) });
                }
            }
            shards.push(Shard { path: f.clone(), map, data_start: 8 + n });
        }
        Ok(Checkpoint { shards, tensors, used: Mutex::new(Default::default()) })
    }

    pub fn contains(&self, name: &str) -> bool {
        self.tensors.contains_key(name)
    }

    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.tensors.keys().map(|s| s.as_str())
    }

    pub fn shape(&self, name: &str) -> Option<Vec<i64>> {
        self.tensors.get(name).map(|(_, i)| i.shape.iter().map(|&d| d as i64).collect())
    }

    /// The stored dtype of `name` (None when absent or of a dtype tch lacks).
    pub fn kind(&self, name: &str) -> Option<Kind> {
        self.tensors.get(name).and_then(|(_, i)| kind_of(i.dtype))
    }

    /// Tensor `name` as `kind` on `device`: one copy out of the map, then the conversion.
    pub fn load(&self, name: &str, kind: Kind, device: Device) -> Result<Tensor> {
        let (shard, info) = self.tensors.get(name).ok_or_else(|| CheckpointError::Missing { name: name.into(), hint: self.hint(name) })?;
        let s = &self.shards[*shard];
        let src_kind = kind_of(info.dtype).ok_or_else(|| CheckpointError::Dtype { name: name.into(), dtype: format!("{:?}", info.dtype), path: s.path.clone() })?;
        let bytes = &s.map[s.data_start + info.data_offsets.0..s.data_start + info.data_offsets.1];
        let shape: Vec<i64> = info.shape.iter().map(|&d| d as i64).collect();
        let t = Tensor::f_from_data_size(bytes, &shape, src_kind)?;
        let t = if src_kind == kind { t } else { t.f_to_kind(kind)? };
        let t = if device == Device::Cpu { t } else { t.f_to_device(device)? };
        self.used.lock().expect("poisoned").insert(name.to_string());
        Ok(t)
    }

    /// Rows `start..start + len` of tensor `name` (along its first dimension): only those bytes are
    /// read from the map, so a sample can be taken out of a large shard.
    pub fn load_rows(&self, name: &str, start: i64, len: i64, kind: Kind, device: Device) -> Result<Tensor> {
        let mut shape = self.shape(name).ok_or_else(|| CheckpointError::Missing { name: name.into(), hint: self.hint(name) })?;
        let path = self.file_of(name).unwrap_or(Path::new("?")).to_path_buf();
        let rows = *shape.first().ok_or_else(|| CheckpointError::Format { path: path.clone(), message: format!("tensor `{name}` is a scalar: it has no rows") })?;
        if start < 0 || len < 0 || start + len > rows {
            return Err(CheckpointError::Format { path, message: format!("tensor `{name}` has {rows} rows; rows {start}..{} asked for", start + len) });
        }
        let row: i64 = shape[1..].iter().product();
        shape[0] = len;
        Ok(self.load_flat(name, start * row, len * row, kind, device)?.f_view(shape.as_slice())?)
    }

    /// Values `start..start + len` of tensor `name` flattened (row-major, as stored): only those
    /// bytes are read from the map, so each ZeRO-3 rank reads its slice of a layer and no more.
    pub fn load_flat(&self, name: &str, start: i64, len: i64, kind: Kind, device: Device) -> Result<Tensor> {
        let (shard, info) = self.tensors.get(name).ok_or_else(|| CheckpointError::Missing { name: name.into(), hint: self.hint(name) })?;
        let s = &self.shards[*shard];
        let src_kind = kind_of(info.dtype).ok_or_else(|| CheckpointError::Dtype { name: name.into(), dtype: format!("{:?}", info.dtype), path: s.path.clone() })?;
        let numel = info.shape.iter().product::<usize>() as i64;
        if start < 0 || len < 0 || start + len > numel {
            return Err(CheckpointError::Format { path: s.path.clone(), message: format!("tensor `{name}` has {numel} values; values {start}..{} asked for", start + len) });
        }
        let elt = src_kind.elt_size_in_bytes();
        let begin = s.data_start + info.data_offsets.0 + start as usize * elt;
        let t = Tensor::f_from_data_size(&s.map[begin..begin + len as usize * elt], &[len], src_kind)?;
        let t = if src_kind == kind { t } else { t.f_to_kind(kind)? };
        self.used.lock().expect("poisoned").insert(name.to_string());
        Ok(if device == Device::Cpu { t } else { t.f_to_device(device)? })
    }

    /// Where tensor `name` lives (for errors).
    pub fn file_of(&self, name: &str) -> Option<&Path> {
        self.tensors.get(name).map(|(i, _)| self.shards[*i].path.as_path())
    }

    /// Tensors never loaded, sorted.
    pub fn unused(&self) -> Vec<String> {
        let used = self.used.lock().expect("poisoned");
        self.tensors.keys().filter(|k| !used.contains(*k)).cloned().collect()
    }

    /// A near miss to suggest when `name` is absent.
    fn hint(&self, name: &str) -> String {
        let leaf = name.rsplit('.').next().unwrap_or(name);
        let near: Vec<&str> = self.names().filter(|n| n.ends_with(leaf)).take(3).collect();
        if near.is_empty() { String::new() } else { format!(" (keys ending in `{leaf}`: {})", near.join(", ")) }
    }
}

/// Write `tensors` to one safetensors file, each as stored (contiguous CPU copies).
pub fn save(path: &Path, tensors: &[(&str, &Tensor)], metadata: Option<HashMap<String, String>>) -> Result<()> {
    // (name, dtype, shape, bytes) of contiguous CPU copies; the views below borrow the bytes.
    let mut owned = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let t = t.f_to_device(Device::Cpu)?.f_contiguous()?;
        let dtype = match t.kind() {
            Kind::Float => Dtype::F32,
            Kind::Double => Dtype::F64,
            Kind::Half => Dtype::F16,
            Kind::BFloat16 => Dtype::BF16,
            Kind::Int64 => Dtype::I64,
            Kind::Int => Dtype::I32,
            Kind::Int8 => Dtype::I8,
            Kind::Uint8 => Dtype::U8,
            k => return Err(CheckpointError::Dtype { name: name.to_string(), dtype: format!("{k:?}"), path: path.into() }),
        };
        let mut bytes = vec![0u8; t.numel() * t.kind().elt_size_in_bytes()];
        t.f_copy_data_u8(&mut bytes, t.numel())?;
        owned.push((name.to_string(), dtype, t.size().iter().map(|&d| d as usize).collect::<Vec<_>>(), bytes));
    }
    let data: Vec<(String, ::safetensors::tensor::TensorView)> = owned
        .iter()
        .map(|(name, dtype, shape, bytes)| (name.clone(), ::safetensors::tensor::TensorView::new(*dtype, shape.clone(), bytes).expect("consistent view")))
        .collect();
    let tmp = path.with_extension("safetensors.partial");
    ::safetensors::tensor::serialize_to_file(data, metadata, &tmp).map_err(|e| CheckpointError::Format { path: tmp.clone(), message: e.to_string() })?;
    std::fs::rename(&tmp, path).map_err(|source| CheckpointError::Io { path: path.into(), source })?;
    Ok(())
}

/// Write a model as transformers' `save_pretrained` lays it out in `dir`: `model.safetensors`, or,
/// past `max_shard_bytes`, shards `model-0000i-of-0000n.safetensors` with `model.safetensors.index.json`
/// (`metadata.total_size`, `weight_map`). `tensors` gives each name with its size in bytes, in the
/// order written; `load` is asked for one shard's tensors at a time (a model never whole in memory);
/// `written` hears of each tensor written. Returns the files written.
pub fn save_sharded(
    dir: &Path,
    tensors: &[(String, u64)],
    max_shard_bytes: u64,
    mut load: impl FnMut(&str) -> Result<Tensor>,
    mut written: impl FnMut(&str),
) -> Result<Vec<PathBuf>> {
    let mut shards: Vec<Vec<&(String, u64)>> = vec![Vec::new()];
    let mut size = 0u64;
    for t in tensors {
        // A tensor larger than the limit gets a shard of its own, as transformers does.
        if size > 0 && size + t.1 > max_shard_bytes {
            shards.push(Vec::new());
            size = 0;
        }
        shards.last_mut().expect("one shard").push(t);
        size += t.1;
    }
    let n = shards.len();
    let name = |i: usize| if n == 1 { "model.safetensors".to_string() } else { format!("model-{:05}-of-{n:05}.safetensors", i + 1) };
    let meta = HashMap::from([("format".to_string(), "pt".to_string())]);
    let mut files = Vec::with_capacity(n + 1);
    let mut weight_map = serde_json::Map::new();
    for (i, shard) in shards.iter().enumerate() {
        let loaded: Vec<(&str, Tensor)> = shard.iter().map(|(k, _)| load(k).map(|t| (k.as_str(), t))).collect::<Result<_>>()?;
        let refs: Vec<(&str, &Tensor)> = loaded.iter().map(|(k, t)| (*k, t)).collect();
        let path = dir.join(name(i));
        save(&path, &refs, Some(meta.clone()))?;
        for (k, _) in shard {
            weight_map.insert(k.clone(), name(i).into());
            written(k);
        }
        files.push(path);
    }
    if n > 1 {
        let total: u64 = tensors.iter().map(|t| t.1).sum();
        let index = serde_json::json!({ "metadata": { "total_size": total }, "weight_map": weight_map });
        let path = dir.join("model.safetensors.index.json");
        std::fs::write(&path, serde_json::to_string_pretty(&index).expect("json")).map_err(|source| CheckpointError::Io { path: path.clone(), source })?;
        files.push(path);
    }
    Ok(files)
}

impl Checkpoint {
    /// The size in bytes of tensor `name` as stored.
    pub fn bytes(&self, name: &str) -> Option<u64> {
        self.tensors.get(name).map(|(_, i)| (i.data_offsets.1 - i.data_offsets.0) as u64)
    }
}
