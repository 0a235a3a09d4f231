//! The triangle mesh type and its basic measures.

use glam::{DVec3, Vec3};

use crate::error::{GeomError, Result};

/// An axis-aligned bounding box, in the mesh's units (metres unless stated).
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Aabb {
    /// Smallest coordinate on each axis.
    pub min: Vec3,
    /// Largest coordinate on each axis.
    pub max: Vec3,
}

impl Aabb {
    /// The box spanned by `points`, or `None` when there are none.
    pub fn from_points(points: &[Vec3]) -> Option<Aabb> {
        let first = *points.first()?;
        let (min, max) = points
            .iter()
            .fold((first, first), |(lo, hi), p| (lo.min(*p), hi.max(*p)));
        Some(Aabb { min, max })
    }

    /// Edge lengths of the box.
    pub fn extents(&self) -> Vec3 {
        self.max - self.min
    }

    /// Centre of the box.
    pub fn center(&self) -> Vec3 {
        (self.min + self.max) * 0.5
    }

    /// The box grown by `margin` on every side.
    pub fn expanded(&self, margin: f32) -> Aabb {
        Aabb {
            min: self.min - Vec3::splat(margin),
            max: self.max + Vec3::splat(margin),
        }
    }
}

/// An indexed triangle mesh.
///
/// Invariants, checked by [`Mesh::new`] and kept by every method that returns a `Mesh`:
/// at least one face, every index below `vertices.len()`, every coordinate finite, and
/// `normals`, when present, one per vertex.
///
/// Coordinates are `f32`, in metres unless stated. At hand scale (objects up to ~0.3 m)
/// f32 resolves ~0.03 µm, far below scan noise and below every tolerance the TOCH
/// pipeline uses (ε = 1e-4 m); sums over the whole mesh (area, volume) are accumulated in
/// f64. Faces are counter-clockwise seen from outside (outward normals, right-hand rule).
#[derive(Debug, Clone, PartialEq)]
pub struct Mesh {
    vertices: Vec<Vec3>,
    faces: Vec<[u32; 3]>,
    normals: Option<Vec<Vec3>>,
}

impl Mesh {
    /// Builds a mesh, checking the invariants listed on [`Mesh`].
    pub fn new(vertices: Vec<Vec3>, faces: Vec<[u32; 3]>) -> Result<Mesh> {
        Self::with_normals(vertices, faces, None)
    }

    /// Builds a mesh with per-vertex normals (not required to be unit length on input;
    /// they are normalised, and zero normals are rejected).
    pub fn with_normals(
        vertices: Vec<Vec3>,
        faces: Vec<[u32; 3]>,
        normals: Option<Vec<Vec3>>,
    ) -> Result<Mesh> {
        if vertices.is_empty() {
            return Err(GeomError::InvalidMesh("the mesh has no vertices".into()));
        }
        if faces.is_empty() {
            return Err(GeomError::InvalidMesh("the mesh has no faces".into()));
        }
        if let Some(i) = vertices.iter().position(|v| !v.is_finite()) {
            return Err(GeomError::InvalidMesh(format!(
                "vertex {i} has a non-finite coordinate {:?}",
                vertices[i].to_array()
            )));
        }
        let n = vertices.len();
        for (fi, f) in faces.iter().enumerate() {
            if let Some(&bad) = f.iter().find(|&&k| k as usize >= n) {
                return Err(GeomError::InvalidMesh(format!(
                    "face {fi} refers to vertex {bad}, but there are only {n} vertices"
                )));
            }
        }
        let normals = match normals {
            None => None,
            Some(ns) => {
                if ns.len() != n {
                    return Err(GeomError::InvalidMesh(format!(
                        "{} normals for {n} vertices",
                        ns.len()
                    )));
                }
                let mut out = Vec::with_capacity(n);
                for (i, v) in ns.iter().enumerate() {
                    let len = v.length();
                    if !len.is_finite() || len == 0.0 {
                        return Err(GeomError::InvalidMesh(format!(
                            "normal of vertex {i} is zero or not finite: {:?}",
                            v.to_array()
                        )));
                    }
                    out.push(*v / len);
                }
                Some(out)
            }
        };
        Ok(Mesh {
            vertices,
            faces,
            normals,
        })
    }

    /// Vertex positions.
    pub fn vertices(&self) -> &[Vec3] {
        &self.vertices
    }

