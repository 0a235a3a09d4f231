//! Spatial queries on a triangle mesh: first-hit ray casts, inside tests, closest points,
//! signed distance, and cheap refitting for deforming meshes.

use glam::{DVec3, Vec3};
use parry3d::query::PointQueryWithLocation;
use parry3d::shape::{TriMesh, TriMeshFlags};

use crate::bvh::{PreparedRay, RayBvh};
use crate::error::{GeomError, Result};
use crate::mesh::Mesh;

/// The first intersection of a ray with a mesh.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RayHit {
    /// Distance from the ray origin to the hit, metres (the direction is normalised).
    pub distance: f32,
    /// Index of the triangle hit.
    pub triangle: u32,
    /// Barycentric coordinates of the hit on that triangle's corners (sum to 1).
    pub barycentric: [f32; 3],
    /// The ray hit the triangle from behind (along its normal's direction).
    pub back_face: bool,
}

/// The point of a mesh surface closest to a query point.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ClosestPoint {
    /// The closest surface point.
    pub point: Vec3,
    /// Unsigned distance from the query to `point`, metres.
    pub distance: f32,
    /// The triangle `point` lies on.
    pub triangle: u32,
    /// Barycentric coordinates of `point` on `triangle` (sum to 1).
    pub barycentric: [f32; 3],
    /// The query point is inside the closed surface (pseudo-normal test).
    pub inside: bool,
}

impl ClosestPoint {
    /// Signed distance: negative inside.
    pub fn signed_distance(&self) -> f32 {
        if self.inside {
            -self.distance
        } else {
            self.distance
        }
    }
}

/// A mesh with a bounding-volume hierarchy (parry3d's `Bvh`) for fast spatial queries.
///
/// Build once per object; for a deforming mesh (a posed hand) call
/// [`MeshBvh::update_vertices`] each frame, which refits the tree instead of rebuilding it.
///
/// Inside tests use angle-weighted pseudo-normals at the closest feature (Bærentzen &
/// Aanæs 2005): exact for closed, consistently oriented manifold meshes, including points
/// next to edges and vertices, with no ray whose direction could graze an edge. For open
/// or self-intersecting meshes use [`crate::winding_number`].
///
/// Precision: f32 throughout. Ray-triangle tests use the watertight algorithm of Woop,
/// Benthin & Wald (2013), so a ray through a shared edge or vertex always hits one of the
/// triangles there; it never slips between them. Rays traverse this crate's own BVH
/// (binned SAH, conservative slab tests): parry's was ~2× slower for rays, and its slab
/// test on the exact, flat box of an axis-aligned triangle rejected a ray through that
/// triangle's edge. Closest points and inside tests use parry3d.
#[derive(Clone)]
pub struct MeshBvh {
    /// Triangles, pseudo-normals and the BVH used for projections and inside tests.
    mesh: TriMesh,
    /// Ray casts (this crate's BVH).
    rays: RayMesh,
}

/// A triangle mesh prepared for ray casts only: this crate's BVH (see [`MeshBvh`] for
/// its guarantees), cheap to refit. Use it for a deforming mesh when only rays are
/// needed (no closest points or pseudo-normal inside tests, which cost a parry3d refit).
#[derive(Clone, Debug)]
pub struct RayMesh {
    vertices: Vec<Vec3>,
    faces: Vec<[u32; 3]>,
    bvh: RayBvh,
}

impl RayMesh {
    /// Builds the BVH. Triangle ids and vertex order are those of `mesh`.
    pub fn new(mesh: &Mesh) -> RayMesh {
        RayMesh {
            vertices: mesh.vertices().to_vec(),
            faces: mesh.faces().to_vec(),
            bvh: RayBvh::new(mesh.vertices(), mesh.faces()),
        }
    }

    /// Current vertex positions.
    pub fn vertices(&self) -> &[Vec3] {
        &self.vertices
    }

    /// Triangles.
    pub fn faces(&self) -> &[[u32; 3]] {
        &self.faces
    }

    /// Moves the vertices (same count) and refits the boxes; the tree structure is kept,
    /// so results depend only on the structure built by [`RayMesh::new`] and the current
    /// vertices (not on earlier updates).
    pub fn update_vertices(&mut self, vertices: &[Vec3]) -> Result<()> {
        check_vertices(vertices, self.vertices.len())?;
        self.vertices.copy_from_slice(vertices);
        self.bvh.refit(&self.vertices, &self.faces);
        Ok(())
    }

