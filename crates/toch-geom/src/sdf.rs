//! A signed distance field sampled on a regular grid: smooth, cheap penalties against a
//! fixed solid (a fitter's hand–object penetration term queries it thousands of times per
//! evaluation, where an exact closest-point query would cost microseconds each).

use glam::Vec3;
use rayon::prelude::*;

use crate::error::{GeomError, Result};
use crate::mesh::Mesh;
use crate::query::MeshBvh;

/// Signed distance (metres, negative inside) of a closed mesh at the nodes of a regular
/// grid, interpolated trilinearly between them. Node (i, j, k) sits at
/// `origin + (i, j, k)·pitch`; the grid covers the mesh's bounding box plus a margin, so
/// every point outside the grid is outside the solid.
#[derive(Debug, Clone, PartialEq)]
pub struct SdfGrid {
    origin: Vec3,
    pitch: f32,
    dims: [usize; 3],
    values: Vec<f32>,
}

/// Most nodes a grid may have (64 MiB of values).
const MAX_NODES: usize = 1 << 24;

impl SdfGrid {
    /// Samples `mesh` (closed: the sign comes from its inside test) every `pitch` metres
    /// over its bounding box grown by `margin` metres (at least one node) on each side.
    /// Nodes are computed in parallel; the result does not depend on the thread count.
    pub fn new(mesh: &Mesh, pitch: f32, margin: f32) -> Result<SdfGrid> {
        if !(pitch > 0.0 && pitch.is_finite() && margin >= 0.0 && margin.is_finite()) {
            return Err(GeomError::InvalidArgument(format!(
                "SDF grid pitch must be positive and the margin ≥ 0 (got {pitch}, {margin})"
            )));
        }
        let bvh = MeshBvh::new(mesh)?;
        let b = bvh.aabb();
        let margin = margin.max(pitch);
        let origin = b.min - margin;
        let n = ((b.max + margin - origin) / pitch).ceil() + 1.0;
        let count = n.x as f64 * n.y as f64 * n.z as f64;
        if !(count.is_finite() && count <= MAX_NODES as f64) {
            return Err(GeomError::InvalidArgument(format!(
                "a {pitch} m SDF grid over {:?} would need {count:.3e} nodes (at most {MAX_NODES})",
                b.extents().to_array()
            )));
        }
        let dims = [n.x as usize, n.y as usize, n.z as usize];
        let slice = dims[0] * dims[1];
        let values: Vec<f32> = (0..dims[2])
            .into_par_iter()
            .flat_map_iter(|k| {
                let bvh = &bvh;
                (0..slice).map(move |ij| {
                    let (i, j) = (ij % dims[0], ij / dims[0]);
                    let p = origin + Vec3::new(i as f32, j as f32, k as f32) * pitch;
                    bvh.signed_distance(p)
                })
            })
            .collect();
        Ok(SdfGrid {
            origin,
            pitch,
            dims,
            values,
        })
    }

    /// Node spacing, metres.
    pub fn pitch(&self) -> f32 {
        self.pitch
    }

    /// Nodes along x, y, z.
    pub fn dims(&self) -> [usize; 3] {
        self.dims
    }

