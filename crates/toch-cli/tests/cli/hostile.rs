//! Every subcommand on broken and hostile inputs: truncated files, wrong shapes, NaN and
//! infinite values, empty and open meshes, sequences of 0 frames, left/right mismatches,
//! checkpoints for another model. Each must exit non-zero with one line naming the file
//! and the problem, and leave no output file (final or temporary) behind. Sequences of 1
//! and 29 frames are valid input and must refine to finite results.

use std::path::{Path, PathBuf};

use crate::common::{fixture, toch, toch_ok};
use toch_field::{Sequence, TochField};
use toch_formats::{Array, Npz};
use toch_geom::Mesh;
use toch_geom::io::{PlyEncoding, write_ply};
use toch_mano::Side;

struct Files {
    dir: tempfile::TempDir,
}

impl Files {
    fn p(&self, name: &str) -> String {
        self.dir.path().join(name).display().to_string()
    }
}

/// Writes `seq` with frames `range` only.
fn clip(seq: &Sequence, range: std::ops::Range<usize>) -> Sequence {
    let mut s = seq.clone();
    s.hand_global_orient = seq.hand_global_orient[range.clone()].to_vec();
    s.hand_pose = seq.hand_pose[range.clone()].to_vec();
    s.hand_transl = seq.hand_transl[range.clone()].to_vec();
    s.obj_global_orient = seq.obj_global_orient[range.clone()].to_vec();
    s.obj_transl = seq.obj_transl[range].to_vec();
    s.hand_verts = None;
    s.hand_joints = None;
    s.contact = None;
    s
}

fn with_array(src: &str, dst: &str, key: &str, a: Array) {
    let mut z = Npz::read(src).unwrap();
    z.insert(key, a);
    z.write(dst).unwrap();
}

fn truncated(src: &str, dst: &str, len: usize) {
    std::fs::write(dst, &std::fs::read(src).unwrap()[..len]).unwrap();
}

