//! `ogd forward` against transformers' outputs (fixtures from scripts/reference/tiny_models.py).

use ogd_tests::{ogd, Scratch};

/// ||got - want|| / ||want|| of tensor `key` in two safetensors files, read as the binary reads them.
fn rel_err(got: &std::path::Path, want: &std::path::Path, key: &str) -> f64 {
    let load = |p: &std::path::Path| ogd_checkpoints::safetensors::Checkpoint::open(p).unwrap().load(key, tch::Kind::Float, tch::Device::Cpu).unwrap();
    let (a, b) = (load(got), load(want));
    f64::try_from((&a - &b).norm()).unwrap() / f64::try_from(b.norm()).unwrap()
}

#[test]
fn forward_matches_transformers_and_names_bad_input() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/qwen2-tiny");
    let tmp = Scratch::new("forward-qwen2");
    let out = tmp.join("out.safetensors");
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
    let tmp = Scratch::new("forward-internvl");
    for dir in ["internvl-300m-hub", "internvl-300m-original"] {
        let out = tmp.join(format!("{dir}.safetensors"));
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
    let tmp = Scratch::new("peft");
    // PEFT -> ogd, through the CLI.
    let out = tmp.join("peft-logits.safetensors");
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
    let python = ogd_tests::python();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/reference/peft_fixture.py");
    let o = std::process::Command::new(&python).args([script, "check", adapter.to_str().unwrap(), out.to_str().unwrap()]).output()
        .unwrap_or_else(|e| panic!("{python}: {e} (scripts/bootstrap.sh makes the venv with transformers and peft)"));
    assert!(o.status.success(), "PEFT check failed:\n{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}

/// The same both ways on the Hugging Face-layout InternVL, with adapters in the vision tower (q_proj,
/// projection_layer, fc1), the projector (linear_1) and the LLM (q_proj), as PEFT resolves the names.
#[test]
fn peft_and_ogd_read_each_others_internvl_adapters() {
    use ogd_models::lora::{load_peft, save_peft, LoraTargets};
    let models = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models");
    let base = models.join("internvl-300m-hub");
    let lora = models.join("internvl-300m-hub-lora");
    let reference = base.join("reference.safetensors");
    let tmp = Scratch::new("peft-internvl");
    let out = tmp.join("logits.safetensors");
    let forward = |adapter: &std::path::Path| {
        let o = ogd(&["forward", "--model", base.to_str().unwrap(), "--adapter", adapter.to_str().unwrap(), "--input", reference.to_str().unwrap(), "--out", out.to_str().unwrap()]).output().unwrap();
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    };
    // PEFT -> ogd.
    forward(&lora);
    let rel = rel_err(&out, &lora.join("reference.safetensors"), "logits");
    assert!(rel < 1e-5, "PEFT InternVL adapter through ogd: {rel:.2e}");
    // The adapter changes the output (so the vision adapters are really applied).
    assert!(rel_err(&out, &reference, "logits") > 1e-3);
    // ogd -> PEFT.
    let (mut m, _) = ogd_models::internvl::InternVl::load(&base, tch::Kind::Float, tch::Device::Cpu).unwrap();
    let lcfg = load_peft(&mut m, &lora).unwrap();
    let mut adapted = Vec::new();
    for (path, lin) in m.linears_mut() {
        if let Some(l) = lin.lora.as_mut() {
            l.a = &l.a * -0.7 + 0.02;
            l.b = &l.b * 1.3;
            adapted.push(path);
        }
    }
    assert_eq!(adapted.len(), 9, "{adapted:?}");
    assert!(adapted.iter().any(|p| p.starts_with("model.vision_tower.")) && adapted.iter().any(|p| p.starts_with("model.multi_modal_projector.")));
    let adapter = tmp.join("ogd-adapter");
    save_peft(&mut m, &lcfg, base.to_str().unwrap(), &adapter).unwrap();
    forward(&adapter);
    let python = ogd_tests::python();
    let script = concat!(env!("CARGO_MANIFEST_DIR"), "/../scripts/reference/peft_fixture.py");
    let o = std::process::Command::new(&python).args([script, "check", adapter.to_str().unwrap(), out.to_str().unwrap(), "internvl"]).output()
        .unwrap_or_else(|e| panic!("{python}: {e} (scripts/bootstrap.sh makes the venv with transformers and peft)"));
    assert!(o.status.success(), "PEFT check failed:\n{}\n{}", String::from_utf8_lossy(&o.stdout), String::from_utf8_lossy(&o.stderr));
}
