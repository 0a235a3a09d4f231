//! Synthetic sequences: grasps obey the acceptance rules, motions are smooth and hold the
//! object, generation is deterministic whatever the thread count, and shards built from
//! the sequences hold exactly the fields `toch-field` computes.

use std::path::{Path, PathBuf};

use toch_data::dataset::{BuildConfig, DatasetObject, Prefit, build_dataset, build_dataset_with};
use toch_data::grasp::GraspObject;
use toch_data::motion::{MotionConfig, SynthSequence, synthesize_set};
use toch_data::perturb::{PerturbConfig, Protocol};
use toch_field::{FieldComputer, FieldShard, Manifest, ObjectPoints, SparseField};
use toch_geom::{Mesh, clean, read_mesh};
use toch_mano::{HandModel, Side};

fn mesh(name: &str) -> (Mesh, PathBuf) {
    let path = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/objects")
        .join(format!("{name}.ply"));
    (clean(&read_mesh(&path).unwrap()).unwrap().0, path)
}

fn object(name: &str) -> GraspObject {
    GraspObject::new(name, mesh(name).0, 1).unwrap()
}

fn generate(threads: usize, side: Side) -> Vec<SynthSequence> {
    let objects = vec![object("005_tomato_soup_can"), object("061_foam_brick")];
    let model = HandModel::builtin(side).unwrap();
    let config = MotionConfig {
        frames: (60, 90),
        ..MotionConfig::default()
    };
    let pool = rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap();
    pool.install(|| {
        synthesize_set(&objects, &model, &config, 2, 7, &|| {})
            .unwrap()
            .0
    })
}

#[test]
fn grasps_touch_with_the_thumb_hold_the_object_and_move_smoothly() {
    for side in [Side::Right, Side::Left] {
        let model = HandModel::builtin(side).unwrap();
        let seqs = generate(2, side);
        assert_eq!(seqs.len(), 4);
        for s in &seqs {
            let st = &s.stats;
            assert!(st.digits_in_contact[0], "thumb");
            assert!(st.digits_in_contact.iter().filter(|&&d| d).count() >= 3);
            assert!(st.grasp_penetration_mm <= 2.0);
            assert!(st.max_penetration_mm < 5.0, "{}", st.max_penetration_mm);
            assert!(st.mean_approach_distance_mm > 5.0);
            s.sequence.validate(Some(&model)).unwrap();
            assert_eq!(s.sequence.side, side);
            // Contact labels: none at the start of the approach, many while holding.
            let c = s.sequence.contact.as_ref().unwrap().to_i64().unwrap();
            let v = model.num_vertices();
            let touching = |f: usize| c[f * v..(f + 1) * v].iter().filter(|&&x| x != 0).count();
            assert_eq!(touching(0), 0, "hand starts away from the object");
            let hold = st.approach_frames + st.hold_frames / 2;
            assert!(
                touching(hold) > 10,
                "holding frame {hold}: {}",
                touching(hold)
            );
            // Smooth: no vertex moves faster than 1.2 m/s (4 cm per frame at 30 fps) relative to
            // the object; quick human reaches peak around 1 m/s.
            let verts = s.sequence.hand_vertices_object_frame(&model).unwrap();
            for f in 1..verts.len() {
                let step = verts[f]
                    .iter()
                    .zip(&verts[f - 1])
                    .map(|(a, b)| (*a - *b).length())
                    .fold(0.0, f64::max);
                assert!(
                    step < 0.04,
                    "frame {f} of {:?}: {step} m",
                    (st.approach_frames, st.hold_frames, st.release_frames)
                );
            }
        }
    }
}

#[test]
fn generation_is_identical_on_one_and_two_threads() {
    let a = generate(1, Side::Right);
    let b = generate(2, Side::Right);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert_eq!(
            x.sequence.to_npz().unwrap().to_bytes().unwrap(),
            y.sequence.to_npz().unwrap().to_bytes().unwrap()
        );
    }
}

