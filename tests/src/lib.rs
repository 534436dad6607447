//! ogd-tests: end-to-end tests of the `ogd` binary (they live in `tests/tests/e2e/`, one test binary).
//!
//! This library finds the binary (`cargo build` puts it in the target folder beside the test
//! executables, and `make test` builds it first) and gives each test its scratch folder.

use std::path::{Path, PathBuf};
use std::process::Command;

/// The `ogd` binary of this build (target/<profile>/ogd).
pub fn ogd_bin() -> PathBuf {
    let exe = std::env::current_exe().expect("current test executable");
    // target/<profile>/deps/<test> -> target/<profile>/ogd
    let profile_dir = exe.parent().and_then(|d| d.parent()).expect("target/<profile> folder");
    let bin = profile_dir.join("ogd");
    assert!(bin.exists(), "{} not found: build it first (`cargo build -p ogd`; `make test` does)", bin.display());
    bin
}

/// A `Command` for `ogd` with the given arguments.
pub fn ogd(args: &[&str]) -> Command {
    let mut c = Command::new(ogd_bin());
    c.args(args);
    c
}

/// The project's Python (the venv with torch, transformers and peft that scripts/bootstrap.sh makes),
/// for the reference scripts.
pub fn python() -> String {
    std::env::var("OGD_PYTHON").unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../.venv/bin/python").to_string())
}

/// A test's own folder under the system temp dir, `ogd-<name>-<pid>`: made empty at the start, removed
/// when the test passes, kept when it fails (its runs and logs are what one reads then).
pub struct Scratch(PathBuf);

impl Scratch {
    pub fn new(name: &str) -> Scratch {
        let dir = std::env::temp_dir().join(format!("ogd-{name}-{}", std::process::id()));
        let _ = std::fs::remove_dir_all(&dir);
        std::fs::create_dir_all(&dir).unwrap_or_else(|e| panic!("{}: {e}", dir.display()));
        Scratch(dir)
    }

    /// `text` written to the file `name` in this folder.
    pub fn file(&self, name: &str, text: &str) -> PathBuf {
        let p = self.0.join(name);
        std::fs::write(&p, text).unwrap_or_else(|e| panic!("{}: {e}", p.display()));
        p
    }
}

impl std::ops::Deref for Scratch {
    type Target = Path;
    fn deref(&self) -> &Path {
        &self.0
    }
}

impl AsRef<Path> for Scratch {
    fn as_ref(&self) -> &Path {
        &self.0
    }
}

impl Drop for Scratch {
    fn drop(&mut self) {
        if !std::thread::panicking() {
            let _ = std::fs::remove_dir_all(&self.0);
        }
    }
}
