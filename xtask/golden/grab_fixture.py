#!/usr/bin/env python3
"""A small GRAB-shaped release and the expected output of TOCH's preprocessing (with the
official script's bugs fixed), for toch-data's `preprocess-grab` golden test.

Writes fixtures/golden/data/:
  GRAB/grab/s1/cube_lift.npz      pickle protocol 3, float64 params (numpy 1.x era, like the release)
  GRAB/grab/s2/cube_pass_1.npz    pickle protocol 2, float32 params, female subject
  GRAB/tools/object_meshes/contact_meshes/cube.ply
  GRAB/tools/subject_meshes/{male,female}/s{1,2}_{r,l}hand.ply   personal hand templates (778 v)
  expected.npz                    the clips: side, first frame, length, hand vertices and joints
                                  (smplx 0.1.28 MANO with v_template, 24 PCA comps, flat mean),
                                  object rotation (column-vector convention)
Every key, nesting level and dtype follows the release (mano-grab-formats.md §B2): every npz
member is a 0-d array; the nested dicts are 0-d object arrays whose data is a pickle.
The hand model is the random MANO-layout model of fixtures/golden/mano (MANO is licensed).
Run:  pip install torch smplx==0.1.28 trimesh scipy numpy ; python3 xtask/golden/grab_fixture.py
"""
import io
import pickle
import pathlib
import zipfile

import numpy as np
import torch
import smplx
import trimesh
from scipy.spatial.transform import Rotation

ROOT = pathlib.Path(__file__).resolve().parents[2]
OUT = ROOT / "fixtures" / "golden" / "data"
GRAB = OUT / "GRAB"
MANO = ROOT / "fixtures" / "golden" / "mano" / "mano_py3.pkl"
rng = np.random.default_rng(2020)
WRIST_RING = [108, 79, 78, 121, 214, 215, 279, 239, 234, 92, 38, 122, 118, 117, 119, 120]
T_RAW, STEP, MIN_CLIP, WRIST_MAX = 480, 4, 30, 0.15


def write_npz(path, members, protocol):
    """np.savez, but with a chosen pickle protocol for the object arrays."""
    path.parent.mkdir(parents=True, exist_ok=True)
    with zipfile.ZipFile(path, "w", zipfile.ZIP_DEFLATED) as z:
        for k, v in members.items():
            buf = io.BytesIO()
            a = np.asanyarray(v)
            if a.dtype.hasobject:
                # numpy >= 2 always pickles with protocol 4; write the same layout by hand
                # with the release's protocol.
                np.lib.format.write_array_header_1_0(buf, np.lib.format.header_data_from_array_1_0(a))
                pickle.dump(a, buf, protocol=protocol)
            else:
                np.lib.format.write_array(buf, a)
            z.writestr(k + ".npy", buf.getvalue())


def write_ply(path, v, f):
    path.parent.mkdir(parents=True, exist_ok=True)
    lines = ["ply", "format ascii 1.0", f"element vertex {len(v)}", "property float x",
             "property float y", "property float z", f"element face {len(f)}",
             "property list uchar int vertex_indices", "end_header"]
    lines += [f"{a:.9g} {b:.9g} {c:.9g}" for a, b, c in v]
    lines += [f"3 {a} {b} {c}" for a, b, c in f]
    path.write_text("\n".join(lines) + "\n")


def smooth(n, dims, scale):
    """A smooth random signal: a few low-frequency sinusoids per channel."""
    t = np.arange(n)[:, None] / n
    out = np.zeros((n, dims))
    for _ in range(3):
        out += rng.normal(scale=scale, size=dims) * np.sin(2 * np.pi * rng.uniform(0.3, 2) * t + rng.uniform(0, 6.3, size=dims))
    return out


# Object: a 10 cm cube, subdivided (contact labels are per object vertex).
cube = trimesh.creation.box(extents=(0.1, 0.1, 0.1)).subdivide()
write_ply(GRAB / "tools/object_meshes/contact_meshes/cube.ply", cube.vertices, cube.faces)
VO = len(cube.vertices)

# Personal templates: the random model's template, reshaped a little.
import pickle
model = pickle.load(open(MANO, "rb"), encoding="latin1")
vt = np.asarray(model["v_template"], dtype=np.float64)
fan = np.array([[0, i, i + 1] for i in range(1, len(vt) - 1)])


def subject(sbj, gender):
    paths = {}
    for side in "rl":
        v = vt + rng.normal(scale=0.002, size=vt.shape)
        rel = f"tools/subject_meshes/{gender}/{sbj}_{side}hand.ply"
        write_ply(GRAB / rel, v, fan)
        paths[side] = rel
    return paths


