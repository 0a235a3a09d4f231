"""The Python package against the CLI and the golden fixtures.

Run by `cargo xtask ci` (which builds the wheel into a virtual environment); by hand:
    TOCH_CLI=target/debug/toch-cli python -m pytest crates/toch-py/tests
"""

import json
import os
import pathlib
import subprocess
import threading
import time

import numpy as np
import pytest

import toch

ROOT = pathlib.Path(__file__).resolve().parents[3]
CAN = ROOT / "fixtures" / "objects" / "005_tomato_soup_can.ply"
GOLDEN_MANO = ROOT / "fixtures" / "golden" / "mano"
REMESHED = ROOT / "fixtures" / "hand" / "remeshed_right.pkl"


def cli():
    path = os.environ.get("TOCH_CLI", str(ROOT / "target" / "debug" / "toch-cli"))
    if not pathlib.Path(path).exists():
        pytest.fail(f"the toch-cli binary {path} is missing (set TOCH_CLI)")
    return path


def run(*args):
    out = subprocess.run([cli(), *map(str, args)], capture_output=True, text=True)
    assert out.returncode == 0, out.stderr
    return out.stdout


@pytest.fixture(scope="session")
def data(tmp_path_factory):
    d = tmp_path_factory.mktemp("data")
    run("synth", "--objects", CAN, "--sequences", 1, "--out", d / "synth",
        "--min-frames", 40, "--max-frames", 45, "--seed", 3)
    gt = d / "synth" / "005_tomato_soup_can_right_000.npz"
    run("perturb", "--seq", gt, "--protocol", "B", "--out", d / "noisy.npz", "--seed", 1)
    return {"dir": d, "gt": gt, "noisy": d / "noisy.npz"}


# ------------------------------------------------------------------ hand models

def test_forward_matches_smplx_on_the_golden_model():
    # smplx 0.1.28 (float64) on a random model in MANO's three layouts. What remains
    # (~2e-8 m) is smplx's Rodrigues, which takes the angle as |θ + 1e-8|; the Rust golden
    # test holds the same bound.
    exp = np.load(GOLDEN_MANO / "expected.npz")
    for name in ["mano_py2.pkl", "mano_py3.pkl", "mano.npz"]:
        m = toch.HandModel.load(GOLDEN_MANO / name)
        assert (m.num_vertices, m.num_joints, m.num_betas) == (778, 16, 10)
        v, j = m.forward(exp["global_orient"], exp["hand_pose"], exp["betas"], exp["transl"])
        np.testing.assert_allclose(v, exp["vertices"], atol=1e-7, rtol=0)
        np.testing.assert_allclose(j, exp["joints"], atol=1e-7, rtol=0)
        v, j = m.forward(exp["global_orient"], exp["pca_coeffs"], exp["betas"], exp["transl"],
                         pca=True, mean="model")
        np.testing.assert_allclose(v, exp["pca_vertices"], atol=1e-7, rtol=0)
        np.testing.assert_allclose(j, exp["pca_joints"], atol=1e-7, rtol=0)


def test_builtin_and_mano_layout_models():
    right, left = toch.HandModel.builtin(), toch.HandModel.builtin("left")
    assert (right.side, left.side) == ("right", "left")
    assert right.faces.shape == (2314, 3) and right.faces.dtype == np.int64
    assert len(right.fingertips) == 5 and right.parents[0] == -1
    v, j = right.forward()
    assert v.shape == (1, 1159, 3) and j.shape == (1, 16, 3)
    # float32 input is accepted; one row broadcasts over the batch.
    v, _ = right.forward(transl=np.zeros((4, 3), np.float32) + [0.0, 0.1, 0.0])
    assert v.shape == (4, 1159, 3)
    np.testing.assert_allclose(v[0] - right.forward()[0][0], [[0.0, 0.1, 0.0]] * 1159, atol=1e-7)
    remeshed = toch.HandModel.load(REMESHED)
    assert remeshed.num_vertices == 790 and remeshed.name == "remeshed-right"


