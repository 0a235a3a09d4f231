//! A signed distance field sampled on a regular grid: smooth, cheap penalties against a
//! fixed solid (a fitter's hand–object penetration term queries it thousands of times per
//! evaluation, where an exact closest-point query would cost microseconds each).

use std::sync::OnceLock;

use glam::Vec3;

use crate::error::{GeomError, Result};
use crate::mesh::Mesh;
use crate::query::MeshBvh;

/// Signed distance (metres, negative inside) of a closed mesh at the nodes of a regular
/// grid, interpolated trilinearly between them. Node (i, j, k) sits at
/// `origin + (i, j, k)·pitch`; the grid covers the mesh's bounding box plus a margin, so
/// every point outside the grid is outside the solid.
///
/// Nodes are computed when first needed, in bricks of 8 × 8 × 8 (a hand visits a small
/// part of an object's box, and an exact node costs a closest-point query). A node's
/// value depends on nothing but its position, so results do not depend on the order of
/// queries or the thread count; the grid may be shared between threads.
#[derive(Clone)]
pub struct SdfGrid {
    origin: Vec3,
    pitch: f32,
    dims: [usize; 3],
    /// Bricks along x, y, z.
    bricks_dims: [usize; 3],
    bvh: MeshBvh,
    bricks: Vec<OnceLock<Box<[f32]>>>,
}

impl std::fmt::Debug for SdfGrid {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SdfGrid")
            .field("origin", &self.origin)
            .field("pitch", &self.pitch)
            .field("dims", &self.dims)
            .field(
                "bricks_computed",
                &self.bricks.iter().filter(|b| b.get().is_some()).count(),
            )
            .finish_non_exhaustive()
    }
}

/// Nodes along each side of a brick.
const BRICK: usize = 8;

/// Most nodes a grid may have (64 MiB of values).
const MAX_NODES: usize = 1 << 24;

