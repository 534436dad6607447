use thiserror::Error;

/// Errors of the ops crate.
#[derive(Debug, Error)]
pub enum OpsError {
    /// No usable CUDA: the driver library is absent, no device, or the wrong kind of tensor.
    #[error("CUDA unavailable: {0}")]
    CudaUnavailable(String),
    #[error("CUDA driver call failed while {what}: {source}")]
    Driver {
        what: &'static str,
        #[source]
        source: cudarc::driver::DriverError,
    },
    #[error("NVRTC could not compile kernel source `{kernel}`: {message}")]
    Compile { kernel: &'static str, message: String },
    #[error("no kernel `{0}` in the kernel table")]
    UnknownKernel(&'static str),
    #[error("tensor `{name}`: expected {expected}, found {found}")]
    Tensor { name: &'static str, expected: String, found: String },
    /// Buffers that do not fit together (lengths, dtypes, devices).
    #[error("{0}")]
    Shape(String),
    /// A CUDA graph's capture or replay failed (`crate::graph`).
    #[error("CUDA graph: {0}")]
    Graph(String),
    #[error(transparent)]
    Torch(#[from] tch::TchError),
}

pub type Result<T, E = OpsError> = std::result::Result<T, E>;

impl OpsError {
    pub(crate) fn driver(what: &'static str) -> impl FnOnce(cudarc::driver::DriverError) -> Self {
        move |source| OpsError::Driver { what, source }
    }
}
