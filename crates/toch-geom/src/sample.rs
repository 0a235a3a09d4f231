//! Area-weighted surface sampling with face normals.

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::error::{GeomError, Result};
use crate::mesh::Mesh;

/// Points sampled on a mesh surface, with the unit normal of the face each lies on.
#[derive(Debug, Clone, PartialEq)]
pub struct SurfaceSamples {
    /// Sample positions, metres.
    pub points: Vec<Vec3>,
    /// Unit face normals at the samples (outward for an outward-oriented mesh).
    pub normals: Vec<Vec3>,
    /// The face each sample lies on.
    pub faces: Vec<u32>,
    /// Barycentric coordinates of each sample in its face (sum to 1).
    pub barycentric: Vec<[f32; 3]>,
}

/// Samples `n` points uniformly by area on `mesh`'s surface.
///
/// Deterministic: the same mesh, `n` and `seed` give bit-identical samples on every
/// platform and thread count (a ChaCha8 stream, sequential draws, f64 cumulative areas).
/// Zero-area faces are never chosen, so every normal is well defined.
pub fn sample_surface(mesh: &Mesh, n: usize, seed: u64) -> Result<SurfaceSamples> {
    let mut cumulative = Vec::with_capacity(mesh.num_faces());
    let mut total = 0.0f64;
    for f in 0..mesh.num_faces() {
        total += mesh.face_area(f);
        cumulative.push(total);
    }
    if total <= 0.0 || !total.is_finite() {
        return Err(GeomError::InvalidMesh(
            "cannot sample a surface of zero area".into(),
        ));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut out = SurfaceSamples {
        points: Vec::with_capacity(n),
        normals: Vec::with_capacity(n),
        faces: Vec::with_capacity(n),
        barycentric: Vec::with_capacity(n),
    };
    for _ in 0..n {
        let target = rng.random::<f64>() * total;
        // First face whose cumulative area exceeds the target; zero-area faces share the
        // previous cumulative value, so they can never be the first to exceed it.
        let mut f = cumulative.partition_point(|&c| c <= target);
        if f >= cumulative.len() {
            f = cumulative.len() - 1;
            while mesh.face_area(f) == 0.0 {
                f -= 1;
            }
        }
        let (r1, r2) = (rng.random::<f64>(), rng.random::<f64>());
        let s = r1.sqrt();
        let bary = [1.0 - s, s * (1.0 - r2), s * r2];
        let [a, b, c] = mesh.triangle_f64(f);
        let p = a * bary[0] + b * bary[1] + c * bary[2];
        out.points.push(p.as_vec3());
        out.normals.push(
            mesh.face_normal(f)
                .expect("zero-area faces are never sampled"),
        );
        out.faces.push(f as u32);
        out.barycentric
            .push([bary[0] as f32, bary[1] as f32, bary[2] as f32]);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::shapes::cuboid;

    #[test]
    fn deterministic_and_area_weighted() {
        // A 1 x 1 x 4 box: the four long sides hold 16 of its 18 m².
        let m = cuboid(Vec3::new(1.0, 1.0, 4.0));
        let a = sample_surface(&m, 20_000, 7).unwrap();
        let b = sample_surface(&m, 20_000, 7).unwrap();
        assert_eq!(a, b);
        assert_ne!(a.points, sample_surface(&m, 20_000, 8).unwrap().points);
        let on_caps = a.normals.iter().filter(|n| n.z.abs() > 0.5).count() as f64;
        let frac = on_caps / 20_000.0;
        // expected 2/18 = 0.111; binomial sd ~ 0.0022
        assert!((frac - 2.0 / 18.0).abs() < 0.01, "{frac}");
        for ((p, n), f) in a.points.iter().zip(&a.normals).zip(&a.faces) {
            // every point lies on its face's plane, inside the box
            let [v0, ..] = m.triangle(*f as usize);
            assert!((*p - v0).dot(*n).abs() < 1e-6);
            assert!(p.abs().cmple(Vec3::new(0.5, 0.5, 2.0) + 1e-6).all());
        }
    }

    #[test]
    fn zero_area_faces_are_never_sampled() {
        let v = vec![Vec3::ZERO, Vec3::X, Vec3::Y, Vec3::new(2.0, 0.0, 0.0)];
        // face 1 is degenerate (collinear points)
        let m = Mesh::new(v, vec![[0, 1, 2], [0, 1, 3]]).unwrap();
        let s = sample_surface(&m, 1000, 1).unwrap();
        assert!(s.faces.iter().all(|&f| f == 0));
        let flat = Mesh::new(
            vec![Vec3::ZERO, Vec3::X, Vec3::new(2.0, 0.0, 0.0)],
            vec![[0, 1, 2]],
        )
        .unwrap();
        assert!(sample_surface(&flat, 10, 1).is_err());
    }
}
