//! PLY reading and writing on `ply-rs-bw`.

use std::io::Write;
use std::path::Path;

use glam::Vec3;
use ply_rs::parser::Parser;
use ply_rs::ply::{
    Addable, BeginList, ElementDef, Encoding, Ply, Property, PropertyAccess, PropertyAccessResult,
    PropertyDef, PropertyType, ScalarType,
};
use ply_rs::writer::Writer;

use super::{mesh_or_parse_error, read_file, write_atomic};
use crate::error::{GeomError, Result};
use crate::mesh::Mesh;

/// PLY payload encoding for [`write_ply`].
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PlyEncoding {
    /// Human-readable text.
    Ascii,
    /// Binary little-endian (compact; the default for files this project writes).
    BinaryLittleEndian,
}

/// One PLY element, vertex or face; the parser fills whichever fields its element has.
#[derive(Default)]
struct Element {
    xyz: [f32; 3],
    normal: [f32; 3],
    indices: Vec<u32>,
    /// A face list held a negative index or an index property had a non-integer type.
    bad_list: Option<String>,
}

fn coordinate_slot(name: &str) -> Option<(bool, usize)> {
    match name {
        "x" => Some((false, 0)),
        "y" => Some((false, 1)),
        "z" => Some((false, 2)),
        "nx" => Some((true, 0)),
        "ny" => Some((true, 1)),
        "nz" => Some((true, 2)),
        _ => None,
    }
}

fn is_index_list(name: &str) -> bool {
    name == "vertex_indices" || name == "vertex_index"
}

impl PropertyAccess for Element {
    fn new() -> Self {
        Element::default()
    }

    fn set_property(&mut self, name: &str, property: Property) -> PropertyAccessResult {
        if let Some((is_normal, k)) = coordinate_slot(name) {
            if let Some(v) = match property {
                Property::Double(d) => Some(d as f32),
                ref p => p.to_f32_lossy(),
            } {
                if is_normal {
                    self.normal[k] = v;
                } else {
                    self.xyz[k] = v;
                }
            }
            return PropertyAccessResult::Set;
        }
        if is_index_list(name) {
            match property.to_u32_list() {
                Some(list) => self.indices = list,
                None => {
                    self.bad_list = Some(format!(
                        "property {name} must be a list of non-negative integers, got {property:?}"
                    ))
                }
            }
            return PropertyAccessResult::Set;
        }
        PropertyAccessResult::Ignored
    }

    fn begin_list_uint(&mut self, name: &str, _len: usize) -> BeginList<'_, u32> {
        if is_index_list(name) {
            BeginList::Fill(&mut self.indices)
        } else {
            BeginList::UseSetter
        }
    }

    fn get_float(&self, name: &str) -> Option<f32> {
        coordinate_slot(name).map(|(is_normal, k)| {
            if is_normal {
                self.normal[k]
            } else {
                self.xyz[k]
            }
        })
    }

    fn get_list_uint(&self, name: &str) -> Option<&[u32]> {
        is_index_list(name).then_some(&self.indices[..])
    }
}

/// Reads a PLY file (ASCII, binary little- or big-endian). Vertex properties `x y z`
/// (any numeric type) are required and `nx ny nz` optional; faces are read from
/// `vertex_indices` or `vertex_index` lists of any integer type; polygons with more than
/// three corners are fan-triangulated. Other elements and properties are skipped.
pub fn read_ply(path: impl AsRef<Path>) -> Result<Mesh> {
    let path = path.as_ref();
    read_ply_bytes(&read_file(path)?, path)
}

