//! Metric properties against exact answers.

use glam::{DVec3, Vec3};
use toch_eval::{EvalConfig, EvalObject, evaluate, solid_intersection_cm3};
use toch_field::Sequence;
use toch_geom::shapes::cuboid;
use toch_mano::{HandModel, HandParams, Side};

#[test]
fn solid_intersection_of_two_boxes_is_their_overlap() {
    let a = cuboid(Vec3::splat(0.04));
    let b = toch_geom::Mesh::new(
        a.vertices()
            .iter()
            .map(|v| *v + Vec3::new(0.02, 0.0, 0.0))
            .collect(),
        a.faces().to_vec(),
    )
    .unwrap();
    // 2 × 4 × 4 cm = 32 cm³.
    for pitch in [0.002, 0.005] {
        let iv = solid_intersection_cm3(&a, &b, pitch).unwrap();
        assert!((iv - 32.0).abs() < 32.0 * 0.1, "{pitch}: {iv}");
    }
    let far = toch_geom::Mesh::new(
        a.vertices().iter().map(|v| *v + Vec3::X).collect(),
        a.faces().to_vec(),
    )
    .unwrap();
    assert_eq!(solid_intersection_cm3(&a, &far, 0.002).unwrap(), 0.0);
}

fn sequence(model: &HandModel, shift: DVec3, turn: f64) -> Sequence {
    let t = 5;
    let rest = HandParams::rest(model);
    Sequence {
        hand_global_orient: vec![DVec3::new(0.0, 0.0, turn); t],
        hand_pose: vec![vec![0.1; model.articulated_len()]; t],
        hand_transl: (0..t)
            .map(|f| DVec3::new(0.0, 0.0, 0.05 + 0.001 * f as f64) + shift)
            .collect(),
        hand_betas: rest.betas,
        side: model.side(),
        obj_global_orient: vec![DVec3::new(0.1, 0.2, 0.0); t],
        obj_transl: vec![DVec3::new(0.3, 0.0, 0.8); t],
        fps: 30.0,
        hand_verts: None,
        hand_joints: None,
        contact: None,
        object_name: None,
    }
}

#[test]
fn pose_errors_follow_their_alignment() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let object = EvalObject::new(&cuboid(Vec3::splat(0.06)), &EvalConfig::default()).unwrap();
    let gt = sequence(&model, DVec3::ZERO, 0.0);
    let same = evaluate(&object, &gt, &gt, &model, &EvalConfig::default()).unwrap();
    assert_eq!(same.all.mpjpe_mm, 0.0);
    assert_eq!(same.all.contact_iou_pct, 100.0);
    // A 7 mm translation (in the world; the object frame is a rotation of it): unaligned
    // error 7 mm, root-aligned and Procrustes 0.
    let shifted = sequence(&model, DVec3::new(0.007, 0.0, 0.0), 0.0);
    let r = evaluate(&object, &shifted, &gt, &model, &EvalConfig::default()).unwrap();
    assert!((r.all.mpjpe_mm - 7.0).abs() < 1e-6, "{}", r.all.mpjpe_mm);
    assert!((r.all.mpvpe_mm - 7.0).abs() < 1e-6);
    assert!(
        r.all.mpjpe_root_mm < 1e-6 && r.all.mpvpe_pa_mm < 1e-6,
        "{:?}",
        r.all
    );
    // A rotation: root-aligned error stays, Procrustes removes it.
    let turned = sequence(&model, DVec3::ZERO, 0.3);
    let r = evaluate(&object, &turned, &gt, &model, &EvalConfig::default()).unwrap();
    assert!(r.all.mpjpe_root_mm > 5.0);
    assert!(r.all.mpjpe_pa_mm < 1e-6, "{}", r.all.mpjpe_pa_mm);
}

#[test]
fn penetration_and_contact_respond_to_the_hand_entering_the_object() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let box_mesh = cuboid(Vec3::splat(0.06));
    let cfg = EvalConfig::default();
    let object = EvalObject::new(&box_mesh, &cfg).unwrap();
    let mut far = sequence(&model, DVec3::ZERO, 0.0);
    far.obj_global_orient = vec![DVec3::ZERO; far.len()];
    far.obj_transl = vec![DVec3::new(0.0, 0.0, -0.5); far.len()];
    let (vals, _) = toch_eval::plausibility(&object, &far, &model, &cfg).unwrap();
    assert!(
        vals.iter()
            .all(|v| v.pd_max_mm == 0.0 && v.iv_cm3[0] == 0.0 && v.contact.iter().all(|c| !c))
    );
    // Move the object into the hand.
    let mut inside = far.clone();
    let palm = model.forward(&inside.hand_params(0)).unwrap().joints[4];
    inside.obj_transl = vec![palm; inside.len()];
    let (vals, _) = toch_eval::plausibility(&object, &inside, &model, &cfg).unwrap();
    assert!(
        vals.iter()
            .all(|v| v.pd_max_mm > 5.0 && v.iv_cm3[0] > 1.0 && v.contact.iter().any(|c| *c))
    );
}
