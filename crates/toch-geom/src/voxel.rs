//! Solid voxelisation of closed meshes (for intersection-volume metrics).

use glam::{DVec2, Vec3};

use crate::error::{GeomError, Result};
use crate::mesh::{Aabb, Mesh};

/// A regular grid: voxel (i, j, k) is the cube `origin + [i, i+1)·pitch × …`, and it is
/// classified by its centre `origin + (i + ½, j + ½, k + ½)·pitch`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct VoxelGridSpec {
    /// Corner of voxel (0, 0, 0), metres.
    pub origin: Vec3,
    /// Voxel edge length, metres.
    pub pitch: f32,
    /// Number of voxels along x, y, z.
    pub dims: [usize; 3],
}

impl VoxelGridSpec {
    /// The smallest grid with the given pitch whose voxels cover `bbox`. The grid is
    /// anchored at integer multiples of `pitch`, so two grids of the same pitch always
    /// align voxel for voxel.
    pub fn covering(bbox: &Aabb, pitch: f32) -> Result<VoxelGridSpec> {
        if !(pitch > 0.0 && pitch.is_finite()) {
            return Err(GeomError::InvalidArgument(format!(
                "voxel pitch must be positive and finite, got {pitch}"
            )));
        }
        let lo = (bbox.min / pitch).floor();
        let hi = (bbox.max / pitch).floor() + 1.0;
        let n = hi - lo;
        let count = n.x as f64 * n.y as f64 * n.z as f64;
        if !(count.is_finite() && count <= 2e9) {
            return Err(GeomError::InvalidArgument(format!(
                "a {pitch} m grid over {:?} would need {count:.3e} voxels",
                bbox.extents().to_array()
            )));
        }
        Ok(VoxelGridSpec {
            origin: lo * pitch,
            pitch,
            dims: [n.x as usize, n.y as usize, n.z as usize],
        })
    }

    /// The grid covering two boxes (e.g. a hand and an object) at once.
    pub fn covering_both(a: &Aabb, b: &Aabb, pitch: f32) -> Result<VoxelGridSpec> {
        let both = Aabb {
            min: a.min.min(b.min),
            max: a.max.max(b.max),
        };
        Self::covering(&both, pitch)
    }

    /// Total number of voxels.
    pub fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }

    /// True when the grid has no voxels.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Volume of one voxel, m³.
    pub fn voxel_volume(&self) -> f64 {
        (self.pitch as f64).powi(3)
    }

    /// Centre of voxel (i, j, k).
    pub fn center(&self, i: usize, j: usize, k: usize) -> Vec3 {
        self.origin + (Vec3::new(i as f32, j as f32, k as f32) + 0.5) * self.pitch
    }

    fn index(&self, i: usize, j: usize, k: usize) -> usize {
        (k * self.dims[1] + j) * self.dims[0] + i
    }
}

/// Occupancy of a [`VoxelGridSpec`].
#[derive(Debug, Clone, PartialEq)]
pub struct VoxelGrid {
    /// The grid.
    pub spec: VoxelGridSpec,
    occupied: Vec<bool>,
}

impl VoxelGrid {
    /// Is voxel (i, j, k) inside the solid?
    pub fn get(&self, i: usize, j: usize, k: usize) -> bool {
        self.occupied[self.spec.index(i, j, k)]
    }

    /// Number of occupied voxels.
    pub fn count(&self) -> usize {
        self.occupied.iter().filter(|o| **o).count()
    }

    /// Occupied volume, m³.
    pub fn volume_m3(&self) -> f64 {
        self.count() as f64 * self.spec.voxel_volume()
    }

    /// Number of voxels occupied in both grids (which must share one spec).
    pub fn intersection_count(&self, other: &VoxelGrid) -> Result<usize> {
        if self.spec != other.spec {
            return Err(GeomError::InvalidArgument(
                "voxel grids with different specs cannot be intersected".into(),
            ));
        }
        Ok(self
            .occupied
            .iter()
            .zip(&other.occupied)
            .filter(|(a, b)| **a && **b)
            .count())
    }
}