    /// First hit of the ray `origin + t·dir`, `0 ≤ t < max_distance` (metres; `dir` is
    /// normalised here). Both front and back faces count. `None` when nothing is hit, or
    /// when `dir` is zero or the input is not finite.
    pub fn ray_cast(&self, origin: Vec3, dir: Vec3, max_distance: f32) -> Option<RayHit> {
        let dir = dir.try_normalize()?;
        if !origin.is_finite() {
            return None;
        }
        let ray = PreparedRay::new(origin, dir);
        let (tri, t, barycentric) = self.bvh.first_hit(&ray, max_distance)?;
        let [a, b, c] = self.faces[tri as usize].map(|k| self.vertices[k as usize]);
        Some(RayHit {
            distance: t,
            triangle: tri,
            barycentric,
            back_face: (b - a).cross(c - a).dot(dir) > 0.0,
        })
    }

    /// Does the ray hit anything with `0 ≤ t < max_distance`? Stops at the first hit
    /// found, in any order: use it for occlusion checks.
    pub fn ray_hits_within(&self, origin: Vec3, dir: Vec3, max_distance: f32) -> bool {
        let Some(dir) = dir.try_normalize() else {
            return false;
        };
        origin.is_finite()
            && self
                .bvh
                .any_hit(&PreparedRay::new(origin, dir), max_distance)
    }
}

fn check_vertices(vertices: &[Vec3], expected: usize) -> Result<()> {
    if vertices.len() != expected {
        return Err(GeomError::InvalidArgument(format!(
            "{} vertices given to a BVH of {expected}",
            vertices.len()
        )));
    }
    if let Some(i) = vertices.iter().position(|v| !v.is_finite()) {
        return Err(GeomError::InvalidArgument(format!(
            "vertex {i} is not finite: {:?}",
            vertices[i].to_array()
        )));
    }
    Ok(())
}

impl std::fmt::Debug for MeshBvh {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("MeshBvh")
            .field("vertices", &self.mesh.vertices().len())
            .field("triangles", &self.mesh.indices().len())
            .finish()
    }
}

impl MeshBvh {
    /// Builds the hierarchy and the pseudo-normals. Triangle ids and vertex order are those
    /// of `mesh`.
    pub fn new(mesh: &Mesh) -> Result<MeshBvh> {
        let mesh = TriMesh::with_flags(
            mesh.vertices().to_vec(),
            mesh.faces().to_vec(),
            TriMeshFlags::ORIENTED,
        )
        .map_err(|e| GeomError::InvalidMesh(format!("cannot build the BVH: {e:?}")))?;
        let rays = RayMesh::new(&Mesh::new(
            mesh.vertices().to_vec(),
            mesh.indices().to_vec(),
        )?);
        Ok(MeshBvh { mesh, rays })
    }

    /// Vertex positions currently in the hierarchy.
    pub fn vertices(&self) -> &[Vec3] {
        self.mesh.vertices()
    }

    /// Triangles (vertex indices).
    pub fn faces(&self) -> &[[u32; 3]] {
        self.mesh.indices()
    }

    /// Moves the vertices (same count, same faces) and refits the hierarchy and the
    /// pseudo-normals. Much cheaper than building a new `MeshBvh`.
    pub fn update_vertices(&mut self, vertices: &[Vec3]) -> Result<()> {
        self.rays.update_vertices(vertices)?;
        self.mesh.set_vertices(vertices);
        Ok(())
    }

    /// First hit of the ray `origin + t·dir`, `0 ≤ t < max_distance` (metres; `dir` is
    /// normalised here). Both front and back faces count. `None` when nothing is hit, or
    /// when `dir` is zero or the input is not finite.
    pub fn ray_cast(&self, origin: Vec3, dir: Vec3, max_distance: f32) -> Option<RayHit> {
        self.rays.ray_cast(origin, dir, max_distance)
    }

    /// Does the ray `origin + t·dir` hit anything with `0 ≤ t < max_distance`? Faster than
    /// [`MeshBvh::ray_cast`] (stops at the first hit found, in any order): use it for
    /// occlusion checks.
    pub fn ray_hits_within(&self, origin: Vec3, dir: Vec3, max_distance: f32) -> bool {
        self.rays.ray_hits_within(origin, dir, max_distance)
    }

    /// The ray-casting part alone.
    pub fn rays(&self) -> &RayMesh {
        &self.rays
    }

    /// Is `p` inside the closed surface? (Pseudo-normal test; see the type's docs.)
    pub fn contains(&self, p: Vec3) -> bool {
        self.closest_point(p).is_some_and(|c| c.inside)
    }