fn setup() -> Files {
    let f = Files {
        dir: tempfile::tempdir().unwrap(),
    };
    let cube = fixture("077_rubiks_cube.ply").display().to_string();
    toch_ok(&[
        "synth",
        "--objects",
        &cube,
        "--sequences",
        "1",
        "--out",
        &f.p("seq"),
        "--min-frames",
        "40",
        "--max-frames",
        "45",
        "--seed",
        "5",
    ]);
    let gt_path = f.p("seq/077_rubiks_cube_right_000.npz");
    std::fs::copy(&gt_path, f.p("gt.npz")).unwrap();
    let gt = Sequence::read(&gt_path).unwrap();
    let frames = gt.len();
    toch_ok(&[
        "field",
        "--object",
        &cube,
        "--seq",
        &f.p("gt.npz"),
        "--out",
        &f.p("field.npz"),
        "--points",
        "500",
    ]);

    // Truncated files.
    truncated(&f.p("gt.npz"), &f.p("cut_seq.npz"), 200);
    truncated(&f.p("field.npz"), &f.p("cut_field.npz"), 300);
    truncated(&cube, &f.p("cut_mesh.ply"), 500);
    // Wrong shapes and values.
    with_array(
        &f.p("gt.npz"),
        &f.p("shape_seq.npz"),
        "hand_transl",
        Array::from_f64(&[frames, 2], &vec![0.0; frames * 2]).unwrap(),
    );
    let mut transl: Vec<f64> = gt.hand_transl.iter().flat_map(|v| v.to_array()).collect();
    transl[4] = f64::NAN;
    with_array(
        &f.p("gt.npz"),
        &f.p("nan_seq.npz"),
        "hand_transl",
        Array::from_f64(&[frames, 3], &transl).unwrap(),
    );
    transl[4] = f64::INFINITY;
    with_array(
        &f.p("gt.npz"),
        &f.p("inf_seq.npz"),
        "hand_transl",
        Array::from_f64(&[frames, 3], &transl).unwrap(),
    );
    // Validation: per-frame betas that differ, a hand_verts of another size, NaN in the
    // optional hand_joints, betas no hand has.
    let rows: Vec<f64> = (0..frames * 10).map(|i| (i % 7) as f64 * 0.1).collect();
    with_array(
        &f.p("gt.npz"),
        &f.p("betas_rows.npz"),
        "hand_betas",
        Array::from_f64(&[frames, 10], &rows).unwrap(),
    );
    with_array(
        &f.p("gt.npz"),
        &f.p("verts_shape.npz"),
        "hand_verts",
        Array::from_f64(&[frames, 10, 3], &vec![0.01; frames * 30]).unwrap(),
    );
    let mut joints = vec![0.02; frames * 21 * 3];
    joints[2 * 63 + 5] = f64::NAN;
    with_array(
        &f.p("gt.npz"),
        &f.p("nan_joints.npz"),
        "hand_joints",
        Array::from_f64(&[frames, 21, 3], &joints).unwrap(),
    );
    let mut betas = vec![0.0; 10];
    betas[3] = 1e6;
    with_array(
        &f.p("gt.npz"),
        &f.p("big_betas.npz"),
        "hand_betas",
        Array::from_f64(&[10], &betas).unwrap(),
    );
    let field = TochField::read(f.p("field.npz")).unwrap();
    let n = field.num_points();
    let mut d: Vec<f32> = field.d.iter().flatten().copied().collect();
    d[7] = f32::NAN;
    with_array(
        &f.p("field.npz"),
        &f.p("nan_field.npz"),
        "d",
        Array::from_f32(&[frames, n], &d).unwrap(),
    );
    with_array(
        &f.p("field.npz"),
        &f.p("shape_field.npz"),
        "d",
        Array::from_f32(&[frames, n - 1], &d[..frames * (n - 1)]).unwrap(),
    );
    // Sequence lengths 0, 1 and 29; the other hand.
    clip(&gt, 0..0).write(f.p("seq0.npz")).unwrap();
    clip(&gt, 0..1).write(f.p("seq1.npz")).unwrap();
    clip(&gt, 0..29).write(f.p("seq29.npz")).unwrap();
    let mut left = clip(&gt, 0..frames);
    left.side = Side::Left;
    left.write(f.p("left.npz")).unwrap();
    clip(&gt, 0..frames - 3).write(f.p("short.npz")).unwrap();
    // Meshes: empty, with an infinite coordinate, open (one face removed).
    std::fs::write(
        f.p("empty.ply"),
        "ply\nformat ascii 1.0\nelement vertex 0\nproperty float x\nproperty float y\n\
         property float z\nelement face 0\nproperty list uchar int vertex_indices\nend_header\n",
    )
    .unwrap();
    std::fs::write(
        f.p("inf.ply"),
        "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\n\
         property float z\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n\
         0 0 0\n1 0 inf\n0 1 0\n3 0 1 2\n",
    )
    .unwrap();
    let mesh = toch_geom::read_mesh(&cube).unwrap();
    let (mesh, _) = toch_geom::clean(&mesh).unwrap();
    let open = Mesh::new(
        mesh.vertices().to_vec(),
        mesh.faces()[..mesh.num_faces() - 40].to_vec(),
    )
    .unwrap();
    write_ply(
        f.dir.path().join("open.ply"),
        &open,
        PlyEncoding::Ascii,
        &[],
    )
    .unwrap();
    // Checkpoints: another configuration's description over these weights; another hand.
    let ck = crate::common::root().join("fixtures/checkpoints/small");
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(ck.with_extension("json")).unwrap()).unwrap();
    for (name, edit) in [("other_config", "config"), ("other_hand", "hand_models")] {
        let mut j = json.clone();
        match edit {
            "config" => j["config"]["encoder_widths"][0] = serde_json::json!(24),
            // As a checkpoint trained on MANO would be: TOCH's MANO canonical space.
            _ => {
                j["hand_models"] = serde_json::json!(["MANO_RIGHT"]);
                j["canonical_scale"] = serde_json::json!(toch_field::TOCH_MANO_SCALE);
            }
        }
        std::fs::write(f.p(&format!("{name}.json")), j.to_string()).unwrap();
        std::fs::copy(
            ck.with_extension("safetensors"),
            f.p(&format!("{name}.safetensors")),
        )
        .unwrap();
    }
    // Hand-model parameters with NaN for `mano`.
    let mut z = Npz::new();
    z.insert("pose", Array::from_f64(&[1, 45], &[f64::NAN; 45]).unwrap());
    z.write(f.p("nan_params.npz")).unwrap();
    // A folder of sequences with one broken file, and a folder that is not a dataset.
    std::fs::create_dir(f.p("broken_seqs")).unwrap();
    std::fs::copy(f.p("gt.npz"), f.p("broken_seqs/a.npz")).unwrap();
    std::fs::copy(f.p("cut_seq.npz"), f.p("broken_seqs/b.npz")).unwrap();
    std::fs::create_dir(f.p("not_a_dataset")).unwrap();
    f
}

/// Nothing named `out` and no temporary file may be left in its folder.
fn left_behind(out: &Path, before: &[PathBuf]) -> Option<String> {
    if out.exists() {
        return Some(format!("{} was left behind", out.display()));
    }
    let dir = out.parent()?;
    std::fs::read_dir(dir)
        .ok()?
        .map(|e| e.unwrap().path())
        .find(|p| !before.contains(p))
        .map(|p| format!("{} appeared", p.display()))
}