def test_hand_model_errors_are_exceptions():
    with pytest.raises(toch.FileFormatError):
        toch.HandModel.load(ROOT / "no-such-model.pkl")
    with pytest.raises(toch.InvalidInputError, match="side"):
        toch.HandModel.builtin("middle")
    m = toch.HandModel.builtin()
    with pytest.raises(toch.InvalidInputError, match="hand_pose"):
        m.forward(hand_pose=np.zeros((2, 44)))
    with pytest.raises(toch.InvalidInputError, match="NaN"):
        m.forward(transl=[np.nan, 0.0, 0.0])
    with pytest.raises(toch.InvalidInputError, match="rows"):
        m.forward(transl=np.zeros((3, 3)), global_orient=np.zeros((2, 3)))
    assert issubclass(toch.InvalidInputError, toch.TochError)


# ------------------------------------------------------------------ meshes

def test_mesh_round_trip_and_report():
    can = toch.Mesh.load(CAN)
    report = can.report()
    assert report["watertight"] and report["faces"] == can.faces.shape[0]
    again = toch.Mesh(can.vertices, can.faces)
    np.testing.assert_array_equal(again.vertices, can.vertices)
    np.testing.assert_array_equal(again.faces, can.faces)
    assert again.report() == report
    # The CLI's inspect reads the same file into the same report.
    cli_report = json.loads(run("inspect", CAN, "--json"))
    for k, v in report.items():
        assert cli_report[k] == (pytest.approx(v, rel=1e-12) if isinstance(v, float) else v), k


