use thiserror::Error;

#[derive(Debug, Error)]
pub enum ParallelError {
    #[error("environment variable {var}={value:?}: expected {expected}")]
    BadEnv { var: &'static str, value: String, expected: &'static str },
    #[error("rank layout from {launcher}: rank {rank} is not below world size {world_size}")]
    BadLayout { launcher: &'static str, rank: usize, world_size: usize },
    #[error("MPI: {0}")]
    Mpi(String),
    /// The TCP group of `ogd launch` / torchrun-style ranks: who failed, and how.
    #[error("ranks: {0}")]
    Peer(String),
    /// A peer's connection closed mid-run: this rank fails because another one ended first, so
    /// `ogd launch` names that other rank, not this one (the binary's [`ParallelError::PEER_EXITED`]).
    #[error("ranks: {0}")]
    PeerExited(String),
    #[error("ZeRO-3: {0}")]
    Partition(String),
    /// The optimizer offload's pinned link to a GPU.
    #[error("optimizer offload: {0}")]
    Offload(String),
    /// The flat AdamW: its state, its thread, a checkpoint of it that does not fit the run.
    #[error("optimizer: {0}")]
    Optimizer(String),
    #[error(transparent)]
    Checkpoint(#[from] ogd_checkpoints::CheckpointError),
    #[error("NCCL {what}: {message}")]
    Nccl { what: &'static str, message: String },
    #[error(transparent)]
    Ops(#[from] ogd_ops::OpsError),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

impl ParallelError {
    /// The exit status of a rank that failed only because a peer's connection closed.
    pub const PEER_EXITED: u8 = 76;
}

pub type Result<T, E = ParallelError> = std::result::Result<T, E>;