#[test]
fn every_command_refuses_broken_input_cleanly() {
    let f = setup();
    let cube = fixture("077_rubiks_cube.ply").display().to_string();
    let p = |n: &str| f.p(n);
    let ck = |n: &str| {
        crate::common::root()
            .join("fixtures/checkpoints")
            .join(n)
            .display()
            .to_string()
    };
    // (arguments with OUT for the output path, words the one-line error must contain)
    let mut cases: Vec<(Vec<String>, Vec<&str>)> = vec![
        (args(&["inspect", &p("cut_mesh.ply")]), vec!["cut_mesh.ply"]),
        (args(&["inspect", &p("empty.ply")]), vec!["empty.ply"]),
        (args(&["inspect", &p("inf.ply")]), vec!["inf.ply"]),
        (
            args(&[
                "field",
                "--object",
                &p("cut_mesh.ply"),
                "--seq",
                &p("gt.npz"),
            ]),
            vec!["cut_mesh.ply"],
        ),
        (
            args(&["field", "--object", &p("empty.ply"), "--seq", &p("gt.npz")]),
            vec!["empty.ply"],
        ),
        (
            args(&["field", "--object", &cube, "--seq", &p("cut_seq.npz")]),
            vec!["cut_seq.npz"],
        ),
        (
            args(&["field", "--object", &cube, "--seq", &p("shape_seq.npz")]),
            vec!["shape_seq.npz", "hand_transl"],
        ),
        (
            args(&["field", "--object", &cube, "--seq", &p("nan_seq.npz")]),
            vec!["nan_seq.npz", "NaN"],
        ),
        (
            args(&["field", "--object", &cube, "--seq", &p("inf_seq.npz")]),
            vec!["inf_seq.npz", "infinite"],
        ),
        (
            args(&["field", "--object", &cube, "--seq", &p("seq0.npz")]),
            vec!["seq0.npz", "frames"],
        ),
        (
            args(&["fit", "--object", &cube, "--field", &p("cut_field.npz")]),
            vec!["cut_field.npz"],
        ),
        (
            args(&["fit", "--object", &cube, "--field", &p("nan_field.npz")]),
            vec!["nan_field.npz", "NaN"],
        ),
        (
            args(&["fit", "--object", &cube, "--field", &p("shape_field.npz")]),
            vec!["shape_field.npz", "`d`"],
        ),
        (
            args(&[
                "fit",
                "--object",
                &cube,
                "--field",
                &p("field.npz"),
                "--init",
                &p("nan_seq.npz"),
            ]),
            vec!["nan_seq.npz", "NaN"],
        ),
        (
            args(&[
                "fit",
                "--object",
                &cube,
                "--field",
                &p("field.npz"),
                "--init",
                &p("short.npz"),
            ]),
            vec!["short.npz", "frames"],
        ),
        (
            args(&[
                "fit",
                "--object",
                &cube,
                "--field",
                &p("field.npz"),
                "--init",
                &p("left.npz"),
            ]),
            vec!["left.npz", "left"],
        ),
        (
            // A mesh that is not the sequence's object (its `object_name`).
            args(&[
                "field",
                "--object",
                &fixture("013_apple.ply").display().to_string(),
                "--seq",
                &p("gt.npz"),
            ]),
            vec!["013_apple.ply", "`077_rubiks_cube`", "--force"],
        ),
        (
            // Open meshes: one policy in every command that computes with the object.
            args(&["field", "--object", &p("open.ply"), "--seq", &p("gt.npz")]),
            vec!["open.ply", "not closed", "Close Holes"],
        ),
        (
            args(&["synth", "--objects", &p("open.ply"), "--out", "OUT"]),
            vec!["open.ply", "not closed", "Close Holes"],
        ),
        (
            args(&["inspect", f.dir.path().to_str().unwrap()]),
            vec!["is a folder, not a mesh file"],
        ),
        (
            args(&["mano", "--params", &p("gt.npz")]),
            vec!["gt.npz", "interaction sequence", "export"],
        ),
        (
            args(&[
                "refine",
                "--object",
                &cube,
                "--seq",
                &p("gt.npz"),
                "--checkpoint",
                &p("no_such_checkpoint"),
            ]),
            vec![
                "no_such_checkpoint.json",
                "no such file",
                "STEM.safetensors",
            ],
        ),
        (
            // Only the network gives a confidence.
            args(&[
                "refine",
                "--object",
                &cube,
                "--seq",
                &p("gt.npz"),
                "--denoiser",
                "consensus",
                "--confidence",
            ]),
            vec!["--confidence", "`consensus` denoiser gives none"],
        ),
        (
            // Only the network can add correspondences; refused before any file is read.
            args(&[
                "refine",
                "--object",
                &cube,
                "--seq",
                &p("no_such_sequence.npz"),
                "--denoiser",
                "none",
                "--new-contacts",
            ]),
            vec!["--new-contacts", "`none` denoiser is not the network"],
        ),
        (
            // A threshold of 1 keeps no point, and NaN none either: refused, not run,
            // and before any file is read (the sequences named here do not exist).
            args(&[
                "refine",
                "--object",
                &cube,
                "--seq",
                &p("no_such_sequence.npz"),
                "--threshold",
                "1",
            ]),
            vec!["--threshold", "strictly between 0 and 1", "not 1"],
        ),
        (
            args(&[
                "transfer",
                "--source-object",
                &cube,
                "--target-object",
                &cube,
                "--seq",
                &p("no_such_sequence.npz"),
                "--out",
                "OUT",
                "--threshold",
                "nan",
            ]),
            vec!["--threshold", "strictly between 0 and 1", "NaN"],
        ),
        (
            args(&["perturb", "--seq", &p("betas_rows.npz")]),
            vec!["betas_rows.npz", "`hand_betas`", "expected (B,)"],
        ),
        (
            args(&[
                "eval",
                "--object",
                &cube,
                "--pred",
                &p("verts_shape.npz"),
                "--gt",
                &p("gt.npz"),
                "--report",
                "OUT",
            ]),
            vec!["verts_shape.npz", "`hand_verts`", "(T, 10, 3)"],
        ),
        (
            args(&["field", "--object", &cube, "--seq", &p("nan_joints.npz")]),
            vec!["nan_joints.npz", "frame 2", "`hand_joints`", "NaN"],
        ),
        (
            args(&["refine", "--object", &cube, "--seq", &p("big_betas.npz")]),
            vec!["big_betas.npz", "`hand_betas`", "--force"],
        ),
        (
            args(&["perturb", "--seq", &p("big_betas.npz")]),
            vec!["big_betas.npz", "1000000", "--force"],
        ),
        (
            args(&["perturb", "--seq", &p("cut_seq.npz")]),
            vec!["cut_seq.npz"],
        ),
        (
            args(&["perturb", "--seq", &p("seq0.npz")]),
            vec!["seq0.npz", "frames"],
        ),
        (
            args(&["refine", "--object", &cube, "--seq", &p("nan_seq.npz")]),
            vec!["nan_seq.npz", "NaN"],
        ),
        (
            args(&["refine", "--object", &cube, "--seq", &p("shape_seq.npz")]),
            vec!["shape_seq.npz", "hand_transl"],
        ),
        (
            args(&["refine", "--object", &cube, "--seq", &p("seq0.npz")]),
            vec!["seq0.npz", "frames"],
        ),
        (
            args(&["refine", "--object", &p("open.ply"), "--seq", &p("gt.npz")]),
            vec!["open.ply", "closed"],
        ),
        (
            args(&[
                "refine",
                "--object",
                &cube,
                "--seq",
                &p("gt.npz"),
                "--gate-mm=-5",
            ]),
            vec!["--gate-mm", "≥ 0"],
        ),
        (
            args(&[
                "refine",
                "--object",
                &cube,
                "--seq",
                &p("gt.npz"),
                "--corr-weight=-1",
            ]),
            vec!["--corr-weight", "≥ 0"],
        ),
        (
            args(&[
                "refine",
                "--object",
                &cube,
                "--seq",
                &p("gt.npz"),
                "--max-distance-mm=NaN",
            ]),
            vec!["--max-distance-mm", "≥ 0"],
        ),
        (
            args(&["refine", "--object", &p("inf.ply"), "--seq", &p("gt.npz")]),
            vec!["inf.ply"],
        ),
        (
            args(&[
                "refine",
                "--object",
                &cube,
                "--seq",
                &p("gt.npz"),
                "--checkpoint",
                &p("other_config.json"),
            ]),
            vec!["other_config", "configuration"],
        ),
        (
            args(&[
                "refine",
                "--object",
                &cube,
                "--seq",
                &p("gt.npz"),
                "--checkpoint",
                &p("other_hand.json"),
            ]),
            vec!["gt.npz", "canonical space", "MANO_RIGHT"],
        ),
        (
            args(&[
                "transfer",
                "--source-object",
                &cube,
                "--target-object",
                &p("cut_mesh.ply"),
                "--seq",
                &p("gt.npz"),
            ]),
            vec!["cut_mesh.ply"],
        ),
        (
            args(&[
                "eval",
                "--object",
                &cube,
                "--pred",
                &p("cut_seq.npz"),
                "--gt",
                &p("gt.npz"),
                "--report",
                "OUT",
            ]),
            vec!["cut_seq.npz"],
        ),
        (
            args(&[
                "eval",
                "--object",
                &cube,
                "--pred",
                &p("short.npz"),
                "--gt",
                &p("gt.npz"),
                "--report",
                "OUT",
            ]),
            vec!["short.npz", "frames"],
        ),
        (
            args(&[
                "eval",
                "--object",
                &cube,
                "--pred",
                &p("left.npz"),
                "--gt",
                &p("gt.npz"),
                "--report",
                "OUT",
            ]),
            vec!["left.npz", "left"],
        ),
        (
            args(&[
                "eval",
                "--object",
                &p("open.ply"),
                "--pred",
                &p("gt.npz"),
                "--gt",
                &p("gt.npz"),
                "--report",
                "OUT",
            ]),
            vec!["open.ply", "closed"],
        ),
        (
            args(&["export", "--object", &cube, "--seq", &p("nan_seq.npz")]),
            vec!["nan_seq.npz", "NaN"],
        ),
        (
            args(&["export", "--object", &p("empty.ply"), "--seq", &p("gt.npz")]),
            vec!["empty.ply"],
        ),
        (
            args(&["mano", "--params", &p("nan_params.npz"), "--out", "OUT"]),
            vec!["nan_params.npz"],
        ),
        (
            args(&[
                "synth",
                "--objects",
                &p("empty.ply"),
                "--sequences",
                "1",
                "--out",
                "OUT",
            ]),
            vec!["empty.ply"],
        ),
        (
            args(&[
                "dataset",
                "build",
                "--sequences",
                &p("broken_seqs"),
                "--objects",
                &cube,
                "--out",
                "OUT",
            ]),
            vec!["b.npz"],
        ),
        (
            args(&["train", "--data", &p("not_a_dataset"), "--out", "OUT"]),
            vec!["not_a_dataset", "not a dataset folder", "dataset build"],
        ),
        (
            args(&[
                "train",
                "--data",
                &p("not_a_dataset"),
                "--init",
                &p("other_config.json"),
                "--out",
                "OUT",
            ]),
            vec!["other_config", "configuration"],
        ),
        (
            args(&[
                "train",
                "--data",
                &p("not_a_dataset"),
                "--y-weight=-1",
                "--out",
                "OUT",
            ]),
            vec!["--y-weight", "≥ 0"],
        ),
        (
            args(&[
                "train",
                "--data",
                &p("not_a_dataset"),
                "--config",
                "residual",
                "--change-weight",
                "0",
                "--out",
                "OUT",
            ]),
            vec!["--change-weight", "positive"],
        ),
        (
            args(&[
                "train",
                "--data",
                &p("not_a_dataset"),
                "--config",
                "residual",
                "--keep-target",
                "--keep-tolerance-mm",
                "10,0",
                "--out",
                "OUT",
            ]),
            vec!["--keep-tolerance-mm", "two positive numbers"],
        ),
        (
            // The mean of two models of other layers is no model.
            args(&[
                "average",
                &ck("small"),
                &ck("residual-cascade-v2"),
                "--out",
                "OUT",
            ]),
            vec!["checkpoint 2 of 2", "`residual`", "layers differ"],
        ),
        (
            args(&[
                "average",
                &ck("small"),
                &p("no_such_checkpoint"),
                "--out",
                "OUT",
            ]),
            vec!["no_such_checkpoint", "no such file"],
        ),
        (
            // A CPU-only build says how to get a CUDA one; a CUDA build without a GPU
            // says there is no usable device. Either way, before any data is read.
            args(&[
                "train",
                "--data",
                &p("not_a_dataset"),
                "--cuda",
                "--out",
                "OUT",
            ]),
            vec!["--cuda", "CUDA"],
        ),
    ];
    // Only a residual configuration's queries carry the input field: each option that
    // reads it is refused with the default `small`.
    for flag in [
        &["--change-weight", "3"][..],
        &["--keep-target"],
        &["--input-correspondences-only"],
    ] {
        let mut argv = args(&["train", "--data", &p("not_a_dataset"), "--out", "OUT"]);
        argv.extend(args(flag));
        cases.push((argv, vec![flag[0], "residual", "`small`"]));
    }
    let mut failures = Vec::new();
    for (i, (argv, needles)) in cases.iter().enumerate() {
        let out_path = f.dir.path().join(format!("out_{i}.npz"));
        let out_str = out_path.display().to_string();
        let argv: Vec<&str> = argv
            .iter()
            .map(|a| {
                if a == "OUT" {
                    out_str.as_str()
                } else {
                    a.as_str()
                }
            })
            .collect();
        let mut full = argv.clone();
        if !argv.contains(&out_str.as_str()) && !matches!(argv[0], "inspect") {
            full.extend(["--out", out_str.as_str()]);
        }
        let before: Vec<PathBuf> = std::fs::read_dir(f.dir.path())
            .unwrap()
            .map(|e| e.unwrap().path())
            .collect();
        let result = toch(&full);
        let stderr = String::from_utf8_lossy(&result.stderr).into_owned();
        let problem = if result.status.success() {
            Some("succeeded".to_string())
        } else if stderr.trim().lines().count() != 1 {
            Some(format!("not one line: {stderr}"))
        } else {
            needles
                .iter()
                .find(|n| !stderr.contains(**n))
                .map(|n| format!("`{n}` missing from: {}", stderr.trim()))
        };
        if let Some(problem) = problem.or_else(|| left_behind(&out_path, &before)) {
            failures.push(format!(
                "case {i} {:?}: {problem}",
                &argv[..2.min(argv.len())]
            ));
        }
        let _ = std::fs::remove_dir_all(&out_path).or_else(|_| std::fs::remove_file(&out_path));
    }
    assert!(failures.is_empty(), "\n{}", failures.join("\n"));
}

