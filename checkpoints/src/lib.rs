//! ogd-checkpoints: what goes to and comes from disk for models and runs.
//!
//! Hugging Face safetensors checkpoints (sharded, with the index file, memory-mapped), the resumable
//! training state of a run (manifest, atomic commit, checksums), and PEFT adapters. Uses only
//! third-party crates, so every other crate can depend on it.
