//! The teacher cache: for every reasoning token of every sample, the teacher's token id, its last
//! hidden state before lm_head (at the position that predicts the token) and optionally its top-k
//! logits, written once by `ogd cache-teacher` and streamed by `ogd distill`.
//!
//! On disk: `manifest.json` and `shard-NNNNN.safetensors`. A shard holds its samples concatenated
//! along the token axis (`tokens` [T] i64, `hidden` [T, H] bf16|f16|i8, `hidden_scale` [T] f32 for
//! i8, `topk_ids` [T, k] i64, `topk_logits` [T, k] bf16); the manifest lists each shard's samples
//! (id, first token, length), its size and CRC-32C, and the teacher it came from. Shards and the
//! manifest are written to `.partial` files and renamed, so a killed run leaves whole shards: on
//! resume they are kept, the unfinished one is redone. The reader memory-maps shards, copies out one
//! sample's rows, and checks a shard's checksum the first time it touches it.

use std::collections::{HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use ogd_checkpoints::safetensors::{save, Checkpoint};
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::{DataError, Result};

const FORMAT: u32 = 1;
pub const MANIFEST: &str = "manifest.json";

/// How hidden states are stored.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize, Default)]
#[serde(rename_all = "lowercase")]
pub enum HiddenDtype {
    #[default]
    Bf16,
    F16,
    /// Symmetric int8 with one f32 scale per token (max |h| / 127): a quarter of f32, half of bf16.
    Int8,
}

/// What made the cache; a resumed run must match it exactly.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CacheMeta {
    /// The teacher checkpoint (its folder name or id).
    pub teacher: String,
    /// A hash of the teacher's config.json and the prompt version.
    pub config_hash: String,
    pub hidden_size: i64,
    pub hidden_dtype: HiddenDtype,
    /// Cached top-k logits per token (0: none).
    pub top_k: i64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct SampleEntry {
    pub id: String,
    pub start: i64,
    pub len: i64,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct ShardEntry {
    pub file: String,
    pub bytes: u64,
    pub crc32c: u32,
    pub tokens: i64,
    pub samples: Vec<SampleEntry>,
}

#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct Manifest {
    pub format: u32,
    pub meta: CacheMeta,
    pub shards: Vec<ShardEntry>,
    /// Set when cache-teacher went through its whole reasoning set.
    pub complete: bool,
}

/// One sample's targets. `hidden` [T, H]; `top_k`: ([T, k] ids, [T, k] logits).
pub struct TeacherSample {
    pub id: String,
    pub tokens: Tensor,
    pub hidden: Tensor,
    pub top_k: Option<(Tensor, Tensor)>,
}

fn bad(dir: &Path, message: impl Into<String>) -> DataError {
    DataError::BadInput { what: format!("teacher cache {}", dir.display()), message: message.into() }
}

fn ckpt_err(path: &Path) -> impl Fn(ogd_checkpoints::CheckpointError) -> DataError + '_ {
    move |e| DataError::BadInput { what: format!("teacher cache shard {}", path.display()), message: e.to_string() }
}

fn torch_err(what: &str) -> impl Fn(tch::TchError) -> DataError + '_ {
    move |e| DataError::BadInput { what: what.to_string(), message: e.to_string() }
}

fn read_manifest(dir: &Path) -> Result<Option<Manifest>> {
    let path = dir.join(MANIFEST);
    match std::fs::read_to_string(&path) {
        Ok(text) => serde_json::from_str(&text).map(Some).map_err(|e| bad(dir, format!("{MANIFEST} does not parse: {e}"))),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => Ok(None),
        Err(e) => Err(DataError::io(&path, e)),
    }
}

fn write_manifest(dir: &Path, m: &Manifest) -> Result<()> {
    let path = dir.join(MANIFEST);
    let tmp = dir.join(format!("{MANIFEST}.partial"));
    let text = serde_json::to_string_pretty(m).map_err(|e| bad(dir, e.to_string()))?;
    std::fs::write(&tmp, text).map_err(|e| DataError::io(&tmp, e))?;
    std::fs::rename(&tmp, &path).map_err(|e| DataError::io(&path, e))
}

