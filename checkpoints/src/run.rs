//! A run's checkpoints, in `<run>/checkpoints/`: one folder per saved step (`step-00000010/`), each
//! with `manifest.json` (the step, and the size and CRC-32C of every file), and `latest` naming the
//! newest. What goes into a checkpoint is the trainer's; how it is made durable and found again is here.
//!
//! A save is written into `step-N.partial/`, its files fsynced, the manifest written last, the folder
//! renamed to `step-N/` and its parent fsynced, then `latest` replaced (written beside, renamed), then
//! old checkpoints pruned by the retention rules. A crash at any moment leaves every earlier
//! checkpoint whole: `.partial` folders are never read, and a resume verifies a checkpoint's files
//! against its manifest before it uses it, falling back to the previous one (and saying which file was
//! damaged) when they differ.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{CheckpointError, Result};

const MANIFEST: &str = "manifest.json";

/// The checkpoints of one run folder.
pub struct RunCheckpoints {
    root: PathBuf,
}

/// Which checkpoints a save keeps.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Retention {
    /// The newest N (at least 1: the one just written).
    pub keep_last_n: usize,
    /// Also every checkpoint whose step is a multiple of this (0: none).
    pub keep_every_n_steps: u64,
}

#[derive(Debug, Serialize, Deserialize)]
struct Manifest {
    step: u64,
    /// Relative path (with `/`) -> size and checksum.
    files: std::collections::BTreeMap<String, FileEntry>,
}

#[derive(Debug, Serialize, Deserialize)]
struct FileEntry {
    bytes: u64,
    crc32c: u32,
}

/// A checkpoint that could not be used, and why (the file named).
#[derive(Debug, Clone)]
pub struct Damaged {
    pub dir: PathBuf,
    pub reason: String,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> CheckpointError + '_ {
    move |source| CheckpointError::Io { path: path.to_path_buf(), source }
}

/// Every file under `dir`, relative, sorted (the manifest's own excluded).
fn files_under(dir: &Path) -> Result<Vec<String>> {
    fn walk(base: &Path, dir: &Path, out: &mut Vec<String>) -> Result<()> {
        for e in std::fs::read_dir(dir).map_err(io(dir))? {
            let p = e.map_err(io(dir))?.path();
            if p.is_dir() {
                walk(base, &p, out)?;
            } else {
                let rel = p.strip_prefix(base).expect("under base").to_string_lossy().replace('\\', "/");
                if rel != MANIFEST {
                    out.push(rel);
                }
            }
        }
        Ok(())
    }
    let mut out = Vec::new();
    walk(dir, dir, &mut out)?;
    out.sort();
    Ok(out)
}

/// fsync a file or a folder (a folder's fsync makes the renames inside it durable).
fn sync(path: &Path) -> Result<()> {
    std::fs::File::open(path).and_then(|f| f.sync_all()).map_err(io(path))
}

fn sync_tree(dir: &Path) -> Result<()> {
    for e in std::fs::read_dir(dir).map_err(io(dir))? {
        let p = e.map_err(io(dir))?.path();
        if p.is_dir() {
            sync_tree(&p)?;
        } else {
            sync(&p)?;
        }
    }
    sync(dir)
}

impl RunCheckpoints {
    /// The checkpoints of run folder `run_dir` (`run_dir/checkpoints`).
    pub fn new(run_dir: &Path) -> RunCheckpoints {
        RunCheckpoints { root: run_dir.join("checkpoints") }
    }

    pub fn root(&self) -> &Path {
        &self.root
    }

    fn name(step: u64) -> String {
        format!("step-{step:08}")
    }

    /// An empty folder to write the checkpoint of `step` into; [`RunCheckpoints::commit`] seals it.
    pub fn begin(&self, step: u64) -> Result<PathBuf> {
        let tmp = self.root.join(format!("{}.partial", Self::name(step)));
        if tmp.exists() {
            std::fs::remove_dir_all(&tmp).map_err(io(&tmp))?;
        }
        std::fs::create_dir_all(&tmp).map_err(io(&tmp))?;
        Ok(tmp)
    }

