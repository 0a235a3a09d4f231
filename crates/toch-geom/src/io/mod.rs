//! Mesh file I/O: PLY (ASCII and binary), STL (binary and ASCII, read), OBJ.
//!
//! Readers never panic on malformed input: every problem comes back as a
//! [`GeomError`] that names the file and, where known, the element or line. Sizes read from
//! a file are checked against the file's length before anything is allocated.
//! Writers are atomic (`toch_formats::atomic`): they write a temporary file beside the
//! target and rename it into place, so an interrupted write never leaves a partial file
//! under the final name.

mod obj;
mod ply;
mod stl;

use std::fs;
use std::io::Write;
use std::path::Path;

pub use obj::{read_obj, read_obj_bytes, write_obj};
pub use ply::{PlyEncoding, read_ply, read_ply_bytes, write_ply};
pub use stl::{read_stl, read_stl_bytes};

use crate::error::{GeomError, Result};
use crate::mesh::Mesh;

/// A mesh file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum MeshFormat {
    /// Stanford PLY.
    Ply,
    /// STL (read only).
    Stl,
    /// Wavefront OBJ.
    Obj,
}

impl MeshFormat {
    /// The format named by a path's extension (case-insensitive).
    pub fn from_path(path: &Path) -> Result<MeshFormat> {
        let ext = path
            .extension()
            .and_then(|e| e.to_str())
            .map(str::to_ascii_lowercase);
        match ext.as_deref() {
            Some("ply") => Ok(MeshFormat::Ply),
            Some("stl") => Ok(MeshFormat::Stl),
            Some("obj") => Ok(MeshFormat::Obj),
            _ => Err(GeomError::UnknownFormat {
                path: path.to_path_buf(),
            }),
        }
    }
}

/// Reads a mesh, choosing the format by extension. The mesh is returned as stored (STL
/// corners are welded by exact position, since STL stores no indices); call
/// [`crate::clean`] to repair scans.
pub fn read_mesh(path: impl AsRef<Path>) -> Result<Mesh> {
    let path = path.as_ref();
    if path.is_dir() {
        return Err(GeomError::Parse {
            path: path.to_path_buf(),
            message: "is a folder, not a mesh file (.ply, .obj or .stl)".into(),
        });
    }
    match MeshFormat::from_path(path)? {
        MeshFormat::Ply => read_ply(path),
        MeshFormat::Stl => read_stl(path),
        MeshFormat::Obj => read_obj(path),
    }
}

/// Writes a mesh, choosing the format by extension (PLY is written binary little-endian).
pub fn write_mesh(path: impl AsRef<Path>, mesh: &Mesh) -> Result<()> {
    let path = path.as_ref();
    match MeshFormat::from_path(path)? {
        MeshFormat::Ply => write_ply(path, mesh, PlyEncoding::BinaryLittleEndian, &[]),
        MeshFormat::Obj => write_obj(path, mesh),
        MeshFormat::Stl => Err(GeomError::InvalidArgument(format!(
            "{}: writing STL is not supported (it drops the vertex indices); write .ply or .obj",
            path.display()
        ))),
    }
}

pub(crate) fn read_file(path: &Path) -> Result<Vec<u8>> {
    fs::read(path).map_err(|e| GeomError::io(path, e))
}

/// Writes a file with `toch_formats::write_atomic_with`: atomically over a regular file
/// (temporary file beside it, synced, renamed), in place on a FIFO or character device,
/// never over a directory, socket or block device. On error `path` is untouched.
pub fn write_atomic(
    path: &Path,
    write: impl FnOnce(&mut dyn Write) -> std::io::Result<()>,
) -> Result<()> {
    toch_formats::write_atomic_with(path, write).map_err(|e| match e {
        toch_formats::FormatError::Io { error, .. } => GeomError::io(path, error),
        other => GeomError::io(path, std::io::Error::other(other.to_string())),
    })
}

/// Turns a mesh-construction error into a parse error naming the file.
pub(crate) fn mesh_or_parse_error(path: &Path, built: Result<Mesh>) -> Result<Mesh> {
    built.map_err(|e| match e {
        GeomError::InvalidMesh(m) => GeomError::parse(path, m),
        other => other,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::icosphere;

    #[test]
    fn round_trips_through_every_writable_format() {
        let dir = tempfile::tempdir().unwrap();
        let m = icosphere(0.05, 2);
        let with_normals = Mesh::with_normals(
            m.vertices().to_vec(),
            m.faces().to_vec(),
            Some(m.compute_vertex_normals()),
        )
        .unwrap();
        for name in ["a.ply", "a.obj"] {
            let p = dir.path().join(name);
            write_mesh(&p, &with_normals).unwrap();
            let back = read_mesh(&p).unwrap();
            assert_eq!(back.vertices(), with_normals.vertices(), "{name}");
            assert_eq!(back.faces(), with_normals.faces(), "{name}");
            let (na, nb) = (back.normals().unwrap(), with_normals.normals().unwrap());
            for (a, b) in na.iter().zip(nb) {
                assert!((*a - *b).length() < 1e-6, "{name}");
            }
        }
        let p = dir.path().join("ascii.ply");
        write_ply(&p, &m, PlyEncoding::Ascii, &["hello".into()]).unwrap();
        let back = read_mesh(&p).unwrap();
        assert_eq!(back.faces(), m.faces());
        for (a, b) in back.vertices().iter().zip(m.vertices()) {
            assert!((*a - *b).length() < 1e-7);
        }
        // No temporary files left behind.
        let names: Vec<_> = fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().into_string().unwrap())
            .collect();
        assert!(names.iter().all(|n| !n.ends_with(".tmp")), "{names:?}");
    }

    #[test]
    fn unknown_extension_is_an_error() {
        let e = read_mesh("mesh.fbx").unwrap_err();
        assert!(e.to_string().contains("mesh.fbx"));
        assert!(write_mesh("x.stl", &icosphere(1.0, 0)).is_err());
    }

    #[test]
    fn failed_atomic_write_leaves_nothing() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.ply");
        let r = write_atomic(&p, |_w| Err(std::io::Error::other("boom")));
        assert!(r.is_err());
        assert_eq!(fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