/// Reads PLY from memory; `path` is used in error messages only.
pub fn read_ply_bytes(bytes: &[u8], path: &Path) -> Result<Mesh> {
    let parser = Parser::<Element>::new();
    let mut reader = std::io::BufReader::new(bytes);
    let ply = parser.read_ply(&mut reader).map_err(|e| {
        // ply-rs messages span several lines; keep ours to one.
        let text = e.to_string();
        let one_line: Vec<&str> = text.split_whitespace().collect();
        GeomError::parse(path, format!("malformed PLY: {}", one_line.join(" ")))
    })?;

    let vdef = ply
        .header
        .elements
        .get("vertex")
        .ok_or_else(|| GeomError::parse(path, "no `vertex` element in the header"))?;
    for axis in ["x", "y", "z"] {
        if !vdef.properties.contains_key(axis) {
            return Err(GeomError::parse(
                path,
                format!("element `vertex` has no property `{axis}`"),
            ));
        }
    }
    let has_normals = ["nx", "ny", "nz"]
        .iter()
        .all(|k| vdef.properties.contains_key(*k));
    let fdef =
        ply.header.elements.get("face").ok_or_else(|| {
            GeomError::parse(path, "no `face` element (point clouds are not meshes)")
        })?;
    if !fdef.properties.keys().any(|k| is_index_list(k)) {
        return Err(GeomError::parse(
            path,
            "element `face` has no `vertex_indices` (or `vertex_index`) list",
        ));
    }

    let empty = Vec::new();
    let verts = ply.payload.get("vertex").unwrap_or(&empty);
    let faces_in = ply.payload.get("face").unwrap_or(&empty);
    let vertices: Vec<Vec3> = verts.iter().map(|e| Vec3::from_array(e.xyz)).collect();
    if let Some(i) = vertices.iter().position(|v| !v.is_finite()) {
        return Err(GeomError::parse(
            path,
            format!(
                "vertex {i}: non-finite coordinate {:?}",
                vertices[i].to_array()
            ),
        ));
    }
    let mut faces = Vec::with_capacity(faces_in.len());
    for (fi, e) in faces_in.iter().enumerate() {
        if let Some(msg) = &e.bad_list {
            return Err(GeomError::parse(path, format!("face {fi}: {msg}")));
        }
        if e.indices.len() < 3 {
            return Err(GeomError::parse(
                path,
                format!(
                    "face {fi} has {} corners; at least 3 are needed",
                    e.indices.len()
                ),
            ));
        }
        for k in 1..e.indices.len() - 1 {
            faces.push([e.indices[0], e.indices[k], e.indices[k + 1]]);
        }
    }
    let normals = has_normals.then(|| verts.iter().map(|e| Vec3::from_array(e.normal)).collect());
    mesh_or_parse_error(path, Mesh::with_normals(vertices, faces, normals))
}

/// Writes a PLY file atomically: `x y z` as float, `nx ny nz` when the mesh has
/// normals, faces as `list uchar uint vertex_indices`. `comments` go into the header
/// (use them for provenance and licence notices).
pub fn write_ply(
    path: impl AsRef<Path>,
    mesh: &Mesh,
    encoding: PlyEncoding,
    comments: &[String],
) -> Result<()> {
    let path = path.as_ref();
    write_atomic(path, |w| write_ply_to(w, mesh, encoding, comments))
}