/// Size and CRC-32C of a shard.
fn file_crc(path: &Path) -> Result<(u64, u32)> {
    ogd_checkpoints::crc::file_crc(path).map_err(|e| DataError::io(path, e))
}

/// Shard `entry` of the cache in `dir` checked against its manifest entry: size, then CRC-32C.
fn check_shard(dir: &Path, entry: &ShardEntry) -> Result<()> {
    let path = dir.join(&entry.file);
    let damaged = |what: String| DataError::Shard { file: path.clone(), what };
    let (bytes, crc) = match file_crc(&path) {
        Ok(v) => v,
        Err(DataError::Io { source, .. }) if source.kind() == std::io::ErrorKind::NotFound => return Err(damaged("missing (the manifest lists it)".into())),
        Err(e) => return Err(e),
    };
    if bytes != entry.bytes {
        return Err(damaged(format!("{bytes} bytes where the manifest has {} (truncated or overwritten); run cache-teacher again to recompute it", entry.bytes)));
    }
    if crc != entry.crc32c {
        return Err(damaged(format!("checksum mismatch: CRC-32C {crc:08x} where the manifest has {:08x}; run cache-teacher again to recompute it", entry.crc32c)));
    }
    Ok(())
}

/// The number in a shard's file name (`shard-00012.safetensors` -> 12).
fn shard_index(file: &str) -> Option<usize> {
    file.strip_prefix("shard-")?.strip_suffix(".safetensors")?.parse().ok()
}

/// Writes a cache, resuming one that a killed run left.
pub struct CacheWriter {
    dir: PathBuf,
    manifest: Manifest,
    done: HashSet<String>,
    pending: Vec<TeacherSample>,
    pending_tokens: i64,
    shard_tokens: i64,
    /// The number of the next shard file (after every one the manifest lists).
    next_shard: usize,
    /// Shards found damaged on opening, dropped to be recomputed: (file, what was wrong).
    pub repaired: Vec<(String, String)>,
}

impl CacheWriter {
    /// Open `dir` for `meta`, creating it or resuming it. Every shard the manifest lists is checked
    /// (size and CRC-32C): a damaged one is named, removed and dropped from the manifest, so its
    /// samples are computed again ([`Self::repaired`]). Shards `dir` holds beyond the manifest's
    /// (an unfinished shard of a killed run) are removed. A cache of another teacher, config or
    /// layout is an error: nothing is overwritten.
    pub fn open(dir: &Path, meta: CacheMeta, shard_tokens: i64) -> Result<CacheWriter> {
        std::fs::create_dir_all(dir).map_err(|e| DataError::io(dir, e))?;
        let mut manifest = match read_manifest(dir)? {
            Some(m) => {
                if m.meta != meta {
                    return Err(bad(dir, format!("was made with {:?}; this run has {:?}. Choose another output folder or delete this one", m.meta, meta)));
                }
                m
            }
            None => Manifest { format: FORMAT, meta, shards: Vec::new(), complete: false },
        };
        let next_shard = manifest.shards.iter().filter_map(|s| shard_index(&s.file)).max().map_or(0, |i| i + 1);
        let mut repaired = Vec::new();
        let mut kept = Vec::with_capacity(manifest.shards.len());
        for entry in std::mem::take(&mut manifest.shards) {
            match check_shard(dir, &entry) {
                Ok(()) => kept.push(entry),
                Err(DataError::Shard { file, what }) => {
                    tracing::warn!(shard = %file.display(), "{what}: its {} samples are computed again", entry.samples.len());
                    repaired.push((entry.file.clone(), what));
                }
                Err(e) => return Err(e),
            }
        }
        manifest.shards = kept;
        if !repaired.is_empty() {
            manifest.complete = false;
            write_manifest(dir, &manifest)?;
        }
        let listed: HashSet<&str> = manifest.shards.iter().map(|s| s.file.as_str()).collect();
        for entry in std::fs::read_dir(dir).map_err(|e| DataError::io(dir, e))? {
            let path = entry.map_err(|e| DataError::io(dir, e))?.path();
            let name = path.file_name().and_then(|n| n.to_str()).unwrap_or_default().to_string();
            let stray = (name.starts_with("shard-") && !listed.contains(name.as_str())) || name.ends_with(".partial");
            if stray {
                tracing::info!(file = %path.display(), "removing an unfinished shard of an earlier run");
                std::fs::remove_file(&path).map_err(|e| DataError::io(&path, e))?;
            }
        }
        let done = manifest.shards.iter().flat_map(|s| s.samples.iter().map(|e| e.id.clone())).collect();
        Ok(CacheWriter { dir: dir.to_path_buf(), manifest, done, pending: Vec::new(), pending_tokens: 0, shard_tokens: shard_tokens.max(1), next_shard, repaired })
    }

