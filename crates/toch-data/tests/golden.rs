//! Golden test of the GRAB importer: a GRAB-shaped release (same keys, nesting, dtypes and
//! pickle protocols 2 and 3) preprocessed here must give the clips, hand vertices and
//! object poses that an independent numpy + smplx + trimesh implementation gives
//! (`xtask/golden/grab_fixture.py`).

use std::path::{Path, PathBuf};

use toch_data::grab::{GrabConfig, preprocess_grab, read_grab_sequence};
use toch_field::Sequence;
use toch_formats::Npz;
use toch_mano::{HandModel, LoadOptions, Side};

fn dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/golden/data")
}

fn models() -> (HandModel, HandModel) {
    let pkl = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/golden/mano/mano_py3.pkl");
    let load = |side| {
        HandModel::load(
            &pkl,
            LoadOptions {
                side: Some(side),
                ..LoadOptions::default()
            },
        )
        .unwrap()
    };
    (load(Side::Right), load(Side::Left))
}

#[test]
fn grab_preprocessing_matches_the_reference() {
    let (right, left) = models();
    let out = tempfile::tempdir().unwrap();
    let report = preprocess_grab(
        &dir().join("GRAB"),
        &right,
        &left,
        out.path(),
        (0, 1),
        &GrabConfig::default(),
        &|| {},
    )
    .unwrap();
    let exp = Npz::read(dir().join("expected.npz")).unwrap();
    let n = exp.require("num_clips").unwrap().to_i64().unwrap()[0] as usize;
    assert_eq!(report.sequences, 2);
    assert_eq!(report.clips.len(), n, "{:#?}", report.clips);
    for k in 0..n {
        let name = exp
            .require(&format!("clip{k}_name"))
            .unwrap()
            .to_text()
            .unwrap();
        let entry = report
            .clips
            .iter()
            .find(|c| c.file.ends_with(&format!("{name}.npz")))
            .unwrap_or_else(|| panic!("clip {name} missing"));
        assert_eq!(entry.split, "train");
        let seq = Sequence::read(out.path().join(&entry.file)).unwrap();
        let frames = exp
            .require(&format!("clip{k}_frames"))
            .unwrap()
            .to_i64()
            .unwrap();
        assert_eq!(seq.len(), frames.len(), "{name}");
        assert_eq!(entry.first_frame as i64, frames[0]);
        assert_eq!(seq.fps, 30.0);
        assert_eq!(seq.object_name.as_deref(), Some("cube"));
        assert_eq!(seq.side == Side::Left, name.contains("_left_"));
        let verts = exp
            .require(&format!("clip{k}_verts"))
            .unwrap()
            .to_f64()
            .unwrap();
        let joints = exp
            .require(&format!("clip{k}_joints"))
            .unwrap()
            .to_f64()
            .unwrap();
        let rot = exp
            .require(&format!("clip{k}_obj_rot"))
            .unwrap()
            .to_f64()
            .unwrap();
        let hv = seq.hand_verts.as_ref().unwrap();
        let hj = seq.hand_joints.as_ref().unwrap();
        let mut worst = 0.0f64;
        for f in 0..seq.len() {
            for (i, v) in hv[f].iter().enumerate() {
                let e = &verts[(f * 778 + i) * 3..(f * 778 + i) * 3 + 3];
                worst = worst.max(
                    (v.x - e[0])
                        .abs()
                        .max((v.y - e[1]).abs())
                        .max((v.z - e[2]).abs()),
                );
            }
            for (j, v) in hj[f].iter().take(16).enumerate() {
                let e = &joints[(f * 16 + j) * 3..(f * 16 + j) * 3 + 3];
                worst = worst.max(
                    (v.x - e[0])
                        .abs()
                        .max((v.y - e[1]).abs())
                        .max((v.z - e[2]).abs()),
                );
            }
            let r = seq.object_rotation(f);
            for a in 0..3 {
                for b in 0..3 {
                    // expected is row-major R[a][b]; glam is column-major.
                    let e = rot[f * 9 + a * 3 + b];
                    assert!((r.col(b)[a] - e).abs() < 1e-6, "{name} frame {f}");
                }
            }
        }
        // hand_verts are stored as f32: ~1e-7 relative of ~1 m.
        assert!(worst < 2e-6, "{name}: {worst} m");
    }
}

#[test]
fn shards_split_the_work_without_overlap() {
    let (right, left) = models();
    let root = dir().join("GRAB");
    let run = |i, n| {
        let out = tempfile::tempdir().unwrap();
        let r = preprocess_grab(
            &root,
            &right,
            &left,
            out.path(),
            (i, n),
            &GrabConfig::default(),
            &|| {},
        )
        .unwrap();
        assert!(out.path().join(format!("import_{i}_of_{n}.json")).is_file());
        r.clips.into_iter().map(|c| c.file).collect::<Vec<_>>()
    };
    let mut both = run(0, 2);
    let second = run(1, 2);
    assert!(!both.is_empty() && !second.is_empty());
    both.extend(second);
    both.sort();
    let mut all = run(0, 1);
    all.sort();
    assert_eq!(both, all);
    let out = tempfile::tempdir().unwrap();
    assert!(
        preprocess_grab(
            &root,
            &right,
            &left,
            out.path(),
            (2, 2),
            &GrabConfig::default(),
            &|| {}
        )
        .is_err()
    );
}

#[test]
fn both_pickle_protocols_and_dtypes_read_alike() {
    let a = read_grab_sequence(&dir().join("GRAB/grab/s1/cube_lift.npz")).unwrap();
    let b = read_grab_sequence(&dir().join("GRAB/grab/s2/cube_pass_1.npz")).unwrap();
    for s in [&a, &b] {
        assert_eq!(s.framerate, 120.0);
        assert_eq!(s.frames, 480);
        assert_eq!(s.object, "cube");
        assert_eq!(s.rhand.hand_pose[0].len(), 24);
        assert!(s.contact_object.is_some());
    }
    assert_eq!((a.gender.as_str(), b.gender.as_str()), ("male", "female"));
    assert_eq!(b.intent, "pass");
}

#[test]
fn broken_grab_files_fail_with_the_file_and_key() {
    let src = std::fs::read(dir().join("GRAB/grab/s1/cube_lift.npz")).unwrap();
    let tmp = tempfile::tempdir().unwrap();
    let p = tmp.path().join("cut.npz");
    std::fs::write(&p, &src[..src.len() / 2]).unwrap();
    let e = read_grab_sequence(&p).unwrap_err().to_string();
    assert!(e.contains("cut.npz"), "{e}");
    // A sequence without its right hand.
    let mut z = Npz::read(dir().join("GRAB/grab/s1/cube_lift.npz")).unwrap();
    let names: Vec<String> = z.names().map(String::from).collect();
    let mut without = Npz::new();
    for k in names.iter().filter(|k| *k != "rhand") {
        without.insert(k.clone(), z.require(k).unwrap().clone());
    }
    z = without;
    let p = tmp.path().join("nohand.npz");
    z.write(&p).unwrap();
    let e = read_grab_sequence(&p).unwrap_err().to_string();
    assert!(e.contains("nohand.npz") && e.contains("rhand"), "{e}");
}