    /// Seal what was written into `partial` as the checkpoint of `step`: checksums into the manifest,
    /// everything fsynced, renamed into place, `latest` moved to it, older checkpoints pruned by `keep`.
    /// A checkpoint of the same step already there is replaced.
    pub fn commit(&self, partial: &Path, step: u64, keep: Retention) -> Result<PathBuf> {
        let mut files = std::collections::BTreeMap::new();
        for rel in files_under(partial)? {
            let p = partial.join(&rel);
            let (bytes, crc32c) = crate::crc::file_crc(&p).map_err(io(&p))?;
            files.insert(rel, FileEntry { bytes, crc32c });
        }
        let manifest = partial.join(MANIFEST);
        std::fs::write(&manifest, serde_json::to_string_pretty(&Manifest { step, files }).expect("json")).map_err(io(&manifest))?;
        sync_tree(partial)?;
        let dst = self.root.join(Self::name(step));
        if dst.exists() {
            // Only a resumed run that saves the step it resumed from again gets here.
            let old = self.root.join(format!("{}.replaced", Self::name(step)));
            let _ = std::fs::remove_dir_all(&old);
            std::fs::rename(&dst, &old).map_err(io(&dst))?;
            std::fs::rename(partial, &dst).map_err(io(&dst))?;
            let _ = std::fs::remove_dir_all(&old);
        } else {
            std::fs::rename(partial, &dst).map_err(io(&dst))?;
        }
        sync(&self.root)?;
        let latest = self.root.join("latest");
        let tmp = self.root.join("latest.partial");
        std::fs::write(&tmp, format!("{}\n", Self::name(step))).map_err(io(&tmp))?;
        sync(&tmp)?;
        std::fs::rename(&tmp, &latest).map_err(io(&latest))?;
        sync(&self.root)?;
        self.prune(keep)?;
        Ok(dst)
    }

    /// Complete checkpoints (sealed folders), newest first.
    pub fn list(&self) -> Result<Vec<(u64, PathBuf)>> {
        if !self.root.exists() {
            return Ok(Vec::new());
        }
        let mut out = Vec::new();
        for e in std::fs::read_dir(&self.root).map_err(io(&self.root))? {
            let p = e.map_err(io(&self.root))?.path();
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            if let Some(step) = name.strip_prefix("step-").and_then(|s| s.parse::<u64>().ok()) {
                if p.is_dir() {
                    out.push((step, p));
                }
            }
        }
        out.sort_by(|a, b| b.0.cmp(&a.0));
        Ok(out)
    }

    /// Check every file of checkpoint `dir` against its manifest: the error names the file.
    pub fn verify(dir: &Path) -> std::result::Result<u64, String> {
        let mpath = dir.join(MANIFEST);
        let text = std::fs::read_to_string(&mpath).map_err(|e| format!("{}: {e}", mpath.display()))?;
        let m: Manifest = serde_json::from_str(&text).map_err(|e| format!("{}: not a manifest ({e})", mpath.display()))?;
        for (rel, want) in &m.files {
            let p = dir.join(rel);
            let (bytes, crc) = crate::crc::file_crc(&p).map_err(|e| format!("{}: {e}", p.display()))?;
            if bytes != want.bytes {
                return Err(format!("{}: {bytes} bytes, the manifest says {} (truncated or overwritten)", p.display(), want.bytes));
            }
            if crc != want.crc32c {
                return Err(format!("{}: CRC-32C {crc:08x}, the manifest says {:08x} (the file was changed or damaged)", p.display(), want.crc32c));
            }
        }
        let present = files_under(dir).map_err(|e| e.to_string())?;
        if let Some(extra) = present.iter().find(|f| !m.files.contains_key(*f)) {
            return Err(format!("{}: not in the manifest", dir.join(extra).display()));
        }
        Ok(m.step)
    }

    /// The newest checkpoint whose files match its manifest, and those newer than it that did not
    /// (each with the reason, naming the file).
    pub fn newest_valid(&self) -> Result<(Option<(u64, PathBuf)>, Vec<Damaged>)> {
        let mut damaged = Vec::new();
        for (step, dir) in self.list()? {
            match Self::verify(&dir) {
                Ok(s) if s == step => return Ok((Some((step, dir)), damaged)),
                Ok(s) => damaged.push(Damaged { dir: dir.clone(), reason: format!("{}: the manifest is of step {s}", dir.join(MANIFEST).display()) }),
                Err(reason) => damaged.push(Damaged { dir, reason }),
            }
        }
        Ok((None, damaged))
    }

