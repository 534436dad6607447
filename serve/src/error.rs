use thiserror::Error;

/// Errors of the serve crate.
#[derive(Debug, Error)]
pub enum ServeError {
    #[error("binding {addr}: {source}")]
    Bind { addr: String, source: std::io::Error },
    #[error("the HTTP server stopped: {0}")]
    Server(std::io::Error),
    /// A request the server refused for good (a 4xx other than 429): retrying cannot help.
    #[error("{url} answered {status}: {message}")]
    Refused { url: String, status: u16, message: String },
    /// Every attempt failed; the last reason.
    #[error("{url}: gave up after {attempts} attempts; last: {last}")]
    GaveUp { url: String, attempts: u32, last: String },
    #[error("bad fault spec {spec:?}: {message}")]
    FaultSpec { spec: String, message: String },
    #[error("{0}")]
    Config(String),
}

pub type Result<T, E = ServeError> = std::result::Result<T, E>;
