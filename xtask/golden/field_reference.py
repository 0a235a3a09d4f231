#!/usr/bin/env python3
"""Golden data for toch-field: TOCH fields computed independently with trimesh 4.5.3,
exactly as the official `compute_hand_obj_corr.py` does (trimesh `contains`, first-hit ray
casts, the object self-occlusion ray from p + 1e-4 r, squared distances compared).

Inputs: the built-in hand (fixtures/hand/builtin_right.npz, rest pose, rigidly placed in
contact) against two cleaned fixture objects: 013_apple (convex) and 024_bowl (concave, so
that the object occludes itself). One-off; the output fixtures/golden/field/<object>.npz
holds the inputs (points, normals, hand vertices per frame) and the reference c, d, y.
    python3 xtask/golden/field_reference.py
"""
import pathlib
import sys

import numpy as np
import trimesh

ROOT = pathlib.Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT / "xtask" / "golden"))
from geom_reference import clean, load  # noqa: E402  (same numpy cleaning)

OUT = ROOT / "fixtures" / "golden" / "field"
OUT.mkdir(parents=True, exist_ok=True)
hand = np.load(ROOT / "fixtures" / "hand" / "builtin_right.npz")
V = hand["v_template"]
F = hand["f"].astype(np.int64)
J = hand["J"]
# Canonical space for non-MANO models (toch-field's documented rule).
lo, hi = V.min(0), V.max(0)
centre, scale = (lo + hi) / 2, 1.0 / (hi - lo).max()
canon = (V - centre) * scale
palm_c = (J[0] + J[1] + J[4] + J[7] + J[10]) / 5
L = (J[4] - J[0]) / np.linalg.norm(J[4] - J[0])
W = (J[1] - J[7]) / np.linalg.norm(J[1] - J[7])
N = np.cross(L, W)
N /= np.linalg.norm(N)


def rot_to(a, b):
    """Rotation taking unit a to unit b (Rodrigues)."""
    v = np.cross(a, b)
    c = float(np.dot(a, b))
    if np.linalg.norm(v) < 1e-12:
        return np.eye(3) if c > 0 else -np.eye(3) + 2 * np.outer(np.array([1.0, 0, 0]), [1.0, 0, 0])
    k = np.array([[0, -v[2], v[1]], [v[2], 0, -v[0]], [-v[1], v[0], 0]])
    return np.eye(3) + k + k @ k * (1 / (1 + c))


def axis_rot(axis, ang):
    axis = axis / np.linalg.norm(axis)
    k = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
    return np.eye(3) + np.sin(ang) * k + (1 - np.cos(ang)) * k @ k


def reference(name, frames, n_points, seed):
    v, f = clean(*load(name))
    obj = trimesh.Trimesh(v.astype(np.float64), f, process=False)
    rng = np.random.default_rng(seed)
    pts, fid = trimesh.sample.sample_surface(obj, n_points, seed=seed)
    pts = pts.astype(np.float32).astype(np.float64)
    nrm = obj.face_normals[fid].astype(np.float32).astype(np.float64)
    hands, C, D, Y = [], [], [], []
    for k in range(frames):
        q = pts[rng.integers(n_points)]
        m = nrm[rng.integers(n_points)]
        q, m = pts[k * 7 % n_points], nrm[k * 7 % n_points]
        R = axis_rot(m, rng.uniform(0, 2 * np.pi)) @ rot_to(N, -m)
        h = rng.uniform(0.004, 0.02)
        hv = (V - palm_c) @ R.T + q + m * h
        hv = hv.astype(np.float32).astype(np.float64)
        hands.append(hv)
        hm = trimesh.Trimesh(hv, F, process=False)
        inside = hm.contains(pts)
        dirs = np.where(inside[:, None], -nrm, nrm)
        tri, ray, loc = hm.ray.intersects_id(pts, dirs, multiple_hits=True, return_locations=True)
        best = np.full(n_points, np.inf)
        btri = np.full(n_points, -1)
        bloc = np.zeros((n_points, 3))
        for t, r, p in zip(tri, ray, loc):
            dd = float(np.dot(p - pts[r], dirs[r]))
            if 0 <= dd < best[r]:
                best[r], btri[r], bloc[r] = dd, t, p
        hit = np.isfinite(best)
        # Object self-occlusion, as the official code: from p + 1e-4 r, squared distances.
        oidx = np.where(hit)[0]
        o_org = pts[oidx] + 1e-4 * dirs[oidx]
        otri, oray, oloc = obj.ray.intersects_id(o_org, dirs[oidx], multiple_hits=True, return_locations=True)
        occl = np.zeros(n_points, bool)
        for r, p in zip(oray, oloc):
            i = oidx[r]
            if np.dot(p - o_org[r], dirs[i]) >= 0 and np.sum((p - pts[i]) ** 2) < np.sum((bloc[i] - pts[i]) ** 2):
                occl[i] = True
        c = hit & ~occl
        d = np.where(inside, -best, best)
        c &= ~(d > 0.1)
        d = np.where(c, d, 0.0)
        y = np.zeros((n_points, 3))
        for i in np.where(c)[0]:
            b = trimesh.triangles.points_to_barycentric(hv[F[btri[i]]][None], bloc[i][None], method="cross")[0]
            y[i] = b @ canon[F[btri[i]]]
        C.append(c)
        D.append(d)
        Y.append(y)
        print(f"{name} frame {k}: {c.sum()} correspondences, {int((c & (d < 0)).sum())} penetrating, "
              f"{int((hit & occl).sum())} occluded")
    np.savez_compressed(OUT / f"{name}.npz", points=pts, normals=nrm, hands=np.array(hands),
                        c=np.array(C), d=np.array(D), y=np.array(Y), trimesh=np.array(trimesh.__version__))


reference("013_apple", 4, 2000, 1)
reference("024_bowl", 4, 2000, 2)
