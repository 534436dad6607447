//! `ogd doctor` on this machine, alone and as two MPI ranks.

use ogd_tests::ogd;
use serde_json::Value;

fn checks(report: &Value) -> impl Iterator<Item = &Value> {
    report["checks"].as_array().expect("checks array").iter()
}

fn status<'a>(report: &'a Value, name: &str) -> &'a str {
    checks(report).find(|c| c["name"] == name).unwrap_or_else(|| panic!("no check {name}"))["status"]
        .as_str()
        .unwrap()
}

#[test]
fn cpu_checks_pass() {
    let out = ogd(&["doctor", "--json"]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "doctor failed:\n{text}\n{}", String::from_utf8_lossy(&out.stderr));
    let report: Value = serde_json::from_str(text.trim()).unwrap();
    assert_eq!(status(&report, "libtorch"), "OK");
    assert_eq!(status(&report, "cpu-matmul"), "OK");
    assert!(checks(&report).all(|c| c["status"] != "FAILED"), "{report:#}");
    let libtorch = checks(&report).find(|c| c["name"] == "libtorch").unwrap()["detail"].as_str().unwrap();
    assert!(libtorch.starts_with("2.11.0"), "{libtorch}");
}

#[test]
fn gpu_mode_passes_only_with_a_gpu() {
    let out = ogd(&["doctor", "--json", "--gpu"]).output().unwrap();
    let report: Value = serde_json::from_slice(&out.stdout).unwrap();
    if status(&report, "cuda-driver") == "OK" {
        // A machine with a GPU checks the other side: every required GPU check passes.
        eprintln!("doctor.rs: a CUDA driver is present, so --gpu must pass (not the no-GPU failure)");
        assert!(out.status.success(), "--gpu failed on a machine with a driver: {report:#}");
        for name in ["libtorch-cuda", "nvrtc-kernel", "dropout-kernel", "cublas-matmul", "nccl", "zero3-nccl", "worst-axis-kernel", "host-offload", "host-link", "batcher-graph"] {
            assert_eq!(status(&report, name), "OK", "{report:#}");
        }
        return;
    }
    assert!(!out.status.success(), "--gpu must fail when the driver is missing: {report:#}");
    let kernel = checks(&report).find(|c| c["name"] == "nvrtc-kernel").unwrap();
    assert_eq!(kernel["status"], "MISSING");
    assert_eq!(kernel["required"], true);
}

#[test]
fn table_names_every_check() {
    let out = ogd(&["doctor"]).output().unwrap();
    let text = String::from_utf8_lossy(&out.stdout);
    for name in ["mpi", "libtorch", "cpu-matmul", "host", "cuda-driver", "libtorch-cuda", "nvrtc-kernel", "dropout-kernel", "cublas-matmul", "nccl", "zero3-nccl", "worst-axis-kernel", "host-offload", "host-link", "batcher-graph"] {
        assert!(text.lines().any(|l| l.split_whitespace().nth(1) == Some(name)), "no line for {name}:\n{text}");
    }
}

#[test]
fn two_mpi_ranks_report_rank_and_size() {
    let bin = ogd_tests::ogd_bin();
    // Each rank's output in its own file: mpirun forwards the ranks' stdout in chunks of about 2 KB, so
    // two longer report lines can interleave on mpirun's own stdout (seen once in CI).
    let dir = ogd_tests::Scratch::new("doctor-mpi");
    let files = dir.join("out");
    let out = std::process::Command::new("mpirun")
        .args(["--oversubscribe", "-np", "2", "--output-filename"])
        .arg(&files)
        .env("OMPI_ALLOW_RUN_AS_ROOT", "1")
        .env("OMPI_ALLOW_RUN_AS_ROOT_CONFIRM", "1")
        .arg(&bin)
        .args(["doctor", "--json", "--mpi"])
        .output()
        .expect("mpirun (Open MPI) must be installed: scripts/bootstrap.sh installs it");
    assert!(out.status.success(), "mpirun failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    // <dir>/<job>/rank.<r>/stdout, one per rank.
    let mut text = String::new();
    for job in std::fs::read_dir(&files).unwrap().flatten() {
        for rank in std::fs::read_dir(job.path()).unwrap().flatten() {
            text += &std::fs::read_to_string(rank.path().join("stdout")).unwrap_or_default();
        }
    }
    let mut ranks: Vec<(u64, u64)> = text
        .lines()
        .map(|l| serde_json::from_str::<Value>(l).unwrap())
        .map(|r| {
            assert_eq!(status(&r, "mpi"), "OK", "{r:#}");
            let detail = checks(&r).find(|c| c["name"] == "mpi").unwrap()["detail"].as_str().unwrap().to_string();
            assert!(detail.contains("all-reduce of ranks = 1"), "{detail}");
            (r["rank"].as_u64().unwrap(), r["world_size"].as_u64().unwrap())
        })
        .collect();
    ranks.sort();
    assert_eq!(ranks, vec![(0, 2), (1, 2)]);
}
