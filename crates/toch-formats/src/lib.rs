//! File formats shared by the toch-rs crates: NumPy `.npy`/`.npz` (read and write) and a
//! pickle reader that never executes anything.
//!
//! - [`npy`]: [`Array`] (dtype, shape, little-endian C-order bytes) with checked
//!   conversions, [`read_npy`], [`write_npy`].
//! - [`npz`]: [`Npz`], a whole archive in memory; stored or deflated members.
//! - [`atomic`]: how every output of the workspace is written — atomically over regular
//!   files, in place on FIFOs and character devices, never over directories, sockets or
//!   block devices — and stale temporary files of dead runs removed.
//! - [`pickle`]: [`read_pickle`] builds a [`Value`] tree; every global must be on an
//!   [`AllowList`], anything else is an error naming it. No code runs, whatever the input.
//! - [`numpy`]: numpy arrays, dtypes and scalars inside pickles (numpy 1.x and 2.x,
//!   Python 2 and 3 layouts).
//!
//! This crate knows nothing of meshes or hands; it only turns bytes into values and back,
//! and files into bytes.
//! Sizes read from a file are checked against the file before anything is allocated.

pub mod atomic;
mod error;
pub mod npy;
pub mod npz;
pub mod numpy;
pub mod pickle;

pub use atomic::{check_writable, replace_file, write_atomic, write_atomic_with};
pub use error::{FormatError, Result};
pub use npy::{Array, DType, read_npy, write_npy};
pub use npz::Npz;
pub use numpy::{PyArray, array_of, bytes_of, dtype_of, ndarray_of};
pub use pickle::{AllowList, Value, read_pickle};
