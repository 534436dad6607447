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
