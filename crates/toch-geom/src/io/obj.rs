//! Wavefront OBJ reading and writing (geometry only: `v`, `vn`, `f`).

use std::io::Write;
use std::path::Path;

use glam::Vec3;

use super::{mesh_or_parse_error, read_file, write_atomic};
use crate::error::{GeomError, Result};
use crate::mesh::Mesh;

/// Reads an OBJ file: `v` positions, optional `vn` normals, `f` faces in any of the forms
/// `a`, `a/t`, `a/t/n`, `a//n`, with negative (relative) indices; polygons are
/// fan-triangulated. Normals are kept only when every use of a vertex names the same
/// normal (OBJ normals are per corner; this mesh type stores them per vertex).
pub fn read_obj(path: impl AsRef<Path>) -> Result<Mesh> {
    let path = path.as_ref();
    read_obj_bytes(&read_file(path)?, path)
}

/// Reads OBJ from memory; `path` is used in error messages only.
pub fn read_obj_bytes(bytes: &[u8], path: &Path) -> Result<Mesh> {
    let text = std::str::from_utf8(bytes)
        .map_err(|e| GeomError::parse(path, format!("OBJ is not valid UTF-8: {e}")))?;
    let mut vertices: Vec<Vec3> = Vec::new();
    let mut normals_in: Vec<Vec3> = Vec::new();
    let mut faces: Vec<[u32; 3]> = Vec::new();
    // Normal index chosen for each vertex: None = unseen, Some(None) = conflicting/absent.
    let mut vertex_normal: Vec<Option<Option<usize>>> = Vec::new();
    let err = |ln: usize, msg: String| GeomError::parse(path, format!("line {}: {msg}", ln + 1));

    for (ln, raw) in text.lines().enumerate() {
        let line = raw.split('#').next().unwrap_or("");
        let mut tok = line.split_whitespace();
        match tok.next() {
            Some(kind @ ("v" | "vn")) => {
                let mut xyz = [0f32; 3];
                for c in &mut xyz {
                    let s = tok
                        .next()
                        .ok_or_else(|| err(ln, format!("`{kind}` needs 3 numbers")))?;
                    *c = s
                        .parse()
                        .map_err(|_| err(ln, format!("bad number {s:?}")))?;
                }
                let v = Vec3::from_array(xyz);
                if !v.is_finite() {
                    return Err(err(ln, "non-finite coordinate".into()));
                }
                if kind == "v" {
                    vertices.push(v);
                    vertex_normal.push(None);
                } else {
                    normals_in.push(v);
                }
            }
            Some("f") => {
                let mut corners: Vec<(u32, Option<usize>)> = Vec::new();
                for c in tok {
                    let mut parts = c.split('/');
                    let vi = resolve(parts.next(), vertices.len())
                        .ok_or_else(|| err(ln, format!("bad vertex reference {c:?}")))?;
                    let _tex = parts.next();
                    let ni = match parts.next() {
                        Some(s) if !s.is_empty() => Some(
                            resolve(Some(s), normals_in.len())
                                .ok_or_else(|| err(ln, format!("bad normal reference {c:?}")))?,
                        ),
                        _ => None,
                    };
                    corners.push((vi as u32, ni));
                }
                if corners.len() < 3 {
                    return Err(err(ln, format!("face has {} corners", corners.len())));
                }
                for &(v, n) in &corners {
                    let slot = &mut vertex_normal[v as usize];
                    *slot = match *slot {
                        None => Some(n),
                        Some(prev) if prev == n => Some(prev),
                        Some(_) => Some(None),
                    };
                }
                for k in 1..corners.len() - 1 {
                    faces.push([corners[0].0, corners[k].0, corners[k + 1].0]);
                }
            }
            _ => {}
        }
    }
    let normals =
        if !normals_in.is_empty() && vertex_normal.iter().all(|n| matches!(n, Some(Some(_)))) {
            Some(
                vertex_normal
                    .iter()
                    .map(|n| normals_in[n.flatten().unwrap_or(0)])
                    .collect(),
            )
        } else {
            None
        };
    mesh_or_parse_error(path, Mesh::with_normals(vertices, faces, normals))
}

/// An OBJ index (1-based, or negative = relative to the end) as a 0-based index.
fn resolve(token: Option<&str>, len: usize) -> Option<usize> {
    let i: i64 = token?.parse().ok()?;
    let idx = if i > 0 { i - 1 } else { len as i64 + i };
    (0..len as i64).contains(&idx).then_some(idx as usize)
}

/// Writes an OBJ file atomically (`v`, `vn` when the mesh has normals, `f`).
pub fn write_obj(path: impl AsRef<Path>, mesh: &Mesh) -> Result<()> {
    write_atomic(path.as_ref(), |w| write_obj_to(w, mesh))
}

fn write_obj_to(w: &mut dyn Write, mesh: &Mesh) -> std::io::Result<()> {
    writeln!(w, "# written by toch-geom")?;
    // `{:?}` on f32 prints the shortest string that parses back to the same value.
    for v in mesh.vertices() {
        writeln!(w, "v {:?} {:?} {:?}", v.x, v.y, v.z)?;
    }
    if let Some(ns) = mesh.normals() {
        for n in ns {
            writeln!(w, "vn {:?} {:?} {:?}", n.x, n.y, n.z)?;
        }
        for [a, b, c] in mesh.faces() {
            writeln!(w, "f {0}//{0} {1}//{1} {2}//{2}", a + 1, b + 1, c + 1)?;
        }
    } else {
        for [a, b, c] in mesh.faces() {
            writeln!(w, "f {} {} {}", a + 1, b + 1, c + 1)?;
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn reads_all_face_forms() {
        let text = "v 0 0 0\nv 1 0 0\nv 1 1 0\nv 0 1 0\nvt 0 0\nvn 0 0 1\nf 1/1/1 2//1 3/1/1 -1//1 # quad\n";
        let m = read_obj_bytes(text.as_bytes(), Path::new("q.obj")).unwrap();
        assert_eq!(m.faces(), &[[0, 1, 2], [0, 2, 3]]);
        assert_eq!(m.normals().unwrap()[3], Vec3::Z);
        let plain =
            read_obj_bytes(b"v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2 3\n", Path::new("t.obj")).unwrap();
        assert!(plain.normals().is_none());
    }

    #[test]
    fn bad_files_are_errors() {
        for (text, needle) in [
            ("v 0 0 0\nv 1 0 0\nf 1 2 3\n", "line 3"),
            ("v 0 0\n", "line 1"),
            ("v 0 0 x\n", "bad number"),
            ("v 0 0 inf\n", "non-finite"),
            ("v 0 0 0\nv 1 0 0\nv 0 1 0\nf 1 2\n", "corners"),
            ("v 0 0 0\n", "no faces"),
            ("", "no vertices"),
        ] {
            let e = read_obj_bytes(text.as_bytes(), Path::new("bad.obj")).unwrap_err();
            let msg = e.to_string();
            assert!(msg.contains("bad.obj") && msg.contains(needle), "{msg}");
        }
    }
}