    /// Whether sample `id` is already in a finished shard (or waiting for the next one).
    pub fn contains(&self, id: &str) -> bool {
        self.done.contains(id)
    }

    /// Samples in finished shards or pending.
    pub fn len(&self) -> usize {
        self.done.len()
    }

    pub fn is_empty(&self) -> bool {
        self.done.is_empty()
    }

    pub fn shards(&self) -> usize {
        self.manifest.shards.len()
    }

    /// Whether the cache was finished (and nothing in it was found damaged).
    pub fn is_complete(&self) -> bool {
        self.manifest.complete
    }

    pub fn hidden_size(&self) -> i64 {
        self.manifest.meta.hidden_size
    }

    /// Queue one sample (hidden states of any float dtype, on any device); a shard is written once
    /// `shard_tokens` tokens are queued.
    pub fn add(&mut self, s: TeacherSample) -> Result<()> {
        let what = format!("teacher cache sample `{}`", s.id);
        let m = &self.manifest.meta;
        let t = s.tokens.size();
        if t.len() != 1 || s.hidden.size() != [t[0], m.hidden_size] {
            return Err(bad(&self.dir, format!("{what}: expected tokens [T] and hidden [T, {}], got {:?} and {:?}", m.hidden_size, t, s.hidden.size())));
        }
        match (&s.top_k, m.top_k) {
            (None, 0) => {}
            (Some((ids, lg)), k) if k > 0 && ids.size() == [t[0], k] && lg.size() == [t[0], k] => {}
            (got, k) => return Err(bad(&self.dir, format!("{what}: expected top-{k} logits, got {:?}", got.as_ref().map(|(i, _)| i.size())))),
        }
        if self.done.contains(&s.id) {
            return Err(bad(&self.dir, format!("{what} is already in the cache")));
        }
        let cpu = |x: &Tensor| x.f_to_device(Device::Cpu).map_err(torch_err(&what));
        let sample = TeacherSample {
            id: s.id.clone(),
            tokens: cpu(&s.tokens)?.f_to_kind(Kind::Int64).map_err(torch_err(&what))?,
            hidden: cpu(&s.hidden)?,
            top_k: match &s.top_k {
                Some((i, l)) => Some((cpu(i)?.f_to_kind(Kind::Int64).map_err(torch_err(&what))?, cpu(l)?.f_to_kind(Kind::BFloat16).map_err(torch_err(&what))?)),
                None => None,
            },
        };
        self.pending_tokens += t[0];
        self.done.insert(s.id);
        self.pending.push(sample);
        if self.pending_tokens >= self.shard_tokens {
            self.flush()?;
        }
        Ok(())
    }

