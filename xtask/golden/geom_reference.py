#!/usr/bin/env python3
"""Independent reference values for toch-geom's golden tests, computed with trimesh.

One-off script; its output is committed as fixtures/golden/geom/reference.json and read by
crates/toch-geom/tests/golden.rs. Re-run only when the fixtures change:

    pip install trimesh==4.5.3 rtree==1.4.1 numpy scipy
    python3 xtask/golden/geom_reference.py

Nothing here calls toch-geom. The cleaning procedure is re-implemented in numpy from its
specification (merge bit-identical vertices, drop faces with a repeated vertex, drop every
copy of a duplicated face, drop unused vertices); measures, inside tests and ray casts are
trimesh's; closest points are an exhaustive float64 search (closest.py; see
closest_on_triangles for why).
"""
import json
import pathlib

import numpy as np
import trimesh

from closest import closest_on_triangles

ROOT = pathlib.Path(__file__).resolve().parents[2]
OBJECTS = ROOT / "fixtures" / "objects"
OUT = ROOT / "fixtures" / "golden" / "geom" / "reference.json"
QUERY_OBJECTS = ["011_banana", "024_bowl", "006_mustard_bottle", "077_rubiks_cube"]


def clean(v, f):
    # 1. merge bit-identical positions (first occurrence wins; +0/-0 equal)
    v = v.astype(np.float32)
    key = v.copy()
    key[key == 0] = 0  # canonical zero
    _, first, inverse = np.unique(key.view(np.uint32).reshape(-1, 3), axis=0,
                                  return_index=True, return_inverse=True)
    remap = first[inverse.reshape(-1)]
    f = remap[f]
    # 2. faces with a repeated vertex
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 0] != f[:, 2])]
    # 3. every copy of a face whose vertex set repeats
    s = np.sort(f, axis=1)
    _, inv, counts = np.unique(s, axis=0, return_inverse=True, return_counts=True)
    f = f[counts[inv.reshape(-1)] == 1]
    # 4. unused vertices, original order kept
    used = np.zeros(len(v), bool)
    used[f.reshape(-1)] = True
    new = np.cumsum(used) - 1
    return v[used], new[f]


def brute_closest(m, points):
    tris = m.triangles
    dist = np.empty(len(points))
    tri = np.empty(len(points), np.int64)
    for i, p in enumerate(points):
        d = np.linalg.norm(closest_on_triangles(tris, p) - p, axis=1)
        tri[i] = int(d.argmin())
        dist[i] = float(d[tri[i]])
    # Sanity check against trimesh's own (slightly inexact) answer.
    _, d_tm, _ = trimesh.proximity.closest_point(m, points)
    gap = d_tm - dist
    print(f"  closest: trimesh is farther by up to {gap.max():.2e} m (never nearer: {gap.min():.1e})")
    assert gap.min() > -1e-12
    return dist, tri


def load(name):
    m = trimesh.load(OBJECTS / f"{name}.ply", process=False)
    return np.asarray(m.vertices, np.float32), np.asarray(m.faces, np.int64)


def summary(name):
    v_raw, f_raw = load(name)
    v, f = clean(v_raw, f_raw)
    m = trimesh.Trimesh(v.astype(np.float64), f, process=False)
    raw = trimesh.Trimesh(v_raw.astype(np.float64), f_raw, process=False)
    return {
        "name": name,
        "raw_vertices": int(len(v_raw)),
        "raw_faces": int(len(f_raw)),
        "raw_watertight": bool(raw.is_watertight),
        "vertices": int(len(v)),
        "faces": int(len(f)),
        "watertight": bool(m.is_watertight),
        "winding_consistent": bool(m.is_winding_consistent),
        "euler": int(m.euler_number),
        "area_m2": float(m.area),
        "volume_m3": float(m.volume),
        "bbox_min": m.bounds[0].tolist(),
        "bbox_max": m.bounds[1].tolist(),
    }


def queries(name, rng):
    v, f = clean(*load(name))
    m = trimesh.Trimesh(v.astype(np.float64), f, process=False)
    lo, hi = m.bounds
    uniform = rng.uniform(lo - 0.01, hi + 0.01, size=(200, 3))
    pts, fid = trimesh.sample.sample_surface(m, 200, seed=int(rng.integers(1 << 31)))
    off = rng.uniform(0.0005, 0.003, size=200) * rng.choice([-1.0, 1.0], size=200)
    near = pts + m.face_normals[fid] * off[:, None]
    points = np.vstack([uniform, near]).astype(np.float32).astype(np.float64)
    contains = m.contains(points)
    # Exhaustive exact closest point over every triangle (see closest_on_triangles).
    distance, triangle = brute_closest(m, points)

    # Rays: from just outside the surface inwards along -normal (they cross the object),
    # and from the query points in random directions.
    spts, sfid = trimesh.sample.sample_surface(m, 150, seed=int(rng.integers(1 << 31)))
    o1 = spts + m.face_normals[sfid] * 1e-4
    d1 = -m.face_normals[sfid]
    o2 = points[:150]
    d2 = rng.normal(size=(150, 3))
    d2 /= np.linalg.norm(d2, axis=1, keepdims=True)
    origins = np.vstack([o1, o2]).astype(np.float32).astype(np.float64)
    dirs = np.vstack([d1, d2]).astype(np.float32).astype(np.float64)
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    tri, ray, loc = m.ray.intersects_id(origins, dirs, multiple_hits=True, return_locations=True)
    hit_dist = np.full(len(origins), np.inf)
    hit_tri = np.full(len(origins), -1)
    for t, r, p in zip(tri, ray, loc):
        d = float(np.dot(p - origins[r], dirs[r]))
        if d >= 0 and d < hit_dist[r]:
            hit_dist[r], hit_tri[r] = d, t
    return {
        "name": name,
        "points": points.tolist(),
        "contains": contains.tolist(),
        "closest_distance": distance.tolist(),
        "closest_triangle": triangle.tolist(),
        "ray_origins": origins.tolist(),
        "ray_dirs": dirs.tolist(),
        "ray_hit": [bool(np.isfinite(d)) for d in hit_dist],
        "ray_distance": [float(d) if np.isfinite(d) else None for d in hit_dist],
        "ray_triangle": [int(t) for t in hit_tri],
    }


def main():
    names = sorted(p.stem for p in OBJECTS.glob("*.ply"))
    rng = np.random.default_rng(20221023)
    out = {
        "generator": "xtask/golden/geom_reference.py",
        "trimesh": trimesh.__version__,
        "numpy": np.__version__,
        "meshes": [summary(n) for n in names],
        "queries": [queries(n, rng) for n in QUERY_OBJECTS],
    }
    OUT.parent.mkdir(parents=True, exist_ok=True)
    OUT.write_text(json.dumps(out, separators=(",", ":")))
    print(f"wrote {OUT} ({OUT.stat().st_size} bytes)")
    for s in out["meshes"]:
        print(s["name"], s["vertices"], s["faces"], s["watertight"], s["euler"],
              round(s["volume_m3"] * 1e6, 2))


if __name__ == "__main__":
    main()
