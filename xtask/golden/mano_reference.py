#!/usr/bin/env python3
"""Golden data for toch-mano: a random model in MANO's exact file layouts, and the
outputs of smplx's MANO layer (the implementation users trust) on random parameters.

One-off script; outputs are committed under fixtures/golden/mano/:
  mano_py2.pkl  the official layout: Python-2 pickle protocol 2 (BINSTRING strings,
                GLOBAL opcodes), chumpy Ch + Select for shapedirs, scipy csc_matrix for
                J_regressor, __builtin__.set, memoised dtypes. Emitted byte by byte here
                (Python 3 cannot write Python-2 pickles), then read back with stub classes
                to prove the stream is what Python 2 would have written.
  mano_py3.pkl  a Python-3 re-pickle (protocol 4): plain ndarrays, real scipy csc_matrix
  mano.npz      an .npz conversion with a dense J_regressor
  expected.npz  parameters and smplx 0.1.28 (torch, float64) outputs
Run:  pip install torch smplx==0.1.28 scipy numpy ; python3 xtask/golden/mano_reference.py
The model's values are random (MANO itself is licensed and never used).
"""
import io
import pathlib
import pickle
import struct

import numpy as np
import scipy.sparse
import torch
import smplx

OUT = pathlib.Path(__file__).resolve().parents[2] / "fixtures" / "golden" / "mano"
OUT.mkdir(parents=True, exist_ok=True)
rng = np.random.default_rng(20221023)
V, J, S, SBASE = 778, 16, 10, 20
PARENTS = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]

# ---------------------------------------------------------------- a random MANO-shaped model
v_template = rng.uniform([-0.05, -0.02, -0.1], [0.05, 0.02, 0.1], size=(V, 3))
shapedirs_base = rng.normal(scale=0.005, size=(V, 3, SBASE))
shapedirs = shapedirs_base[:, :, :S].copy()
posedirs = rng.normal(scale=0.002, size=(V, 3, 9 * (J - 1)))
# Skinning: each vertex on 1-4 random joints.
weights = np.zeros((V, J))
for i in range(V):
    k = rng.integers(1, 5)
    js = rng.choice(J, size=k, replace=False)
    w = rng.uniform(0.1, 1.0, size=k)
    weights[i, js] = w / w.sum()
# Regressor: each joint a convex combination of 8 vertices.
jreg = np.zeros((J, V))
for j in range(J):
    vs = rng.choice(V, size=8, replace=False)
    w = rng.uniform(0.1, 1.0, size=8)
    jreg[j, vs] = w / w.sum()
kintree = np.array([[4294967295] + PARENTS[1:], list(range(J))], dtype=np.int64)
faces = rng.integers(0, V, size=(1538, 3)).astype(np.uint32)
q, _ = np.linalg.qr(rng.normal(size=(45, 45)))
hands_components = q.T.copy()  # rows are components
hands_mean = rng.normal(scale=0.2, size=45)
hands_coeffs = rng.normal(size=(20, 45))
J_template = jreg @ v_template


