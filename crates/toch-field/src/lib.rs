//! TOCH fields: object-centric hand correspondences (Zhou et al., ECCV 2022, §3.1).
//!
//! For object surface points `o` with normals `n` and a posed hand, a TOCH field stores
//! per point a flag `c`, a signed distance `d` along ±n to the first hand hit (negative:
//! `o` is inside the hand) and the hit's location `y` on the canonical hand template.
//!
//! - [`FieldComputer`] computes fields frame by frame (parallel, deterministic).
//! - [`TochField`] holds them and reads/writes `.npz`; [`TochField::targets`] gives the
//!   fitting targets `o + d·n`, [`CanonicalTemplate::project`] the Proj_Y projection.
//! - [`temporal_consensus`] is a non-learned denoiser: per-point robust temporal
//!   consensus of `(c, d, y)` in the object frame.
//! - [`TemplateMap`] maps canonical points between two hand models' templates, so that
//!   a field computed with one model can be denoised by a checkpoint trained on another.
//! - [`Sequence`] is the interaction-sequence file format shared by all crates above
//!   (`docs/FORMATS.md`).
//!
//! This crate does not train, fit or evaluate; it computes and stores fields.

mod canonical;
mod consensus;
mod error;
mod field;
mod sequence;
mod shard;
mod template_map;

pub use canonical::{CanonicalSpace, CanonicalTemplate, TOCH_MANO_CENTRE, TOCH_MANO_SCALE};
pub use consensus::{ConsensusConfig, temporal_consensus};
pub use error::{FieldError, Result};
pub use field::{CorrespondenceCounts, FieldComputer, FieldConfig, ObjectPoints, TochField};
pub use sequence::{MAX_ABS_BETA, PoseConvention, Sequence};
pub use shard::{
    DATASET_FORMAT, FieldShard, Manifest, ManifestObject, ManifestShard, SparseField, SplitCounts,
    window_starts,
};
pub use template_map::TemplateMap;