    /// Write the queued samples as one shard and record it in the manifest.
    pub fn flush(&mut self) -> Result<()> {
        if self.pending.is_empty() {
            return Ok(());
        }
        let file = format!("shard-{:05}.safetensors", self.next_shard);
        let path = self.dir.join(&file);
        let what = format!("writing {}", path.display());
        let te = torch_err(&what);
        let mut samples = Vec::with_capacity(self.pending.len());
        let mut start = 0;
        for s in &self.pending {
            let len = s.tokens.size()[0];
            samples.push(SampleEntry { id: s.id.clone(), start, len });
            start += len;
        }
        let tokens = Tensor::f_cat(&self.pending.iter().map(|s| &s.tokens).collect::<Vec<_>>(), 0).map_err(&te)?;
        let hidden = Tensor::f_cat(&self.pending.iter().map(|s| &s.hidden).collect::<Vec<_>>(), 0).map_err(&te)?;
        let mut named: Vec<(&str, Tensor)> = vec![("tokens", tokens)];
        match self.manifest.meta.hidden_dtype {
            HiddenDtype::Bf16 => named.push(("hidden", hidden.f_to_kind(Kind::BFloat16).map_err(&te)?)),
            HiddenDtype::F16 => named.push(("hidden", hidden.f_to_kind(Kind::Half).map_err(&te)?)),
            HiddenDtype::Int8 => {
                let (q, scale) = quantize_int8(&hidden).map_err(&te)?;
                named.push(("hidden", q));
                named.push(("hidden_scale", scale));
            }
        }
        if self.manifest.meta.top_k > 0 {
            let ids: Vec<&Tensor> = self.pending.iter().filter_map(|s| s.top_k.as_ref().map(|t| &t.0)).collect();
            let lg: Vec<&Tensor> = self.pending.iter().filter_map(|s| s.top_k.as_ref().map(|t| &t.1)).collect();
            named.push(("topk_ids", Tensor::f_cat(&ids, 0).map_err(&te)?));
            named.push(("topk_logits", Tensor::f_cat(&lg, 0).map_err(&te)?));
        }
        let refs: Vec<(&str, &Tensor)> = named.iter().map(|(n, t)| (*n, t)).collect();
        save(&path, &refs, None).map_err(ckpt_err(&path))?;
        let (bytes, crc) = file_crc(&path)?;
        self.manifest.shards.push(ShardEntry { file, bytes, crc32c: crc, tokens: start, samples });
        self.next_shard += 1;
        self.manifest.complete = false;
        write_manifest(&self.dir, &self.manifest)?;
        self.pending.clear();
        self.pending_tokens = 0;
        Ok(())
    }

    /// Write what is queued and mark the cache complete (a cache complete already is left as it is).
    pub fn finish(mut self) -> Result<Manifest> {
        if self.manifest.complete && self.pending.is_empty() {
            return Ok(self.manifest);
        }
        self.flush()?;
        self.manifest.complete = true;
        write_manifest(&self.dir, &self.manifest)?;
        Ok(self.manifest)
    }
}

/// Per-token symmetric int8: (q [T, H] i8, scale [T] f32), h ≈ q · scale.
pub fn quantize_int8(h: &Tensor) -> std::result::Result<(Tensor, Tensor), tch::TchError> {
    let hf = h.f_to_kind(Kind::Float)?;
    let amax = hf.f_abs()?.f_amax([1i64].as_slice(), false)?;
    let scale = amax.f_clamp_min(1e-12)? / 127.0;
    let q = (hf / scale.f_unsqueeze(1)?).f_round()?.f_clamp(-127.0, 127.0)?.f_to_kind(Kind::Int8)?;
    Ok((q, scale))
}

/// Reads a cache: random access by sample, shards mapped on first use and checked then.
pub struct TeacherCache {
    dir: PathBuf,
    manifest: Manifest,
    /// (shard, entry) of each sample, in manifest order.
    index: Vec<(usize, usize)>,
    by_id: HashMap<String, usize>,
    shards: Mutex<Vec<Option<Arc<Checkpoint>>>>,
}