    /// Triangles as vertex indices, counter-clockwise seen from outside.
    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }

    /// Per-vertex unit normals, when the source had them.
    pub fn normals(&self) -> Option<&[Vec3]> {
        self.normals.as_deref()
    }

    /// Drops the per-vertex normals.
    pub fn without_normals(mut self) -> Mesh {
        self.normals = None;
        self
    }

    /// Number of vertices.
    pub fn num_vertices(&self) -> usize {
        self.vertices.len()
    }

    /// Number of faces.
    pub fn num_faces(&self) -> usize {
        self.faces.len()
    }

    /// The three corners of face `f`.
    #[inline]
    pub fn triangle(&self, f: usize) -> [Vec3; 3] {
        let [a, b, c] = self.faces[f];
        [
            self.vertices[a as usize],
            self.vertices[b as usize],
            self.vertices[c as usize],
        ]
    }

    /// The three corners of face `f` in f64.
    #[inline]
    pub(crate) fn triangle_f64(&self, f: usize) -> [DVec3; 3] {
        let [a, b, c] = self.triangle(f);
        [a.as_dvec3(), b.as_dvec3(), c.as_dvec3()]
    }

    /// Area of face `f` in square metres (f64).
    pub fn face_area(&self, f: usize) -> f64 {
        let [a, b, c] = self.triangle_f64(f);
        0.5 * (b - a).cross(c - a).length()
    }

    /// Unit normal of face `f` (right-hand rule), or `None` for a zero-area face.
    pub fn face_normal(&self, f: usize) -> Option<Vec3> {
        let [a, b, c] = self.triangle_f64(f);
        let n = (b - a).cross(c - a);
        let len = n.length();
        (len > 0.0).then(|| (n / len).as_vec3())
    }

    /// Total surface area in m², summed in f64.
    pub fn area(&self) -> f64 {
        (0..self.faces.len()).map(|f| self.face_area(f)).sum()
    }

    /// Enclosed volume in m³ by the divergence theorem (signed: negative when the faces
    /// point inwards). Meaningful only for closed meshes; summed in f64 about the bounding
    /// box centre to limit cancellation.
    pub fn signed_volume(&self) -> f64 {
        let c = self.aabb().center().as_dvec3();
        (0..self.faces.len())
            .map(|f| {
                let [a, b, d] = self.triangle_f64(f);
                (a - c).dot((b - c).cross(d - c))
            })
            .sum::<f64>()
            / 6.0
    }

    /// Bounding box of the vertices.
    pub fn aabb(&self) -> Aabb {
        // `new` guarantees at least one vertex.
        Aabb::from_points(&self.vertices).unwrap_or(Aabb {
            min: Vec3::ZERO,
            max: Vec3::ZERO,
        })
    }

    /// A copy with every vertex (and normal) transformed by `rotation` then `translation`
    /// (`v' = R v + t`, column vectors).
    pub fn transformed(&self, rotation: glam::Mat3, translation: Vec3) -> Mesh {
        Mesh {
            vertices: self
                .vertices
                .iter()
                .map(|v| rotation * *v + translation)
                .collect(),
            faces: self.faces.clone(),
            normals: self
                .normals
                .as_ref()
                .map(|ns| ns.iter().map(|n| (rotation * *n).normalize()).collect()),
        }
    }

    /// A copy with every face's winding reversed (normals flipped).
    pub fn flipped(&self) -> Mesh {
        Mesh {
            vertices: self.vertices.clone(),
            faces: self.faces.iter().map(|&[a, b, c]| [a, c, b]).collect(),
            normals: self
                .normals
                .as_ref()
                .map(|ns| ns.iter().map(|n| -*n).collect()),
        }
    }

    /// Replaces the vertex positions, keeping the faces (e.g. a posed hand).
    /// Drops stored normals, which no longer match.
    pub fn with_vertices(&self, vertices: Vec<Vec3>) -> Result<Mesh> {
        if vertices.len() != self.vertices.len() {
            return Err(GeomError::InvalidArgument(format!(
                "{} vertices given for a mesh of {}",
                vertices.len(),
                self.vertices.len()
            )));
        }
        Mesh::new(vertices, self.faces.clone())
    }

    /// Area-weighted vertex normals computed from the faces (unit length; a vertex with no
    /// non-degenerate incident face gets +Z).
    pub fn compute_vertex_normals(&self) -> Vec<Vec3> {
        let mut acc = vec![DVec3::ZERO; self.vertices.len()];
        for (f, idx) in self.faces.iter().enumerate() {
            let [a, b, c] = self.triangle_f64(f);
            let n = (b - a).cross(c - a); // length = 2 * area: area weighting for free
            for &k in idx {
                acc[k as usize] += n;
            }
        }
        acc.into_iter()
            .map(|n| {
                if n.length_squared() > 0.0 {
                    n.normalize().as_vec3()
                } else {
                    Vec3::Z
                }
            })
            .collect()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_cube() -> Mesh {
        crate::shapes::cuboid(Vec3::ONE)
    }

    #[test]
    fn rejects_bad_input() {
        assert!(Mesh::new(vec![], vec![]).is_err());
        assert!(Mesh::new(vec![Vec3::ZERO; 3], vec![]).is_err());
        assert!(Mesh::new(vec![Vec3::ZERO; 3], vec![[0, 1, 3]]).is_err());
        let e = Mesh::new(
            vec![Vec3::ZERO, Vec3::X, Vec3::new(f32::NAN, 0.0, 0.0)],
            vec![[0, 1, 2]],
        )
        .unwrap_err();
        assert!(e.to_string().contains("vertex 2"), "{e}");
        assert!(
            Mesh::with_normals(
                vec![Vec3::ZERO; 3],
                vec![[0, 1, 2]],
                Some(vec![Vec3::ZERO; 3])
            )
            .is_err()
        );
    }

    #[test]
    fn cube_measures() {
        let m = unit_cube();
        assert!((m.area() - 6.0).abs() < 1e-12);
        assert!((m.signed_volume() - 1.0).abs() < 1e-12);
        assert!((m.flipped().signed_volume() + 1.0).abs() < 1e-12);
        let t = m.transformed(glam::Mat3::from_rotation_z(0.7), Vec3::new(3.0, -2.0, 1.0));
        assert!((t.signed_volume() - 1.0).abs() < 1e-6);
    }
}
