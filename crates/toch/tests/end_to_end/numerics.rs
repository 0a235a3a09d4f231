//! Numerically awkward input through the whole pipeline (field → network → fit → the
//! written sequence): rotations at and near 0 and π, objects with zero-area triangles,
//! and hands far outside the object's bounding box. No output may hold NaN or infinity.

use std::f64::consts::PI;
use std::path::Path;

use candle_core::Device;
use glam::{DVec3, Vec3};
use toch::{RefineOptions, refine};
use toch_eval::{EvalConfig, EvalObject, evaluate};
use toch_field::Sequence;
use toch_geom::{Mesh, clean, read_mesh};
use toch_mano::{HandModel, Side};

fn cube() -> Mesh {
    let p =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/objects/077_rubiks_cube.ply");
    clean(&read_mesh(&p).unwrap()).unwrap().0
}

/// 12 frames whose orientations and articulations sweep the awkward angles.
fn awkward_sequence(model: &HandModel, offset: DVec3) -> Sequence {
    let frames = 12;
    let pose_len = 3 * (model.num_joints() - 1);
    let angles = [
        0.0,
        1e-12,
        1e-8,
        1e-4,
        PI / 2.0,
        PI - 1e-4,
        PI - 1e-8,
        PI,
        PI + 1e-8,
        2.0 * PI,
        3.0,
        1e-6,
    ];
    let axis = DVec3::new(1.0, 2.0, -0.5).normalize();
    Sequence {
        hand_global_orient: angles.iter().map(|a| axis * *a).collect(),
        hand_pose: angles
            .iter()
            .map(|a| {
                (0..pose_len)
                    .map(|k| if k % 3 == 0 { *a } else { 0.0 })
                    .collect()
            })
            .collect(),
        hand_transl: (0..frames)
            .map(|t| offset + DVec3::new(0.0, 0.004 * t as f64, 0.0))
            .collect(),
        hand_betas: vec![0.0; model.num_betas()],
        side: model.side(),
        obj_global_orient: angles
            .iter()
            .rev()
            .map(|a| DVec3::new(axis.y, axis.z, axis.x) * *a)
            .collect(),
        obj_transl: vec![DVec3::ZERO; frames],
        fps: 30.0,
        hand_verts: None,
        hand_joints: None,
        contact: None,
        object_name: None,
    }
}

fn assert_finite(seq: &Sequence, what: &str) {
    let verts = seq.hand_verts.as_ref().expect("vertices written");
    let joints = seq.hand_joints.as_ref().expect("joints written");
    assert!(
        verts.iter().chain(joints).flatten().all(|v| v.is_finite()),
        "{what}: vertices"
    );
    let params = seq
        .hand_global_orient
        .iter()
        .chain(&seq.hand_transl)
        .all(|v| v.is_finite())
        && seq.hand_pose.iter().flatten().all(|x| x.is_finite());
    assert!(params, "{what}: parameters");
}

fn options() -> RefineOptions {
    RefineOptions {
        num_points: 300,
        ..RefineOptions::default()
    }
}

#[test]
fn awkward_rotations_and_far_hands_give_finite_output() {
    let object = cube();
    let device = Device::Cpu;
    let ck = toch::default_checkpoint(&device).unwrap();
    let config = EvalConfig::default();
    let eval_object = EvalObject::new(&object, &config).unwrap();
    for side in [Side::Right, Side::Left] {
        let model = HandModel::builtin(side).unwrap();
        // Touching distance, then 3 m and 1 km from the object.
        for offset in [
            DVec3::new(0.0, 0.0, 0.06),
            DVec3::new(3.0, 0.0, 0.0),
            DVec3::new(0.0, -1000.0, 0.0),
        ] {
            let seq = awkward_sequence(&model, offset);
            let what = format!("{side:?} at {offset}");
            let r = refine(&seq, &object, &model, &ck, &options(), &device).unwrap();
            assert_finite(&r.sequence, &what);
            // The input's own field, as refine computed it before freeing it.
            let points = toch_field::ObjectPoints::sample(&object, 300, 0).unwrap();
            let fc = toch_field::FieldComputer::new(
                &object,
                &points,
                &model,
                toch_field::FieldConfig::default(),
            )
            .unwrap();
            let input = fc
                .compute(&seq.hand_vertices_object_frame(&model).unwrap())
                .unwrap();
            assert!(
                input.d.iter().flatten().all(|d| d.is_finite())
                    && r.target_field
                        .as_ref()
                        .unwrap()
                        .d
                        .iter()
                        .flatten()
                        .all(|d| d.is_finite()),
                "{what}"
            );
            let report = evaluate(&eval_object, &r.sequence, &seq, &model, &config).unwrap();
            let json = serde_json::to_string(&report).unwrap();
            assert!(
                !json.contains("NaN") && !json.contains("null"),
                "{what}: {json}"
            );
        }
    }
}

#[test]
fn zero_area_triangles_in_the_object_are_harmless() {
    // The cube with degenerate triangles appended: a repeated vertex, three collinear
    // vertices and a needle; the mesh stays closed (they add no boundary edges in pairs).
    let cube = cube();
    let mut vertices = cube.vertices().to_vec();
    let mut faces = cube.faces().to_vec();
    let a = vertices.len() as u32;
    let v0 = vertices[0];
    vertices.extend([v0 + Vec3::X * 1e-3, v0 + Vec3::X * 2e-3]);
    faces.extend([[0, 0, 1], [0, a, a + 1], [a, a + 1, 0], [0, a + 1, a]]);
    let object = Mesh::new(vertices, faces).unwrap();
    assert!(object.face_area(object.num_faces() - 1) < 1e-12);
    let device = Device::Cpu;
    let ck = toch::default_checkpoint(&device).unwrap();
    let model = HandModel::builtin(Side::Right).unwrap();
    let seq = awkward_sequence(&model, DVec3::new(0.0, 0.0, 0.06));
    match refine(&seq, &object, &model, &ck, &options(), &device) {
        Ok(r) => assert_finite(&r.sequence, "degenerate triangles"),
        // Refusing is acceptable only with the open-mesh advice, never a NaN or a panic.
        Err(e) => assert!(e.to_string().contains("clean"), "{e}"),
    }
    // Through the cleaning every command applies, the object is accepted.
    let (cleaned, _) = clean(&object).unwrap();
    let r = refine(&seq, &cleaned, &model, &ck, &options(), &device).unwrap();
    assert_finite(&r.sequence, "cleaned degenerate triangles");
}
