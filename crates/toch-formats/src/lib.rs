//! File formats shared by the toch-rs crates: NumPy `.npy`/`.npz` (read and write) and a
//! pickle reader that never executes anything.
//!
//! - [`npy`]: [`Array`] (dtype, shape, little-endian C-order bytes) with checked
//!   conversions, [`read_npy`], [`write_npy`].
//! - [`npz`]: [`Npz`], a whole archive in memory; stored or deflated members; atomic
//!   writes.
//! - [`pickle`]: [`read_pickle`] builds a [`Value`] tree; every global must be on an
//!   [`AllowList`], anything else is an error naming it. No code runs, whatever the input.
//! - [`numpy`]: numpy arrays, dtypes and scalars inside pickles (numpy 1.x and 2.x,
//!   Python 2 and 3 layouts).
//!
//! This crate knows nothing of meshes or hands; it only turns bytes into values and back.
//! Sizes read from a file are checked against the file before anything is allocated.

mod error;
pub mod npy;
pub mod npz;
pub mod numpy;
pub mod pickle;

pub use error::{FormatError, Result};
pub use npy::{Array, DType, read_npy, write_npy};
pub use npz::{Npz, write_atomic};
pub use numpy::{PyArray, array_of, bytes_of, dtype_of, ndarray_of};
pub use pickle::{AllowList, Value, read_pickle};
