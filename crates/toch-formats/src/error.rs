//! The error type of this crate.

/// Everything that can go wrong reading or writing NumPy and pickle data.
#[derive(Debug, thiserror::Error)]
pub enum FormatError {
    /// An I/O error, with the file it concerns.
    #[error("{path}: {error}")]
    Io {
        /// The file.
        path: String,
        /// What the operating system said.
        error: std::io::Error,
    },
    /// Malformed or truncated data; the message says where.
    #[error("{0}")]
    Malformed(String),
    /// A pickle refers to a global that is not on the allow-list (nothing is executed).
    #[error("pickle refers to the global `{module}.{name}`, which is not allowed here")]
    ForbiddenGlobal {
        /// Module of the global.
        module: String,
        /// Name of the global.
        name: String,
    },
    /// Data is well formed but not what the caller asked for (wrong dtype, shape, key).
    #[error("{0}")]
    Unexpected(String),
}

impl FormatError {
    pub(crate) fn malformed(msg: impl Into<String>) -> Self {
        FormatError::Malformed(msg.into())
    }

    /// An error about data that is not what the caller expected.
    pub fn unexpected(msg: impl Into<String>) -> Self {
        FormatError::Unexpected(msg.into())
    }

    /// Prefixes the message with a context (a file, a key).
    pub fn context(self, ctx: impl std::fmt::Display) -> Self {
        match self {
            FormatError::Malformed(m) => FormatError::Malformed(format!("{ctx}: {m}")),
            FormatError::Unexpected(m) => FormatError::Unexpected(format!("{ctx}: {m}")),
            FormatError::ForbiddenGlobal { module, name } => FormatError::Unexpected(format!(
                "{ctx}: pickle refers to the global `{module}.{name}`, which is not allowed here"
            )),
            other => other,
        }
    }
}

/// Shorthand for results of this crate.
pub type Result<T, E = FormatError> = std::result::Result<T, E>;
