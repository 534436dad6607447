//! ogd-tests: end-to-end tests of the `ogd` binary (they live in `tests/tests/e2e/`, one test binary).
//!
//! This library only finds the binary: `cargo build` puts it in the target folder beside the test
//! executables, and `make test` builds it first.

use std::path::PathBuf;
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