fn args(a: &[&str]) -> Vec<String> {
    a.iter().map(|s| s.to_string()).collect()
}

#[test]
fn one_and_twenty_nine_frames_refine_to_finite_results() {
    let f = setup();
    let cube = fixture("077_rubiks_cube.ply").display().to_string();
    for (name, frames) in [("seq1.npz", 1), ("seq29.npz", 29)] {
        let out = f.p(&format!("refined_{name}"));
        toch_ok(&[
            "refine",
            "--object",
            &cube,
            "--seq",
            &f.p(name),
            "--out",
            &out,
        ]);
        let r = Sequence::read(&out).unwrap();
        assert_eq!(r.len(), frames);
        let verts = r.hand_verts.expect("refine writes vertices");
        assert!(verts.iter().flatten().all(|v| v.is_finite()), "{name}");
    }
}

/// Outputs are never renamed over what is not a regular file: a directory or a socket is
/// refused (and left as it was) before any work, a character device is written in place,
/// a missing folder is named at once, and the temporary files of dead runs are removed.
#[test]
fn outputs_that_are_not_regular_files_are_never_replaced() {
    let f = setup();
    let cube = fixture("077_rubiks_cube.ply").display().to_string();
    let perturb = |out: &str| {
        toch(&[
            "perturb",
            "--seq",
            &f.p("gt.npz"),
            "--out",
            out,
            "--protocol",
            "B",
        ])
    };
    let refuses = |o: std::process::Output, says: &str| {
        let err = String::from_utf8_lossy(&o.stderr).into_owned();
        assert!(!o.status.success() && err.contains(says), "{err}");
    };
    // A directory.
    let dir = f.p("a_folder");
    std::fs::create_dir(&dir).unwrap();
    std::fs::write(Path::new(&dir).join("keep.txt"), b"mine").unwrap();
    refuses(perturb(&dir), "is a directory");
    for cmd in [
        vec![
            "refine",
            "--object",
            &cube,
            "--seq",
            &f.p("gt.npz"),
            "--out",
            &dir,
        ],
        vec![
            "export",
            "--object",
            &cube,
            "--seq",
            &f.p("gt.npz"),
            "--out",
            &dir,
        ],
        vec![
            "field",
            "--object",
            &cube,
            "--seq",
            &f.p("gt.npz"),
            "--out",
            &dir,
        ],
    ] {
        refuses(toch(&cmd), "is a directory");
    }
    assert!(Path::new(&dir).is_dir());
    assert_eq!(
        std::fs::read(Path::new(&dir).join("keep.txt")).unwrap(),
        b"mine"
    );
    // A missing folder, named before the work.
    refuses(perturb(&f.p("missing/x.npz")), "does not exist");
    refuses(
        toch(&[
            "refine",
            "--object",
            &cube,
            "--seq",
            &f.p("gt.npz"),
            "--out",
            &f.p("missing/r.npz"),
        ]),
        "does not exist",
    );
    // A socket.
    #[cfg(unix)]
    {
        let sock = f.p("out.sock");
        let _listener = std::os::unix::net::UnixListener::bind(&sock).unwrap();
        refuses(perturb(&sock), "socket");
        use std::os::unix::fs::FileTypeExt;
        assert!(
            std::fs::symlink_metadata(&sock)
                .unwrap()
                .file_type()
                .is_socket()
        );
        // A character device is written in place and stays one.
        let o = perturb("/dev/null");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        assert!(
            std::fs::metadata("/dev/null")
                .unwrap()
                .file_type()
                .is_char_device()
        );
    }
    // A killed run's temporary file (its process is gone) is removed by the next write.
    let out = f.p("noisy_out.npz");
    let stale = f.p(".noisy_out.npz.999999999.tmp");
    std::fs::write(&stale, vec![0u8; 2048]).unwrap();
    let o = perturb(&out);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert!(Sequence::read(&out).is_ok());
    if cfg!(target_os = "linux") {
        assert!(!Path::new(&stale).exists());
    }
}

