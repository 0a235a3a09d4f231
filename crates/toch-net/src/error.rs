//! The error type of this crate.

/// Everything that can go wrong building, training, loading or running the network.
#[derive(Debug, thiserror::Error)]
pub enum NetError {
    /// From candle.
    #[error("tensor error: {0}")]
    Candle(#[from] candle_core::Error),
    /// From fields, shards and manifests.
    #[error(transparent)]
    Field(#[from] toch_field::FieldError),
    /// A checkpoint that cannot be used (missing, corrupt, or for another model or hand).
    #[error("{path}: {message}")]
    Checkpoint {
        /// The checkpoint file.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// Training data problems.
    #[error("{0}")]
    Data(String),
    /// Bad arguments.
    #[error("{0}")]
    Invalid(String),
    /// File system errors.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// The cause.
        source: std::io::Error,
    },
}

/// Shorthand for results of this crate.
pub type Result<T, E = NetError> = std::result::Result<T, E>;
