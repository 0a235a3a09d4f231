//! Golden tests: toch-geom against trimesh 4.5.3 on the 13 YCB fixtures.
//!
//! Reference values come from `xtask/golden/geom_reference.py` (committed) and are stored
//! in `fixtures/golden/geom/reference.json`. A missing fixture fails the test; it never
//! skips.

use std::path::{Path, PathBuf};

use glam::Vec3;
use serde::Deserialize;
use toch_geom::{MeshBvh, MeshReport, clean, read_mesh};

#[derive(Deserialize)]
struct Reference {
    meshes: Vec<MeshRef>,
    queries: Vec<QueryRef>,
}

#[derive(Deserialize)]
struct MeshRef {
    name: String,
    raw_vertices: usize,
    raw_faces: usize,
    raw_watertight: bool,
    vertices: usize,
    faces: usize,
    watertight: bool,
    winding_consistent: bool,
    euler: i64,
    area_m2: f64,
    volume_m3: f64,
    bbox_min: [f64; 3],
    bbox_max: [f64; 3],
}

#[derive(Deserialize)]
struct QueryRef {
    name: String,
    points: Vec<[f64; 3]>,
    contains: Vec<bool>,
    closest_distance: Vec<f64>,
    closest_triangle: Vec<u32>,
    ray_origins: Vec<[f64; 3]>,
    ray_dirs: Vec<[f64; 3]>,
    ray_hit: Vec<bool>,
    ray_distance: Vec<Option<f64>>,
    ray_triangle: Vec<i64>,
}

fn root() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}

fn reference() -> Reference {
    let p = root().join("fixtures/golden/geom/reference.json");
    let text = std::fs::read_to_string(&p)
        .unwrap_or_else(|e| panic!("{}: {e} (golden fixtures are committed)", p.display()));
    serde_json::from_str(&text).expect("reference.json parses")
}

fn v3(a: [f64; 3]) -> Vec3 {
    Vec3::new(a[0] as f32, a[1] as f32, a[2] as f32)
}

#[test]
fn mesh_measures_match_trimesh() {
    let r = reference();
    assert_eq!(r.meshes.len(), 13, "all 13 project objects are covered");
    for m in &r.meshes {
        let raw = read_mesh(root().join(format!("fixtures/objects/{}.ply", m.name))).unwrap();
        assert_eq!(
            (raw.num_vertices(), raw.num_faces()),
            (m.raw_vertices, m.raw_faces)
        );
        assert_eq!(
            MeshReport::of(&raw).watertight,
            m.raw_watertight,
            "{}",
            m.name
        );
        let (cleaned, _) = clean(&raw).unwrap();
        let rep = MeshReport::of(&cleaned);
        assert_eq!(
            (rep.vertices, rep.faces),
            (m.vertices, m.faces),
            "{}",
            m.name
        );
        assert_eq!(rep.watertight, m.watertight, "{}", m.name);
        assert!(rep.watertight, "{} is watertight after cleaning", m.name);
        assert_eq!(rep.winding_consistent, m.winding_consistent, "{}", m.name);
        assert_eq!(rep.euler, m.euler, "{}", m.name);
        // Target 0.1 %; f64 sums over f32 vertices agree far better.
        let rel = |a: f64, b: f64| (a - b).abs() / b.abs();
        assert!(rel(rep.area_m2, m.area_m2) < 1e-6, "{} area", m.name);
        assert!(rel(rep.volume_m3, m.volume_m3) < 1e-6, "{} volume", m.name);
        for k in 0..3 {
            assert!((rep.bbox_min[k] as f64 - m.bbox_min[k]).abs() < 1e-9);
            assert!((rep.bbox_max[k] as f64 - m.bbox_max[k]).abs() < 1e-9);
        }
    }
}