/// `src` with one more member, `unused`: `bytes` zeros (an `.npy` of u8), deflated fast.
/// Written by streaming, so the test itself never holds the member.
fn with_unused_member(src: &str, dst: &str, bytes: usize) {
    use std::io::Write;
    let z = Npz::read(src).unwrap();
    let mut zip = zip::ZipWriter::new(std::fs::File::create(dst).unwrap());
    let opts = zip::write::SimpleFileOptions::default()
        .compression_method(zip::CompressionMethod::Deflated)
        .compression_level(Some(1));
    for name in z.names() {
        zip.start_file(format!("{name}.npy"), opts).unwrap();
        zip.write_all(&toch_formats::write_npy(z.get(name).unwrap()))
            .unwrap();
    }
    zip.start_file("unused.npy", opts).unwrap();
    // Format 1.0: magic, version, header length, the header padded to 64 bytes.
    let dict = format!("{{'descr': '|u1', 'fortran_order': False, 'shape': ({bytes},), }}");
    let header = format!("{dict:<width$}\n", width = 127 - 10);
    let mut lead = b"\x93NUMPY\x01\x00".to_vec();
    lead.extend_from_slice(&(header.len() as u16).to_le_bytes());
    lead.extend_from_slice(header.as_bytes());
    zip.write_all(&lead).unwrap();
    let chunk = vec![0u8; 1 << 20];
    for _ in 0..bytes >> 20 {
        zip.write_all(&chunk).unwrap();
    }
    zip.finish().unwrap();
}

