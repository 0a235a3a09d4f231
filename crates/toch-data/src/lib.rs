//! Hand-object interaction data for TOCH.
//!
//! What this crate is for:
//! - **Synthetic interaction sequences** on real object meshes with any MANO-ordered hand
//!   (the built-in hand needs no licence): grasp synthesis ([`grasp`]), anatomical joint
//!   coordinates and limits ([`anatomy`]), and approach–grasp–hold–release motions
//!   ([`motion`]), with a quality report.
//! - **Tracker-noise protocols** (the paper's T, R and B, i.i.d. or temporally
//!   correlated): [`perturb`].
//! - **Dataset shards**: windows of clean and noisy TOCH fields over fixed object point
//!   sets, with a manifest, fast to load for training: [`dataset`].
//! - **The GRAB importer** with TOCH's preprocessing (bugs of the official script fixed):
//!   [`grab`].
//!
//! What it is not: no networks or training (that is `toch-net`), no fitting (`toch-fit`),
//! no command-line concerns (progress is reported through callbacks).

pub mod anatomy;
pub mod dataset;
mod error;
pub mod grab;
pub mod grasp;
pub mod motion;
pub mod perturb;

pub use error::{DataError, Result};
