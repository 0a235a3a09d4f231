//! MANO-structured hand models, with no Python anywhere.
//!
//! - [`HandModel`]: template, blend shapes, sparse joint regressor, skinning weights,
//!   kinematic tree, pose PCA, fingertips, optional wrist ring. Nothing assumes 778
//!   vertices or 16 joints.
//! - Loaders ([`HandModel::load`]): official `MANO_{RIGHT,LEFT}.pkl` read by a
//!   non-executing pickle reader (chumpy `Ch`/`Select`, scipy `csc_matrix`), Python-3
//!   re-pickles, `.npz` conversions, and this project's model files.
//! - The forward pass ([`HandModel::forward`]), matching smplx's `lbs()` exactly, in f64.
//! - Analytic Jacobians ([`LbsState::jtr`], [`LbsState::vertex_jacobian`]).
//! - [`HandModel::builtin`]: an open, MIT-licensed hand (the WebXR generic hand) in the
//!   same structure, embedded, so nothing needs a MANO licence.
//! - Sealing the wrist ([`HandModel::sealed_mesh`]) and mirroring ([`HandModel::mirrored`]).
//!
//! Units: metres and radians. This crate does not read sequences, fit, or print.

mod builtin;
mod error;
mod jacobian;
pub mod joints;
mod lbs;
mod load;
pub mod mirror;
mod model;
pub mod rotation;
mod save;
mod seal;

pub use error::{ManoError, Result};
pub use glam;

/// A `DVec3` from the first three values of a slice (zeros where it is shorter).
pub fn glam_dvec3(v: &[f64]) -> glam::DVec3 {
    let g = |k: usize| v.get(k).copied().unwrap_or(0.0);
    glam::DVec3::new(g(0), g(1), g(2))
}
pub use jacobian::{ParamGradient, PointJacobian};
pub use lbs::{Articulation, HandOutput, HandParams, LbsState, PoseMean, ShapedHand};
pub use load::{LoadOptions, MANO_FINGERTIPS, MANO_WRIST_RING, mano_allow_list};
pub use model::{HandModel, HandModelParts, Side};