impl TeacherCache {
    pub fn open(dir: &Path) -> Result<TeacherCache> {
        let manifest = read_manifest(dir)?.ok_or_else(|| bad(dir, format!("no {MANIFEST}: not a teacher cache (make one with `ogd cache-teacher`)")))?;
        if manifest.format != FORMAT {
            return Err(bad(dir, format!("format {} is not the {FORMAT} this ogd reads", manifest.format)));
        }
        let mut index = Vec::new();
        let mut by_id = HashMap::new();
        for (si, s) in manifest.shards.iter().enumerate() {
            for (ei, e) in s.samples.iter().enumerate() {
                if by_id.insert(e.id.clone(), index.len()).is_some() {
                    return Err(bad(dir, format!("sample `{}` is listed twice", e.id)));
                }
                index.push((si, ei));
            }
        }
        let n = manifest.shards.len();
        Ok(TeacherCache { dir: dir.to_path_buf(), manifest, index, by_id, shards: Mutex::new(vec![None; n]) })
    }

    pub fn meta(&self) -> &CacheMeta {
        &self.manifest.meta
    }

    pub fn is_complete(&self) -> bool {
        self.manifest.complete
    }

    pub fn len(&self) -> usize {
        self.index.len()
    }

    pub fn is_empty(&self) -> bool {
        self.index.is_empty()
    }

    pub fn ids(&self) -> impl Iterator<Item = &str> {
        self.index.iter().map(|&(s, e)| self.manifest.shards[s].samples[e].id.as_str())
    }

    pub fn position(&self, id: &str) -> Option<usize> {
        self.by_id.get(id).copied()
    }

    /// Tokens in the cache.
    pub fn tokens(&self) -> i64 {
        self.manifest.shards.iter().map(|s| s.tokens).sum()
    }

    /// Shard `i`, mapped and checked against the manifest on first use.
    fn shard(&self, i: usize) -> Result<Arc<Checkpoint>> {
        if let Some(c) = &self.shards.lock().expect("poisoned")[i] {
            return Ok(c.clone());
        }
        let entry = &self.manifest.shards[i];
        let path = self.dir.join(&entry.file);
        check_shard(&self.dir, entry)?;
        let c = Arc::new(Checkpoint::open(&path).map_err(ckpt_err(&path))?);
        self.shards.lock().expect("poisoned")[i] = Some(c.clone());
        Ok(c)
    }

    /// Check every shard now (instead of on first use).
    pub fn verify(&self) -> Result<()> {
        (0..self.manifest.shards.len()).try_for_each(|i| self.shard(i).map(|_| ()))
    }

