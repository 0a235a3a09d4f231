//! Generalised winding number: the exact (slow, O(faces)) inside test that does not
//! depend on closest features or ray directions. Used as a reference and for meshes that
//! are not closed.

use glam::{DVec3, Vec3};

use crate::mesh::Mesh;

/// The generalised winding number of `mesh` at `p`: the sum of the signed solid angles
/// of its faces seen from `p`, divided by 4π (Van Oosterom & Strackee).
///
/// For a closed outward-oriented mesh it is 1 inside and 0 outside (k inside k nested
/// shells); for an open mesh it degrades gracefully towards ½ near holes. Costs O(faces)
/// per query, in f64.
pub fn winding_number(mesh: &Mesh, p: Vec3) -> f64 {
    let p = p.as_dvec3();
    let mut total = 0.0;
    for f in 0..mesh.num_faces() {
        let [a, b, c] = mesh.triangle_f64(f);
        total += solid_angle(a - p, b - p, c - p);
    }
    total / (4.0 * std::f64::consts::PI)
}

fn solid_angle(a: DVec3, b: DVec3, c: DVec3) -> f64 {
    let (la, lb, lc) = (a.length(), b.length(), c.length());
    let det = a.dot(b.cross(c));
    let denom = la * lb * lc + a.dot(b) * lc + b.dot(c) * la + c.dot(a) * lb;
    2.0 * det.atan2(denom)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::{cuboid, icosphere};

    #[test]
    fn inside_is_one_outside_is_zero() {
        let m = icosphere(1.0, 2);
        assert!((winding_number(&m, Vec3::ZERO) - 1.0).abs() < 1e-9);
        assert!(winding_number(&m, Vec3::new(0.0, 0.0, 2.0)).abs() < 1e-9);
        let c = cuboid(Vec3::ONE);
        assert!((winding_number(&c, Vec3::splat(0.49)) - 1.0).abs() < 1e-9);
        assert!((winding_number(&c.flipped(), Vec3::splat(0.1)) + 1.0).abs() < 1e-9);
    }
}
