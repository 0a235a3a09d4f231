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

/// Reads an `.npz`, naming the file in errors. Returns the archive and the name. With
/// `members`, only those are read (the layout's own; anything else in the file is left
/// unread, so it costs no memory).
pub(crate) fn read_npz(
    path: &std::path::Path,
    members: Option<&[&str]>,
) -> Result<(toch_formats::Npz, String)> {
    let name = path.display().to_string();
    let z = match members {
        Some(m) => toch_formats::Npz::read_members(path, m),
        None => toch_formats::Npz::read(path),
    }
    .map_err(|e| FieldError::Format {
        path: name.clone(),
        source: e,
    })?;
    Ok((z, name))
}

/// Writes an `.npz` atomically, naming the file in errors.
pub(crate) fn write_npz(z: &toch_formats::Npz, path: &std::path::Path) -> Result<()> {
    z.write(path).map_err(|e| FieldError::Format {
        path: path.display().to_string(),
        source: e,
    })
}
