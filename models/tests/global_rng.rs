//! Library code never touches torch's process-wide generator (it used to reseed it per sampling step,
//! per random tensor and per LoRA init, which raced with every other user of it: CI saw a seeded
//! sampling run differ from itself). Alone in its own test binary, so no other test draws meanwhile.

use std::sync::Arc;

use ogd_checkpoints::safetensors::Checkpoint;
use ogd_checkpoints::weights::{Source, Weights};
use ogd_models::lora::{apply, LoraConfig, Targets};
use ogd_models::qwen2::{Qwen2, Qwen2Config, Sampling};
use tch::{Device, Kind, Tensor};

#[test]
fn init_lora_and_sampling_leave_the_global_generator_alone() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/fixtures/models/qwen2-tiny");
    let cfg = Qwen2Config::from_file(&dir.join("config.json")).unwrap();
    let draw = || Tensor::randn([8], (Kind::Float, Device::Cpu));
    tch::manual_seed(42);
    let expected = draw();
    tch::manual_seed(42);
    // Random weights, LoRA init, a fresh decoder head and seeded sampling, in between.
    let mut random = Qwen2::new(&Weights::new(Source::Random { seed: 1, std: 0.1 }, Kind::Float, Device::Cpu), &cfg).unwrap();
    let lcfg = LoraConfig { r: 2, lora_alpha: 4.0, lora_dropout: 0.1, use_rslora: false, target_modules: Targets::Names(vec!["q_proj".into()]) };
    apply(&mut random, &lcfg, 3).unwrap();
    let head_cfg: ogd_models::realnum::RealNumConfig = serde_json::from_str(&std::fs::read_to_string(std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../jobs/tiny/realnum-config.json")).unwrap()).unwrap();
    ogd_models::realnum::fresh_head(&head_cfg, 64, 5).unwrap();
    let model = Qwen2::new(&Weights::new(Source::Checkpoint(Arc::new(Checkpoint::open(&dir.join("model.safetensors")).unwrap())), Kind::Float, Device::Cpu), &cfg).unwrap();
    let sampling = Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: None, seed: 3 };
    let a = tch::no_grad(|| model.generate(&[vec![1, 2, 3], vec![4, 5]], 6, 11, sampling)).unwrap();
    assert!(expected.equal(&draw()), "library code drew from or reseeded torch's global generator");
    // And seeded sampling does not depend on it.
    tch::manual_seed(7);
    let b = tch::no_grad(|| model.generate(&[vec![1, 2, 3], vec![4, 5]], 6, 11, sampling)).unwrap();
    assert_eq!(a, b);
    let other = tch::no_grad(|| model.generate(&[vec![1, 2, 3], vec![4, 5]], 6, 11, Sampling::Sample { temperature: 0.8, top_k: Some(20), top_p: None, seed: 4 })).unwrap();
    assert_ne!(a, other, "another seed samples other tokens");
}
