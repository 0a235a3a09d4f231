//! Hand motion reconstruction from TOCH fields (paper §3.3).
//!
//! The objective ([`Objective`]) is the official one, term for term and weight for weight
//! (mean-normalised correspondence, pose-velocity, joint-acceleration, shape and pose
//! terms), over shared shape and per-frame orientation, translation and articulation.
//! It is minimised with argmin's L-BFGS over `toch-mano`'s analytic Jᵀr (no autodiff, no
//! finite differences), in two stages as in the paper: orientation and translation, then
//! everything. The official Adam schedule is available for comparison
//! ([`FitConfig::official_adam`]). Frames are evaluated in parallel; results do not depend
//! on the thread count.
//!
//! Frames without correspondences are carried by the temporal terms and the priors; a
//! sequence with no contact at all keeps its input shape and motion up to the priors'
//! pull towards the flat hand (which the weights keep small).

mod error;
mod fit;
mod objective;
mod solve;

pub use error::{FitError, Result};
pub use fit::{
    FitConfig, FitReport, Init, correspondences, fit_sequence, fit_sequence_with_object, fit_window,
};
pub use objective::{Correspondence, Evaluation, FitWeights, Objective, PoseParam};
pub use solve::{Solver, StageReport};
