//! The error type of this crate.

/// Everything that can go wrong loading or evaluating a hand model.
#[derive(Debug, thiserror::Error)]
pub enum ManoError {
    /// Reading the file failed (I/O, malformed pickle or npz, forbidden global).
    #[error("{path}: {source}")]
    Format {
        /// The file.
        path: String,
        /// What the format reader said.
        source: toch_formats::FormatError,
    },
    /// The file was read but does not describe a valid hand model.
    #[error("{path}: {message}")]
    InvalidModel {
        /// The file (or the model's name).
        path: String,
        /// What is wrong.
        message: String,
    },
    /// Parameters do not fit the model (wrong lengths, non-finite values).
    #[error("invalid hand parameters: {0}")]
    InvalidParams(String),
}

/// Shorthand for results of this crate.
pub type Result<T, E = ManoError> = std::result::Result<T, E>;
