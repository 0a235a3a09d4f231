//! The error type of this crate.

/// Everything that can go wrong fitting.
#[derive(Debug, thiserror::Error)]
pub enum FitError {
    /// Inputs that do not fit together.
    #[error("{0}")]
    Mismatch(String),
    /// From the hand model.
    #[error(transparent)]
    Mano(#[from] toch_mano::ManoError),
    /// From the field layer.
    #[error(transparent)]
    Field(#[from] toch_field::FieldError),
}

/// Shorthand for results of this crate.
pub type Result<T, E = FitError> = std::result::Result<T, E>;