#[test]
fn shards_hold_the_fields_and_a_rebuild_resumes() {
    let seqs = generate(2, Side::Right);
    let dir = tempfile::tempdir().unwrap();
    let seq_dir = dir.path().join("seq");
    std::fs::create_dir_all(&seq_dir).unwrap();
    let files: Vec<PathBuf> = seqs
        .iter()
        .enumerate()
        .map(|(k, s)| {
            let p = seq_dir.join(format!("s{k}.npz"));
            s.sequence.write(&p).unwrap();
            p
        })
        .collect();
    let objects: Vec<DatasetObject> = ["005_tomato_soup_can", "061_foam_brick"]
        .iter()
        .map(|n| {
            let (m, p) = mesh(n);
            DatasetObject {
                name: n.to_string(),
                mesh: m,
                mesh_path: p.display().to_string(),
            }
        })
        .collect();
    let right = HandModel::builtin(Side::Right).unwrap();
    let left = HandModel::builtin(Side::Left).unwrap();
    let config = BuildConfig {
        num_points: 600,
        noisy_variants: 2,
        split: toch_data::dataset::SplitSpec {
            test: vec!["061_foam_brick".into()],
            val: vec![],
        },
        ..BuildConfig::default()
    };
    let out = dir.path().join("ds");
    let m = build_dataset(&files, &objects, &right, &left, &out, &config, &|| {}).unwrap();
    assert_eq!(m, Manifest::read(&out).unwrap());
    assert_eq!(m.shards.len(), 4);
    assert_eq!(m.counts["test"].clips, 2);
    assert_eq!(m.counts["train"].clips, 2);
    // The clean shard equals the field computed directly.
    let entry = &m.shards[0];
    let shard = FieldShard::read(out.join(&entry.file)).unwrap();
    let seq = toch_field::Sequence::read(seq_dir.join(&shard.sequence)).unwrap();
    let (mesh, _) = mesh(&shard.object);
    let points = ObjectPoints::read(out.join(format!("objects/{}.npz", shard.object))).unwrap();
    let direct = FieldComputer::new(&mesh, &points, &right, config.field)
        .unwrap()
        .compute(&seq.hand_vertices_object_frame(&right).unwrap())
        .unwrap();
    assert_eq!(shard.clean, SparseField::from_field(&direct));
    assert_eq!(shard.noisy.len(), 2);
    assert_ne!(shard.noisy[0], shard.noisy[1], "independent noise draws");
    assert_ne!(shard.noisy[0], shard.clean);
    let windows = toch_field::window_starts(seq.len(), 30, 15);
    assert_eq!(shard.windows, windows);
    // Rebuild: complete shards are kept untouched.
    let stamp = std::fs::metadata(out.join(&entry.file))
        .unwrap()
        .modified()
        .unwrap();
    let again = build_dataset(&files, &objects, &right, &left, &out, &config, &|| {}).unwrap();
    assert_eq!(again, m);
    assert_eq!(
        std::fs::metadata(out.join(&entry.file))
            .unwrap()
            .modified()
            .unwrap(),
        stamp
    );
    // Other settings into the same folder are refused, naming each one, and nothing is
    // touched; so is a folder whose build was interrupted before its manifest.
    let other = BuildConfig {
        seed: 7,
        window: 20,
        ..config.clone()
    };
    for without_manifest in [false, true] {
        if without_manifest {
            std::fs::remove_file(out.join("manifest.json")).unwrap();
        }
        let e = build_dataset(&files, &objects, &right, &left, &out, &other, &|| {})
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("`seed` 0 there, 7 now") && e.contains("`window` 30 there, 20 now"),
            "{e}"
        );
        assert!(!e.contains("noise"), "{e}");
        let after = std::fs::metadata(out.join(&entry.file))
            .unwrap()
            .modified()
            .unwrap();
        assert_eq!(after, stamp);
    }
    // With `overwrite` the folder is rebuilt with the new settings.
    let over = BuildConfig {
        overwrite: true,
        ..other.clone()
    };
    let m7 = build_dataset(&files, &objects, &right, &left, &out, &over, &|| {}).unwrap();
    assert_eq!((m7.seed, m7.window), (7, 20));
    assert_eq!(Manifest::read(&out).unwrap(), m7);
    let rebuilt = FieldShard::read(out.join(&m7.shards[0].file)).unwrap();
    assert_eq!(rebuilt.window, 20);
    // And the same settings again resume it.
    assert_eq!(
        build_dataset(&files, &objects, &right, &left, &out, &other, &|| {}).unwrap(),
        m7
    );
    // A folder recorded before the prefit was a setting (no `prefit` in its record) was
    // built without one, and resumes as such.
    let record = out.join(toch_data::dataset::SETTINGS_FILE);
    let mut old: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(&record).unwrap()).unwrap();
    assert!(old["prefit"].is_null());
    old.as_object_mut().unwrap().remove("prefit").unwrap();
    std::fs::write(&record, old.to_string()).unwrap();
    assert_eq!(
        build_dataset(&files, &objects, &right, &left, &out, &other, &|| {}).unwrap(),
        m7
    );

    // A prefit that maps every perturbed sequence back to the clean one makes every noisy
    // variant the clean field: the noisy fields are computed from the prefit's hand.
    // Variants alternate between the given noise settings, recorded in the manifest.
    let by_file: Vec<(usize, toch_field::Sequence)> = seqs
        .iter()
        .map(|s| (s.sequence.len(), s.sequence.clone()))
        .collect();
    let back_to_clean = |noisy: &toch_field::Sequence, _: &HandModel| {
        by_file
            .iter()
            .find(|(t, s)| *t == noisy.len() && s.obj_transl == noisy.obj_transl)
            .map(|(_, s)| s.clone())
            .ok_or_else(|| "no clean sequence".to_string())
    };
    let mixed = BuildConfig {
        noise: vec![
            PerturbConfig::protocol(Protocol::B, None),
            PerturbConfig::protocol(Protocol::B, None).drifting(),
        ],
        input_hand: "clean".into(),
        prefit_settings: serde_json::json!({"maps": "back to the clean sequence"}),
        ..config.clone()
    };
    let out2 = dir.path().join("ds-prefit");
    let prefit: Prefit = &back_to_clean;
    let m2 = build_dataset_with(
        &files,
        &objects,
        &right,
        &left,
        &out2,
        &mixed,
        Some(prefit),
        &|| {},
    )
    .unwrap();
    assert_eq!(m2.input_hand, "clean");
    assert_eq!(m2.prefit, mixed.prefit_settings);
    assert_eq!(m2.noise.as_array().map(Vec::len), Some(2));
    let shard = FieldShard::read(out2.join(&m2.shards[0].file)).unwrap();
    assert!(shard.noisy.iter().all(|v| *v == shard.clean));
    // A prefit must be named, and a named one given.
    let e = build_dataset(&files, &objects, &right, &left, &out2, &mixed, &|| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("needs a prefit"), "{e}");
    // Shards of another prefit are not mixed in: the folder is refused, naming it.
    let another = BuildConfig {
        prefit_settings: serde_json::json!({"maps": "elsewhere"}),
        ..mixed.clone()
    };
    let e = build_dataset_with(
        &files,
        &objects,
        &right,
        &left,
        &out2,
        &another,
        Some(prefit),
        &|| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("`prefit`") && e.contains("elsewhere"), "{e}");
}