    /// Remove checkpoints beyond the newest `keep_last_n` unless their step is a multiple of
    /// `keep_every_n_steps`; leftover `.partial` folders of older steps go too.
    pub fn prune(&self, keep: Retention) -> Result<()> {
        let all = self.list()?;
        let newest = all.first().map(|c| c.0);
        for (i, (step, dir)) in all.iter().enumerate() {
            let kept = i < keep.keep_last_n.max(1) || (keep.keep_every_n_steps > 0 && step % keep.keep_every_n_steps == 0);
            if !kept {
                std::fs::remove_dir_all(dir).map_err(io(dir))?;
            }
        }
        for e in std::fs::read_dir(&self.root).map_err(io(&self.root))? {
            let p = e.map_err(io(&self.root))?.path();
            let name = p.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
            let step = name.strip_prefix("step-").and_then(|s| s.strip_suffix(".partial")).and_then(|s| s.parse::<u64>().ok());
            if step.is_some_and(|s| newest.is_some_and(|n| s <= n)) {
                std::fs::remove_dir_all(&p).map_err(io(&p))?;
            }
        }
        Ok(())
    }
}

/// What a run's frozen base is, without copying it: each safetensors file of the folder by name and
/// size, with a CRC-32C over its header (every tensor's name, dtype, shape and offsets) and over 1 MiB
/// at its start, middle and end. Saved with each checkpoint (`base.json`) and compared on resume, so a
/// checkpoint is never continued over another model; cheap enough for a 16 GB base (a few MiB read),
/// and unchanged by copying the folder elsewhere.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct BaseFingerprint {
    pub path: PathBuf,
    pub files: std::collections::BTreeMap<String, FileFingerprint>,
}

#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
pub struct FileFingerprint {
    pub bytes: u64,
    pub sampled_crc32c: u32,
}

impl BaseFingerprint {
    pub fn of(dir: &Path) -> Result<BaseFingerprint> {
        use std::io::{Read, Seek, SeekFrom};
        let mut files = std::collections::BTreeMap::new();
        let entries = std::fs::read_dir(dir).map_err(io(dir))?;
        for e in entries {
            let p = e.map_err(io(dir))?.path();
            if p.extension().is_none_or(|x| x != "safetensors") || !p.is_file() {
                continue;
            }
            let mut f = std::fs::File::open(&p).map_err(io(&p))?;
            let bytes = f.metadata().map_err(io(&p))?.len();
            let mut crc = 0u32;
            let mut len = [0u8; 8];
            f.read_exact(&mut len).map_err(io(&p))?;
            let header = u64::from_le_bytes(len).min(bytes.saturating_sub(8));
            let mut at = vec![0u64, 8, 8 + header, bytes / 2, bytes.saturating_sub(1 << 20)];
            at.dedup();
            for (i, &start) in at.iter().enumerate() {
                let n = if i == 1 { header } else { (1u64 << 20).min(bytes.saturating_sub(start)) };
                let mut buf = vec![0u8; n as usize];
                f.seek(SeekFrom::Start(start)).map_err(io(&p))?;
                f.read_exact(&mut buf).map_err(io(&p))?;
                crc = crate::crc::crc32c_append(crc, &buf);
            }
            let name = p.file_name().expect("a file").to_string_lossy().into_owned();
            files.insert(name, FileFingerprint { bytes, sampled_crc32c: crc });
        }
        if files.is_empty() {
            return Err(CheckpointError::Format { path: dir.into(), message: "no *.safetensors file to fingerprint".into() });
        }
        Ok(BaseFingerprint { path: dir.to_path_buf(), files })
    }

