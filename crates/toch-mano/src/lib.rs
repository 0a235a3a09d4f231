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
//! - Sealing the wrist ([`HandModel::sealed_mesh`]) and mirroring ([`HandModel::mirrored`]).
//!
//! Units: metres and radians. This crate does not read sequences, fit, or print.

mod error;
mod jacobian;
pub mod joints;
mod lbs;
mod load;
pub mod mirror;
mod model;
pub mod rotation;
mod seal;

pub use error::{ManoError, Result};
pub use jacobian::{ParamGradient, PointJacobian};
pub use lbs::{Articulation, HandOutput, HandParams, LbsState, PoseMean};
pub use load::{LoadOptions, MANO_FINGERTIPS, MANO_WRIST_RING, mano_allow_list};
pub use model::{HandModel, HandModelParts, Side};
