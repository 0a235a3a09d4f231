//! Inside tests near edges and vertices, against analytic answers (convex polyhedra:
//! inside iff every face plane has the point behind it) and against the exact winding
//! number on real scans.

use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toch_geom::{Mesh, MeshBvh, clean, read_mesh, sample_surface, shapes, winding_number};

/// Signed distance to the nearest face plane of a convex outward mesh: > 0 outside.
fn convex_plane_distance(m: &Mesh, p: Vec3) -> f64 {
    (0..m.num_faces())
        .map(|f| {
            let [a, _, _] = m.triangle(f);
            let n = m.face_normal(f).unwrap().as_dvec3();
            n.dot((p - a).as_dvec3())
        })
        .fold(f64::NEG_INFINITY, f64::max)
}

fn random_unit(rng: &mut ChaCha8Rng) -> Vec3 {
    loop {
        let v = Vec3::new(rng.random(), rng.random(), rng.random()) * 2.0 - 1.0;
        if v.length_squared() > 0.01 && v.length_squared() <= 1.0 {
            return v.normalize();
        }
    }
}

/// Points within `delta` of the edges and vertices of `m`; checks every decisive one.
fn check_near_features(m: &Mesh, delta: f32, seed: u64) -> usize {
    let bvh = MeshBvh::new(m).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut checked = 0;
    for f in 0..m.num_faces() {
        let tri = m.triangle(f);
        for k in 0..3 {
            let (a, b) = (tri[k], tri[(k + 1) % 3]);
            for s in [0.0, 0.5, rng.random::<f32>()] {
                let on_edge = a + (b - a) * s; // s = 0 is a vertex
                for _ in 0..4 {
                    let p = on_edge + random_unit(&mut rng) * delta * rng.random::<f32>();
                    let truth = convex_plane_distance(m, p);
                    // Closer than a few f32 ulps of the coordinates, the point itself is
                    // uncertain: f32 geometry cannot decide (at 0.2 m that is ~1e-7 m).
                    let ulps = 4.0 * f32::EPSILON as f64 * p.abs().max_element() as f64;
                    if truth.abs() < ulps {
                        continue;
                    }
                    assert_eq!(
                        bvh.contains(p),
                        truth < 0.0,
                        "p = {p:?}, plane distance {truth:e} (delta {delta})"
                    );
                    let sd = bvh.signed_distance(p);
                    assert_eq!(sd < 0.0, truth < 0.0);
                    checked += 1;
                }
            }
        }
    }
    checked
}

#[test]
fn box_near_edges_and_vertices() {
    let cube = shapes::cuboid(Vec3::new(0.05, 0.03, 0.08));
    for (delta, seed) in [(1e-6, 1), (1e-5, 2), (1e-3, 3)] {
        assert!(check_near_features(&cube, delta, seed) > 300);
    }
    // A rotated, translated box: nothing axis-aligned left to be lucky with.
    let rot = glam::Mat3::from_euler(glam::EulerRot::XYZ, 0.3, -0.7, 1.1);
    let moved = cube.transformed(rot, Vec3::new(0.2, -0.1, 0.05));
    assert!(check_near_features(&moved, 1e-6, 4) > 150);
    assert!(check_near_features(&moved, 1e-5, 5) > 300);
}

#[test]
fn icosphere_near_edges_and_vertices() {
    for sub in [0, 2] {
        let ball = shapes::icosphere(0.05, sub);
        for (delta, seed) in [(1e-6, 5), (2e-5, 6)] {
            assert!(check_near_features(&ball, delta, seed) > 200);
        }
    }
}

/// On a real scan (non-convex, 16k faces): points 1 µm – 1 mm from the surface, compared
/// with the exact winding number.
#[test]
fn scans_agree_with_the_winding_number() {
    let root = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/objects");
    for name in ["024_bowl", "077_rubiks_cube", "031_spoon"] {
        let (m, _) = clean(&read_mesh(root.join(format!("{name}.ply"))).unwrap()).unwrap();
        let bvh = MeshBvh::new(&m).unwrap();
        let s = sample_surface(&m, 150, 11).unwrap();
        let mut rng = ChaCha8Rng::seed_from_u64(12);
        let mut n = 0;
        for (p, nrm) in s.points.iter().zip(&s.normals) {
            for scale in [1e-6f32, 1e-5, 1e-4, 1e-3] {
                let q =
                    *p + (random_unit(&mut rng) * 0.5 + *nrm * rng.random_range(-1.0..1.0)) * scale;
                let w = winding_number(&m, q);
                if (w - 0.5).abs() < 0.25 {
                    continue; // only on a defect of the scan
                }
                assert_eq!(bvh.contains(q), w > 0.5, "{name}: {q:?}, winding {w}");
                n += 1;
            }
        }
        assert!(n > 550, "{name}: {n}");
    }
}