/// Runs `toch-cli` with its address space capped at `limit_mib` (so an allocation of the
/// unused member's size cannot succeed) and with `env` set.
fn toch_capped(limit_mib: usize, env: &[(&str, &str)], args: &[&str]) -> std::process::Output {
    let mut c = std::process::Command::new("sh");
    c.arg("-c")
        .arg(format!(
            "ulimit -v {} && exec \"$0\" \"$@\"",
            limit_mib << 10
        ))
        .arg(env!("CARGO_BIN_EXE_toch-cli"))
        .args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().unwrap()
}

#[test]
fn unused_archive_members_cost_no_memory_and_the_total_is_capped() {
    let f = setup();
    let cube = fixture("077_rubiks_cube.ply").display().to_string();
    // 1.5 GiB of zeros in a ~1.5 MB file, beside a valid sequence.
    with_unused_member(&f.p("gt.npz"), &f.p("bomb.npz"), 1536 << 20);
    assert!(std::fs::metadata(f.p("bomb.npz")).unwrap().len() < 16 << 20);
    assert!(Sequence::read(f.p("bomb.npz")).is_ok());
    // Under a 768 MiB address space the commands pass: they read what they use and
    // nothing else.
    let runs: [&[&str]; 3] = [
        &[
            "field",
            "--object",
            &cube,
            "--seq",
            &f.p("bomb.npz"),
            "--points",
            "300",
            "--out",
            &f.p("bf.npz"),
        ],
        &[
            "perturb",
            "--seq",
            &f.p("bomb.npz"),
            "--out",
            &f.p("bp.npz"),
        ],
        &[
            "eval",
            "--object",
            &cube,
            "--pred",
            &f.p("bomb.npz"),
            "--gt",
            &f.p("bomb.npz"),
        ],
    ];
    for a in runs {
        let o = toch_capped(768, &[], a);
        assert!(
            o.status.success(),
            "{a:?}: {}",
            String::from_utf8_lossy(&o.stderr)
        );
    }
    // (The member is twice the limit, so a reader that inflated it could not pass.)
    // The cap on what is read, and its override, named in the message.
    for (value, words) in [
        (
            "1000",
            vec!["gt.npz", "TOCH_NPZ_MAX_BYTES", "limit of 1000"],
        ),
        ("lots", vec!["TOCH_NPZ_MAX_BYTES", "whole number"]),
    ] {
        let o = toch_capped(
            768,
            &[("TOCH_NPZ_MAX_BYTES", value)],
            &["perturb", "--seq", &f.p("gt.npz"), "--out", &f.p("bq.npz")],
        );
        let e = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success(), "{value}");
        for w in words {
            assert!(e.contains(w), "{value}: {e}");
        }
        assert!(!Path::new(&f.p("bq.npz")).exists());
    }
    let o = toch_capped(
        768,
        &[("TOCH_NPZ_MAX_BYTES", "100000000")],
        &["perturb", "--seq", &f.p("gt.npz"), "--out", &f.p("bq.npz")],
    );
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
}

