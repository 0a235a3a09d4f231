#!/usr/bin/env python3
"""Pickle and npy fixtures for toch-formats' tests, written by real CPython + numpy.

One-off; outputs are committed under fixtures/golden/formats/ with expected.json. Re-run with
    python3 xtask/golden/formats_fixtures.py
The malicious pickles are built from classes whose __reduce__ names dangerous callables;
they are only ever *written* here, never loaded.
"""
import io
import json
import os
import pathlib
import pickle
import subprocess

import numpy as np

OUT = pathlib.Path(__file__).resolve().parents[2] / "fixtures" / "golden" / "formats"
OUT.mkdir(parents=True, exist_ok=True)
expected = {}


def put(name, obj, protocol, value):
    (OUT / name).write_bytes(pickle.dumps(obj, protocol=protocol))
    expected[name] = value


arrays = {
    "f8": np.arange(6, dtype="<f8").reshape(2, 3) * 0.5,
    "i4": np.array([-1, 0, 7, 2**31 - 1], dtype="<i4"),
    "u1": np.array([[0, 255], [3, 4]], dtype="u1"),
    "f4_fortran": np.asfortranarray(np.arange(12, dtype="<f4").reshape(3, 4)),
    "f8_big": np.array([1.5, -2.25, 1e300], dtype=">f8"),
    "u4_root": np.array([4294967295, 0, 1], dtype="<u4"),
    "i8_3d": np.arange(24, dtype="<i8").reshape(2, 3, 4) - 5,
}
for proto in [0, 2, 3, 4, 5]:
    for key, a in arrays.items():
        put(f"array_{key}_p{proto}.pkl", a, proto,
            {"shape": list(a.shape), "values": np.ascontiguousarray(a).astype(np.float64).ravel().tolist()})

put("scalar_f8_p2.pkl", np.float64(5.1807), 2, {"shape": [], "values": [5.1807]})
put("dict_set_p2.pkl", {"a": 1, "s": {3, 4}, "l": [1.5, None, True], "u": "h\u00e9"}, 2,
    {"a": 1, "s": [3, 4], "l": [1.5, None, True], "u": "h\u00e9"})

# An object-array .npy the way np.savez stores a dict (GRAB's nested dicts).
buf = io.BytesIO()
np.save(buf, np.array({"params": {"transl": np.zeros((2, 3), np.float32)}, "vtemp": "x.ply"}, dtype=object),
        allow_pickle=True)
(OUT / "object_dict.npy").write_bytes(buf.getvalue())
expected["object_dict.npy"] = {"shape": [], "transl_shape": [2, 3], "vtemp": "x.ply"}


class Evil:
    def __init__(self, fn, args):
        self.fn, self.args = fn, args

    def __reduce__(self):
        return (self.fn, self.args)


evil = {
    "evil_os_system_p2.pkl": (Evil(os.system, ("echo pwned",)), 2, "system"),
    "evil_eval_p4.pkl": (Evil(eval, ("1+1",)), 4, "eval"),
    "evil_popen_in_dict_p3.pkl": ({"ok": 1, "bad": [Evil(subprocess.Popen, (["true"],))]}, 3, "Popen"),
    "evil_exec_in_list_p0.pkl": ([1, 2, Evil(exec, ("x=1",))], 0, "exec"),
    "evil_getattr_p5.pkl": (Evil(getattr, (Evil(__import__, ("os",)), "system")), 5, "getattr"),
}
for name, (obj, proto, global_name) in evil.items():
    (OUT / name).write_bytes(pickle.dumps(obj, protocol=proto))
    expected[name] = {"forbidden": global_name}

(OUT / "expected.json").write_text(json.dumps(expected, indent=1, sort_keys=True))
print(f"wrote {len(expected)} fixtures to {OUT}")