    /// The closest surface point to `p`, with its triangle, barycentric coordinates and the
    /// inside flag. `None` only for a non-finite `p`.
    pub fn closest_point(&self, p: Vec3) -> Option<ClosestPoint> {
        if !p.is_finite() {
            return None;
        }
        let (proj, (tri, location)) = self.mesh.project_local_point_and_get_location(p, false);
        let barycentric = location.barycentric_coordinates()?;
        Some(ClosestPoint {
            point: proj.point,
            distance: (p - proj.point).length(),
            triangle: tri,
            barycentric,
            inside: proj.is_inside,
        })
    }

    /// Signed distance to the surface, metres: negative inside. `NaN` for a non-finite `p`.
    pub fn signed_distance(&self, p: Vec3) -> f32 {
        self.closest_point(p)
            .map_or(f32::NAN, |c| c.signed_distance())
    }

    /// The axis-aligned bounding box of the current vertices.
    pub fn aabb(&self) -> crate::Aabb {
        let b = self.mesh.local_aabb();
        crate::Aabb {
            min: b.mins,
            max: b.maxs,
        }
    }
}

/// Barycentric coordinates of `p` with respect to triangle (a, b, c), computed in f64
/// (least-squares onto the triangle's plane for points off it; a degenerate triangle gives
/// `[1, 0, 0]`).
pub fn barycentric(p: Vec3, [a, b, c]: [Vec3; 3]) -> [f32; 3] {
    let (p, a, b, c) = (p.as_dvec3(), a.as_dvec3(), b.as_dvec3(), c.as_dvec3());
    let (e0, e1, d) = (b - a, c - a, p - a);
    let (d00, d01, d11) = (e0.dot(e0), e0.dot(e1), e1.dot(e1));
    let (d20, d21) = (d.dot(e0), d.dot(e1));
    let denom = d00 * d11 - d01 * d01;
    if denom.abs() <= f64::EPSILON * d00 * d11 || denom == 0.0 {
        return [1.0, 0.0, 0.0];
    }
    let v = (d11 * d20 - d01 * d21) / denom;
    let w = (d00 * d21 - d01 * d20) / denom;
    [(1.0 - v - w) as f32, v as f32, w as f32]
}

