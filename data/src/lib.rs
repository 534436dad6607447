//! ogd-data: everything the stages read.
//!
//! Waymo E2E TFRecords ([`tfrecord`]) and their frames ([`frame`], decoded by hand from the protobuf
//! wire format in [`proto`]) and camera projection by their calibration ([`camera`]); model inputs
//! (images, tokens, past states), the synthetic driving world, waypoint verbalization, the reasoning
//! set ([`reasoning`]) and the teacher cache ([`teacher_cache`]: sharded, checksummed, resumable) with
//! a prefetching [`loader`].

pub mod camera;
pub mod frame;
pub mod image;
pub mod inputs;
pub mod loader;
pub mod proto;
pub mod reasoning;
pub mod sample;
pub mod synth;
pub mod teacher_cache;
pub mod tfrecord;
pub mod tokenizer;
pub mod verbalize;

use std::path::{Path, PathBuf};

/// Errors of the data crate: each names the file, and the record offset where there is one.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    #[error("{file}: {source}")]
    Io { file: PathBuf, source: std::io::Error },
    #[error("{file}: corrupt record at offset {offset}: {what}")]
    Corrupt { file: PathBuf, offset: u64, what: String },
    #[error("{file}: record at offset {offset}: not a valid E2EDFrame: {source}")]
    Decode { file: PathBuf, offset: u64, source: proto::WireError },
    #[error("{what}: {message}")]
    BadInput { what: String, message: String },
    /// A teacher-cache shard that is not what its manifest says (truncated, overwritten).
    #[error("{file}: damaged teacher-cache shard: {what}")]
    Shard { file: PathBuf, what: String },
}

impl DataError {
    pub fn io(file: &Path, source: std::io::Error) -> DataError {
        DataError::Io { file: file.to_path_buf(), source }
    }
}

impl std::error::Error for proto::WireError {}

pub type Result<T, E = DataError> = std::result::Result<T, E>;
