//! Helpers the end-to-end tests share: run the binary, read what a run folder holds, compare runs.

use std::path::{Path, PathBuf};
use std::process::Output;

use ogd_tests::ogd;
use serde_json::Value;

pub fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).parent().unwrap().to_path_buf()
}

pub fn run<S: AsRef<str>>(args: &[S], envs: &[(&str, &str)]) -> Output {
    let args: Vec<&str> = args.iter().map(|s| s.as_ref()).collect();
    let mut c = ogd(&args);
    c.current_dir(repo());
    for (k, v) in envs {
        c.env(k, v);
    }
    c.output().unwrap()
}

pub fn ok<S: AsRef<str>>(args: &[S]) -> Output {
    let o = run(args, &[]);
    let shown: Vec<&str> = args.iter().map(|s| s.as_ref()).collect();
    assert!(o.status.success(), "ogd {shown:?} failed:\n{}", String::from_utf8_lossy(&o.stderr));
    o
}

/// `ok` for each of several independent runs at once: CI's machine has two cores and the compared
/// runs use one thread each (tests/tests/e2e/distill.rs says why), so running them side by side shortens
/// the wait (decoder test 397 -> 267 s) without changing any result.
pub fn ok_together<S: AsRef<str> + Sync>(jobs: &[&[S]]) -> Vec<Output> {
    std::thread::scope(|s| jobs.iter().map(|args| s.spawn(move || ok(args))).collect::<Vec<_>>().into_iter().map(|h| h.join().unwrap_or_else(|e| std::panic::resume_unwind(e))).collect())
}

pub fn json(p: &Path) -> Value {
    serde_json::from_str(&std::fs::read_to_string(p).unwrap_or_else(|e| panic!("{}: {e}", p.display()))).unwrap()
}

pub fn metrics(p: &Path) -> Vec<Value> {
    std::fs::read_to_string(p).unwrap().lines().map(|l| serde_json::from_str(l).unwrap()).collect()
}

/// The largest relative difference between two runs' per-step training losses and held-out
/// losses; the same steps are required. A run that trained the same way tracks the other to float
/// rounding (1e-7 here).
pub fn loss_gap(a: &Path, b: &Path) -> f64 {
    let losses = |p: &Path| -> Vec<(u64, f64)> {
        let m = metrics(&p.join("metrics.jsonl"));
        let of = |key: &str, tag: u64| -> Vec<(u64, f64)> { m.iter().filter_map(|l| Some((tag + l["step"].as_u64()?, l.get(key)?.as_f64()?))).collect() };
        // Held-out losses are tagged apart from the training loss of the same step.
        [of("loss", 0), of("eval_loss", 1 << 32)].concat()
    };
    let (x, y) = (losses(a), losses(b));
    assert_eq!(x.iter().map(|s| s.0).collect::<Vec<_>>(), y.iter().map(|s| s.0).collect::<Vec<_>>(), "{} and {} logged other steps", a.display(), b.display());
    x.iter().zip(&y).map(|(p, q)| (p.1 - q.1).abs() / q.1.abs().max(1e-12)).fold(0.0, f64::max)
}

/// The largest difference between the tensors of two safetensors files (two adapters, two decoder
/// heads), relative to each tensor's largest value (0 when bit-identical); the same names are required.
pub fn tensors_difference(a: &Path, b: &Path) -> f64 {
    if std::fs::read(a).unwrap() == std::fs::read(b).unwrap() {
        return 0.0;
    }
    let (x, y) = (ogd_checkpoints::safetensors::Checkpoint::open(a).unwrap(), ogd_checkpoints::safetensors::Checkpoint::open(b).unwrap());
    let names: Vec<String> = x.names().map(String::from).collect();
    assert_eq!(names, y.names().map(String::from).collect::<Vec<_>>(), "{} and {} hold other tensors", a.display(), b.display());
    let mut worst = 0.0f64;
    for n in &names {
        let (p, q) = (x.load(n, tch::Kind::Float, tch::Device::Cpu).unwrap(), y.load(n, tch::Kind::Float, tch::Device::Cpu).unwrap());
        let d = f64::try_from((&p - &q).abs().max()).unwrap() / f64::try_from(q.abs().max()).unwrap().max(1e-12);
        worst = worst.max(if d.is_nan() { f64::INFINITY } else { d });
    }
    worst
}


/// `ogd ARGS` over `np` MPI ranks (Open MPI), bounded in time: a collective that one rank never joins
/// would hang, so such a fault fails the test instead.
pub fn mpirun<S: AsRef<str>>(np: usize, args: &[S]) -> Output {
    mpirun_with(np, args, &[], 600)
}

/// `mpirun -np N ogd ARGS` with `env` exported to every rank (`-x`), stopped after `limit_s`
/// seconds (status 124).
pub fn mpirun_with<S: AsRef<str>>(np: usize, args: &[S], env: &[(&str, &str)], limit_s: u64) -> Output {
    let mut c = std::process::Command::new("timeout");
    c.args([limit_s.to_string().as_str(), "mpirun", "--oversubscribe", "-np", &np.to_string()]);
    for (k, v) in env {
        c.args(["-x", &format!("{k}={v}")]);
    }
    c.env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .arg(ogd_tests::ogd_bin())
        .args(args.iter().map(|s| s.as_ref()))
        .current_dir(repo())
        .output()
        .expect("mpirun (Open MPI) must be installed: scripts/bootstrap.sh installs it")
}

/// The step of the newest whole checkpoint of a run folder, the one a resume starts from: its
/// newest `checkpoints/step-N` folder (`latest` may lag it by one when a kill came between the
/// folder's rename and `latest`'s replacement); 0 when none.
pub fn newest_checkpoint_step(run: &Path) -> u64 {
    std::fs::read_dir(run.join("checkpoints"))
        .map(|r| r.filter_map(|e| e.ok()?.file_name().to_str()?.strip_prefix("step-")?.parse::<u64>().ok()).max().unwrap_or(0))
        .unwrap_or(0)
}

/// The newest checkpoint folder of a run folder (`checkpoints/latest` names it).
pub fn latest_checkpoint(run: &Path) -> std::path::PathBuf {
    let name = std::fs::read_to_string(run.join("checkpoints/latest")).unwrap_or_else(|e| panic!("{}/checkpoints/latest: {e}", run.display()));
    run.join("checkpoints").join(name.trim())
}
