//! The error type of this crate.

/// Everything that can go wrong computing or reading fields and sequences.
#[derive(Debug, thiserror::Error)]
pub enum FieldError {
    /// A file could not be read or written, or is malformed.
    #[error("{path}: {source}")]
    Format {
        /// The file.
        path: String,
        /// What the reader said.
        source: toch_formats::FormatError,
    },
    /// A file was read but its content is invalid (missing keys, wrong shapes, NaN, …).
    #[error("{path}: {message}")]
    Invalid {
        /// The file (or `<memory>`).
        path: String,
        /// What is wrong.
        message: String,
    },
    /// Inputs that do not fit together (vertex counts, sides, empty point sets, …).
    #[error("{0}")]
    Mismatch(String),
    /// From the hand model.
    #[error(transparent)]
    Mano(#[from] toch_mano::ManoError),
    /// From the geometry layer.
    #[error(transparent)]
    Geom(#[from] toch_geom::GeomError),
}

/// Shorthand for results of this crate.
pub type Result<T, E = FieldError> = std::result::Result<T, E>;
