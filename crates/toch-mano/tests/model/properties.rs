//! Properties of the forward pass and analytic Jacobians (against central finite
//! differences in f64) on a synthetic model.
#![allow(clippy::needless_range_loop)] // index loops mirror the maths here

use crate::common::toy_model;
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toch_geom::MeshReport;
use toch_mano::mirror::{mirror_params, mirror_point};
use toch_mano::{Articulation, HandModel, HandParams, PoseMean};

fn random_params(model: &HandModel, rng: &mut ChaCha8Rng, scale: f64, pca: bool) -> HandParams {
    let n = model.articulated_len();
    HandParams {
        global_orient: DVec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        ) * scale,
        articulation: if pca {
            Articulation::Pca(
                (0..model.num_pca_components())
                    .map(|_| rng.random_range(-1.0..1.0) * scale)
                    .collect(),
            )
        } else {
            Articulation::AxisAngle(
                (0..n)
                    .map(|_| rng.random_range(-1.0..1.0) * scale)
                    .collect(),
            )
        },
        mean: if pca { PoseMean::Model } else { PoseMean::Flat },
        betas: (0..model.num_betas())
            .map(|_| rng.random_range(-2.0..2.0))
            .collect(),
        transl: DVec3::new(0.1, -0.2, 0.3),
    }
}

/// Flattened parameters in `ParamGradient::to_vec` order, and back.
fn flatten(p: &HandParams) -> Vec<f64> {
    let mut v = p.global_orient.to_array().to_vec();
    v.extend(p.transl.to_array());
    match &p.articulation {
        Articulation::AxisAngle(a) | Articulation::Pca(a) => v.extend(a),
    }
    v.extend(&p.betas);
    v
}

fn unflatten(template: &HandParams, x: &[f64]) -> HandParams {
    let mut p = template.clone();
    p.global_orient = DVec3::new(x[0], x[1], x[2]);
    p.transl = DVec3::new(x[3], x[4], x[5]);
    let n = match &p.articulation {
        Articulation::AxisAngle(a) | Articulation::Pca(a) => a.len(),
    };
    let pose = x[6..6 + n].to_vec();
    p.articulation = match &p.articulation {
        Articulation::AxisAngle(_) => Articulation::AxisAngle(pose),
        Articulation::Pca(_) => Articulation::Pca(pose),
    };
    p.betas = x[6 + n..].to_vec();
    p
}

fn objective(model: &HandModel, p: &HandParams, r: &[DVec3], rho: &[DVec3]) -> f64 {
    let out = model.forward(p).unwrap();
    out.vertices
        .iter()
        .zip(r)
        .map(|(v, r)| v.dot(*r))
        .sum::<f64>()
        + out
            .joints
            .iter()
            .zip(rho)
            .map(|(j, r)| j.dot(*r))
            .sum::<f64>()
}