    /// Why `now` is not the base this fingerprint was taken of (None: the same files).
    pub fn differs(&self, now: &BaseFingerprint) -> Option<String> {
        for (name, f) in &self.files {
            match now.files.get(name) {
                None => return Some(format!("{} has no {name} (the checkpoint's base had it)", now.path.display())),
                Some(g) if g != f => return Some(format!("{}: {} bytes, sampled CRC-32C {:08x}; the checkpoint's base had {} bytes, {:08x}", now.path.join(name).display(), g.bytes, g.sampled_crc32c, f.bytes, f.sampled_crc32c)),
                Some(_) => {}
            }
        }
        now.files.keys().find(|n| !self.files.contains_key(*n)).map(|n| format!("{} is not in the checkpoint's base", now.path.join(n).display()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn tmp(name: &str) -> PathBuf {
        let d = std::env::temp_dir().join(format!("ogd-run-ckpt-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&d);
        d
    }

    fn save(c: &RunCheckpoints, step: u64, keep: Retention) -> PathBuf {
        let p = c.begin(step).unwrap();
        std::fs::create_dir_all(p.join("adapter")).unwrap();
        std::fs::write(p.join("adapter/weights.bin"), vec![step as u8; 1000]).unwrap();
        std::fs::write(p.join("state.json"), format!("{{\"step\": {step}}}")).unwrap();
        c.commit(&p, step, keep).unwrap()
    }

    #[test]
    fn a_changed_base_is_told_apart_and_a_copied_one_is_not() {
        let dir = tmp("base");
        std::fs::create_dir_all(&dir).unwrap();
        let t = tch::Tensor::arange(3_000_000i64, (tch::Kind::Float, tch::Device::Cpu));
        crate::safetensors::save(&dir.join("model.safetensors"), &[("w", &t)], None).unwrap();
        let a = BaseFingerprint::of(&dir).unwrap();
        let copy = tmp("base-copy");
        std::fs::create_dir_all(&copy).unwrap();
        std::fs::copy(dir.join("model.safetensors"), copy.join("model.safetensors")).unwrap();
        assert_eq!(a.differs(&BaseFingerprint::of(&copy).unwrap()), None);
        // One value changed in the middle of the file.
        let t2 = t.copy();
        let _ = t2.narrow(0, 1_500_000, 1).fill_(-1.0);
        crate::safetensors::save(&copy.join("model.safetensors"), &[("w", &t2)], None).unwrap();
        let why = a.differs(&BaseFingerprint::of(&copy).unwrap()).unwrap();
        assert!(why.contains("model.safetensors") && why.contains("sampled CRC-32C"), "{why}");
        let _ = (std::fs::remove_dir_all(&dir), std::fs::remove_dir_all(&copy));
    }

    const KEEP3: Retention = Retention { keep_last_n: 3, keep_every_n_steps: 0 };

    #[test]
    fn saves_are_verified_and_damage_falls_back_to_the_previous_one() {
        let run = tmp("verify");
        let c = RunCheckpoints::new(&run);
        for s in [10, 20, 30] {
            save(&c, s, KEEP3);
        }
        assert_eq!(std::fs::read_to_string(c.root().join("latest")).unwrap().trim(), "step-00000030");
        let (best, damaged) = c.newest_valid().unwrap();
        assert_eq!(best.unwrap().0, 30);
        assert!(damaged.is_empty());
        // One flipped bit in the newest: named, and step 20 is used.
        let f = c.root().join("step-00000030/adapter/weights.bin");
        let mut bytes = std::fs::read(&f).unwrap();
        bytes[500] ^= 0x10;
        std::fs::write(&f, bytes).unwrap();
        let (best, damaged) = c.newest_valid().unwrap();
        assert_eq!(best.unwrap().0, 20);
        assert!(damaged[0].reason.contains("step-00000030/adapter/weights.bin") && damaged[0].reason.contains("CRC-32C"), "{damaged:?}");
        // Truncated too: the size names it.
        let f = c.root().join("step-00000020/state.json");
        std::fs::write(&f, "{").unwrap();
        let (best, damaged) = c.newest_valid().unwrap();
        assert_eq!(best.unwrap().0, 10);
        assert!(damaged[1].reason.contains("step-00000020/state.json") && damaged[1].reason.contains("truncated"), "{damaged:?}");
        // A missing manifest (not sealed) is damage too, never a silent pick.
        std::fs::remove_file(c.root().join("step-00000010/manifest.json")).unwrap();
        let (best, damaged) = c.newest_valid().unwrap();
        assert!(best.is_none() && damaged.len() == 3);
        let _ = std::fs::remove_dir_all(&run);
    }

    #[test]
    fn a_partial_save_is_never_read_and_retention_keeps_what_it_says() {
        let run = tmp("retention");
        let c = RunCheckpoints::new(&run);
        let keep = Retention { keep_last_n: 2, keep_every_n_steps: 20 };
        for s in [10, 20, 30, 40, 50] {
            save(&c, s, keep);
        }
        let steps: Vec<u64> = c.list().unwrap().iter().map(|c| c.0).collect();
        assert_eq!(steps, vec![50, 40, 20]);
        // A save that died before its commit: ignored, and cleared by the next save.
        let p = c.begin(60).unwrap();
        std::fs::write(p.join("state.json"), "half").unwrap();
        assert_eq!(c.newest_valid().unwrap().0.unwrap().0, 50);
        save(&c, 60, keep);
        let steps: Vec<u64> = c.list().unwrap().iter().map(|c| c.0).collect();
        assert_eq!(steps, vec![60, 50, 40, 20]);
        assert!(!c.root().join("step-00000060.partial").exists());
        // A file that no manifest lists is named.
        std::fs::write(c.root().join("step-00000060/stray"), "x").unwrap();
        assert!(RunCheckpoints::verify(&c.root().join("step-00000060")).unwrap_err().contains("stray"));
        let _ = std::fs::remove_dir_all(&run);
    }
}
