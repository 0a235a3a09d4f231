//! STL reading (binary and ASCII). STL stores a triangle soup; corners are welded by exact
//! position, which loses nothing.

use std::path::Path;

use glam::Vec3;

use super::{mesh_or_parse_error, read_file};
use crate::clean::weld_compact;
use crate::error::{GeomError, Result};
use crate::mesh::Mesh;

/// Reads a binary or ASCII STL file.
pub fn read_stl(path: impl AsRef<Path>) -> Result<Mesh> {
    let path = path.as_ref();
    read_stl_bytes(&read_file(path)?, path)
}

/// Reads STL from memory; `path` is used in error messages only.
pub fn read_stl_bytes(bytes: &[u8], path: &Path) -> Result<Mesh> {
    // A binary STL is exactly 84 + 50 n bytes. Some binary headers start with "solid",
    // so the size test comes first.
    if bytes.len() >= 84 {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as u64;
        if 84 + 50 * n == bytes.len() as u64 {
            return read_binary(bytes, n as usize, path);
        }
    }
    let head = &bytes[..bytes.len().min(512)];
    let looks_ascii = bytes.trim_ascii_start().starts_with(b"solid") && head.is_ascii();
    if looks_ascii {
        return read_ascii(bytes, path);
    }
    if bytes.len() >= 84 {
        let n = u32::from_le_bytes([bytes[80], bytes[81], bytes[82], bytes[83]]) as u64;
        return Err(GeomError::parse(
            path,
            format!(
                "binary STL header says {n} triangles ({} bytes) but the file has {} bytes \
                 (truncated or corrupt)",
                84 + 50 * n,
                bytes.len()
            ),
        ));
    }
    Err(GeomError::parse(
        path,
        format!("{} bytes is too short for an STL file", bytes.len()),
    ))
}

fn read_binary(bytes: &[u8], n: usize, path: &Path) -> Result<Mesh> {
    let mut corners = Vec::with_capacity(3 * n);
    for t in 0..n {
        let rec = &bytes[84 + 50 * t..84 + 50 * (t + 1)];
        for k in 0..3 {
            let off = 12 + 12 * k;
            let f = |i: usize| {
                let o = off + 4 * i;
                f32::from_le_bytes([rec[o], rec[o + 1], rec[o + 2], rec[o + 3]])
            };
            let v = Vec3::new(f(0), f(1), f(2));
            if !v.is_finite() {
                return Err(GeomError::parse(
                    path,
                    format!(
                        "triangle {t}, corner {k}: non-finite coordinate {:?}",
                        v.to_array()
                    ),
                ));
            }
            corners.push(v);
        }
    }
    build(corners, path)
}

fn read_ascii(bytes: &[u8], path: &Path) -> Result<Mesh> {
    let text = std::str::from_utf8(bytes)
        .map_err(|e| GeomError::parse(path, format!("ASCII STL is not valid UTF-8: {e}")))?;
    let mut corners = Vec::new();
    let mut in_loop = 0usize;
    for (ln, line) in text.lines().enumerate() {
        let mut tok = line.split_whitespace();
        match tok.next() {
            Some("vertex") => {
                let mut xyz = [0f32; 3];
                for c in &mut xyz {
                    let s = tok.next().ok_or_else(|| {
                        GeomError::parse(
                            path,
                            format!("line {}: vertex needs 3 coordinates", ln + 1),
                        )
                    })?;
                    *c = s.parse().map_err(|_| {
                        GeomError::parse(path, format!("line {}: bad number {s:?}", ln + 1))
                    })?;
                }
                let v = Vec3::from_array(xyz);
                if !v.is_finite() {
                    return Err(GeomError::parse(
                        path,
                        format!("line {}: non-finite coordinate", ln + 1),
                    ));
                }
                corners.push(v);
                in_loop += 1;
            }
            Some("endloop") => {
                if in_loop != 3 {
                    return Err(GeomError::parse(
                        path,
                        format!("line {}: facet has {in_loop} vertices, expected 3", ln + 1),
                    ));
                }
                in_loop = 0;
            }
            _ => {}
        }
    }
    if in_loop != 0 || corners.len() % 3 != 0 {
        return Err(GeomError::parse(
            path,
            "ASCII STL ends inside a facet (truncated?)",
        ));
    }
    build(corners, path)
}

