//! Hand motion reconstruction from TOCH fields (paper §3.3).
//!
//! The objective ([`Objective`]) contains the official one, term for term and weight for
//! weight (mean-normalised correspondence, pose-velocity, joint-acceleration, shape and
//! pose terms; [`FitWeights::official`]), over shared shape and per-frame orientation,
//! translation and articulation, plus optional terms the official code lacks: data terms
//! to the input (weakly on by default) and a penetration penalty against the object (off).
//! It is minimised with argmin's L-BFGS over `toch-mano`'s analytic Jᵀr (no autodiff, no
//! finite differences), preconditioned by each frame's Gauss-Newton block, in two stages
//! as in the paper: orientation and translation, then everything. The official Adam
//! schedule is available for comparison ([`FitConfig::official_adam`]). Frames are
//! evaluated in parallel; results do not depend on the thread count.
//!
//! Frames without correspondences are carried by the temporal terms, the priors and the
//! data terms to the input. A sequence with no contact at all therefore comes out as a
//! temporally smoothed copy of its input; with the official weights alone (no data terms)
//! such frames keep only a smoothed translation and their articulation converges toward
//! the flat hand, which is why the default keeps the data terms on.

mod error;
mod fit;
pub mod hold;
mod objective;
mod solve;

pub use error::{FitError, Result};
pub use fit::{
    FitConfig, FitReport, Init, OBJECT_GRID_MARGIN_M, correspondences, correspondences_within,
    fit_sequence, fit_sequence_from, fit_sequence_with_object, fit_sequence_with_object_owned,
    fit_window, penetration_grid,
};
pub use hold::{HoldConfig, HoldReport, average_holds, hold_segments};
pub use objective::{Correspondence, Evaluation, FitWeights, Objective, PoseParam};
pub use solve::{Solver, StageReport};
