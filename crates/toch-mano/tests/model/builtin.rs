//! The built-in hand: structure, closedness, exact regressor, shape space.

use glam::DVec3;
use toch_geom::MeshReport;
use toch_mano::{Articulation, HandModel, HandParams, Side};

#[test]
fn builtin_hands_are_closed_mano_structured_models() {
    for side in [Side::Right, Side::Left] {
        let m = HandModel::builtin(side).unwrap();
        assert_eq!(m.side(), side);
        assert_eq!((m.num_vertices(), m.faces().len()), (1159, 2314));
        assert_eq!(m.num_joints(), 16);
        assert_eq!(m.num_betas(), 10);
        assert_eq!(m.num_pca_components(), 45);
        assert_eq!(
            m.parents(),
            &[-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14]
        );
        assert!(m.wrist_ring().is_none(), "the WebXR hand is closed");
        assert!(m.warnings().is_empty(), "{:?}", m.warnings());
        let out = m.forward(&HandParams::rest(&m)).unwrap();
        let mesh = m.sealed_mesh(&out.vertices).unwrap();
        let r = MeshReport::of(&mesh);
        assert!(
            r.watertight && r.manifold && r.winding_consistent && r.volume_m3 > 0.0,
            "{r:?}"
        );
        assert_eq!(r.euler, 2);
        // About 21 cm long.
        let e = r.extents();
        assert!(e.max_element() > 0.19 && e.max_element() < 0.23, "{e:?}");
        // Fingertips are distinct vertices at the ends of the fingers.
        let tips = m.fingertips();
        for t in tips {
            let d = (out.vertices[t as usize] - out.joints[0]).length();
            assert!(d > 0.06, "tip {t} is {d} m from the wrist");
        }
    }
}

#[test]
fn shape_directions_are_orthogonal_and_size_scales_the_hand() {
    let m = HandModel::builtin(Side::Right).unwrap();
    let (nv, s) = (m.num_vertices(), m.num_betas());
    let sd = &m.parts().shapedirs;
    let col = |b: usize| (0..nv * 3).map(move |k| sd[k * s + b]);
    for a in 0..s {
        let na: f64 = col(a).map(|x| x * x).sum::<f64>().sqrt();
        assert!(na > 0.0);
        for b in a + 1..s {
            let nb: f64 = col(b).map(|x| x * x).sum::<f64>().sqrt();
            let c: f64 = col(a).zip(col(b)).map(|(x, y)| x * y).sum::<f64>() / (na * nb);
            assert!(c.abs() < 1e-9, "directions {a} and {b}: cos {c}");
        }
    }
    // β0 = 1 makes the hand 6 % larger about the wrist: joints follow the surface.
    let mut p = HandParams::rest(&m);
    p.betas[0] = 1.0;
    let big = m.forward(&p).unwrap();
    let rest = m.forward(&HandParams::rest(&m)).unwrap();
    let span = |o: &toch_mano::HandOutput| (o.joints[6] - o.joints[0]).length();
    let ratio = span(&big) / span(&rest);
    assert!((ratio - 1.06).abs() < 1e-9, "{ratio}");
    // Posing works and keeps the surface closed.
    let mut p = HandParams::rest(&m);
    let mut pose = vec![0.0; 45];
    for k in 0..15 {
        pose[3 * k + 2] = 0.6; // curl every joint
    }
    p.articulation = Articulation::AxisAngle(pose);
    p.transl = DVec3::new(0.1, 0.0, 0.0);
    let out = m.forward(&p).unwrap();
    let r = MeshReport::of(&m.sealed_mesh(&out.vertices).unwrap());
    assert!(r.watertight);
}

/// The MANO_LEFT bug: a left model whose shapedirs carry the right hand's x sign is
/// detected and fixed on load (and kept as is when the fix is switched off).
#[test]
fn left_shapedirs_bug_is_detected_and_fixed() {
    use toch_formats::{Array, Npz};
    use toch_mano::LoadOptions;
    let left = HandModel::builtin(Side::Right).unwrap().mirrored();
    let p = left.parts();
    let (nv, s) = (left.num_vertices(), left.num_betas());
    let mut buggy = p.shapedirs.clone();
    for i in 0..nv {
        for b in 0..s {
            buggy[i * 3 * s + b] *= -1.0;
        }
    }
    let mut z = Npz::new();
    let flat: Vec<f64> = p.v_template.iter().flat_map(|v| v.to_array()).collect();
    z.insert("v_template", Array::from_f64(&[nv, 3], &flat).unwrap());
    z.insert("shapedirs", Array::from_f64(&[nv, 3, s], &buggy).unwrap());
    let f: Vec<i64> = p.faces.iter().flat_map(|t| t.map(|k| k as i64)).collect();
    z.insert("f", Array::from_i64(&[p.faces.len(), 3], &f).unwrap());
    let mut reg = vec![0.0; 16 * nv];
    for (j, v, w) in &p.j_regressor {
        reg[*j as usize * nv + *v as usize] += w;
    }
    z.insert("J_regressor", Array::from_f64(&[16, nv], &reg).unwrap());
    z.insert("weights", Array::from_f64(&[nv, 16], &p.weights).unwrap());
    let mut kin: Vec<i64> = p.parents.iter().map(|x| *x as i64).collect();
    kin.extend(0..16);
    z.insert("kintree_table", Array::from_i64(&[2, 16], &kin).unwrap());
    let tips: Vec<i64> = p.fingertips.iter().map(|t| *t as i64).collect();
    z.insert("fingertips", Array::from_i64(&[5], &tips).unwrap());
    z.insert("side", Array::from_text("left"));
    let fixed = HandModel::from_npz(&z, "buggy_left.npz", None, LoadOptions::default()).unwrap();
    assert_eq!(fixed.parts().shapedirs, p.shapedirs);
    assert!(
        fixed.warnings().iter().any(|w| w.contains("MANO_LEFT")),
        "{:?}",
        fixed.warnings()
    );
    let kept = HandModel::from_npz(
        &z,
        "buggy_left.npz",
        None,
        LoadOptions {
            fix_left_shapedirs: false,
            ..LoadOptions::default()
        },
    )
    .unwrap();
    assert_eq!(kept.parts().shapedirs, buggy);
    // A correct left model is left alone.
    let mut good = z.clone();
    good.insert(
        "shapedirs",
        Array::from_f64(&[nv, 3, s], &p.shapedirs).unwrap(),
    );
    let same = HandModel::from_npz(&good, "left.npz", None, LoadOptions::default()).unwrap();
    assert_eq!(same.parts().shapedirs, p.shapedirs);
}

#[test]
fn left_is_the_mirror_of_right_and_npz_round_trips() {
    use toch_mano::LoadOptions;
    let right = HandModel::builtin(Side::Right).unwrap();
    let left = HandModel::builtin(Side::Left).unwrap();
    let mirrored = right.mirrored();
    assert_eq!(left.parts().v_template, mirrored.parts().v_template);
    assert_eq!(left.parts().faces, mirrored.parts().faces);
    assert_eq!(left.parts().shapedirs, mirrored.parts().shapedirs);
    let back = HandModel::from_npz(&right.to_npz(), "x", None, LoadOptions::default()).unwrap();
    let (a, b) = (back.parts(), right.parts());
    assert_eq!(
        (&a.v_template, &a.faces, &a.shapedirs, &a.weights),
        (&b.v_template, &b.faces, &b.shapedirs, &b.weights)
    );
    assert_eq!(
        (a.side, &a.name, a.fingertips),
        (b.side, &b.name, b.fingertips)
    );
}