    /// Sample `i` (manifest order). Hidden states come as stored (bf16, f16), or as f32 for int8.
    pub fn get(&self, i: usize) -> Result<TeacherSample> {
        let &(si, ei) = self.index.get(i).ok_or_else(|| bad(&self.dir, format!("no sample {i} (it has {})", self.index.len())))?;
        let entry = &self.manifest.shards[si];
        let e = &entry.samples[ei];
        let c = self.shard(si)?;
        let path = self.dir.join(&entry.file);
        let rows = |name: &str, kind: Kind| c.load_rows(name, e.start, e.len, kind, Device::Cpu).map_err(ckpt_err(&path));
        let tokens = rows("tokens", Kind::Int64)?;
        let hidden = match self.manifest.meta.hidden_dtype {
            HiddenDtype::Bf16 => rows("hidden", Kind::BFloat16)?,
            HiddenDtype::F16 => rows("hidden", Kind::Half)?,
            HiddenDtype::Int8 => {
                let q = rows("hidden", Kind::Float)?;
                let scale = rows("hidden_scale", Kind::Float)?;
                q * scale.unsqueeze(1)
            }
        };
        let top_k = if self.manifest.meta.top_k > 0 { Some((rows("topk_ids", Kind::Int64)?, rows("topk_logits", Kind::BFloat16)?)) } else { None };
        Ok(TeacherSample { id: e.id.clone(), tokens, hidden, top_k })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn meta(dtype: HiddenDtype, k: i64) -> CacheMeta {
        CacheMeta { teacher: "tiny".into(), config_hash: "abc".into(), hidden_size: 8, hidden_dtype: dtype, top_k: k }
    }

    /// Sample `i`, made without the global RNG (tests run in parallel threads that share it).
    fn sample(i: i64, k: i64) -> TeacherSample {
        let t = 3 + i % 4;
        let wave = |n: i64, cols: i64, f: f64| (Tensor::arange(n * cols, (Kind::Float, Device::Cpu)) * f + i as f64).sin().view([n, cols]) * 2.0;
        TeacherSample {
            id: format!("s{i}"),
            tokens: Tensor::arange_start(i * 10, i * 10 + t, (Kind::Int64, Device::Cpu)),
            hidden: wave(t, 8, 0.37),
            top_k: (k > 0).then(|| ((Tensor::arange(t * k, (Kind::Int64, Device::Cpu)) * 7 + i).remainder(100).view([t, k]), wave(t, k, 1.3))),
        }
    }

    #[test]
    fn round_trip_in_every_dtype() {
        for (dtype, tol) in [(HiddenDtype::Bf16, 1e-2), (HiddenDtype::F16, 1e-3), (HiddenDtype::Int8, 2e-2)] {
            let tmp = tempdir();
            let dir = tmp.path();
            let mut w = CacheWriter::open(&dir, meta(dtype, 3), 10).unwrap();
            for i in 0..7 {
                w.add(sample(i, 3)).unwrap();
            }
            let m = w.finish().unwrap();
            assert!(m.complete && m.shards.len() > 1, "{} shards", m.shards.len());
            let c = TeacherCache::open(&dir).unwrap();
            assert_eq!(c.len(), 7);
            for i in [6usize, 0, 3] {
                let want = sample(i as i64, 3);
                let got = c.get(c.position(&want.id).unwrap()).unwrap();
                assert!(got.tokens.equal(&want.tokens));
                let d = f64::try_from((got.hidden.to_kind(Kind::Float) - &want.hidden).abs().max()).unwrap();
                let s = f64::try_from(want.hidden.abs().max()).unwrap();
                assert!(d / s < tol, "{dtype:?}: hidden off by {:.2e}", d / s);
                assert!(got.top_k.unwrap().0.equal(&want.top_k.unwrap().0));
            }
        }
    }

    #[test]
    fn corrupt_shard_is_named() {
        let tmp = tempdir();
        let dir = tmp.path();
        let mut w = CacheWriter::open(&dir, meta(HiddenDtype::Bf16, 0), 10).unwrap();
        for i in 0..5 {
            w.add(sample(i, 0)).unwrap();
        }
        w.finish().unwrap();
        let shard = dir.join("shard-00001.safetensors");
        let mut bytes = std::fs::read(&shard).unwrap();
        let n = bytes.len();
        bytes[n - 3] ^= 0x40;
        std::fs::write(&shard, bytes).unwrap();
        let c = TeacherCache::open(&dir).unwrap();
        c.get(0).unwrap(); // shard 0 is fine
        let e = c.verify().expect_err("a flipped bit must be found").to_string();
        assert!(e.contains("shard-00001.safetensors") && e.contains("damaged teacher-cache shard") && e.contains("CRC-32C"), "{e}");
    }

    /// A truncated shard of a finished cache is found when the writer opens it again (issue 34, 2:
    /// it was trusted), named, and recomputed; the other shards stay as they were. A complete cache
    /// opened and finished again writes nothing.
    #[test]
    fn a_damaged_shard_is_recomputed_on_resume() {
        let tmp = tempdir();
        let dir = tmp.path();
        let mut w = CacheWriter::open(&dir, meta(HiddenDtype::Bf16, 0), 10).unwrap();
        for i in 0..7 {
            w.add(sample(i, 0)).unwrap();
        }
        let m = w.finish().unwrap();
        assert!(m.shards.len() >= 3, "{} shards", m.shards.len());
        let manifest_time = || std::fs::metadata(dir.join(MANIFEST)).unwrap().modified().unwrap();
        let t0 = manifest_time();
        let w = CacheWriter::open(&dir, meta(HiddenDtype::Bf16, 0), 10).unwrap();
        assert!(w.repaired.is_empty());
        w.finish().unwrap();
        assert_eq!(manifest_time(), t0, "a complete, sound cache is not written again");

        let shard = dir.join("shard-00001.safetensors");
        let len = std::fs::metadata(&shard).unwrap().len();
        std::fs::OpenOptions::new().write(true).open(&shard).unwrap().set_len(len / 2).unwrap();
        let e = TeacherCache::open(&dir).unwrap().verify().expect_err("a truncated shard").to_string();
        assert!(e.contains("shard-00001.safetensors") && e.contains("truncated"), "{e}");
        let first = std::fs::metadata(dir.join("shard-00000.safetensors")).unwrap().modified().unwrap();
        let mut w = CacheWriter::open(&dir, meta(HiddenDtype::Bf16, 0), 10).unwrap();
        assert_eq!(w.repaired.len(), 1);
        assert_eq!(w.repaired[0].0, "shard-00001.safetensors");
        let missing: Vec<i64> = (0..7).filter(|i| !w.contains(&format!("s{i}"))).collect();
        assert!(!missing.is_empty() && missing.len() < 7, "{missing:?}");
        for &i in &missing {
            w.add(sample(i, 0)).unwrap();
        }
        let m = w.finish().unwrap();
        assert!(m.complete);
        assert!(!shard.exists() && m.shards.iter().all(|s| s.file != "shard-00001.safetensors"), "the damaged shard is gone, its samples in a new one");
        assert_eq!(std::fs::metadata(dir.join("shard-00000.safetensors")).unwrap().modified().unwrap(), first, "sound shards are kept");
        let c = TeacherCache::open(&dir).unwrap();
        c.verify().unwrap();
        assert_eq!(c.len(), 7);
        for i in 0..7 {
            let want = sample(i, 0);
            assert!(c.get(c.position(&want.id).unwrap()).unwrap().tokens.equal(&want.tokens));
        }
    }

    #[test]
    fn resume_keeps_finished_shards_and_redoes_the_rest() {
        let tmp = tempdir();
        let dir = tmp.path();
        let mut w = CacheWriter::open(&dir, meta(HiddenDtype::Bf16, 0), 10).unwrap();
        for i in 0..5 {
            w.add(sample(i, 0)).unwrap();
        }
        let shards = w.shards();
        assert!(shards >= 1);
        let first = std::fs::metadata(dir.join("shard-00000.safetensors")).unwrap().modified().unwrap();
        drop(w); // killed: the pending samples are lost
        std::fs::write(dir.join("shard-00009.safetensors.partial"), b"torn").unwrap();
        let mut w = CacheWriter::open(&dir, meta(HiddenDtype::Bf16, 0), 10).unwrap();
        assert!(!dir.join("shard-00009.safetensors.partial").exists());
        let kept = (0..5).filter(|i| w.contains(&format!("s{i}"))).count();
        assert!(kept > 0 && kept < 5, "kept {kept}");
        for i in 0..7 {
            if !w.contains(&format!("s{i}")) {
                w.add(sample(i, 0)).unwrap();
            }
        }
        w.finish().unwrap();
        assert_eq!(std::fs::metadata(dir.join("shard-00000.safetensors")).unwrap().modified().unwrap(), first);
        let c = TeacherCache::open(&dir).unwrap();
        assert_eq!(c.len(), 7);
        c.verify().unwrap();
        // Another teacher into the same folder is refused.
        let mut other = meta(HiddenDtype::Bf16, 0);
        other.teacher = "big".into();
        let e = CacheWriter::open(&dir, other, 10).err().unwrap().to_string();
        assert!(e.contains("another output folder"), "{e}");
    }

    /// A fresh folder of the test's own, removed when the test ends.
    fn tempdir() -> tempfile::TempDir {
        tempfile::Builder::new().prefix("ogd-cache-test-").tempdir().unwrap()
    }
}