fn check_gradient(model: &HandModel, p: &HandParams, rng: &mut ChaCha8Rng, label: &str) {
    let r: Vec<DVec3> = (0..model.num_vertices())
        .map(|_| {
            DVec3::new(
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
                rng.random_range(-1.0..1.0),
            )
        })
        .collect();
    let rho: Vec<DVec3> = (0..model.num_joints())
        .map(|_| DVec3::new(rng.random(), rng.random(), rng.random()))
        .collect();
    let state = model.forward_state(p).unwrap();
    let g = state.jtr(model, &r, Some(&rho)).to_vec();
    let x = flatten(p);
    assert_eq!(g.len(), x.len());
    // Five-point central differences: truncation O(h⁴), rounding ~1e-11 here.
    let h = 1e-4;
    let at = |k: usize, d: f64| {
        let mut y = x.clone();
        y[k] += d;
        unflatten(p, &y)
    };
    for k in 0..x.len() {
        let f = |d: f64| objective(model, &at(k, d), &r, &rho);
        let fd = (8.0 * (f(h) - f(-h)) - (f(2.0 * h) - f(-2.0 * h))) / (12.0 * h);
        let err = (fd - g[k]).abs() / fd.abs().max(g[k].abs()).max(1e-3);
        assert!(
            err < 1e-6,
            "{label}: parameter {k}: analytic {} vs FD {fd} (rel {err:e})",
            g[k]
        );
    }
    // Per-point Jacobian columns (translation: the identity) against the same finite
    // differences of the point `pick` takes from the forward pass.
    let check_point = |what: &str,
                       jac: toch_mano::PointJacobian,
                       pick: &dyn Fn(&toch_mano::HandOutput) -> DVec3| {
        let mut cols: Vec<DVec3> = jac.global_orient.to_vec();
        cols.extend([DVec3::X, DVec3::Y, DVec3::Z]);
        cols.extend(&jac.pose);
        cols.extend(&jac.betas);
        for k in 0..x.len() {
            let v = |d: f64| pick(&model.forward(&at(k, d)).unwrap());
            let fd = ((v(h) - v(-h)) * 8.0 - (v(2.0 * h) - v(-2.0 * h))) / (12.0 * h);
            let err = (fd - cols[k]).length() / fd.length().max(cols[k].length()).max(1e-3);
            assert!(
                err < 1e-6,
                "{label}: {what} param {k}: {:?} vs FD {fd:?}",
                cols[k]
            );
        }
    };
    for i in [0, model.num_vertices() / 2, model.num_vertices() - 1] {
        check_point(
            &format!("vertex {i}"),
            state.vertex_jacobian(model, i),
            &|o| o.vertices[i],
        );
    }
    for j in 0..model.num_joints() {
        check_point(
            &format!("joint {j}"),
            state.joint_jacobian(model, j),
            &|o| o.joints[j],
        );
    }
    // A subset pass poses those vertices and the joints as the full pass does, and its
    // Jᵀr over residuals on the subset is the full pass's.
    let subset: Vec<u32> = (0..model.num_vertices() as u32).step_by(3).collect();
    let part = model.forward_state_subset(p, &subset).unwrap();
    for (a, b) in part.output.joints.iter().zip(&state.output.joints) {
        assert!((*a - *b).length() < 1e-12, "{label}: subset joints");
    }
    let mut r_sub = vec![DVec3::ZERO; model.num_vertices()];
    for &i in &subset {
        let i = i as usize;
        assert!((part.output.vertices[i] - state.output.vertices[i]).length() < 1e-12);
        r_sub[i] = r[i];
    }
    assert!(
        part.output.vertices[1].x.is_nan(),
        "{label}: unposed vertices are NaN"
    );
    let (gs, gf) = (
        part.jtr(model, &r_sub, Some(&rho)).to_vec(),
        state.jtr(model, &r_sub, Some(&rho)).to_vec(),
    );
    for (a, b) in gs.iter().zip(&gf) {
        assert!(
            (a - b).abs() <= 1e-10 * b.abs().max(1.0),
            "{label}: subset Jᵀr"
        );
    }
    assert!(
        model
            .forward_state_subset(p, &[model.num_vertices() as u32])
            .is_err()
    );
    // From a rest shape computed once, the subset pass is the same to the bit; the rest
    // shape of other betas is refused.
    let shaped = model.shaped(&p.betas).unwrap();
    let via = model.forward_state_shaped(&shaped, p, &subset).unwrap();
    let bits = |v: &[DVec3]| -> Vec<[u64; 3]> {
        v.iter().map(|x| x.to_array().map(f64::to_bits)).collect()
    };
    assert_eq!(
        bits(&via.output.vertices),
        bits(&part.output.vertices),
        "{label}"
    );
    assert_eq!(
        bits(&via.output.joints),
        bits(&part.output.joints),
        "{label}"
    );
    assert_eq!(
        via.jtr(model, &r_sub, Some(&rho)).to_vec(),
        gs,
        "{label}: Jᵀr from the rest shape"
    );
    let mut other = p.clone();
    other.betas = p.betas.iter().map(|b| b + 0.1).collect();
    assert!(
        model
            .forward_state_shaped(&shaped, &other, &subset)
            .is_err()
    );
}

#[test]
fn jacobians_match_finite_differences() {
    let model = toy_model(1);
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    for (scale, pca, label) in [
        (0.8, false, "random axis-angle"),
        (1e-9, false, "near-zero rotations"),
        (0.8, true, "random PCA with model mean"),
    ] {
        let p = random_params(&model, &mut rng, scale, pca);
        check_gradient(&model, &p, &mut rng, label);
    }
    // Near π: every joint turned by ~3.1 rad about a random axis.
    let mut p = random_params(&model, &mut rng, 1.0, false);
    let near_pi = |rng: &mut ChaCha8Rng| {
        let a = DVec3::new(
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
            rng.random_range(-1.0..1.0),
        )
        .normalize();
        a * (std::f64::consts::PI - 1e-3)
    };
    p.global_orient = near_pi(&mut rng);
    let n = model.num_joints() - 1;
    p.articulation =
        Articulation::AxisAngle((0..n).flat_map(|_| near_pi(&mut rng).to_array()).collect());
    check_gradient(&model, &p, &mut rng, "near-pi rotations");
}