fn write_ply_to(
    w: &mut dyn Write,
    mesh: &Mesh,
    encoding: PlyEncoding,
    comments: &[String],
) -> std::io::Result<()> {
    let mut ply = Ply::<Element>::new();
    ply.header.encoding = match encoding {
        PlyEncoding::Ascii => Encoding::Ascii,
        PlyEncoding::BinaryLittleEndian => Encoding::BinaryLittleEndian,
    };
    ply.header.comments.extend(comments.iter().cloned());

    let float = || PropertyType::Scalar(ScalarType::Float);
    let mut vdef = ElementDef::new("vertex".into());
    for axis in ["x", "y", "z"] {
        vdef.properties.add(PropertyDef::new(axis.into(), float()));
    }
    if mesh.normals().is_some() {
        for axis in ["nx", "ny", "nz"] {
            vdef.properties.add(PropertyDef::new(axis.into(), float()));
        }
    }
    ply.header.elements.add(vdef);
    let mut fdef = ElementDef::new("face".into());
    fdef.properties.add(PropertyDef::new(
        "vertex_indices".into(),
        PropertyType::List(ScalarType::UChar, ScalarType::UInt),
    ));
    ply.header.elements.add(fdef);

    let normals = mesh.normals();
    let vertices = mesh
        .vertices()
        .iter()
        .enumerate()
        .map(|(i, v)| Element {
            xyz: v.to_array(),
            normal: normals.map(|n| n[i].to_array()).unwrap_or_default(),
            ..Element::default()
        })
        .collect();
    let faces = mesh
        .faces()
        .iter()
        .map(|f| Element {
            indices: f.to_vec(),
            ..Element::default()
        })
        .collect();
    ply.payload.insert("vertex".into(), vertices);
    ply.payload.insert("face".into(), faces);
    Writer::<Element>::new().write_ply(&mut &mut *w, &mut ply)?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    const QUAD_ASCII: &str = "ply\nformat ascii 1.0\nelement vertex 4\nproperty double x\nproperty double y\nproperty double z\nproperty uchar red\nelement face 1\nproperty list uchar int vertex_index\nend_header\n0 0 0 255\n1 0 0 0\n1 1 0 0\n0 1 0 0\n4 0 1 2 3\n";

    #[test]
    fn reads_polygons_and_other_types() {
        let m = read_ply_bytes(QUAD_ASCII.as_bytes(), Path::new("quad.ply")).unwrap();
        assert_eq!(m.faces(), &[[0, 1, 2], [0, 2, 3]]);
        assert!((m.area() - 1.0).abs() < 1e-12);
        assert!(m.normals().is_none());
    }

    #[test]
    fn short_index_types() {
        let text = QUAD_ASCII.replace("list uchar int", "list uchar ushort");
        let m = read_ply_bytes(text.as_bytes(), Path::new("q.ply")).unwrap();
        assert_eq!(m.num_faces(), 2);
    }

    #[test]
    fn bad_files_are_errors_naming_the_file() {
        let cases: Vec<(String, &str)> = vec![
            (QUAD_ASCII.replace("4 0 1 2 3", "4 0 1 2 9"), "vertex 9"),
            (QUAD_ASCII.replace("4 0 1 2 3", "4 0 1 -2 3"), "face 0"),
            (QUAD_ASCII.replace("4 0 1 2 3", "2 0 1"), "corners"),
            (QUAD_ASCII.replace("1 1 0 0\n", "1 nan 0 0\n"), "Line 13"),
            (QUAD_ASCII.replace("property double z\n", ""), "`z`"),
            (
                QUAD_ASCII.replace("element face 1", "element face 0"),
                "no faces",
            ),
            (QUAD_ASCII[..QUAD_ASCII.len() - 6].to_string(), ""),
            ("plx\n".to_string(), ""),
            (String::new(), ""),
        ];
        for (text, needle) in cases {
            let e = read_ply_bytes(text.as_bytes(), Path::new("bad.ply")).unwrap_err();
            let msg = e.to_string();
            assert!(msg.contains("bad.ply") && msg.contains(needle), "{msg}");
        }
    }

    #[test]
    fn truncated_binary_is_an_error() {
        let m = crate::shapes::icosphere(1.0, 1);
        let mut buf = Vec::new();
        write_ply_to(&mut buf, &m, PlyEncoding::BinaryLittleEndian, &[]).unwrap();
        let back = read_ply_bytes(&buf, Path::new("ok.ply")).unwrap();
        assert_eq!(back, m);
        for cut in [buf.len() - 1, buf.len() / 2, 200] {
            assert!(
                read_ply_bytes(&buf[..cut], Path::new("cut.ply")).is_err(),
                "cut {cut}"
            );
        }
        // A vertex count far beyond the file's size: an error, not a huge allocation.
        let text = String::from_utf8_lossy(&buf).into_owned();
        let header_end = text.find("end_header\n").unwrap();
        let huge = text[..header_end].replace("element vertex 42", "element vertex 4000000000");
        let mut bytes = huge.into_bytes();
        bytes.extend_from_slice(&buf[header_end..]);
        assert!(read_ply_bytes(&bytes, Path::new("huge.ply")).is_err());
    }
}
