#!/usr/bin/env python3
"""A second hand model in MANO's pickle layout, derived from the built-in (MIT) hand.

It stands in for "a hand model the shipped checkpoint was not trained on": a different
topology (quadric decimation of the built-in right hand to ~790 vertices; not 778, so
that nothing mistakes it for official MANO), a different vertex order (a seeded
permutation), skinning weights and shape directions transferred from the nearest point
of the built-in surface, and a joint regressor re-solved on the new vertices so that the
rest joints stay those of the built-in hand.

Output, committed: fixtures/hand/remeshed_right.pkl, a Python-3 pickle (protocol 4)
of a dict with MANO's keys: v_template (V,3) f8, f (F,3) u4, shapedirs (V,3,10) f8,
posedirs (V,3,135) f8 (zeros: the built-in hand has no pose correctives),
J_regressor scipy.sparse.csc_matrix (16,V), J (16,3), weights (V,16), kintree_table
(2,16) i8, hands_components (45,45), hands_mean (45,), hands_coeffs (1,45),
bs_style 'lbs', bs_type 'lrotmin'; plus this project's extra keys fingertips (5,) i8,
name and licence (MANO-sized defaults do not apply to a 790-vertex model).

Run (deterministic; needs numpy, scipy and fast-simplification from PyPI):
    pip install numpy scipy fast-simplification==0.2.0
    python3 xtask/golden/remeshed_hand.py
"""
import pathlib
import pickle

import fast_simplification
import numpy as np
import scipy.sparse

from closest import closest_on_triangles

ROOT = pathlib.Path(__file__).resolve().parents[2]
SRC = ROOT / "fixtures" / "hand" / "builtin_right.npz"
OUT = ROOT / "fixtures" / "hand" / "remeshed_right.pkl"
TARGET_VERTICES = 790
SEED = 20261219

src = np.load(SRC)
v0 = src["v_template"].astype(np.float64)
f0 = src["f"].astype(np.int64)
shapedirs0 = src["shapedirs"].astype(np.float64)
weights0 = src["weights"].astype(np.float64)
joints = src["J"].astype(np.float64)
fingertips0 = src["fingertips"].astype(np.int64)

# ---------------------------------------------------------------- decimation
# A closed surface has F = 2V - 4 triangles.
target_faces = 2 * TARGET_VERTICES - 4
v1, f1 = fast_simplification.simplify(
    v0.astype(np.float32), f0.astype(np.int32), target_count=target_faces
)
v1 = v1.astype(np.float64)
f1 = f1.astype(np.int64)
# Drop unreferenced vertices, if any.
used = np.unique(f1)
remap = -np.ones(len(v1), dtype=np.int64)
remap[used] = np.arange(len(used))
v1, f1 = v1[used], remap[f1]
edges = np.sort(np.concatenate([f1[:, [0, 1]], f1[:, [1, 2]], f1[:, [2, 0]]]), axis=1)
_, counts = np.unique(edges, axis=0, return_counts=True)
euler = len(v1) - len(counts) + len(f1)
assert (counts == 2).all(), "decimation left a non-manifold or open edge"
assert euler == 2, f"Euler characteristic {euler}, not a sphere"
assert len(v1) != 778

# ---------------------------------------------------------------- a new vertex order
rng = np.random.default_rng(SEED)
perm = rng.permutation(len(v1))  # new vertex k is decimated vertex perm[k]
inv = np.empty_like(perm)
inv[perm] = np.arange(len(perm))
v = v1[perm]
f = inv[f1]
# Rotate each triangle's vertex list too (same orientation, different first corner).
shift = rng.integers(0, 3, size=len(f))
f = np.stack([np.roll(t, -s) for t, s in zip(f, shift)])


# ---------------------------------------------------------------- attribute transfer
def barycentric(q, a, b, c):
    """Barycentric coordinates of q, a point of triangle (a, b, c)."""
    v0, v1, v2 = b - a, c - a, q - a
    d00, d01, d11 = v0 @ v0, v0 @ v1, v1 @ v1
    d20, d21 = v2 @ v0, v2 @ v1
    den = d00 * d11 - d01 * d01
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    return np.array([1.0 - v - w, v, w])


tris = v0[f0]
weights = np.zeros((len(v), weights0.shape[1]))
shapedirs = np.zeros((len(v), 3, shapedirs0.shape[2]))
max_gap = 0.0
for k, p in enumerate(v):
    q = closest_on_triangles(tris, p)
    t = int(np.argmin(((q - p) ** 2).sum(1)))
    max_gap = max(max_gap, float(np.linalg.norm(q[t] - p)))
    ids, w = f0[t], barycentric(q[t], *v0[f0[t]])
    weights[k] = (w[:, None] * weights0[ids]).sum(0)
    shapedirs[k] = (w[:, None, None] * shapedirs0[ids]).sum(0)
weights = np.clip(weights, 0.0, None)
weights /= weights.sum(1, keepdims=True)
print(f"{len(v)} vertices, {len(f)} faces; vertices lie within {max_gap * 1e3:.2f} mm of the built-in surface")

# ---------------------------------------------------------------- joint regressor
# Per joint: affine least-norm weights over its 16 nearest vertices that reproduce the
# built-in rest joint exactly (the built-in hand's own construction).
rows, cols, vals = [], [], []
for j, x in enumerate(joints):
    near = np.argsort(((v - x) ** 2).sum(1))[:16]
    m = np.vstack([v[near].T, np.ones(16)])  # 4 x 16
    w = np.linalg.pinv(m) @ np.append(x, 1.0)
    assert np.abs(m @ w - np.append(x, 1.0)).max() < 1e-12
    rows += [j] * 16
    cols += list(near)
    vals += list(w)
j_regressor = scipy.sparse.csc_matrix((vals, (rows, cols)), shape=(len(joints), len(v)))

# Fingertips: the new vertices nearest the built-in fingertip vertices.
fingertips = np.array(
    [int(np.argmin(((v - v0[t]) ** 2).sum(1))) for t in fingertips0], dtype=np.int64
)

model = {
    "v_template": v,
    "f": f.astype(np.uint32),
    "shapedirs": shapedirs,
    "posedirs": np.zeros((len(v), 3, 135)),
    "J_regressor": j_regressor,
    "J": joints,
    "weights": weights,
    "kintree_table": src["kintree_table"].astype(np.int64),
    "hands_components": src["hands_components"].astype(np.float64),
    "hands_mean": src["hands_mean"].astype(np.float64),
    "hands_coeffs": np.zeros((1, 45)),
    "bs_style": "lbs",
    "bs_type": "lrotmin",
    "fingertips": fingertips,
    "name": "remeshed-right",
    "licence": (
        "Derived from the WebXR generic hand (@webxr-input-profiles/assets 1.0.20, "
        "MIT licence, Copyright (c) 2019 Amazon); see fixtures/hand/NOTICE."
    ),
}
OUT.write_bytes(pickle.dumps(model, protocol=4))
print(f"wrote {OUT.relative_to(ROOT)} ({OUT.stat().st_size} bytes)")
