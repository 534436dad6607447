//! ogd-models: the networks of the paper as plain tch module trees loaded by Hugging Face key names.
//!
//! InternViT, the MLP projector, the Qwen2 decoder and their InternVL composition; LoRA in PEFT's
//! format; the RealNum-Decoder (state token, GRU waypoint head). Model files hold only the math:
//! sharding, offload and checkpointing are applied from outside by `ogd-parallel` and the trainer.
