//! Job files and overrides through the CLI.

use ogd_tests::{ogd, Scratch};

#[test]
fn override_wins_over_file() {
    let dir = Scratch::new("cli-config-override");
    let p = dir.file("ok.toml", "[optimizer]\nlr = 1e-3\n");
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
    let dir = Scratch::new("cli-config-typo");
    let p = dir.file("typo.toml", "[parallel]\ntrain_batch_sise = 128\n");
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

/// Every job file in jobs/ reads and validates as its stage reads it, and the launch scripts in
/// jobs/launch/ are valid shell naming a job file that exists.
#[test]
fn every_shipped_job_and_launch_script_is_valid() {
    let repo = std::path::Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/.."));
    let mut jobs = 0;
    for e in std::fs::read_dir(repo.join("jobs")).unwrap() {
        let p = e.unwrap().path();
        if p.extension().is_some_and(|x| x == "toml") {
            let name = p.file_name().unwrap().to_string_lossy().into_owned();
            let stage = if name.starts_with("decoder") { "decoder" } else { "distill" };
            let out = ogd(&["config", "--stage", stage, "--config", p.to_str().unwrap()]).current_dir(repo).output().unwrap();
            assert!(out.status.success(), "{name}: {}", String::from_utf8_lossy(&out.stderr));
            jobs += 1;
        }
    }
    assert!(jobs >= 6, "{jobs} job files");
    let two: toml::Table = String::from_utf8(ogd(&["config", "--config", "jobs/distill-8b-2gpu.toml"]).current_dir(repo).output().unwrap().stdout).unwrap().parse().unwrap();
    assert_eq!(two["parallel"]["zero_optimization"]["stage"].as_integer(), Some(3));
    for e in std::fs::read_dir(repo.join("jobs/launch")).unwrap() {
        let p = e.unwrap().path();
        let o = std::process::Command::new("bash").arg("-n").arg(&p).output().unwrap();
        assert!(o.status.success(), "{}: {}", p.display(), String::from_utf8_lossy(&o.stderr));
        let text = std::fs::read_to_string(&p).unwrap();
        let job = text.split_whitespace().find(|w| w.starts_with("jobs/") && w.ends_with(".toml")).unwrap_or_else(|| panic!("{} names no job file", p.display()));
        assert!(repo.join(job).exists(), "{}: {job} does not exist", p.display());
    }
}

/// A command that fails says so once, on one line, with the path and the reason once (issue 34, 3:
/// it printed the error twice, each with the OS error repeated).
#[test]
fn a_missing_job_file_is_one_message_once() {
    let dir = Scratch::new("cli-config-missing");
    let missing = dir.join("missing.toml");
    let out = ogd(&["distill", "--config", missing.to_str().unwrap()]).output().unwrap();
    assert!(!out.status.success());
    let err = String::from_utf8_lossy(&out.stderr);
    let lines: Vec<&str> = err.lines().filter(|l| !l.trim().is_empty()).collect();
    assert_eq!(lines.len(), 1, "one line: {err}");
    assert!(lines[0].starts_with("error: ") && lines[0].contains(missing.to_str().unwrap()), "{err}");
    assert_eq!(lines[0].matches("os error 2").count(), 1, "the reason once: {err}");
}
