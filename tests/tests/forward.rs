//! `ogd forward` against transformers' outputs (fixtures from scripts/reference/tiny_models.py).

use ogd_tests::ogd;

#[test]
fn forward_matches_transformers_and_names_bad_input() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("fixtures/models/qwen2-tiny");
    let out = std::env::temp_dir().join(format!("ogd-forward-{}.safetensors", std::process::id()));
    let reference = dir.join("reference.safetensors");
    let o = ogd(&["forward", "--model", dir.to_str().unwrap(), "--input", reference.to_str().unwrap(), "--out", out.to_str().unwrap()]).output().unwrap();
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(!String::from_utf8_lossy(&o.stderr).contains("unused"), "every checkpoint tensor is used");
    // Compare with the reference through the same safetensors reader the binary uses.
    let got = ogd_checkpoints::safetensors::Checkpoint::open(&out).unwrap();
    let want = ogd_checkpoints::safetensors::Checkpoint::open(&reference).unwrap();
    for key in ["last_hidden_state", "logits"] {
        let (a, b) = (got.load(key, tch::Kind::Float, tch::Device::Cpu).unwrap(), want.load(key, tch::Kind::Float, tch::Device::Cpu).unwrap());
        let rel = f64::try_from((&a - &b).norm()).unwrap() / f64::try_from(b.norm()).unwrap();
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
        let got = ogd_checkpoints::safetensors::Checkpoint::open(&out).unwrap();
        let want = ogd_checkpoints::safetensors::Checkpoint::open(&reference).unwrap();
        for key in ["last_hidden_state", "logits"] {
            let (a, b) = (got.load(key, tch::Kind::Float, tch::Device::Cpu).unwrap(), want.load(key, tch::Kind::Float, tch::Device::Cpu).unwrap());
            let rel = f64::try_from((&a - &b).norm()).unwrap() / f64::try_from(b.norm()).unwrap();
            assert!(rel < 1e-5, "{dir} {key}: {rel:.2e}");
        }
    }
}
