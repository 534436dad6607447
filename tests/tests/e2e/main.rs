//! The end-to-end tests, one test binary: libtest runs them side by side on the machine's cores (one
//! binary per file ran each file's tests after the last file's, most of them on one core), and the
//! crate links once. `cargo test -p ogd-tests --test e2e checkpoints::` runs one file's tests.

mod common;

mod bench;
mod checkpoints;
mod config;
mod data;
mod decoder;
mod distill;
mod doctor;
mod export;
mod forward;
mod layout;
mod score;
mod serve;