#[test]
fn zero_pose_gives_the_shaped_template() {
    let model = toy_model(3);
    let mut p = HandParams::rest(&model);
    let out = model.forward(&p).unwrap();
    for (a, b) in out.vertices.iter().zip(model.v_template()) {
        assert!((*a - *b).length() < 1e-15);
    }
    p.betas = vec![0.5, -1.0, 0.0, 2.0];
    let out = model.forward(&p).unwrap();
    let s = model.num_betas();
    for (i, v) in out.vertices.iter().enumerate() {
        let mut expect = model.v_template()[i];
        for c in 0..3 {
            for b in 0..s {
                expect[c] += model.parts().shapedirs[(i * 3 + c) * s + b] * p.betas[b];
            }
        }
        assert!((*v - expect).length() < 1e-15);
    }
}

#[test]
fn rotating_one_joint_moves_only_its_vertices() {
    let model = toy_model(4);
    let mut no_blend = model.parts().clone();
    no_blend.posedirs.iter_mut().for_each(|x| *x = 0.0); // pose blend shapes move everything
    let model = HandModel::new(no_blend).unwrap();
    let rest = model.forward(&HandParams::rest(&model)).unwrap();
    let nj = model.num_joints();
    for joint in 1..nj {
        let mut p = HandParams::rest(&model);
        let mut pose = vec![0.0; model.articulated_len()];
        // A generic axis, so that no vertex lies on it.
        pose[3 * (joint - 1)] = 0.5;
        pose[3 * (joint - 1) + 1] = 0.3;
        pose[3 * (joint - 1) + 2] = -0.4;
        p.articulation = Articulation::AxisAngle(pose);
        let out = model.forward(&p).unwrap();
        // Joints in the subtree of `joint`:
        let mut subtree = vec![false; nj];
        for k in 0..nj {
            let mut a = k as i32;
            while a >= 0 {
                if a as usize == joint {
                    subtree[k] = true;
                }
                a = model.parents()[a as usize];
            }
        }
        for i in 0..model.num_vertices() {
            let weighted = (0..nj).any(|k| subtree[k] && model.weight(i, k) > 0.0);
            let moved = (out.vertices[i] - rest.vertices[i]).length() > 1e-12;
            assert_eq!(moved, weighted, "joint {joint}, vertex {i}");
        }
    }
}

#[test]
fn mirroring_twice_is_the_identity_and_poses_mirror() {
    let model = toy_model(5);
    let twice = model.mirrored().mirrored();
    assert_eq!(twice.parts().v_template, model.parts().v_template);
    assert_eq!(twice.parts().faces, model.parts().faces);
    assert_eq!(twice.parts().shapedirs, model.parts().shapedirs);
    assert_eq!(twice.parts().posedirs, model.parts().posedirs);
    assert_eq!(twice.parts().pca_components, model.parts().pca_components);
    let left = model.mirrored();
    assert_eq!(left.side(), model.side().opposite());
    let mut rng = ChaCha8Rng::seed_from_u64(6);
    for pca in [false, true] {
        let p = random_params(&model, &mut rng, 0.9, pca);
        let a = model.forward(&p).unwrap();
        let b = left.forward(&mirror_params(&p)).unwrap();
        for (x, y) in a.vertices.iter().zip(&b.vertices) {
            assert!((mirror_point(*x) - *y).length() < 1e-12);
        }
        for (x, y) in a.joints.iter().zip(&b.joints) {
            assert!((mirror_point(*x) - *y).length() < 1e-12);
        }
    }
}

#[test]
fn sealed_hand_is_closed_on_both_sides() {
    let model = toy_model(7);
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    for m in [model.clone(), model.mirrored()] {
        let p = random_params(&m, &mut rng, 0.5, false);
        let out = m.forward(&p).unwrap();
        let sealed = m.sealed_mesh(&out.vertices).unwrap();
        let r = MeshReport::of(&sealed);
        assert!(r.watertight && r.winding_consistent && r.manifold, "{r:?}");
        assert_eq!(r.euler, 2);
        assert!(r.volume_m3 > 0.0, "outward: {}", r.volume_m3);
        assert_eq!(sealed.num_vertices(), m.num_vertices() + 1);
    }
}

#[test]
fn bad_parameters_are_errors() {
    let model = toy_model(9);
    let mut p = HandParams::rest(&model);
    p.articulation = Articulation::AxisAngle(vec![0.0; 5]);
    assert!(model.forward(&p).is_err());
    let mut p = HandParams::rest(&model);
    p.transl.x = f64::NAN;
    assert!(model.forward(&p).is_err());
    let mut p = HandParams::rest(&model);
    p.betas = vec![0.0; 99];
    assert!(model.forward(&p).is_err());
    let mut p = HandParams::rest(&model);
    p.articulation = Articulation::Pca(vec![0.0; 99]);
    assert!(model.forward(&p).is_err());
}