    /// The interpolated signed distance at `p` and its gradient (the gradient of the
    /// trilinear interpolant, ≈ the outward normal near the surface). `None` outside the
    /// grid (there the point is outside the solid, at least the margin away) or for a
    /// non-finite `p`. Accuracy: exact at nodes; between them the interpolation error is
    /// of the order of the pitch times the surface's curvature over a cell.
    pub fn sample(&self, p: Vec3) -> Option<(f32, Vec3)> {
        let u = (p - self.origin) / self.pitch;
        if !u.is_finite() {
            return None;
        }
        let max = Vec3::new(
            (self.dims[0] - 1) as f32,
            (self.dims[1] - 1) as f32,
            (self.dims[2] - 1) as f32,
        );
        if u.cmplt(Vec3::ZERO).any() || u.cmpgt(max).any() {
            return None;
        }
        // The cell's lower corner (clamped so the last node belongs to the last cell).
        let c = u.floor().min(max - 1.0).max(Vec3::ZERO);
        let f = u - c;
        let (i, j, k) = (c.x as usize, c.y as usize, c.z as usize);
        let at = |di: usize, dj: usize, dk: usize| {
            self.values[((k + dk) * self.dims[1] + j + dj) * self.dims[0] + i + di]
        };
        let (c000, c100, c010, c110) = (at(0, 0, 0), at(1, 0, 0), at(0, 1, 0), at(1, 1, 0));
        let (c001, c101, c011, c111) = (at(0, 0, 1), at(1, 0, 1), at(0, 1, 1), at(1, 1, 1));
        let lerp = |a: f32, b: f32, t: f32| a + (b - a) * t;
        // Along x, then y, then z.
        let (x00, x10) = (lerp(c000, c100, f.x), lerp(c010, c110, f.x));
        let (x01, x11) = (lerp(c001, c101, f.x), lerp(c011, c111, f.x));
        let (y0, y1) = (lerp(x00, x10, f.y), lerp(x01, x11, f.y));
        let value = lerp(y0, y1, f.z);
        let dx = lerp(
            lerp(c100 - c000, c110 - c010, f.y),
            lerp(c101 - c001, c111 - c011, f.y),
            f.z,
        );
        let dy = lerp(x10 - x00, x11 - x01, f.z);
        let dz = y1 - y0;
        Some((value, Vec3::new(dx, dy, dz) / self.pitch))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes;

    #[test]
    fn a_ball_has_its_radial_distance_and_outward_gradient() {
        let ball = shapes::icosphere(0.04, 4);
        let grid = SdfGrid::new(&ball, 0.002, 0.01).unwrap();
        let bvh = MeshBvh::new(&ball).unwrap();
        for p in [
            Vec3::new(0.0, 0.0, 0.0),
            Vec3::new(0.035, 0.001, -0.002),
            Vec3::new(-0.01, 0.02, 0.03),
            Vec3::new(0.0, 0.0, 0.045),
        ] {
            let (d, g) = grid.sample(p).unwrap();
            let exact = bvh.signed_distance(p);
            // Interpolating a cone-like field near the centre is the worst case.
            assert!((d - exact).abs() < 1.5e-3, "{p:?}: {d} vs {exact}");
            if p.length() > 0.01 {
                assert!(g.normalize().dot(p.normalize()) > 0.98, "{p:?}: {g:?}");
                assert!((g.length() - 1.0).abs() < 0.1, "{p:?}: |∇| {}", g.length());
            }
        }
        assert!(grid.sample(Vec3::new(0.2, 0.0, 0.0)).is_none());
        assert!(grid.sample(Vec3::NAN).is_none());
    }

    #[test]
    fn the_gradient_is_the_interpolants_derivative() {
        let ball = shapes::icosphere(0.04, 3);
        let grid = SdfGrid::new(&ball, 0.003, 0.01).unwrap();
        let h = 1e-5;
        for p in [
            Vec3::new(0.0123, -0.0211, 0.0307),
            Vec3::new(-0.031, 0.0047, 0.0172),
        ] {
            let (_, g) = grid.sample(p).unwrap();
            for a in 0..3 {
                let mut e = Vec3::ZERO;
                e[a] = h;
                let fd =
                    (grid.sample(p + e).unwrap().0 - grid.sample(p - e).unwrap().0) / (2.0 * h);
                assert!(
                    (fd - g[a]).abs() < 2e-2,
                    "{p:?} axis {a}: {fd} vs {} ({g:?})",
                    g[a]
                );
            }
        }
    }

    #[test]
    fn bad_sizes_are_errors() {
        let ball = shapes::icosphere(0.04, 1);
        assert!(SdfGrid::new(&ball, 0.0, 0.0).is_err());
        assert!(SdfGrid::new(&ball, f32::NAN, 0.0).is_err());
        assert!(SdfGrid::new(&ball, 1e-6, 0.0).is_err());
    }
}