impl SdfGrid {
    /// Samples `mesh` (closed: the sign comes from its inside test) every `pitch` metres
    /// over its bounding box grown by `margin` metres (at least one node) on each side.
    /// The nodes are computed lazily (see [`SdfGrid`]).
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
        let bricks_dims = dims.map(|d| d.div_ceil(BRICK));
        let bricks = (0..bricks_dims.iter().product())
            .map(|_| OnceLock::new())
            .collect();
        Ok(SdfGrid {
            origin,
            pitch,
            dims,
            bricks_dims,
            bvh,
            bricks,
        })
    }

    /// The nodes of brick (bi, bj, bk) (in range), x fastest, computing them if needed.
    fn brick(&self, bi: usize, bj: usize, bk: usize) -> &[f32] {
        let b = (bk * self.bricks_dims[1] + bj) * self.bricks_dims[0] + bi;
        self.bricks[b].get_or_init(|| {
            let mut v = vec![0.0f32; BRICK * BRICK * BRICK];
            for dk in 0..BRICK {
                for dj in 0..BRICK {
                    for di in 0..BRICK {
                        let (ni, nj, nk) = (bi * BRICK + di, bj * BRICK + dj, bk * BRICK + dk);
                        if ni < self.dims[0] && nj < self.dims[1] && nk < self.dims[2] {
                            let p = self.origin
                                + Vec3::new(ni as f32, nj as f32, nk as f32) * self.pitch;
                            v[(dk * BRICK + dj) * BRICK + di] = self.bvh.signed_distance(p);
                        }
                    }
                }
            }
            v.into_boxed_slice()
        })
    }

    /// The signed distance at node (i, j, k) (in range), computing its brick if needed.
    fn node(&self, i: usize, j: usize, k: usize) -> f32 {
        let brick = self.brick(i / BRICK, j / BRICK, k / BRICK);
        brick[((k % BRICK) * BRICK + j % BRICK) * BRICK + i % BRICK]
    }

    /// The eight nodes of the cell whose lower corner is (i, j, k), in the order
    /// c000, c100, c010, c110, c001, c101, c011, c111. A cell inside one brick (most of
    /// them) reads that brick once instead of looking up each node's.
    fn cell(&self, i: usize, j: usize, k: usize) -> [f32; 8] {
        // Corner n is (n & 1, n >> 1 & 1, n >> 2) from the lower one.
        fn corners(at: impl Fn(usize, usize, usize) -> f32) -> [f32; 8] {
            std::array::from_fn(|n| at(n & 1, n >> 1 & 1, n >> 2))
        }
        let (di, dj, dk) = (i % BRICK, j % BRICK, k % BRICK);
        if di + 1 < BRICK && dj + 1 < BRICK && dk + 1 < BRICK {
            let brick = self.brick(i / BRICK, j / BRICK, k / BRICK);
            corners(|a, b, c| brick[((dk + c) * BRICK + dj + b) * BRICK + di + a])
        } else {
            corners(|a, b, c| self.node(i + a, j + b, k + c))
        }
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
        let [c000, c100, c010, c110, c001, c101, c011, c111] = self.cell(i, j, k);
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

    /// Nodes are computed lazily, brick by brick: each is exactly the mesh's signed
    /// distance at its position, whichever thread or query order reached it first.
    #[test]
    fn lazy_nodes_are_exact_and_independent_of_query_order() {
        use rayon::prelude::*;
        let ball = shapes::icosphere(0.04, 3);
        let bvh = MeshBvh::new(&ball).unwrap();
        let points: Vec<Vec3> = (0..400)
            .map(|i| {
                let t = i as f32 * 0.37;
                Vec3::new(t.sin(), (1.3 * t).cos(), (0.7 * t).sin()) * 0.045
            })
            .collect();
        let forward = SdfGrid::new(&ball, 0.002, 0.01).unwrap();
        let a: Vec<_> = points.iter().map(|p| forward.sample(*p)).collect();
        let backward = SdfGrid::new(&ball, 0.002, 0.01).unwrap();
        let mut b: Vec<_> = points
            .par_iter()
            .rev()
            .map(|p| backward.sample(*p))
            .collect();
        b.reverse();
        assert_eq!(a, b);
        assert!(a.iter().all(Option::is_some));
        // At a node, the interpolant is the node's exact value.
        let [nx, ny, nz] = forward.dims();
        for (i, j, k) in [
            (0, 0, 0),
            (nx / 2, ny / 3, nz / 2),
            (nx - 1, ny - 1, nz - 1),
        ] {
            let p = forward.origin + Vec3::new(i as f32, j as f32, k as f32) * forward.pitch;
            assert_eq!(forward.node(i, j, k), bvh.signed_distance(p));
        }
        assert!(format!("{forward:?}").contains("bricks_computed"));
    }

    #[test]
    fn a_cell_reads_the_nodes_of_its_corners_inside_and_across_bricks() {
        let ball = shapes::icosphere(0.03, 2);
        let grid = SdfGrid::new(&ball, 0.004, 0.004).unwrap();
        let [nx, ny, nz] = grid.dims();
        assert!(nx > 2 * BRICK, "the grid must span several bricks");
        let mut across = 0;
        for k in 0..nz - 1 {
            for j in 0..ny - 1 {
                for i in 0..nx - 1 {
                    let mut expected = [0.0; 8];
                    for (n, e) in expected.iter_mut().enumerate() {
                        *e = grid.node(i + (n & 1), j + (n >> 1 & 1), k + (n >> 2));
                    }
                    assert_eq!(grid.cell(i, j, k), expected, "cell ({i}, {j}, {k})");
                    across += usize::from((i % BRICK == BRICK - 1) || (j % BRICK == BRICK - 1));
                }
            }
        }
        assert!(across > 0);
    }

    #[test]
    fn bad_sizes_are_errors() {
        let ball = shapes::icosphere(0.04, 1);
        assert!(SdfGrid::new(&ball, 0.0, 0.0).is_err());
        assert!(SdfGrid::new(&ball, f32::NAN, 0.0).is_err());
        assert!(SdfGrid::new(&ball, 1e-6, 0.0).is_err());
    }
}
