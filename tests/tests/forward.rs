//! `ogd forward` against transformers' outputs (fixtures from scripts/reference/tiny_models.py).

use ogd_tests::ogd;

/// ||got - want|| / ||want|| of tensor `key` in two safetensors files, read as the binary reads them.
fn rel_err(got: &std::path::Path, want: &std::path::Path, key: &str) -> f64 {
    let load = |p: &std::path::Path| ogd_checkpoints::safetensors::Checkpoint::open(p).unwrap().load(key, tch::Kind::Float, tch::Device::Cpu).unwrap();
    let (a, b) = (load(got), load(want));
    f64::try_from((&a - &b).norm()).unwrap() / f64::try_from(b.norm()).unwrap()
}

#[test]
fn forward_matches_transformers_and_names_bad_input() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/qwen2-tiny");
    let out = std::env::temp_dir().join(format!("ogd-forward-{}.safetensors", std::process::id()));
    let reference = dir.join("reference.safetensors");
    let o = ogd(&["forward", "--model", dir.to_str().unwrap(), "--input", reference.to_str().unwrap(), "--out", out.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!String::from_utf8_lossy(&o.stderr).contains("unused"), "every checkpoint tensor is used");
    for key in ["last_hidden_state", "logits"] {
        let rel = rel_err(&out, &reference, key);
        assert!(rel < 1e-5, "{key}: {rel:.2e}");
    }
    // An input without input_ids is named.
    let o = ogd(&["forward", "--model", dir.to_str().unwrap(), "--input", dir.join("model.safetensors").to_str().unwrap(), "--out", out.to_str().unwrap()]).output().unwrap();
    assert!(!o.status.success());
    assert!(String::from_utf8_lossy(&o.stderr).contains("no `input_ids` tensor"));
}

#[test]
fn forward_internvl_in_both_flavours() {
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models");
    let reference = models.join("internvl-300m-hub/reference.safetensors");
    for dir in ["internvl-300m-hub", "internvl-300m-original"] {
        let out = std::env::temp_dir().join(format!("ogd-forward-{}-{dir}.safetensors", std::process::id()));
        let o = ogd(&["forward", "--model", models.join(dir).to_str().unwrap(), "--input", reference.to_str().unwrap(), "--out", out.to_str().unwrap()]).output().unwrap();
        assert!(o.status.success(), "{dir}: {}", String::from_utf8_lossy(&o.stderr));
        for key in ["last_hidden_state", "logits"] {
            let rel = rel_err(&out, &reference, key);
            assert!(rel < 1e-5, "{dir} {key}: {rel:.2e}");
        }
    }
}

/// An adapter saved by ogd loads in PEFT (`PeftModel.from_pretrained`) and gives ogd's logits; a PEFT
/// adapter gives PEFT's logits through `ogd forward --adapter`.
#[test]
fn peft_and_ogd_read_each_others_adapters() {
    use ogd_models::lora::{load_peft, save_peft, LoraTargets};
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models");
    let base = models.join("qwen2-tiny");
    let reference = base.join("reference.safetensors");
    let tmp = std::env::temp_dir().join(format!("ogd-peft-{}", std::process::id()));
    // PEFT -> ogd, through the CLI.
    let out = tmp.join("peft-logits.safetensors");
    std::fs::create_dir_all(&tmp).unwrap();
    let o = ogd(&["forward", "--model", base.to_str().unwrap(), "--adapter", models.join("qwen2-tiny-lora").to_str().unwrap(), "--input", reference.to_str().unwrap(), "--out", out.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let rel = rel_err(&out, &models.join("qwen2-tiny-lora/reference.safetensors"), "logits");
    assert!(rel < 1e-5, "PEFT adapter through ogd: {rel:.2e}");
    // ogd -> PEFT: change the adapter, save it with ogd, and let PEFT compute the logits.
    let cfg = ogd_models::qwen2::Qwen2Config::from_file(&base.join("config.json")).unwrap();
    let ckpt = std::sync::Arc::new(ogd_checkpoints::safetensors::Checkpoint::open(&base.join("model.safetensors")).unwrap());
    let w = ogd_checkpoints::weights::Weights::new(ogd_checkpoints::weights::Source::Checkpoint(ckpt), tch::Kind::Float, tch::Device::Cpu);
    let mut m = ogd_models::qwen2::Qwen2::new(&w, &cfg).unwrap();
    let lcfg = load_peft(&mut m, &models.join("qwen2-tiny-lora")).unwrap();
    for (_, lin) in m.linears_mut() {
        if let Some(l) = lin.lora.as_mut() {
            l.a = &l.a * -0.7 + 0.02;
            l.b = &l.b * 1.3;
        }
    }
    let adapter = tmp.join("ogd-adapter");
    save_peft(&mut m, &lcfg, base.to_str().unwrap(), &adapter).unwrap();
    let o = ogd(&["forward", "--model", base.to_str().unwrap(), "--adapter", adapter.to_str().unwrap(), "--input", reference.to_str().unwrap(), "--out", out.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let python = std::env::var("OGD_PYTHON").unwrap_or_else(|_| concat!(env!("CARGO_MANIFEST_DIR"), "/../.venv/bin/python").to_string());
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/reference/peft_fixture.py");
    let o = std::process::Command::new(&python).args([script, "check", adapter.to_str().unwrap(), out.to_str().unwrap()]).output()
        .unwrap_or_else(|e| panic!("{python}: {e} (scripts/bootstrap.sh makes the venv with transformers and peft)"));
    assert!(o.status.success(), "PEFT check failed:\n{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}
