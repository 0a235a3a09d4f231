//! The canonical hand space in which TOCH stores correspondences (`y`).
//!
//! `y = (v − centre) · scale` applied to the *right-hand* rest template (zero pose, zero
//! shape), sealed if the model's wrist is open. For official MANO (778 vertices) we use
//! TOCH's own constants (scale 5.180721556271635, centre (−0.09076019, −0.02022504,
//! −0.05842724), from its `scale_center.pkl`), so `y` is interchangeable with the
//! official data. For any other model: `centre` is the template's bounding-box centre and
//! `scale` = 1 / (largest bounding-box extent), which gives MANO's template roughly the
//! same unit size that TOCH's constants do.

use glam::{DVec3, Vec3};
use toch_geom::{Mesh, MeshBvh};
use toch_mano::{HandModel, HandParams, Side};

use crate::error::Result;

/// TOCH's normalisation constants for official MANO.
pub const TOCH_MANO_SCALE: f64 = 5.180721556271635;
/// TOCH's normalisation centre for official MANO, metres.
pub const TOCH_MANO_CENTRE: [f64; 3] = [-0.09076019, -0.02022504, -0.05842724];

/// A similarity `y = (v − centre) · scale`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct CanonicalSpace {
    /// Multiplier, 1/m.
    pub scale: f64,
    /// Centre, metres.
    pub centre: DVec3,
}

impl CanonicalSpace {
    /// Maps a template point to canonical coordinates.
    pub fn to_canonical(&self, v: DVec3) -> DVec3 {
        (v - self.centre) * self.scale
    }

    /// Whether `other` is the same space to float rounding (as spaces written to files
    /// and read back compare).
    pub fn same_as(&self, other: &CanonicalSpace) -> bool {
        (self.scale - other.scale).abs() <= 1e-6 * self.scale.abs()
            && (self.centre - other.centre).length() < 1e-9
    }

    /// Maps canonical coordinates back to the template (metres).
    pub fn from_canonical(&self, y: DVec3) -> DVec3 {
        y / self.scale + self.centre
    }
}

/// The canonical template of a hand model: its right-hand rest surface (sealed) in
/// canonical coordinates, with a BVH for Proj_Y.
#[derive(Debug, Clone)]
pub struct CanonicalTemplate {
    /// The normalisation.
    pub space: CanonicalSpace,
    /// Canonical vertices (sealed: one extra vertex if the wrist was open).
    pub vertices: Vec<DVec3>,
    /// Triangles of the sealed template (the model's faces, then the seal's).
    pub faces: Vec<[u32; 3]>,
    bvh: MeshBvh,
}

impl CanonicalTemplate {
    /// The canonical template of `model` (mirrored to the right side if it is a left
    /// model: TOCH works in the right-hand frame).
    pub fn new(model: &HandModel) -> Result<CanonicalTemplate> {
        let right = if model.side() == Side::Left {
            model.mirrored()
        } else {
            model.clone()
        };
        let rest = right.forward(&HandParams::rest(&right))?;
        let sealed = right.sealed_mesh(&rest.vertices)?;
        let space = if right.num_vertices() == 778 && right.num_joints() == 16 {
            CanonicalSpace {
                scale: TOCH_MANO_SCALE,
                centre: DVec3::from_array(TOCH_MANO_CENTRE),
            }
        } else {
            let b = sealed.aabb();
            CanonicalSpace {
                scale: 1.0 / b.extents().max_element() as f64,
                centre: b.center().as_dvec3(),
            }
        };
        let vertices: Vec<DVec3> = sealed
            .vertices()
            .iter()
            .map(|v| space.to_canonical(v.as_dvec3()))
            .collect();
        let canon_mesh = Mesh::new(
            vertices.iter().map(|v| v.as_vec3()).collect(),
            sealed.faces().to_vec(),
        )?;
        Ok(CanonicalTemplate {
            space,
            vertices,
            faces: sealed.faces().to_vec(),
            bvh: MeshBvh::new(&canon_mesh)?,
        })
    }

    /// The canonical point with barycentric coordinates `bary` on triangle `tri`.
    pub fn point(&self, tri: u32, bary: [f32; 3]) -> DVec3 {
        let f = self.faces[tri as usize];
        (0..3)
            .map(|k| self.vertices[f[k] as usize] * bary[k] as f64)
            .sum()
    }

    /// The first hit of a ray from `origin` along unit `dir` (canonical coordinates)
    /// within `max_distance` canonical units.
    pub fn ray_cast(
        &self,
        origin: Vec3,
        dir: Vec3,
        max_distance: f32,
    ) -> Option<toch_geom::RayHit> {
        self.bvh.ray_cast(origin, dir, max_distance)
    }

    /// Proj_Y: the template surface point nearest `y`, as (triangle, barycentrics).
    pub fn project(&self, y: Vec3) -> Option<(u32, [f32; 3])> {
        self.bvh
            .closest_point(y)
            .map(|c| (c.triangle, c.barycentric))
    }
}
