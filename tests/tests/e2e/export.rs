//! `ogd export`: an adapter as a PEFT folder that PEFT loads, and merged into its base as Hugging Face
//! safetensors that transformers loads alone; both give ogd's logits (scripts/reference/peft_fixture.py
//! runs the Python side).

use std::path::{Path, PathBuf};

use ogd_tests::ogd;

fn rel_err(got: &Path, want: &Path, key: &str) -> f64 {
    let load = |p: &Path| ogd_checkpoints::safetensors::Checkpoint::open(p).unwrap().load(key, tch::Kind::Float, tch::Device::Cpu).unwrap();
    let (a, b) = (load(got), load(want));
    f64::try_from((&a - &b).norm()).unwrap() / f64::try_from(b.norm()).unwrap()
}

fn run(args: &[&str]) -> std::process::Output {
    ogd(args).output().unwrap()
}

fn ok(args: &[&str]) {
    let o = run(args);
    assert!(o.status.success(), "ogd {args:?}:\n{}", String::from_utf8_lossy(&o.stderr));
}

fn python(args: &[&str]) {
    let py = ogd_tests::python();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/reference/peft_fixture.py");
    let o = std::process::Command::new(&py).arg(script).args(args).output().unwrap_or_else(|e| panic!("{py}: {e} (scripts/bootstrap.sh makes the venv)"));
    assert!(o.status.success(), "{args:?}:\n{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}

fn files(dir: &Path) -> Vec<(String, u64)> {
    let mut v: Vec<(String, u64)> = std::fs::read_dir(dir).unwrap().map(|e| e.unwrap()).map(|e| (e.file_name().to_string_lossy().into_owned(), e.metadata().unwrap().len())).collect();
    v.sort();
    v
}

/// Export a PEFT-made adapter (non-zero B) from `lora` onto `base`, sharded small so the index is
/// exercised; ogd's logits through the merged model equal those through base + adapter, PEFT's over
/// the exported adapter and transformers' over the merged model.
fn export_matches(base: &str, lora: &str, which: &str, shard: &str, shards: usize) {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models");
    let (base, lora) = (models.join(base), models.join(lora));
    let tmp = ogd_tests::Scratch::new(&format!("export-{which}"));
    let (merged, peft) = (tmp.join("merged"), tmp.join("peft"));
    let s = |p: &Path| p.to_str().unwrap().to_string();
    ok(&["-q", "export", "--checkpoint", &s(&lora), "--base", &s(&base), "--merged", &s(&merged), "--peft", &s(&peft), "--max-shard-size", shard]);
    let written = files(&merged);
    let n = written.iter().filter(|(f, _)| f.ends_with(".safetensors")).count();
    assert_eq!(n, shards, "{written:?}");
    assert_eq!(shards > 1, merged.join("model.safetensors.index.json").exists());
    assert!(merged.join("config.json").exists() && !tmp.join("merged.partial").exists());

    let input = s(&base.join("reference.safetensors"));
    let (with_adapter, through_merged) = (tmp.join("adapter.safetensors"), tmp.join("merged.safetensors"));
    ok(&["-q", "forward", "--model", &s(&base), "--adapter", &s(&lora), "--input", &input, "--out", &s(&with_adapter)]);
    ok(&["-q", "forward", "--model", &s(&merged), "--input", &input, "--out", &s(&through_merged)]);
    let rel = rel_err(&through_merged, &with_adapter, "logits");
    assert!(rel < 1e-5, "{which}: merged model vs base + adapter in ogd: {rel:.2e}");
    // The merge changed the weights (the adapter is not a no-op on these logits).
    assert!(rel_err(&through_merged, &base.join("reference.safetensors"), "logits") > 1e-3);
    python(&["check", &s(&peft), &s(&with_adapter), which]);
    python(&["check-merged", &s(&merged), &s(&with_adapter), which]);

    // Never over what exists: a second export into the same folder is refused and changes nothing.
    let o = run(&["-q", "export", "--checkpoint", &s(&lora), "--base", &s(&base), "--merged", &s(&merged)]);
    assert!(!o.status.success() && String::from_utf8_lossy(&o.stderr).contains("already exists"), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(files(&merged), written);
}

#[test]
fn qwen2_adapter_exports_for_peft_and_merged_for_transformers() {
    export_matches("qwen2-tiny", "qwen2-tiny-lora", "qwen2", "20KB", 24);
}

/// Adapters in the vision tower, the projector and the LLM, on the Hugging Face hub layout (whose
/// stored names differ from the module paths PEFT uses).
#[test]
fn internvl_adapter_exports_for_peft_and_merged_for_transformers() {
    export_matches("internvl-300m-hub", "internvl-300m-hub-lora", "internvl", "300KB", 3);
}

#[test]
fn export_names_what_is_wrong() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models");
    let s = |p: PathBuf| p.to_str().unwrap().to_string();
    let dir = ogd_tests::Scratch::new("export-bad");
    let out = s(dir.join("out"));
    let err = |args: &[&str]| {
        let o = run(args);
        assert!(!o.status.success(), "{args:?} succeeded");
        assert!(!Path::new(&out).exists(), "a failed export left {out}");
        String::from_utf8_lossy(&o.stderr).into_owned()
    };
    let lora = s(models.join("internvl-300m-hub-lora"));
    let e = err(&["export", "--checkpoint", &lora, "--base", &s(models.join("internvl-300m-hub"))]);
    assert!(e.contains("--peft DIR, --merged DIR"), "{e}");
    let e = err(&["export", "--checkpoint", &s(models.join("qwen2-tiny")), "--merged", &out]);
    assert!(e.contains("no adapter found"), "{e}");
    // The InternVL adapter on the Qwen2 base: its modules are not there.
    let e = err(&["export", "--checkpoint", &lora, "--base", &s(models.join("qwen2-tiny")), "--merged", &out]);
    assert!(e.contains("is not a linear layer of this model"), "{e}");
    let e = err(&["export", "--checkpoint", &lora, "--base", &s(models.join("internvl-300m-hub")), "--merged", &out, "--max-shard-size", "lots"]);
    assert!(e.contains("--max-shard-size"), "{e}");
}
