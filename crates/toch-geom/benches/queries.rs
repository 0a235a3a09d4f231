//! Spatial-query throughput, single-threaded: `cargo bench -p toch-geom`.
//!
//! Meshes: a YCB scan (006_mustard_bottle, 16,380 triangles after cleaning) and a
//! hand-sized closed mesh (an ellipsoid of 2,304 triangles, 9 × 4 × 2 cm semi-axes, a
//! stand-in for the hand until `toch-mano` provides the built-in one). Every query set
//! is generated once, outside the timed loop, with a fixed seed.

use std::hint::black_box;
use std::path::Path;

use criterion::{Criterion, Throughput, criterion_group, criterion_main};
use glam::Vec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toch_geom::{Mesh, MeshBvh, clean, read_mesh, sample_surface, shapes};

const N: usize = 20_000;

fn ycb() -> Mesh {
    let p =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/objects/006_mustard_bottle.ply");
    clean(&read_mesh(p).unwrap()).unwrap().0
}

fn hand_proxy() -> Mesh {
    shapes::ellipsoid(Vec3::new(0.09, 0.04, 0.02), 36, 33)
}

fn unit(rng: &mut ChaCha8Rng) -> Vec3 {
    loop {
        let v = Vec3::new(rng.random(), rng.random(), rng.random()) * 2.0 - 1.0;
        if (0.01..=1.0).contains(&v.length_squared()) {
            return v.normalize();
        }
    }
}

/// Query sets on a mesh: surface points with normals, near-surface points (±3 mm), and
/// random points in the bounding box grown by 2 cm.
struct Queries {
    surface: Vec<(Vec3, Vec3)>,
    near: Vec<Vec3>,
    boxed: Vec<(Vec3, Vec3)>,
}

fn queries(m: &Mesh, seed: u64) -> Queries {
    let s = sample_surface(m, N, seed).unwrap();
    let mut rng = ChaCha8Rng::seed_from_u64(seed + 1);
    let near = s
        .points
        .iter()
        .zip(&s.normals)
        .map(|(p, n)| *p + *n * rng.random_range(-0.003..0.003))
        .collect();
    let b = m.aabb().expanded(0.02);
    let boxed = (0..N)
        .map(|_| {
            let t = Vec3::new(rng.random(), rng.random(), rng.random());
            (b.min + (b.max - b.min) * t, unit(&mut rng))
        })
        .collect();
    Queries {
        surface: s.points.into_iter().zip(s.normals).collect(),
        near,
        boxed,
    }
}

fn bench_mesh(c: &mut Criterion, label: &str, mesh: &Mesh) {
    let bvh = MeshBvh::new(mesh).unwrap();
    let q = queries(mesh, 7);
    let mut g = c.benchmark_group(format!("{label}_{}tris", mesh.num_faces()));
    g.throughput(Throughput::Elements(N as u64));
    // TOCH's object self-check: from just off the surface along the normal, 10 cm max
    // (mostly misses on convex parts).
    g.bench_function("ray_outward_10cm", |b| {
        b.iter(|| {
            let mut hits = 0usize;
            for (p, n) in &q.surface {
                hits += bvh.ray_cast(*p + *n * 1e-4, *n, 0.1).is_some() as usize;
            }
            black_box(hits)
        })
    });
    // Rays that cross the mesh: from just outside, inwards along −normal.
    g.bench_function("ray_inward_through", |b| {
        b.iter(|| {
            let mut acc = 0.0f32;
            for (p, n) in &q.surface {
                if let Some(h) = bvh.ray_cast(*p + *n * 1e-4, -*n, f32::MAX) {
                    acc += h.distance;
                }
            }
            black_box(acc)
        })
    });
    // The same rays through parry3d's own TriMesh ray cast, for comparison.
    let parry =
        parry3d::shape::TriMesh::new(mesh.vertices().to_vec(), mesh.faces().to_vec()).unwrap();
    g.bench_function("ray_inward_through_parry3d", |b| {
        use parry3d::query::{Ray, RayCast};
        b.iter(|| {
            let mut acc = 0.0f32;
            for (p, n) in &q.surface {
                let ray = Ray::new(*p + *n * 1e-4, -*n);
                if let Some(h) = parry.cast_local_ray_and_get_normal(&ray, f32::MAX, false) {
                    acc += h.time_of_impact;
                }
            }
            black_box(acc)
        })
    });
    // Occlusion form: any hit within 2 cm (TOCH's object check against p1).
    g.bench_function("ray_any_hit_2cm", |b| {
        b.iter(|| {
            let mut hits = 0usize;
            for (p, n) in &q.surface {
                hits += bvh.ray_hits_within(*p + *n * 1e-4, -*n, 0.02) as usize;
            }
            black_box(hits)
        })
    });
    g.bench_function("ray_random_in_box", |b| {
        b.iter(|| {
            let mut hits = 0usize;
            for (o, d) in &q.boxed {
                hits += bvh.ray_cast(*o, *d, f32::MAX).is_some() as usize;
            }
            black_box(hits)
        })
    });
    g.bench_function("inside_near_surface", |b| {
        b.iter(|| black_box(q.near.iter().filter(|p| bvh.contains(**p)).count()))
    });
    g.bench_function("inside_random_in_box", |b| {
        b.iter(|| black_box(q.boxed.iter().filter(|(p, _)| bvh.contains(*p)).count()))
    });
    g.bench_function("closest_point_near_surface", |b| {
        b.iter(|| {
            let mut acc = 0.0f32;
            for p in &q.near {
                acc += bvh.closest_point(*p).map_or(0.0, |c| c.distance);
            }
            black_box(acc)
        })
    });
    g.finish();
}

fn bench_refit(c: &mut Criterion) {
    let hand = hand_proxy();
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    // A "next frame": every vertex moved by up to 2 mm.
    let moved: Vec<Vec3> = hand
        .vertices()
        .iter()
        .map(|v| *v + unit(&mut rng) * 0.002 * rng.random::<f32>())
        .collect();
    let mut g = c.benchmark_group(format!("hand_proxy_{}tris", hand.num_faces()));
    g.bench_function("build", |b| {
        b.iter(|| black_box(MeshBvh::new(&hand).unwrap()))
    });
    let mut bvh = MeshBvh::new(&hand).unwrap();
    let mut flip = false;
    g.bench_function("refit", |b| {
        b.iter(|| {
            flip = !flip;
            let v = if flip { &moved[..] } else { hand.vertices() };
            bvh.update_vertices(v).unwrap();
        })
    });
    // The parry3d part of the refit alone (its TriMesh refits its BVH and recomputes the
    // pseudo-normals the inside test needs), to show where the refit time goes.
    let mut parry = parry3d::shape::TriMesh::with_flags(
        hand.vertices().to_vec(),
        hand.faces().to_vec(),
        parry3d::shape::TriMeshFlags::ORIENTED,
    )
    .unwrap();
    g.bench_function("refit_parry3d_trimesh_part", |b| {
        b.iter(|| {
            flip = !flip;
            let v = if flip { &moved[..] } else { hand.vertices() };
            parry.set_vertices(v);
        })
    });
    g.finish();
}

fn all(c: &mut Criterion) {
    bench_mesh(c, "ycb_mustard", &ycb());
    bench_mesh(c, "hand_proxy", &hand_proxy());
    bench_refit(c);
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20).measurement_time(std::time::Duration::from_secs(3));
    targets = all
}
criterion_main!(benches);
