//! TOCH's temporal denoising point auto-encoder (paper §3.2) on candle.
//!
//! What this crate is for:
//! - the model, [`TemporalPointAE`], built like candle's models: a [`NetConfig`]
//!   (`paper`, `small`, the residual decoders, `tiny`: [`NetConfig::NAMES`]), `new(vb)`
//!   building the layers, `forward` reading like the
//!   paper (PointNet per frame, bidirectional GRUs across frames);
//! - training on `toch-data`'s shards with the official loss, optimiser and schedule
//!   ([`train`]), fresh noise each epoch and rotation/time-reversal augmentation
//!   ([`data`]);
//! - checkpoints (safetensors + JSON, [`Checkpoint`]) and sliding-window inference and
//!   grasp transfer on fields of any length ([`infer`]).
//!
//! What it is not: it does not compute fields (`toch-field`) or fit hands (`toch-fit`).
//! CPU by default; the `cuda` feature turns on candle's CUDA backend. On the CPU each
//! PointNet block runs as one fused operation with a hand-derived backward; elsewhere the
//! same block is composed from candle's ops.

mod block_kernel;
pub mod checkpoint;
pub mod config;
pub mod data;
mod error;
mod fused;
pub mod infer;
pub mod layers;
mod model;
pub mod neighbours;
pub mod train;

pub use checkpoint::{CHECKPOINT_FORMAT, Checkpoint, CheckpointMeta};
pub use config::{NetConfig, query_channel};
pub use error::{NetError, Result};
pub use infer::{
    InferOptions, Stitch, check_compatible, check_space, contact_confidence, denoise, transfer,
};
pub use model::{INFER_POINTS_PER_PASS, Prediction, TemporalPointAE};
pub use neighbours::{NeighbourTable, neighbour_field};
pub use train::y_anchors_from;
