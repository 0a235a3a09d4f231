//! Closed primitive meshes (boxes, spheres), for tests, examples and quick experiments.

use std::collections::HashMap;

use glam::Vec3;

use crate::mesh::Mesh;

/// An axis-aligned box centred at the origin with the given edge lengths; 8 vertices,
/// 12 outward-facing triangles.
pub fn cuboid(size: Vec3) -> Mesh {
    let h = size * 0.5;
    let vertices: Vec<Vec3> = (0..8)
        .map(|i| {
            Vec3::new(
                if i & 1 == 0 { -h.x } else { h.x },
                if i & 2 == 0 { -h.y } else { h.y },
                if i & 4 == 0 { -h.z } else { h.z },
            )
        })
        .collect();
    let faces = vec![
        [0, 2, 3],
        [0, 3, 1], // -z
        [4, 5, 7],
        [4, 7, 6], // +z
        [0, 1, 5],
        [0, 5, 4], // -y
        [2, 6, 7],
        [2, 7, 3], // +y
        [0, 4, 6],
        [0, 6, 2], // -x
        [1, 3, 7],
        [1, 7, 5], // +x
    ];
    Mesh::new(vertices, faces).expect("the box is a valid mesh")
}

/// An icosphere of the given radius centred at the origin: an icosahedron subdivided
/// `subdivisions` times, vertices pushed onto the sphere. `subdivisions = 0` is the
/// icosahedron (12 vertices, 20 faces); each level multiplies the face count by 4.
/// The result is convex, closed and outward-facing.
pub fn icosphere(radius: f32, subdivisions: u32) -> Mesh {
    let t = (1.0 + 5f32.sqrt()) / 2.0;
    let mut vertices: Vec<Vec3> = [
        [-1.0, t, 0.0],
        [1.0, t, 0.0],
        [-1.0, -t, 0.0],
        [1.0, -t, 0.0],
        [0.0, -1.0, t],
        [0.0, 1.0, t],
        [0.0, -1.0, -t],
        [0.0, 1.0, -t],
        [t, 0.0, -1.0],
        [t, 0.0, 1.0],
        [-t, 0.0, -1.0],
        [-t, 0.0, 1.0],
    ]
    .iter()
    .map(|p| Vec3::from_array(*p).normalize())
    .collect();
    let mut faces: Vec<[u32; 3]> = vec![
        [0, 11, 5],
        [0, 5, 1],
        [0, 1, 7],
        [0, 7, 10],
        [0, 10, 11],
        [1, 5, 9],
        [5, 11, 4],
        [11, 10, 2],
        [10, 7, 6],
        [7, 1, 8],
        [3, 9, 4],
        [3, 4, 2],
        [3, 2, 6],
        [3, 6, 8],
        [3, 8, 9],
        [4, 9, 5],
        [2, 4, 11],
        [6, 2, 10],
        [8, 6, 7],
        [9, 8, 1],
    ];
    for _ in 0..subdivisions {
        let mut midpoint: HashMap<(u32, u32), u32> = HashMap::new();
        let mut mid = |a: u32, b: u32, vertices: &mut Vec<Vec3>| -> u32 {
            let key = (a.min(b), a.max(b));
            *midpoint.entry(key).or_insert_with(|| {
                vertices.push(((vertices[a as usize] + vertices[b as usize]) * 0.5).normalize());
                (vertices.len() - 1) as u32
            })
        };
        let mut next = Vec::with_capacity(faces.len() * 4);
        for [a, b, c] in faces {
            let ab = mid(a, b, &mut vertices);
            let bc = mid(b, c, &mut vertices);
            let ca = mid(c, a, &mut vertices);
            next.extend_from_slice(&[[a, ab, ca], [b, bc, ab], [c, ca, bc], [ab, bc, ca]]);
        }
        faces = next;
    }
    let vertices = vertices.into_iter().map(|v| v * radius).collect();
    Mesh::new(vertices, faces).expect("the icosphere is a valid mesh")
}

/// A UV ellipsoid centred at the origin with semi-axes `radii`: `segments` around z and
/// `rings` latitude bands (poles are single vertices). It has
/// `segments · (rings − 1) + 2` vertices and `2 · segments · (rings − 1)` faces; with
/// 36 × 33 that is 2,304 faces, the size of a hand mesh.
pub fn ellipsoid(radii: Vec3, segments: u32, rings: u32) -> Mesh {
    let (segments, rings) = (segments.max(3), rings.max(2));
    let mut vertices = vec![Vec3::new(0.0, 0.0, radii.z)];
    for r in 1..rings {
        let theta = std::f32::consts::PI * r as f32 / rings as f32;
        for s in 0..segments {
            let phi = std::f32::consts::TAU * s as f32 / segments as f32;
            let unit = Vec3::new(
                theta.sin() * phi.cos(),
                theta.sin() * phi.sin(),
                theta.cos(),
            );
            vertices.push(unit * radii);
        }
    }
    vertices.push(Vec3::new(0.0, 0.0, -radii.z));
    let south = vertices.len() as u32 - 1;
    let ring = |r: u32, s: u32| 1 + (r - 1) * segments + s % segments;
    let mut faces = Vec::new();
    for s in 0..segments {
        faces.push([0, ring(1, s), ring(1, s + 1)]);
        faces.push([south, ring(rings - 1, s + 1), ring(rings - 1, s)]);
    }
    for r in 1..rings - 1 {
        for s in 0..segments {
            let (a, b, c, d) = (
                ring(r, s),
                ring(r, s + 1),
                ring(r + 1, s),
                ring(r + 1, s + 1),
            );
            faces.push([a, c, d]);
            faces.push([a, d, b]);
        }
    }
    Mesh::new(vertices, faces).expect("the ellipsoid is a valid mesh")
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn icosphere_counts_and_orientation() {
        for s in 0..4 {
            let m = icosphere(0.05, s);
            assert_eq!(m.num_faces(), 20 * 4usize.pow(s));
            assert_eq!(m.num_vertices(), 10 * 4usize.pow(s) + 2);
            assert!(m.signed_volume() > 0.0);
            // Volume approaches the sphere's from below as it is refined.
            let sphere = 4.0 / 3.0 * std::f64::consts::PI * 0.05f64.powi(3);
            assert!(m.signed_volume() < sphere);
        }
        let fine = icosphere(1.0, 5).signed_volume();
        assert!((fine - 4.0 / 3.0 * std::f64::consts::PI).abs() < 5e-3);
    }

    #[test]
    fn ellipsoid_is_closed_and_outward() {
        let m = ellipsoid(Vec3::new(0.09, 0.04, 0.02), 36, 33);
        assert_eq!(m.num_faces(), 2304);
        let r = crate::MeshReport::of(&m);
        assert!(r.watertight && r.manifold && r.winding_consistent && r.genus == Some(0));
        let exact = 4.0 / 3.0 * std::f64::consts::PI * 0.09 * 0.04 * 0.02;
        let v = m.signed_volume();
        assert!(v > 0.97 * exact && v < exact, "{v} vs {exact}");
    }

    #[test]
    fn cuboid_is_outward() {
        let m = cuboid(Vec3::new(1.0, 2.0, 3.0));
        assert!((m.signed_volume() - 6.0).abs() < 1e-9);
        for f in 0..m.num_faces() {
            let [a, b, c] = m.triangle(f);
            let centroid = (a + b + c) / 3.0;
            assert!(m.face_normal(f).unwrap().dot(centroid) > 0.0, "face {f}");
        }
    }
}