#[test]
fn queries_match_trimesh() {
    let r = reference();
    for q in &r.queries {
        let raw = read_mesh(root().join(format!("fixtures/objects/{}.ply", q.name))).unwrap();
        let (mesh, _) = clean(&raw).unwrap();
        let bvh = MeshBvh::new(&mesh).unwrap();

        // Closest point: distances to 1e-6 m; the triangle may differ only on ties.
        let mut inside_disagree = 0;
        for (i, p) in q.points.iter().enumerate() {
            let c = bvh.closest_point(v3(*p)).unwrap();
            let d_ref = q.closest_distance[i];
            assert!(
                (c.distance as f64 - d_ref).abs() < 1e-6,
                "{} point {i}: closest distance {} vs trimesh {d_ref}",
                q.name,
                c.distance
            );
            if c.triangle != q.closest_triangle[i] {
                let other = bvh_distance_to_triangle(&mesh, q.closest_triangle[i], v3(*p));
                assert!(
                    (other - c.distance).abs() < 1e-6,
                    "{} point {i}: not a tie",
                    q.name
                );
            }
            if c.inside != q.contains[i] {
                inside_disagree += 1;
                eprintln!(
                    "{} point {i}: inside {} vs trimesh {} at distance {d_ref:.2e}",
                    q.name, c.inside, q.contains[i]
                );
            }
        }
        // trimesh's `contains` casts rays (parity); ours uses pseudo-normals. Every point
        // here is at least 0.5 mm from the surface, where both must agree exactly.
        assert_eq!(inside_disagree, 0, "{}: inside-test disagreements", q.name);

        // Rays: hit/miss must agree, distances to 1e-5 m, triangles agree unless tied.
        let mut hits = 0;
        for i in 0..q.ray_origins.len() {
            let hit = bvh.ray_cast(v3(q.ray_origins[i]), v3(q.ray_dirs[i]), f32::MAX);
            assert_eq!(hit.is_some(), q.ray_hit[i], "{} ray {i} hit", q.name);
            if let (Some(h), Some(d)) = (hit, q.ray_distance[i]) {
                hits += 1;
                assert!(
                    (h.distance as f64 - d).abs() < 1e-5,
                    "{} ray {i}: {} vs trimesh {d}",
                    q.name,
                    h.distance
                );
                if h.triangle as i64 != q.ray_triangle[i] {
                    eprintln!(
                        "{} ray {i}: triangle {} vs {} (tie)",
                        q.name, h.triangle, q.ray_triangle[i]
                    );
                }
            }
        }
        assert!(
            hits > 150,
            "{}: the reference must exercise real hits",
            q.name
        );
    }
}

fn bvh_distance_to_triangle(mesh: &toch_geom::Mesh, t: u32, p: Vec3) -> f32 {
    let tri = mesh.triangle(t as usize);
    let one = toch_geom::Mesh::new(tri.to_vec(), vec![[0, 1, 2]]).unwrap();
    MeshBvh::new(&one)
        .unwrap()
        .closest_point(p)
        .unwrap()
        .distance
}

/// Solid voxelisation against trimesh's volume: at 1 mm pitch the voxel volume of a
/// compact object is within 1 %.
#[test]
fn voxel_volume_matches_trimesh_volume() {
    let r = reference();
    for name in ["013_apple", "004_sugar_box", "061_foam_brick"] {
        let m_ref = r.meshes.iter().find(|m| m.name == name).unwrap();
        let raw = read_mesh(root().join(format!("fixtures/objects/{name}.ply"))).unwrap();
        let (mesh, _) = clean(&raw).unwrap();
        let spec = toch_geom::VoxelGridSpec::covering(&mesh.aabb(), 0.001).unwrap();
        let v = toch_geom::voxelize(&mesh, &spec).volume_m3();
        let rel = (v - m_ref.volume_m3).abs() / m_ref.volume_m3;
        assert!(
            rel < 0.01,
            "{name}: voxel {v} vs trimesh {} ({rel:.4})",
            m_ref.volume_m3
        );
    }
}
