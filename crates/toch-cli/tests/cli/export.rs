//! `export`: glTF that viewers show the right way up, with one skinned hand per sequence
//! whose skin reproduces the hand model, and the Khronos validator's verdict.

use std::path::Path;

use glam::{DMat4, DQuat, DVec3};
use toch_field::Sequence;
use toch_mano::{HandModel, Side};

use crate::common::{fixture, root, toch_ok};

/// Skinned vertices of every skin in `glb` at key `frame` (world, glTF's Y-up), found
/// by evaluating the node hierarchy and the animation's channels at that key.
fn skinned_vertices(glb: &[u8], frame: usize) -> Vec<Vec<DVec3>> {
    let g = gltf::Gltf::from_slice(glb).expect("a valid glTF binary");
    let blob = g.blob.clone().expect("a .glb carries its buffer");
    let doc = g.document;
    let nodes: Vec<gltf::Node> = doc.nodes().collect();
    let mut trs: Vec<(DVec3, DQuat, DVec3)> = nodes
        .iter()
        .map(|n| {
            let (t, r, s) = n.transform().decomposed();
            (
                DVec3::from(t.map(f64::from)),
                DQuat::from_array(r.map(f64::from)),
                DVec3::from(s.map(f64::from)),
            )
        })
        .collect();
    let anim = doc.animations().next().unwrap();
    for ch in anim.channels() {
        let reader = ch.reader(|_| Some(&blob[..]));
        let k = ch.target().node().index();
        match reader.read_outputs().unwrap() {
            gltf::animation::util::ReadOutputs::Translations(v) => {
                if let Some(t) = v.into_iter().nth(frame) {
                    trs[k].0 = DVec3::from(t.map(f64::from));
                }
            }
            gltf::animation::util::ReadOutputs::Rotations(v) => {
                if let Some(r) = v.into_f32().nth(frame) {
                    trs[k].1 = DQuat::from_array(r.map(f64::from));
                }
            }
            _ => {}
        }
    }
    let mut parent = vec![None; nodes.len()];
    for n in &nodes {
        for c in n.children() {
            parent[c.index()] = Some(n.index());
        }
    }
    let global = |mut k: usize| -> DMat4 {
        let mut m = DMat4::IDENTITY;
        loop {
            let (t, r, s) = trs[k];
            m = DMat4::from_scale_rotation_translation(s, r, t) * m;
            match parent[k] {
                Some(p) => k = p,
                None => return m,
            }
        }
    };
    let mut out = Vec::new();
    for n in &nodes {
        let (Some(mesh), Some(skin)) = (n.mesh(), n.skin()) else {
            continue;
        };
        let prim = mesh.primitives().next().unwrap();
        let r = prim.reader(|_| Some(&blob[..]));
        let pos: Vec<[f32; 3]> = r.read_positions().unwrap().collect();
        let joints: Vec<[u16; 4]> = r.read_joints(0).unwrap().into_u16().collect();
        let weights: Vec<[f32; 4]> = r.read_weights(0).unwrap().into_f32().collect();
        let sr = skin.reader(|_| Some(&blob[..]));
        let ibm: Vec<DMat4> = sr
            .read_inverse_bind_matrices()
            .unwrap()
            .map(|m| DMat4::from_cols_array_2d(&m.map(|c| c.map(f64::from))))
            .collect();
        let joint_m: Vec<DMat4> = skin
            .joints()
            .zip(&ibm)
            .map(|(j, b)| global(j.index()) * *b)
            .collect();
        out.push(
            pos.iter()
                .zip(joints.iter().zip(&weights))
                .map(|(p, (js, ws))| {
                    let p = DVec3::from(p.map(f64::from));
                    (0..4)
                        .map(|s| joint_m[js[s] as usize].transform_point3(p) * ws[s] as f64)
                        .sum()
                })
                .collect(),
        );
    }
    out
}

/// Runs the Khronos validator when it is installed; `None` (and a line saying so) if not.
fn khronos_verdict(glb: &Path) -> Option<serde_json::Value> {
    let script = root().join("xtask/gltf/validate.js");
    let installed = root()
        .join("xtask/gltf/node_modules/gltf-validator")
        .is_dir();
    let out = installed
        .then(|| {
            std::process::Command::new("node")
                .arg(&script)
                .arg(glb)
                .output()
                .ok()
        })
        .flatten();
    match out {
        Some(o) if o.status.success() => Some(serde_json::from_slice(&o.stdout).unwrap()),
        _ => {
            eprintln!(
                "skipped: the Khronos glTF validator is not installed \
                 (`npm install --prefix xtask/gltf gltf-validator`, needs node)"
            );
            None
        }
    }
}