def test_mesh_errors_are_exceptions(tmp_path):
    with pytest.raises(toch.GeometryError, match="vertex 5"):
        toch.Mesh(np.zeros((3, 3)), np.array([[0, 1, 5]]))
    # Lists are array-likes too.
    assert toch.Mesh([[0, 0, 0], [1, 0, 0], [0, 1, 0]], [[0, 1, 2]]).faces.shape == (1, 3)
    with pytest.raises(toch.InvalidInputError):
        toch.Mesh(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    bad = tmp_path / "bad.ply"
    bad.write_text("ply\nformat ascii 1.0\nelement vertex 3\n")
    with pytest.raises(toch.FileFormatError):
        toch.Mesh.load(bad)


# ------------------------------------------------------------------ sequences

def test_sequence_round_trips(data, tmp_path):
    s = toch.Sequence.load(data["gt"])
    arrays = s.to_arrays()
    assert arrays["object_name"] == "005_tomato_soup_can"
    again = toch.Sequence.from_arrays(**arrays)
    assert len(again) == len(s) and again.side == "right"
    for k, v in again.to_arrays().items():
        np.testing.assert_array_equal(v, arrays[k])
    s.save(tmp_path / "copy.npz")
    for k, v in toch.Sequence.load(tmp_path / "copy.npz").to_arrays().items():
        np.testing.assert_array_equal(v, arrays[k])


def test_sequence_errors_are_exceptions(data, tmp_path):
    arrays = toch.Sequence.load(data["gt"]).to_arrays()
    missing = dict(arrays)
    del missing["hand_transl"]
    with pytest.raises(toch.InvalidInputError, match="hand_transl"):
        toch.Sequence.from_arrays(**missing)
    nan = dict(arrays)
    nan["hand_pose"] = arrays["hand_pose"].copy()
    nan["hand_pose"][3, 7] = np.nan
    with pytest.raises(toch.InvalidInputError, match="hand_pose"):
        toch.Sequence.from_arrays(**nan)
    truncated = tmp_path / "truncated.npz"
    truncated.write_bytes(pathlib.Path(data["gt"]).read_bytes()[:200])
    with pytest.raises(toch.FileFormatError):
        toch.Sequence.load(truncated)
    with pytest.raises(toch.FileFormatError):
        toch.Sequence.load(tmp_path / "absent.npz")


# ------------------------------------------------------------------ fields, refine, eval

def test_field_matches_the_cli(data):
    can = toch.Mesh.load(CAN)
    f = toch.field(can, toch.Sequence.load(data["gt"]), points=500, seed=0)
    t = len(toch.Sequence.load(data["gt"]))
    assert f["points"].shape == (500, 3) and f["c"].shape == (t, 500) and f["y"].shape == (t, 500, 3)
    run("field", "--object", CAN, "--seq", data["gt"], "--out", data["dir"] / "field.npz",
        "--points", 500)
    z = np.load(data["dir"] / "field.npz")
    for k in ["points", "normals", "c", "d", "y"]:
        np.testing.assert_array_equal(f[k], z[k])


def test_refine_equals_the_cli_bit_for_bit(data):
    out = data["dir"] / "refined_cli.npz"
    run("refine", "--object", CAN, "--seq", data["noisy"], "--out", out, "--points", 500)
    refined, info = toch.refine(toch.Sequence.load(data["noisy"]), toch.Mesh.load(CAN), points=500)
    assert info["frames"] == len(refined)
    assert set(info["times_s"]) >= {"field_s", "network_s", "fit_s", "total_s"}
    # The shipped checkpoint's training fields are refine's own temporal fit's, and it
    # produces correspondences.
    assert info["checkpoint"] == "the shipped `residual-cascade-v2` (embedded)"
    assert info["checkpoint_prefit_differs"] is False
    assert info["correspondences"]["fitted_field"] > 0
    assert info["correspondences"]["fitted_field_mean_confidence"] is None
    # It corrects the temporal fit's correspondences and adds none, unless new_contacts.
    assert info["corrections_only"] is True
    mine = refined.to_arrays()
    theirs = toch.Sequence.load(out).to_arrays()
    for k in ["hand_pose", "hand_global_orient", "hand_transl", "hand_betas", "hand_verts",
              "hand_joints"]:
        np.testing.assert_array_equal(mine[k], theirs[k], err_msg=k)
    # Hold averaging (on by default, as in the CLI) reports the frames it replaced; with
    # it off, so does `--hold off`, bit for bit.
    assert info["hold"]["frames"] == sum(b - a for a, b in info["hold"]["segments"]) > 0
    default_info = info
    off = data["dir"] / "refined_cli_off.npz"
    run("refine", "--object", CAN, "--seq", data["noisy"], "--out", off, "--points", 500,
        "--hold", "off")
    unheld, info = toch.refine(toch.Sequence.load(data["noisy"]), toch.Mesh.load(CAN),
                               points=500, hold=False)
    assert info["hold"] is None
    np.testing.assert_array_equal(unheld.to_arrays()["hand_verts"],
                                  toch.Sequence.load(off).to_arrays()["hand_verts"])
    assert not np.array_equal(unheld.to_arrays()["hand_verts"], mine["hand_verts"])
    # The fit's object terms: on by default (contact in the held frames), and
    # penetration_weight / contact_weight equal the CLI's flags, bit for bit.
    assert default_info["fit"]["contact_frames"] == default_info["hold"]["frames"]
    bare = data["dir"] / "refined_cli_bare.npz"
    run("refine", "--object", CAN, "--seq", data["noisy"], "--out", bare, "--points", 500,
        "--penetration-weight", 0, "--contact-weight", 0)
    objectless, info = toch.refine(toch.Sequence.load(data["noisy"]), toch.Mesh.load(CAN),
                                   points=500, penetration_weight=0, contact_weight=0)
    assert info["fit"]["contact_frames"] == 0
    np.testing.assert_array_equal(objectless.to_arrays()["hand_verts"],
                                  toch.Sequence.load(bare).to_arrays()["hand_verts"])
    assert not np.array_equal(objectless.to_arrays()["hand_verts"], mine["hand_verts"])
    # new_contacts equals the CLI's --new-contacts, bit for bit.
    free = data["dir"] / "refined_cli_new_contacts.npz"
    run("refine", "--object", CAN, "--seq", data["noisy"], "--out", free, "--points", 500,
        "--new-contacts")
    added, info = toch.refine(toch.Sequence.load(data["noisy"]), toch.Mesh.load(CAN),
                              points=500, new_contacts=True)
    assert info["corrections_only"] is False
    assert info["correspondences"]["fitted_field"] >= default_info["correspondences"]["fitted_field"]
    np.testing.assert_array_equal(added.to_arrays()["hand_verts"],
                                  toch.Sequence.load(free).to_arrays()["hand_verts"])
    with pytest.raises(toch.InvalidInputError, match="contact"):
        toch.refine(toch.Sequence.load(data["noisy"]), toch.Mesh.load(CAN), points=500,
                    contact_weight=float("nan"))


def test_refine_releases_the_gil(data):
    seq, can = toch.Sequence.load(data["noisy"]), toch.Mesh.load(CAN)
    done = threading.Event()
    result = {}

    def work():
        result["out"] = toch.refine(seq, can, points=500, denoiser="consensus")
        done.set()

    ticks = 0
    worker = threading.Thread(target=work)
    start = time.perf_counter()
    worker.start()
    while not done.is_set():
        ticks += 1
        time.sleep(0.001)
    worker.join()
    elapsed = time.perf_counter() - start
    # While the refine runs, this thread keeps waking up: with the GIL held it would
    # tick only once or twice.
    assert elapsed > 0.05 and ticks > 10, (elapsed, ticks)
    assert len(result["out"][0]) == len(seq)


def test_refine_errors_are_exceptions(data):
    seq, can = toch.Sequence.load(data["noisy"]), toch.Mesh.load(CAN)
    with pytest.raises(toch.InvalidInputError, match="denoiser"):
        toch.refine(seq, can, denoiser="magic")
    with pytest.raises(toch.FileFormatError):
        toch.refine(seq, can, checkpoint=data["dir"] / "no-such-checkpoint")
    arrays = seq.to_arrays()
    arrays["hand_betas"] = arrays["hand_betas"] * 0 + 20.0
    with pytest.raises(toch.InvalidInputError, match="hand_betas"):
        toch.refine(toch.Sequence.from_arrays(**arrays), can)


def test_evaluate_matches_eval_json(data):
    can = toch.Mesh.load(CAN)
    pred, gt = toch.Sequence.load(data["noisy"]), toch.Sequence.load(data["gt"])
    mine = toch.evaluate(can, pred, gt)
    theirs = json.loads(run("eval", "--object", CAN, "--pred", data["noisy"], "--gt", data["gt"],
                            "--json"))
    assert mine["prediction"] == theirs["prediction"]
    assert mine["ground_truth"] == theirs["ground_truth"]
    assert mine["prediction"]["all"]["mpjpe_mm"] > 1.0


def test_fit_equals_the_cli_and_transfer_runs(data):
    can = toch.Mesh.load(CAN)
    gt, noisy = toch.Sequence.load(data["gt"]), toch.Sequence.load(data["noisy"])
    f = toch.field(can, gt, points=500)
    fitted, info = toch.fit(f, noisy)
    assert info["mapped_from"] is None and info["correspondences"] > 0
    run("field", "--object", CAN, "--seq", data["gt"], "--out", data["dir"] / "gt_field.npz",
        "--points", 500)
    run("fit", "--object", CAN, "--field", data["dir"] / "gt_field.npz", "--init", data["noisy"],
        "--out", data["dir"] / "fitted_cli.npz")
    theirs = toch.Sequence.load(data["dir"] / "fitted_cli.npz").to_arrays()
    for k in ["hand_pose", "hand_transl", "hand_betas", "hand_verts"]:
        np.testing.assert_array_equal(fitted.to_arrays()[k], theirs[k], err_msg=k)
    # The fit to the true field lands near the truth (the input is ~20 mm off).
    err = toch.evaluate(can, fitted, gt)["prediction"]["all"]["mpjpe_mm"]
    assert err < 5.0, err
    # A field of the built-in hand, fitted with another model, is mapped first.
    _, info = toch.fit(f, noisy, hand_model=toch.HandModel.load(REMESHED), stages=(5, 20))
    assert info["mapped_from"] == toch.HandModel.builtin().name
    brick = toch.Mesh.load(ROOT / "fixtures" / "objects" / "061_foam_brick.ply")
    moved, info = toch.transfer(gt, can, brick, points=500)
    assert len(moved) == len(gt) and info["frames"] == len(gt)
    # Transfer's shipped checkpoint, not refine's (which cannot decode on the brick).
    assert info["checkpoint"] == "the shipped `small` (embedded)"
    assert info["denoiser"] == "transfer"


def test_export_glb_equals_the_cli(data):
    can = toch.Mesh.load(CAN)
    gt, noisy = toch.Sequence.load(data["gt"]), toch.Sequence.load(data["noisy"])
    mine = data["dir"] / "mine.glb"
    toch.export_glb(can, gt, mine, compare=[noisy], names=["005_tomato_soup_can_right_000", "noisy"])
    theirs = data["dir"] / "theirs.glb"
    run("export", "--object", CAN, "--seq", data["gt"], "--compare", data["noisy"], "--out", theirs)
    assert mine.read_bytes()[:4] == b"glTF"
    assert mine.read_bytes() == theirs.read_bytes()
    with pytest.raises(toch.InvalidInputError, match="names"):
        toch.export_glb(can, gt, mine, names=["a", "b"])