def sequence(sbj, gender, name, protocol, dtype):
    tpl = subject(sbj, gender)
    obj_orient = smooth(T_RAW, 3, 0.3)
    obj_transl = np.array([0.1, -0.2, 0.9]) + smooth(T_RAW, 3, 0.05)
    hands = {}
    for side in "rl":
        offset = np.array([0.0, 0.0, 0.1]) if side == "r" else np.array([0.0, 0.1, 0.05])
        transl = obj_transl + offset + smooth(T_RAW, 3, 0.01)
        if side == "r":
            transl[320:340] += 0.6           # ds frames 80..84: wrist too far
        else:
            transl[240:] += 0.6              # ds frames 60..: too far
        hands[side] = dict(global_orient=smooth(T_RAW, 3, 0.4), hand_pose=smooth(T_RAW, 24, 0.3),
                           transl=transl)
    contact_obj = np.zeros((T_RAW, VO), dtype=np.int64)
    contact_obj[160:180, 0] = 26    # left index touches: right pass drops ds 40..44
    contact_obj[40:60, 3] = 41      # right index touches: left pass drops ds 10..14
    contact_obj[200:220, 5] = 22    # the right palm: must not affect the right pass
    params = lambda h: {k: v.astype(dtype) for k, v in h.items()} | {"fullpose": np.zeros((T_RAW, 45), dtype)}
    members = {
        "gender": np.array(gender), "sbj_id": np.array(sbj), "obj_name": np.array("cube"),
        "motion_intent": np.array(name.split("_")[1]), "framerate": np.array(120.0),
        "n_frames": np.array(T_RAW), "n_comps": np.array(24),
        "body": np.array({"params": {"transl": np.zeros((T_RAW, 3), dtype)},
                          "vtemp": f"tools/subject_meshes/{gender}/{sbj}.ply"}, dtype=object),
        "rhand": np.array({"params": params(hands["r"]), "vtemp": tpl["r"]}, dtype=object),
        "lhand": np.array({"params": params(hands["l"]), "vtemp": tpl["l"]}, dtype=object),
        "object": np.array({"params": {"transl": obj_transl.astype(dtype), "global_orient": obj_orient.astype(dtype)},
                            "object_mesh": "tools/object_meshes/contact_meshes/cube.ply"}, dtype=object),
        "table": np.array({"params": {"transl": np.zeros((T_RAW, 3), dtype), "global_orient": np.zeros((T_RAW, 3), dtype)},
                           "table_mesh": "tools/object_meshes/contact_meshes/table.ply"}, dtype=object),
        "contact": np.array({"body": np.zeros((T_RAW, 4), dtype=np.int64), "object": contact_obj}, dtype=object),
    }
    write_npz(GRAB / "grab" / sbj / f"{name}.npz", members, protocol)
    return dict(sbj=sbj, gender=gender, name=name, tpl=tpl, hands=hands, obj_orient=obj_orient.astype(dtype).astype(np.float64),
                obj_transl=obj_transl.astype(dtype).astype(np.float64), contact=contact_obj, dtype=dtype)


def expected(seq):
    clips = []
    for side in "rl":
        v_tpl = np.array([[float(x) for x in l.split()] for l in
                          (GRAB / seq["tpl"][side]).read_text().splitlines()[9:9 + len(vt)]])
        layer = smplx.MANO(str(MANO), is_rhand=(side == "r"), use_pca=True, num_pca_comps=24,
                           flat_hand_mean=True, v_template=torch.tensor(v_tpl.astype(np.float32)).double(),
                           dtype=torch.float64, batch_size=T_RAW)
        h = {k: torch.tensor(v.astype(seq["dtype"]).astype(np.float64)) for k, v in seq["hands"][side].items()}
        out = layer(global_orient=h["global_orient"], hand_pose=h["hand_pose"], transl=h["transl"],
                    betas=torch.zeros(T_RAW, 10, dtype=torch.float64))
        verts, joints = out.vertices.numpy(), out.joints.numpy()[:, :16]
        other = (lambda i: i == 21 or 26 <= i <= 40) if side == "r" else (lambda i: i == 22 or 41 <= i <= 55)
        keep = []
        for f in range(0, T_RAW, STEP):
            if any(other(i) for i in seq["contact"][f]):
                continue
            R = Rotation.from_rotvec(seq["obj_orient"][f]).as_matrix()
            wrist = verts[f, WRIST_RING].mean(0)
            local = (wrist - seq["obj_transl"][f]) @ R.T    # inverse of v @ R + t
            d = 0.0 if cube.contains([local])[0] else trimesh.proximity.closest_point(cube, [local])[1][0]
            if d <= WRIST_MAX:
                keep.append(f)
        start = 0
        for i in range(1, len(keep) + 1):
            if i == len(keep) or keep[i] != keep[i - 1] + STEP:
                if i - start >= MIN_CLIP:
                    fr = keep[start:i]
                    clips.append(dict(sbj=seq["sbj"], name=seq["name"], side=side, first=fr[0], frames=np.array(fr),
                                      verts=verts[fr], joints=joints[fr],
                                      obj_rot=np.stack([Rotation.from_rotvec(seq["obj_orient"][f]).as_matrix().T for f in fr]),
                                      obj_transl=seq["obj_transl"][fr]))
                start = i
    return clips


seqs = [sequence("s1", "male", "cube_lift", 3, np.float64), sequence("s2", "female", "cube_pass_1", 2, np.float32)]
clips = [c for s in seqs for c in expected(s)]
arrays = {}
for k, c in enumerate(clips):
    key = f"{c['sbj']}_{c['name']}_{'right' if c['side'] == 'r' else 'left'}_{c['first']:05d}"
    arrays[f"clip{k}_name"] = np.array(key)
    arrays[f"clip{k}_frames"] = c["frames"]
    arrays[f"clip{k}_verts"] = c["verts"]
    arrays[f"clip{k}_joints"] = c["joints"]
    arrays[f"clip{k}_obj_rot"] = c["obj_rot"]
    arrays[f"clip{k}_obj_transl"] = c["obj_transl"]
    print(key, len(c["frames"]), "frames")
arrays["num_clips"] = np.array(len(clips))
arrays["smplx_version"] = np.array("0.1.28")
np.savez_compressed(OUT / "expected.npz", **arrays)