fn build(corners: Vec<Vec3>, path: &Path) -> Result<Mesh> {
    if corners.is_empty() {
        return Err(GeomError::parse(path, "the STL file has no triangles"));
    }
    let (index, sources) = weld_compact(&corners);
    let vertices = sources.iter().map(|&i| corners[i]).collect();
    let faces = index.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect();
    mesh_or_parse_error(path, Mesh::new(vertices, faces))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::cuboid;

    fn binary_stl(mesh: &Mesh) -> Vec<u8> {
        let mut out = vec![0u8; 80];
        out.extend_from_slice(&(mesh.num_faces() as u32).to_le_bytes());
        for f in 0..mesh.num_faces() {
            out.extend_from_slice(&[0u8; 12]);
            for v in mesh.triangle(f) {
                for c in v.to_array() {
                    out.extend_from_slice(&c.to_le_bytes());
                }
            }
            out.extend_from_slice(&[0u8; 2]);
        }
        out
    }

    #[test]
    fn binary_and_ascii_agree() {
        let cube = cuboid(glam::Vec3::new(1.0, 2.0, 3.0));
        let bin = read_stl_bytes(&binary_stl(&cube), Path::new("cube.stl")).unwrap();
        assert_eq!(bin.num_vertices(), 8);
        assert_eq!(bin.num_faces(), 12);
        assert!((bin.signed_volume() - 6.0).abs() < 1e-9);

        let mut ascii = String::from("solid cube\n");
        for f in 0..cube.num_faces() {
            ascii.push_str(" facet normal 0 0 0\n  outer loop\n");
            for v in cube.triangle(f) {
                ascii.push_str(&format!("   vertex {} {} {}\n", v.x, v.y, v.z));
            }
            ascii.push_str("  endloop\n endfacet\n");
        }
        ascii.push_str("endsolid cube\n");
        let asc = read_stl_bytes(ascii.as_bytes(), Path::new("cube.stl")).unwrap();
        assert_eq!(asc, bin);
    }

    #[test]
    fn broken_files_are_errors() {
        let cube = cuboid(glam::Vec3::ONE);
        let bytes = binary_stl(&cube);
        for cut in [0, 10, 83, 84, 100, bytes.len() - 1] {
            let e = read_stl_bytes(&bytes[..cut], Path::new("cut.stl")).unwrap_err();
            assert!(e.to_string().contains("cut.stl"), "{e}");
        }
        // A huge triangle count in a short file: an error, not an allocation.
        let mut huge = bytes.clone();
        huge[80..84].copy_from_slice(&u32::MAX.to_le_bytes());
        assert!(read_stl_bytes(&huge, Path::new("huge.stl")).is_err());
        // NaN coordinate.
        let mut nan = bytes.clone();
        nan[84 + 12..84 + 16].copy_from_slice(&f32::NAN.to_le_bytes());
        let e = read_stl_bytes(&nan, Path::new("nan.stl")).unwrap_err();
        assert!(e.to_string().contains("non-finite"), "{e}");
        // Empty binary STL.
        let mut empty = vec![0u8; 80];
        empty.extend_from_slice(&0u32.to_le_bytes());
        assert!(read_stl_bytes(&empty, Path::new("e.stl")).is_err());
        let e = read_stl_bytes(
            b"solid x\n facet normal 0 0 0\n outer loop\n vertex 0 0 0\n",
            Path::new("t.stl"),
        )
        .unwrap_err();
        assert!(e.to_string().contains("truncated"), "{e}");
        assert!(read_stl_bytes(b"solid x\n vertex 0 zero 0\n", Path::new("t.stl")).is_err());
    }
}