/// The point with barycentric coordinates `bary` on triangle (a, b, c).
pub fn from_barycentric(bary: [f32; 3], [a, b, c]: [Vec3; 3]) -> Vec3 {
    let p: DVec3 = a.as_dvec3() * bary[0] as f64
        + b.as_dvec3() * bary[1] as f64
        + c.as_dvec3() * bary[2] as f64;
    p.as_vec3()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{cuboid, icosphere};

    #[test]
    fn ray_hits_the_box_faces() {
        let bvh = MeshBvh::new(&cuboid(Vec3::splat(2.0))).unwrap();
        let hit = bvh
            .ray_cast(Vec3::new(0.3, 0.2, -5.0), Vec3::Z, 100.0)
            .unwrap();
        assert!((hit.distance - 4.0).abs() < 1e-6);
        assert!(!hit.back_face);
        let p = from_barycentric(hit.barycentric, bvh_triangle(&bvh, hit.triangle));
        assert!((p - Vec3::new(0.3, 0.2, -1.0)).length() < 1e-6);
        // from inside: hits the back of the +z face
        let hit = bvh
            .ray_cast(Vec3::ZERO, Vec3::new(0.0, 0.0, 3.0), 100.0)
            .unwrap();
        assert!((hit.distance - 1.0).abs() < 1e-6 && hit.back_face);
        // max distance respected, misses are None
        assert!(
            bvh.ray_cast(Vec3::new(0.3, 0.2, -5.0), Vec3::Z, 3.9)
                .is_none()
        );
        assert!(
            bvh.ray_cast(Vec3::new(3.0, 0.0, 0.0), Vec3::Y, 100.0)
                .is_none()
        );
        assert!(bvh.ray_cast(Vec3::ZERO, Vec3::ZERO, 100.0).is_none());
        assert!(bvh.ray_cast(Vec3::NAN, Vec3::X, 100.0).is_none());
    }

    fn bvh_triangle(bvh: &MeshBvh, t: u32) -> [Vec3; 3] {
        bvh.faces()[t as usize].map(|k| bvh.vertices()[k as usize])
    }

    #[test]
    fn rays_through_edges_and_vertices_never_slip_through() {
        // The box's faces are split along diagonals. Aim rays exactly at diagonal edges,
        // box edges and corners, from origins in the cone of directions from which the
        // ray continues into the interior. Every one must hit (watertightness).
        let bvh = MeshBvh::new(&cuboid(Vec3::splat(2.0))).unwrap();
        let targets: [(Vec3, &[Vec3]); 6] = [
            (Vec3::new(0.0, 0.0, -1.0), &[Vec3::NEG_Z]), // centre of -z: on its diagonal
            (Vec3::new(0.5, 0.5, -1.0), &[Vec3::NEG_Z]), // on the diagonal
            (Vec3::new(-0.25, -0.25, 1.0), &[Vec3::Z]),
            (Vec3::new(1.0, 0.0, 0.0), &[Vec3::X]),
            (Vec3::new(1.0, 1.0, 0.3), &[Vec3::X, Vec3::Y]), // on a box edge
            (Vec3::new(1.0, 1.0, 1.0), &[Vec3::X, Vec3::Y, Vec3::Z]), // a corner
        ];
        let mut n = 0;
        for (t, normals) in targets {
            for k in 0..50 {
                let r = |s: f32| ((k as f32 + 1.0) * s).sin();
                let mut origin = t;
                for (m, nrm) in normals.iter().enumerate() {
                    origin += *nrm * (1.5 + r(0.7 + m as f32));
                }
                if normals.len() == 1 {
                    // tangential offsets keep the origin on the outer side of the face
                    let tangent = nrm_perp(normals[0]);
                    origin += tangent * 1.3 * r(1.3) + normals[0].cross(tangent) * 1.1 * r(2.9);
                }
                let d = t - origin;
                let hit = bvh
                    .ray_cast(origin, d, 100.0)
                    .unwrap_or_else(|| panic!("ray from {origin:?} towards {t:?} slipped through"));
                assert!(
                    hit.distance <= d.length() * (1.0 + 1e-6) + 1e-6,
                    "{origin:?} -> {t:?}: {hit:?} vs {}",
                    d.length()
                );
                n += 1;
            }
        }
        assert_eq!(n, 300);
    }

    fn nrm_perp(n: Vec3) -> Vec3 {
        n.any_orthonormal_vector()
    }

    #[test]
    fn inside_test_on_sphere_and_box() {
        let sphere = icosphere(0.05, 3);
        let bvh = MeshBvh::new(&sphere).unwrap();
        assert!(bvh.contains(Vec3::ZERO));
        assert!(!bvh.contains(Vec3::new(0.06, 0.0, 0.0)));
        let sd = bvh.signed_distance(Vec3::ZERO);
        assert!(sd < -0.049 && sd > -0.0501, "{sd}");
        assert!(bvh.signed_distance(Vec3::new(0.0, 0.0, 0.1)) > 0.049);
        let c = bvh.closest_point(Vec3::new(0.0, 0.0, 0.2)).unwrap();
        let on = from_barycentric(c.barycentric, bvh_triangle(&bvh, c.triangle));
        assert!((on - c.point).length() < 1e-7);
        assert!(bvh.closest_point(Vec3::NAN).is_none());
    }

    #[test]
    fn refit_follows_the_vertices() {
        let mesh = icosphere(1.0, 2);
        let mut bvh = MeshBvh::new(&mesh).unwrap();
        let moved: Vec<Vec3> = mesh
            .vertices()
            .iter()
            .map(|v| *v * 2.0 + Vec3::X * 10.0)
            .collect();
        bvh.update_vertices(&moved).unwrap();
        assert!(bvh.contains(Vec3::new(10.0, 0.0, 1.5)));
        assert!(!bvh.contains(Vec3::ZERO));
        let hit = bvh.ray_cast(Vec3::ZERO, Vec3::X, 100.0).unwrap();
        assert!((hit.distance - 8.0).abs() < 0.02);
        assert!(bvh.update_vertices(&moved[1..]).is_err());
        let mut bad = moved.clone();
        bad[3].y = f32::INFINITY;
        assert!(bvh.update_vertices(&bad).is_err());
    }

    #[test]
    fn barycentric_round_trip() {
        let tri = [
            Vec3::new(0.1, 0.0, 0.0),
            Vec3::new(0.0, 0.2, 0.0),
            Vec3::new(0.0, 0.0, 0.3),
        ];
        let b = [0.2, 0.3, 0.5];
        let p = from_barycentric(b, tri);
        let back = barycentric(p, tri);
        for k in 0..3 {
            assert!((back[k] - b[k]).abs() < 1e-6);
        }
    }
}