#[test]
fn force_accepts_implausible_values_and_equal_beta_rows_are_one_shape() {
    let f = setup();
    // `--force` is the escape hatch for the physical range (structure is still checked).
    let o = toch(&[
        "perturb",
        "--force",
        "--seq",
        &f.p("big_betas.npz"),
        "--out",
        &f.p("p.npz"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    assert_eq!(Sequence::read(f.p("p.npz")).unwrap().hand_betas[3], 1e6);
    let o = toch(&[
        "perturb",
        "--force",
        "--seq",
        &f.p("nan_joints.npz"),
        "--out",
        &f.p("q.npz"),
    ]);
    assert!(!o.status.success());
    // Per-frame betas that are all the same are the sequence's betas.
    let gt = Sequence::read(f.p("gt.npz")).unwrap();
    let rows: Vec<f64> = (0..gt.len()).flat_map(|_| gt.hand_betas.clone()).collect();
    with_array(
        &f.p("gt.npz"),
        &f.p("same_rows.npz"),
        "hand_betas",
        Array::from_f64(&[gt.len(), gt.hand_betas.len()], &rows).unwrap(),
    );
    assert_eq!(
        Sequence::read(f.p("same_rows.npz")).unwrap().hand_betas,
        gt.hand_betas
    );
}

#[test]
fn warnings_and_overrides_say_what_happened() {
    let f = setup();
    let apple = fixture("013_apple.ply").display().to_string();
    // `--force` accepts a mesh under another name.
    let o = toch(&[
        "field",
        "--force",
        "--object",
        &apple,
        "--seq",
        &f.p("gt.npz"),
        "--points",
        "200",
        "--out",
        &f.p("fa.npz"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    // A mesh in millimetres is used, with a warning naming the likely unit.
    let cube = toch_geom::read_mesh(fixture("077_rubiks_cube.ply")).unwrap();
    let big = Mesh::new(
        cube.vertices().iter().map(|v| *v * 1000.0).collect(),
        cube.faces().to_vec(),
    )
    .unwrap();
    std::fs::create_dir(f.p("mm")).unwrap();
    let mm = f.dir.path().join("mm/077_rubiks_cube.ply");
    write_ply(&mm, &big, PlyEncoding::BinaryLittleEndian, &[]).unwrap();
    let o = toch(&[
        "field",
        "--object",
        mm.to_str().unwrap(),
        "--seq",
        &f.p("gt.npz"),
        "--points",
        "200",
        "--out",
        &f.p("fm.npz"),
    ]);
    let e = String::from_utf8_lossy(&o.stderr);
    assert!(o.status.success(), "{e}");
    assert!(
        e.contains("warning") && e.contains("millimetres") && e.contains("0.001"),
        "{e}"
    );
    // An open mesh can still be exported (drawing needs no inside), and `inspect` says
    // its volume is undefined.
    let o = toch(&[
        "export",
        "--object",
        &f.p("open.ply"),
        "--seq",
        &f.p("gt.npz"),
        "--force",
        "--out",
        &f.p("open.glb"),
    ]);
    assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
    let out = toch_ok(&["inspect", &f.p("open.ply")]);
    assert!(out.contains("volume            undefined"), "{out}");
    // No contact in either sequence: the contact IoU is not a score.
    let mut far = Sequence::read(f.p("gt.npz")).unwrap();
    for t in &mut far.hand_transl {
        t.z += 1.0;
    }
    far.contact = None;
    far.write(f.p("far.npz")).unwrap();
    let cube_path = fixture("077_rubiks_cube.ply").display().to_string();
    let out = toch_ok(&[
        "eval",
        "--object",
        &cube_path,
        "--pred",
        &f.p("far.npz"),
        "--gt",
        &f.p("far.npz"),
    ]);
    let iou = out.lines().find(|l| l.starts_with("contact IoU")).unwrap();
    assert!(iou.contains("n/a") && !iou.contains("100.000"), "{out}");
    assert!(out.contains("neither hand touches"), "{out}");
}
