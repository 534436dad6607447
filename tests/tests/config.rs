//! Job files and overrides through the CLI.

use ogd_tests::ogd;

fn tmp_job(name: &str, text: &str) -> std::path::PathBuf {
    let dir = std::env::temp_dir().join(format!("ogd-cli-config-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let p = dir.join(name);
    std::fs::write(&p, text).unwrap();
    p
}

#[test]
fn override_wins_over_file() {
    let p = tmp_job("ok.toml", "[optimizer]\nlr = 1e-3\n");
    let out = ogd(&["config", "--config", p.to_str().unwrap(), "--set", "optimizer.lr=2e-4", "--set", "parallel.zero_optimization.stage=3"])
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let shown: toml::Table = String::from_utf8(out.stdout).unwrap().parse().unwrap();
    assert_eq!(shown["optimizer"]["lr"].as_float(), Some(2e-4));
    assert_eq!(shown["parallel"]["zero_optimization"]["stage"].as_integer(), Some(3));
}

#[test]
fn unknown_key_is_an_error_naming_file_and_key() {
    let p = tmp_job("typo.toml", "[parallel]\ntrain_batch_sise = 128\n");
    let out = ogd(&["config", "--config", p.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("typo.toml") && err.contains("parallel") && err.contains("train_batch_sise"), "{err}");
}

#[test]
fn bad_value_names_the_override() {
    let out = ogd(&["config", "--set", "run.device=tpu"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--set run.device=tpu") && err.contains("run.device") && err.contains("cuda"), "{err}");
}

#[test]
fn zero_threads_is_refused_by_key() {
    let out = ogd(&["config", "--set", "run.threads=0"]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("run.threads") && err.contains("at least 1"), "{err}");
    let out = ogd(&["config", "--set", "run.threads=3"]).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let shown: toml::Table = String::from_utf8(out.stdout).unwrap().parse().unwrap();
    assert_eq!(shown["run"]["threads"].as_integer(), Some(3));
}

#[test]
fn the_decoder_job_reads_with_its_own_sections() {
    let out = ogd(&["config", "--stage", "decoder", "--config", "jobs/decoder-tiny.toml", "--set", "loss.axes=\"path\""]).current_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/..")).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let cfg: toml::Table = String::from_utf8(out.stdout).unwrap().parse().unwrap();
    assert_eq!(cfg["loss"]["axes"].as_str(), Some("path"));
    assert_eq!(cfg["decoder"]["train_llm"].as_bool(), Some(true));
    assert!(cfg.get("distill").is_none(), "the decoder job has no [distill]");
    // A distillation key is not a decoder key.
    let out = ogd(&["config", "--stage", "decoder", "--set", "distill.chunk_tokens=64"]).output().unwrap();
    assert!(!out.status.success() && String::from_utf8_lossy(&out.stderr).contains("distill"), "{}", String::from_utf8_lossy(&out.stderr));
}