/// Fills the voxels of `spec` whose centres lie inside `mesh`.
///
/// Method: for each column of voxel centres along z, the crossings of the vertical line
/// with the mesh are found exactly in 2D (edge functions evaluated in f64 with a
/// consistent tie-breaking rule, so a line through a shared edge or vertex is counted
/// once), each crossing weighted by the sign of the face's z-normal; a centre is inside
/// when the winding number below it is non-zero. Correct for closed meshes with any
/// number of shells, holes (genus) or cavities; zero-area faces are harmless.
pub fn voxelize(mesh: &Mesh, spec: &VoxelGridSpec) -> VoxelGrid {
    let [nx, ny, nz] = spec.dims;
    let mut crossings: Vec<Vec<(f64, i32)>> = vec![Vec::new(); nx * ny];
    let pitch = spec.pitch as f64;
    let origin = spec.origin.as_dvec3();
    for f in 0..mesh.num_faces() {
        let [a, b, c] = mesh.triangle_f64(f);
        let (a2, b2, c2) = (a.truncate(), b.truncate(), c.truncate());
        let area2 = (b2 - a2).perp_dot(c2 - a2);
        if area2 == 0.0 {
            continue; // vertical or degenerate in projection: never crossed by a z-line
        }
        // Orient counter-clockwise in the xy projection; remember the sign for winding.
        let (sign, p0, p1, p2) = if area2 > 0.0 {
            (-1, a, b, c) // outward normal points up: the z-line leaves the solid
        } else {
            (1, a, c, b)
        };
        let (q0, q1, q2) = (p0.truncate(), p1.truncate(), p2.truncate());
        let lo = q0.min(q1).min(q2);
        let hi = q0.max(q1).max(q2);
        let i_lo = (((lo.x - origin.x) / pitch - 0.5).ceil().max(0.0)) as usize;
        let j_lo = (((lo.y - origin.y) / pitch - 0.5).ceil().max(0.0)) as usize;
        let i_hi = (((hi.x - origin.x) / pitch - 0.5).floor()).min(nx as f64 - 1.0);
        let j_hi = (((hi.y - origin.y) / pitch - 0.5).floor()).min(ny as f64 - 1.0);
        if i_hi < 0.0 || j_hi < 0.0 {
            continue;
        }
        let area = (q1 - q0).perp_dot(q2 - q0);
        for j in j_lo..=j_hi as usize {
            for i in i_lo..=i_hi as usize {
                let p = DVec2::new(
                    origin.x + (i as f64 + 0.5) * pitch,
                    origin.y + (j as f64 + 0.5) * pitch,
                );
                let w0 = edge_covers(q1, q2, p);
                let w1 = edge_covers(q2, q0, p);
                let w2 = edge_covers(q0, q1, p);
                let (Some(w0), Some(w1), Some(w2)) = (w0, w1, w2) else {
                    continue;
                };
                let z = (w0 * p0.z + w1 * p1.z + w2 * p2.z) / area;
                crossings[j * nx + i].push((z, sign));
            }
        }
    }
    let mut occupied = vec![false; spec.len()];
    for j in 0..ny {
        for i in 0..nx {
            let col = &mut crossings[j * nx + i];
            if col.is_empty() {
                continue;
            }
            col.sort_by(|a, b| a.0.total_cmp(&b.0));
            let mut winding = 0;
            let mut next = 0;
            for k in 0..nz {
                let zc = origin.z + (k as f64 + 0.5) * pitch;
                while next < col.len() && col[next].0 < zc {
                    winding += col[next].1;
                    next += 1;
                }
                occupied[spec.index(i, j, k)] = winding != 0;
            }
        }
    }
    VoxelGrid {
        spec: *spec,
        occupied,
    }
}

/// The edge function of (a → b) at p for a counter-clockwise triangle: `Some(weight ≥ 0)`
/// when p is on the inner side, with points exactly on the edge assigned by the top-left
/// rule (so of two triangles sharing the edge, exactly one owns them).
fn edge_covers(a: DVec2, b: DVec2, p: DVec2) -> Option<f64> {
    // Evaluate with the endpoints in a canonical order so that the two triangles sharing
    // this edge compute bit-identical magnitudes.
    let swapped = (a.x, a.y) > (b.x, b.y);
    let (lo, hi) = if swapped { (b, a) } else { (a, b) };
    let e = (hi - lo).perp_dot(p - lo);
    let e = if swapped { -e } else { e };
    if e > 0.0 {
        return Some(e);
    }
    if e < 0.0 {
        return None;
    }
    let d = b - a;
    let top_left = d.y < 0.0 || (d.y == 0.0 && d.x > 0.0);
    top_left.then_some(0.0)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{cuboid, icosphere};

    #[test]
    fn box_voxels_exact() {
        // A box with faces exactly on voxel centres' planes: tie rules decide, and the
        // count must still be right (faces between centres on one side, through on other).
        let m = cuboid(Vec3::new(0.1, 0.06, 0.04));
        let spec = VoxelGridSpec::covering(&m.aabb().expanded(0.01), 0.01).unwrap();
        let g = voxelize(&m, &spec);
        assert_eq!(g.count(), 10 * 6 * 4);
        assert!((g.volume_m3() - m.signed_volume()).abs() < 1e-9);
    }

    #[test]
    fn sphere_volume_converges() {
        let m = icosphere(0.05, 4);
        let spec = VoxelGridSpec::covering(&m.aabb(), 0.002).unwrap();
        let v = voxelize(&m, &spec).volume_m3();
        let exact = m.signed_volume();
        assert!((v - exact).abs() / exact < 0.01, "{v} vs {exact}");
        // Shifted off the grid's symmetry, still within 1 %.
        let shifted = m.transformed(
            glam::Mat3::from_rotation_x(0.3),
            Vec3::new(0.0013, 0.0007, 0.0),
        );
        let spec = VoxelGridSpec::covering(&shifted.aabb(), 0.002).unwrap();
        let v = voxelize(&shifted, &spec).volume_m3();
        assert!((v - exact).abs() / exact < 0.01, "{v} vs {exact}");
    }

    #[test]
    fn intersection_of_overlapping_boxes() {
        let a = cuboid(Vec3::splat(0.04));
        let b = a.transformed(glam::Mat3::IDENTITY, Vec3::new(0.02, 0.0, 0.0));
        let spec = VoxelGridSpec::covering_both(&a.aabb(), &b.aabb(), 0.005).unwrap();
        let (ga, gb) = (voxelize(&a, &spec), voxelize(&b, &spec));
        let iv = ga.intersection_count(&gb).unwrap() as f64 * spec.voxel_volume();
        assert!((iv - 0.02 * 0.04 * 0.04).abs() < 1e-9, "{iv}");
        let other = VoxelGridSpec::covering(&a.aabb(), 0.004).unwrap();
        assert!(ga.intersection_count(&voxelize(&a, &other)).is_err());
        assert!(VoxelGridSpec::covering(&a.aabb(), 0.0).is_err());
        assert!(VoxelGridSpec::covering(&a.aabb(), 1e-9).is_err());
    }
}