# ---------------------------------------------------------------- Python-2 protocol-2 emitter
class Py2Pickler:
    def __init__(self):
        self.out = bytearray(b"\x80\x02")
        self.n = 0
        self.globals = {}
        self.dtypes = {}

    def put(self):
        i = self.n
        self.n += 1
        self.out += (b"q" + bytes([i])) if i < 256 else (b"r" + struct.pack("<I", i))
        return i

    def get(self, i):
        self.out += (b"h" + bytes([i])) if i < 256 else (b"j" + struct.pack("<I", i))

    def string(self, s):
        s = s.encode("latin1") if isinstance(s, str) else s
        self.out += (b"U" + bytes([len(s)]) + s) if len(s) < 256 else (b"T" + struct.pack("<I", len(s)) + s)
        self.put()

    def int(self, v):
        if 0 <= v < 256:
            self.out += b"K" + bytes([v])
        elif 0 <= v < 65536:
            self.out += b"M" + struct.pack("<H", v)
        elif -(2**31) <= v < 2**31:
            self.out += b"J" + struct.pack("<i", v)
        else:
            b = int(v).to_bytes(9, "little", signed=True).rstrip(b"\x00")
            self.out += b"\x8a" + bytes([len(b)]) + b

    def none(self):
        self.out += b"N"

    def glob(self, module, name):
        key = (module, name)
        if key in self.globals:
            self.get(self.globals[key])
        else:
            self.out += b"c" + module.encode() + b"\n" + name.encode() + b"\n"
            self.globals[key] = self.put()

    def tuple(self, items):
        if not items:
            self.out += b")"
            return
        if len(items) <= 3:
            for it in items:
                self.value(it)
            self.out += bytes([0x84 + len(items)])
        else:
            self.out += b"("
            for it in items:
                self.value(it)
            self.out += b"t"
        self.put()

    def dtype(self, code):
        if code in self.dtypes:
            self.get(self.dtypes[code])
            return
        self.glob("numpy", "dtype")
        self.tuple([code, 0, 1])
        self.out += b"R"
        self.dtypes[code] = self.put()
        order = "|" if code in ("u1", "i1", "b1") else "<"
        self.tuple([3, order, None, None, None, -1, -1, 0])
        self.out += b"b"

    def ndarray(self, a):
        a = np.ascontiguousarray(a)
        code = a.dtype.str[1:]
        self.glob("numpy.core.multiarray", "_reconstruct")
        self.glob("numpy", "ndarray")
        self.tuple([0])
        self.string(b"b")
        self.out += b"\x87"  # TUPLE3: (ndarray, (0,), 'b')
        self.put()
        self.out += b"R"
        self.put()
        self.out += b"("
        self.int(1)
        self.tuple(list(a.shape))
        self.dtype(code)
        self.out += b"\x89"
        self.string(a.tobytes())
        self.out += b"t"
        self.put()
        self.out += b"b"

    def dict(self, items):
        self.out += b"}"
        self.put()
        self.out += b"("
        for k, v in items:
            self.string(k)
            self.value(v)
        self.out += b"u"

    def set(self, items):
        self.glob("__builtin__", "set")
        self.out += b"]"  # set([]): REDUCE(set, ([],))
        self.put()
        self.out += b"\x85"
        self.put()
        self.out += b"R"
        self.put()

    def newobj(self, module, name, state):
        self.glob(module, name)
        self.out += b")\x81"
        self.put()
        self.dict(state)
        self.out += b"b"

    def value(self, v):
        if v is None:
            self.none()
        elif isinstance(v, bool):
            self.out += b"\x88" if v else b"\x89"
        elif isinstance(v, int):
            self.int(v)
        elif isinstance(v, (str, bytes)):
            self.string(v)
        elif isinstance(v, tuple):
            self.tuple(list(v))
        elif isinstance(v, np.ndarray):
            self.ndarray(v)
        elif callable(v):
            v(self)
        else:
            raise TypeError(type(v))


chumpy_bookkeeping = lambda: [("_dirty_vars", lambda p: p.set([])), ("_itr", None), ("_depends_on_deps", lambda p: p.dict([]))]
idxs = np.arange(V * 3 * SBASE).reshape(V, 3, SBASE)[:, :, :S].ravel().astype(np.int64)
csc = scipy.sparse.csc_matrix(jreg)

def ch(p):
    p.newobj("chumpy.ch", "Ch", [("x", shapedirs_base)] + chumpy_bookkeeping())

def select(p):
    p.newobj("chumpy.reordering", "Select",
             [("a", ch), ("idxs", idxs), ("preferred_shape", (V, 3, S))] + chumpy_bookkeeping())

def csc_obj(p):
    p.newobj("scipy.sparse.csc", "csc_matrix",
             [("_shape", (J, V)), ("maxprint", 50), ("indices", csc.indices.astype(np.int32)),
              ("indptr", csc.indptr.astype(np.int32)), ("data", csc.data.astype(np.float64))])

