//! Spatial queries on a triangle mesh: first-hit ray casts, inside tests, closest points,
//! signed distance, and cheap refitting for deforming meshes.

use glam::{DVec3, Vec3};
use parry3d::bounding_volume::Aabb as ParryAabb;
use parry3d::partitioning::{Bvh, BvhBuildStrategy};
use parry3d::query::{PointQueryWithLocation, Ray};
use parry3d::shape::{TriMesh, TriMeshFlags};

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
/// triangles there; it never slips between them. Rays traverse a second parry3d `Bvh`
/// whose leaf boxes are padded by [`LEAF_PAD`] × the mesh size: parry's slab test on
/// the exact, flat box of an axis-aligned triangle can reject a ray that hits the
/// triangle's edge (seen on a box: the ray slipped between two faces).
#[derive(Clone)]
pub struct MeshBvh {
    /// Triangles, pseudo-normals and the BVH used for projections and inside tests.
    mesh: TriMesh,
    /// The BVH used for ray casts, over padded triangle boxes.
    ray_bvh: Bvh,
    /// Padding of the ray BVH's leaf boxes, metres.
    pad: f32,
}

/// Relative padding of the ray-cast BVH's leaf boxes (× the largest bounding-box extent).
pub const LEAF_PAD: f32 = 1e-5;

fn padded_leaf(v: &[Vec3], f: [u32; 3], pad: f32) -> ParryAabb {
    let [a, b, c] = f.map(|k| v[k as usize]);
    ParryAabb::new(a.min(b).min(c) - pad, a.max(b).max(c) + pad)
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
        let b = mesh.local_aabb();
        let pad = (b.maxs - b.mins).max_element() * LEAF_PAD;
        let (v, f) = (mesh.vertices(), mesh.indices());
        let ray_bvh = Bvh::from_iter(
            BvhBuildStrategy::Binned,
            f.iter()
                .enumerate()
                .map(|(i, t)| (i, padded_leaf(v, *t, pad))),
        );
        Ok(MeshBvh { mesh, ray_bvh, pad })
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
        if vertices.len() != self.mesh.vertices().len() {
            return Err(GeomError::InvalidArgument(format!(
                "{} vertices given to a BVH of {}",
                vertices.len(),
                self.mesh.vertices().len()
            )));
        }
        if let Some(i) = vertices.iter().position(|v| !v.is_finite()) {
            return Err(GeomError::InvalidArgument(format!(
                "vertex {i} is not finite: {:?}",
                vertices[i].to_array()
            )));
        }
        self.mesh.set_vertices(vertices);
        let (v, f) = (self.mesh.vertices(), self.mesh.indices());
        for (i, t) in f.iter().enumerate() {
            self.ray_bvh
                .insert_or_update_partially(padded_leaf(v, *t, self.pad), i as u32, 0.0);
        }
        self.ray_bvh.refit_without_opt();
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
        let ray = Ray::new(origin, dir);
        let shear = ShearedRay::new(origin, dir);
        let verts = self.mesh.vertices();
        let faces = self.mesh.indices();
        let (tri, t) = self.ray_bvh.cast_ray(&ray, max_distance, |i, best| {
            let [a, b, c] = faces[i as usize];
            shear
                .intersect(
                    verts[a as usize],
                    verts[b as usize],
                    verts[c as usize],
                    best,
                )
                .map(|(t, _)| t)
        })?;
        let [a, b, c] = faces[tri as usize].map(|k| verts[k as usize]);
        // Recompute the barycentrics of the winning triangle only.
        let (_, bary) = shear.intersect(a, b, c, f32::MAX)?;
        let normal = (b - a).cross(c - a);
        Some(RayHit {
            distance: t,
            triangle: tri,
            barycentric: bary,
            back_face: normal.dot(dir) > 0.0,
        })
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

/// A ray prepared for the watertight ray-triangle test of Woop, Benthin & Wald (JCGT 2013).
#[derive(Clone, Copy)]
struct ShearedRay {
    origin: Vec3,
    k: [usize; 3],
    shear: Vec3,
}

impl ShearedRay {
    fn new(origin: Vec3, dir: Vec3) -> Self {
        let ad = dir.abs();
        let kz = if ad.x >= ad.y && ad.x >= ad.z {
            0
        } else if ad.y >= ad.z {
            1
        } else {
            2
        };
        let mut kx = (kz + 1) % 3;
        let mut ky = (kx + 1) % 3;
        if dir[kz] < 0.0 {
            std::mem::swap(&mut kx, &mut ky);
        }
        ShearedRay {
            origin,
            k: [kx, ky, kz],
            shear: Vec3::new(dir[kx] / dir[kz], dir[ky] / dir[kz], 1.0 / dir[kz]),
        }
    }

    /// Hit distance and barycentrics (on a, b, c) if the ray hits the triangle at
    /// `0 ≤ t < max_t`. Double-sided.
    #[inline]
    fn intersect(&self, a: Vec3, b: Vec3, c: Vec3, max_t: f32) -> Option<(f32, [f32; 3])> {
        let [kx, ky, kz] = self.k;
        let s = self.shear;
        let (a, b, c) = (a - self.origin, b - self.origin, c - self.origin);
        let ax = a[kx] - s.x * a[kz];
        let ay = a[ky] - s.y * a[kz];
        let bx = b[kx] - s.x * b[kz];
        let by = b[ky] - s.y * b[kz];
        let cx = c[kx] - s.x * c[kz];
        let cy = c[ky] - s.y * c[kz];
        let mut u = cx * by - cy * bx;
        let mut v = ax * cy - ay * cx;
        let mut w = bx * ay - by * ax;
        if u == 0.0 || v == 0.0 || w == 0.0 {
            // On an edge in f32: decide in f64 so both neighbours agree.
            let (ax, ay, bx, by, cx, cy) = (
                ax as f64, ay as f64, bx as f64, by as f64, cx as f64, cy as f64,
            );
            u = (cx * by - cy * bx) as f32;
            v = (ax * cy - ay * cx) as f32;
            w = (bx * ay - by * ax) as f32;
        }
        if (u < 0.0 || v < 0.0 || w < 0.0) && (u > 0.0 || v > 0.0 || w > 0.0) {
            return None;
        }
        let det = u + v + w;
        if det == 0.0 {
            return None;
        }
        let t_scaled = u * (s.z * a[kz]) + v * (s.z * b[kz]) + w * (s.z * c[kz]);
        let t = t_scaled / det;
        if !(t >= 0.0 && t < max_t) {
            return None;
        }
        let inv = 1.0 / det;
        Some((t, [u * inv, v * inv, w * inv]))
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
