//! The error type of this crate.

use std::path::PathBuf;

/// Everything that can go wrong in `toch-geom`.
///
/// Errors from file readers name the file and, where it is known, the element or line
/// at fault, so that a user can find the problem without a debugger.
#[derive(Debug, thiserror::Error)]
pub enum GeomError {
    /// The file could not be opened, read or written.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: PathBuf,
        /// What the operating system said (shown in the message, so not also a `source`).
        error: std::io::Error,
    },
    /// The file was read but its content is not a valid mesh of the expected format.
    #[error("{path}: {message}")]
    Parse {
        /// The file (or `<memory>` for in-memory buffers).
        path: PathBuf,
        /// What is wrong and where (element, line or byte offset).
        message: String,
    },
    /// The file extension names no format this crate reads or writes.
    #[error("{path}: unknown mesh format (expected .ply, .stl or .obj)")]
    UnknownFormat {
        /// The file.
        path: PathBuf,
    },
    /// The mesh data is invalid (non-finite coordinates, indices out of range, no faces, ...).
    #[error("invalid mesh: {0}")]
    InvalidMesh(String),
    /// An argument to a query or algorithm is invalid (wrong length, non-positive pitch, ...).
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
}

impl GeomError {
    pub(crate) fn parse(path: impl Into<PathBuf>, message: impl Into<String>) -> Self {
        GeomError::Parse {
            path: path.into(),
            message: message.into(),
        }
    }

    pub(crate) fn io(path: impl Into<PathBuf>, error: std::io::Error) -> Self {
        GeomError::Io {
            path: path.into(),
            error,
        }
    }
}

/// Shorthand for results of this crate.
pub type Result<T, E = GeomError> = std::result::Result<T, E>;
