//! The error type of this crate.

/// Everything that can go wrong generating, perturbing, importing or sharding data.
#[derive(Debug, thiserror::Error)]
pub enum DataError {
    /// A file could not be read or written, or is malformed.
    #[error("{path}: {message}")]
    File {
        /// The file or folder.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// Inputs that do not fit together or values out of range.
    #[error("{0}")]
    Invalid(String),
    /// A dataset folder holds shards made with other settings (the message names each).
    #[error(
        "{folder}: holds a dataset made with other settings ({differences}); build into a new folder, or overwrite this one"
    )]
    SettingsDiffer {
        /// The folder.
        folder: String,
        /// Each setting that differs, with both values.
        differences: String,
    },
    /// From the hand model.
    #[error(transparent)]
    Mano(#[from] toch_mano::ManoError),
    /// From the geometry layer.
    #[error(transparent)]
    Geom(#[from] toch_geom::GeomError),
    /// From fields and sequences.
    #[error(transparent)]
    Field(#[from] toch_field::FieldError),
    /// From the file formats.
    #[error(transparent)]
    Format(#[from] toch_formats::FormatError),
}

impl DataError {
    /// An error about `path`.
    pub(crate) fn file(path: &std::path::Path, message: impl std::fmt::Display) -> DataError {
        DataError::File {
            path: path.display().to_string(),
            message: message.to_string(),
        }
    }
}

/// Shorthand for results of this crate.
pub type Result<T, E = DataError> = std::result::Result<T, E>;