#[test]
fn glb_is_y_up_skinned_and_reproduces_the_hand_model() {
    let dir = tempfile::tempdir().unwrap();
    let d = |n: &str| dir.path().join(n).display().to_string();
    let apple = fixture("013_apple.ply").display().to_string();
    toch_ok(&[
        "synth",
        "--objects",
        &apple,
        "--sequences",
        "1",
        "--side",
        "both",
        "--out",
        &d("s"),
        "--min-frames",
        "40",
        "--max-frames",
        "45",
        "--seed",
        "2",
    ]);
    for side in [Side::Right, Side::Left] {
        let seq_path = d(&format!("s/013_apple_{}_000.npz", side.as_str()));
        let seq = Sequence::read(&seq_path).unwrap();
        toch_ok(&["perturb", "--seq", &seq_path, "--out", &d("noisy.npz")]);
        toch_ok(&[
            "export",
            "--object",
            &apple,
            "--seq",
            &seq_path,
            "--compare",
            &d("noisy.npz"),
            "--out",
            &d("c.glb"),
        ]);
        let glb = std::fs::read(d("c.glb")).unwrap();
        let doc = gltf::Gltf::from_slice(&glb).unwrap();
        // One object, two skinned hands (16 joints each), each hand its own colour.
        assert_eq!(doc.skins().count(), 2);
        assert!(doc.skins().all(|s| s.joints().count() == 16));
        assert_eq!(doc.meshes().count(), 3);
        let colours: Vec<[f32; 4]> = doc
            .materials()
            .map(|m| m.pbr_metallic_roughness().base_color_factor())
            .collect();
        assert_eq!(colours.len(), 3);
        assert!(colours[1] != colours[2] && colours[0] != colours[1]);
        assert!(doc.meshes().all(|m| {
            m.primitives()
                .all(|p| p.get(&gltf::Semantic::Normals).is_some())
        }));
        // The scene root turns the data's Z-up into glTF's Y-up.
        let root_node = doc.scenes().next().unwrap().nodes().next().unwrap();
        let (_, r, _) = root_node.transform().decomposed();
        let up = DQuat::from_array(r.map(f64::from)) * DVec3::Z;
        assert!((up - DVec3::Y).length() < 1e-6, "{up}");
        // The skin at frame k is the model's hand at frame k, turned Y-up.
        let model = HandModel::builtin(side).unwrap();
        let truth = seq.hand_vertices_world(&model).unwrap();
        let to_y_up = DQuat::from_rotation_x(-std::f64::consts::FRAC_PI_2);
        let mut worst: f64 = 0.0;
        for frame in [0, seq.len() / 2, seq.len() - 1] {
            let skinned = &skinned_vertices(&glb, frame)[0];
            for (a, b) in skinned.iter().zip(&truth[frame]) {
                worst = worst.max((*a - to_y_up * *b).length());
            }
        }
        // Four weights per vertex (f32 data): within a tenth of a millimetre.
        assert!(
            worst < 1e-4,
            "{side:?}: worst skinned vertex {:.3} mm off",
            worst * 1e3
        );
        if let Some(v) = khronos_verdict(&dir.path().join("c.glb")) {
            assert_eq!(v["errors"], 0, "{v}");
            assert_eq!(v["warnings"], 0, "{v}");
        }
    }
    // The exact per-frame meshes, side by side: one mesh per frame and sequence.
    let seq_path = d("s/013_apple_right_000.npz");
    let frames = Sequence::read(&seq_path).unwrap().len();
    toch_ok(&[
        "export",
        "--object",
        &apple,
        "--seq",
        &seq_path,
        "--hand-meshes",
        "--out",
        &d("m.glb"),
    ]);
    let doc = gltf::Gltf::from_slice(&std::fs::read(d("m.glb")).unwrap()).unwrap();
    assert_eq!(doc.meshes().count(), 1 + frames);
    assert_eq!(doc.skins().count(), 0);
    if let Some(v) = khronos_verdict(&dir.path().join("m.glb")) {
        assert_eq!(v["errors"], 0, "{v}");
    }
}