pk = Py2Pickler()
pk.dict([
    ("hands_components", hands_components), ("f", faces), ("kintree_table", kintree),
    ("J", J_template), ("bs_style", "lbs"), ("hands_coeffs", hands_coeffs),
    ("weights", weights), ("posedirs", posedirs), ("hands_mean", hands_mean),
    ("v_template", v_template), ("shapedirs", select), ("J_regressor", csc_obj), ("bs_type", "lrotmin"),
])
pk.out += b"."
(OUT / "mano_py2.pkl").write_bytes(bytes(pk.out))


# Read it back the way Python 3 reads the real file, with stub chumpy/scipy classes.
class Stub:
    def __setstate__(self, d):
        self.__dict__.update(d)


class StubUnpickler(pickle.Unpickler):
    def find_class(self, module, name):
        if module.startswith("chumpy") or module.startswith("scipy"):
            return type(name, (Stub,), {})
        if module == "__builtin__":
            module = "builtins"
        return super().find_class(module, name)


back = StubUnpickler(io.BytesIO(bytes(pk.out)), encoding="latin1").load()
sel = back["shapedirs"]
assert np.array_equal(sel.a.x.ravel()[sel.idxs].reshape(sel.preferred_shape), shapedirs)
assert np.array_equal(back["v_template"], v_template) and np.array_equal(back["posedirs"], posedirs)
assert np.array_equal(scipy.sparse.csc_matrix((back["J_regressor"].data, back["J_regressor"].indices,
                                               back["J_regressor"].indptr), shape=(J, V)).toarray(), jreg)
assert back["f"].dtype == np.uint32 and back["kintree_table"][0, 0] == 4294967295

# Python-3 re-pickle (what "clean MANO" scripts write) and an .npz conversion.
clean = dict(v_template=v_template, shapedirs=shapedirs, posedirs=posedirs, J_regressor=csc,
             weights=weights, kintree_table=kintree, f=faces, hands_components=hands_components,
             hands_mean=hands_mean, hands_coeffs=hands_coeffs, J=J_template, bs_style="lbs", bs_type="lrotmin")
(OUT / "mano_py3.pkl").write_bytes(pickle.dumps(clean, protocol=4))
np.savez_compressed(OUT / "mano.npz", **{**clean, "J_regressor": jreg})

# ---------------------------------------------------------------- smplx reference outputs
B = 8
go = rng.normal(scale=0.8, size=(B, 3))
hp = rng.normal(scale=0.6, size=(B, 45))
go[1], hp[1] = 1e-9, 1e-9  # near zero
ax = rng.normal(size=(B, 16, 3))
ax /= np.linalg.norm(ax, axis=2, keepdims=True)
go[2], hp[2] = ax[2, 0] * (np.pi - 1e-4), (ax[2, 1:] * (np.pi - 1e-4)).ravel()  # near pi
betas = rng.normal(scale=1.0, size=(B, S))
transl = rng.normal(scale=0.2, size=(B, 3))
pca = rng.normal(scale=1.0, size=(B, 12))

t = lambda x: torch.tensor(x, dtype=torch.float64)
path = OUT / "mano_py3.pkl"
layer = smplx.MANO(str(path), is_rhand=True, use_pca=False, flat_hand_mean=True, dtype=torch.float64, batch_size=B)
o = layer(global_orient=t(go), hand_pose=t(hp), betas=t(betas), transl=t(transl))
layer_pca = smplx.MANO(str(path), is_rhand=True, use_pca=True, num_pca_comps=12, flat_hand_mean=False,
                       dtype=torch.float64, batch_size=B)
op = layer_pca(global_orient=t(go), hand_pose=t(pca), betas=t(betas), transl=t(transl))
np.savez_compressed(
    OUT / "expected.npz", global_orient=go, hand_pose=hp, betas=betas, transl=transl, pca_coeffs=pca,
    vertices=o.vertices.detach().numpy(), joints=o.joints.detach().numpy(),
    pca_vertices=op.vertices.detach().numpy(), pca_joints=op.joints.detach().numpy(),
    smplx_version=np.array("0.1.28"), torch_version=np.array(torch.__version__))
print("joints per frame from smplx:", o.joints.shape[1])
for f in sorted(OUT.iterdir()):
    print(f.name, f.stat().st_size)
