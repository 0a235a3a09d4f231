//! Fitting: the objective's gradient against finite differences, and recovery of ground-
//! truth hands from their own fields (built-in hand on a YCB fixture).

#[path = "../benches/common/mod.rs"]
mod common;

use common::{field_of, ground_truth, perturbed, push_toward};
use glam::DVec3;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use toch_field::{CanonicalTemplate, FieldComputer, FieldConfig, ObjectPoints};
use toch_fit::{
    FitConfig, FitWeights, Objective, PoseParam, correspondences, correspondences_within,
    fit_sequence,
};
use toch_mano::{HandModel, Side};

#[test]
fn objective_gradient_matches_finite_differences() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, seq) = ground_truth(&model, 4);
    let field = field_of(&apple, &seq, &model, 600);
    let template = CanonicalTemplate::new(&model).unwrap();
    let corrs = correspondences(&field, &template);
    assert!(corrs.iter().all(|c| c.len() > 30));
    // Official terms, then with the optional data terms pulling toward an input.
    let with_input = FitWeights {
        input_transl: 3.0,
        input_pose: 0.5,
        input_shape: 2.0,
        ..FitWeights::default()
    };
    // And the robust correspondence term, at a scale the random point's residuals
    // straddle.
    let robust = FitWeights {
        corr_scale_m: 0.05,
        ..FitWeights::default()
    };
    for (pose, weights) in [
        (PoseParam::AxisAngle, FitWeights::default()),
        (PoseParam::Pca(12), FitWeights::default()),
        (PoseParam::AxisAngle, with_input),
        (PoseParam::AxisAngle, robust),
    ] {
        let obj = Objective::new(&model, &template.faces, &corrs, weights, pose);
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let x: Vec<f64> = (0..obj.len())
            .map(|_| rng.random_range(-0.3..0.3))
            .collect();
        let obj = if weights.input_pose > 0.0 {
            obj.with_anchor(x.iter().map(|v| v * 0.5 + 0.01).collect())
        } else {
            obj
        };
        assert_gradient_matches(&obj, &x, 7, &format!("{pose:?}"));
    }
}

/// Evaluating in blocks of frames (to bound memory) changes nothing, to the bit: with
/// every term on, over blocks that split the accelerations' reach in every way.
#[test]
fn evaluation_in_blocks_of_frames_is_exact() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, seq) = ground_truth(&model, 9);
    let field = field_of(&apple, &seq, &model, 400);
    let template = CanonicalTemplate::new(&model).unwrap();
    let corrs = correspondences(&field, &template);
    let weights = FitWeights {
        input_transl: 3.0,
        input_pose: 0.5,
        ..FitWeights::default()
    };
    let obj = Objective::new(
        &model,
        &template.faces,
        &corrs,
        weights,
        PoseParam::AxisAngle,
    );
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let x: Vec<f64> = (0..obj.len())
        .map(|_| rng.random_range(-0.3..0.3))
        .collect();
    let obj = obj.with_anchor(x.iter().map(|v| v * 0.5 + 0.01).collect());
    let whole = obj.evaluate_in_blocks(&x, usize::MAX);
    assert!(whole.cost > 0.0 && whole.gradient.iter().any(|g| *g != 0.0));
    for block in [1, 2, 3, 4, 8, 9] {
        let e = obj.evaluate_in_blocks(&x, block);
        assert_eq!(e.cost.to_bits(), whole.cost.to_bits(), "block {block}");
        assert_eq!(
            e.corr_mse.to_bits(),
            whole.corr_mse.to_bits(),
            "block {block}"
        );
        let bits = |g: &[f64]| g.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&e.gradient), bits(&whole.gradient), "block {block}");
    }
}

/// Every `stride`-th entry of the objective's gradient at `x` against fourth-order
/// central differences (relative error < 1e-5).
fn assert_gradient_matches(obj: &Objective, x: &[f64], stride: usize, what: &str) {
    let g = obj.evaluate(x).gradient;
    let h = 1e-5;
    for k in (0..x.len()).step_by(stride) {
        let f = |d: f64| {
            let mut y = x.to_vec();
            y[k] += d;
            obj.evaluate(&y).cost
        };
        let fd = (8.0 * (f(h) - f(-h)) - (f(2.0 * h) - f(-2.0 * h))) / (12.0 * h);
        let err = (fd - g[k]).abs() / fd.abs().max(g[k].abs()).max(1e-6);
        assert!(err < 1e-5, "{what} param {k}: analytic {} vs FD {fd}", g[k]);
    }
}

/// The observability weighting keeps the objective one smooth function (its gradient
/// still matches finite differences), changes nothing where the field sees nothing, and
/// weakens the other terms where it does.
#[test]
fn observability_weighting_is_exact_and_only_acts_where_the_field_sees() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, seq) = ground_truth(&model, 4);
    let field = field_of(&apple, &seq, &model, 600);
    let template = CanonicalTemplate::new(&model).unwrap();
    let mut corrs = correspondences(&field, &template);
    assert!(corrs.len() >= 3);
    // One frame the field does not see, so the gains differ across frames.
    corrs[1].clear();
    let weights = |lambda: f64| FitWeights {
        input_transl: 3.0,
        input_pose: 0.5,
        observability: lambda,
        ..FitWeights::default()
    };
    fn objective<'a>(
        model: &'a HandModel,
        faces: &'a [[u32; 3]],
        corrs: &'a [Vec<toch_fit::Correspondence>],
        weights: FitWeights,
        x0: &[f64],
    ) -> Objective<'a> {
        Objective::new(model, faces, corrs, weights, PoseParam::AxisAngle)
            .with_anchor(x0.to_vec())
            .with_observability(x0)
    }
    let n = Objective::new(
        &model,
        &template.faces,
        &corrs,
        weights(0.0),
        PoseParam::AxisAngle,
    )
    .len();
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let x0: Vec<f64> = (0..n).map(|_| rng.random_range(-0.2..0.2)).collect();
    let x: Vec<f64> = x0.iter().map(|v| v * 0.8 + 0.02).collect();
    let faces = &template.faces;
    let obj = objective(&model, faces, &corrs, weights(100.0), &x0);
    assert_gradient_matches(&obj, &x, 5, "observability");
    // Seen frames: every term but the correspondences' weighs less, so the cost away
    // from the input is lower than with fixed weights.
    let fixed = objective(&model, faces, &corrs, weights(0.0), &x0);
    assert!(obj.evaluate(&x).cost < fixed.evaluate(&x).cost);
    // Nothing seen: the weighting is the identity.
    let none: Vec<Vec<toch_fit::Correspondence>> = corrs.iter().map(|_| Vec::new()).collect();
    let a = objective(&model, faces, &none, weights(100.0), &x0).evaluate(&x);
    let b = objective(&model, faces, &none, weights(0.0), &x0).evaluate(&x);
    assert_eq!(a.cost, b.cost);
    assert_eq!(a.gradient, b.gradient);
}

/// Per-correspondence weights: the gradient stays exact with mixed weights; a weight
/// scales its residual's share exactly (all at 0.5 is the correspondence weight halved);
/// and a correspondence at weight 0 is one left out (the term being a mean over the
/// number of correspondences, its weight rescaled by the share kept).
#[test]
fn correspondence_weights_scale_their_residuals() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, seq) = ground_truth(&model, 3);
    let field = field_of(&apple, &seq, &model, 600);
    let template = CanonicalTemplate::new(&model).unwrap();
    let corrs = correspondences(&field, &template);
    let total: usize = corrs.iter().map(Vec::len).sum();
    assert!(total >= 20, "{total} correspondences");
    let faces = &template.faces;
    let weights = |corr: f64| FitWeights {
        corr,
        ..FitWeights::default()
    };
    let objective = |corrs: &[Vec<toch_fit::Correspondence>], corr: f64| {
        let obj = Objective::new(&model, faces, corrs, weights(corr), PoseParam::AxisAngle);
        let n = obj.len();
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        let x: Vec<f64> = (0..n).map(|_| rng.random_range(-0.15..0.15)).collect();
        obj.evaluate(&x)
    };
    let reweighted = |w: &dyn Fn(usize, usize) -> f32| -> Vec<Vec<toch_fit::Correspondence>> {
        corrs
            .iter()
            .enumerate()
            .map(|(t, f)| {
                f.iter()
                    .enumerate()
                    .map(|(i, c)| toch_fit::Correspondence {
                        weight: w(t, i),
                        ..*c
                    })
                    .collect()
            })
            .collect()
    };
    let close = |a: &toch_fit::Evaluation, b: &toch_fit::Evaluation, what: &str| {
        assert!(
            (a.cost - b.cost).abs() <= 1e-9 * a.cost.abs(),
            "{what}: cost {} vs {}",
            a.cost,
            b.cost
        );
        for (k, (p, q)) in a.gradient.iter().zip(&b.gradient).enumerate() {
            assert!(
                (p - q).abs() <= 1e-9 * p.abs().max(q.abs()).max(1e-6),
                "{what}: gradient {k}: {p} vs {q}"
            );
        }
    };
    // Every weight 1 is the unweighted objective the fits always had (the field has no
    // confidence).
    assert!(corrs.iter().flatten().all(|c| c.weight == 1.0));
    // Halved.
    close(
        &objective(&reweighted(&|_, _| 0.5), 20.0),
        &objective(&corrs, 10.0),
        "all at 0.5",
    );
    // Every other correspondence at weight 0, against those left out.
    let zeroed = reweighted(&|_, i| if i % 2 == 0 { 1.0 } else { 0.0 });
    let kept: Vec<Vec<toch_fit::Correspondence>> = corrs
        .iter()
        .map(|f| f.iter().step_by(2).copied().collect())
        .collect();
    let n_kept: usize = kept.iter().map(Vec::len).sum();
    close(
        &objective(&zeroed, 20.0),
        &objective(&kept, 20.0 * n_kept as f64 / total as f64),
        "weight 0",
    );
    // Mixed weights: the gradient is the cost's.
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mixed_w: Vec<Vec<f32>> = corrs
        .iter()
        .map(|f| f.iter().map(|_| rng.random_range(0.0..1.0)).collect())
        .collect();
    let mixed = reweighted(&|t, i| mixed_w[t][i]);
    let obj = Objective::new(&model, faces, &mixed, weights(20.0), PoseParam::AxisAngle);
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let x: Vec<f64> = (0..obj.len())
        .map(|_| rng.random_range(-0.15..0.15))
        .collect();
    assert_gradient_matches(&obj, &x, 7, "mixed weights");
}

/// A fit that no correspondence reaches (refine's temporal fit) keeps the input's shape
/// through the shape data term; without it the shape prior alone acts on β and returns
/// the mean shape, whatever hand the input had.
#[test]
fn a_fit_without_correspondences_keeps_the_input_shape() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (_, mut seq) = ground_truth(&model, 6);
    let betas = vec![1.2, -0.9, 0.6, -0.4, 0.3, 0.8, -0.5, 0.2, -0.7, 0.4];
    seq.hand_betas = betas.clone();
    let init: Vec<_> = (0..seq.len()).map(|f| seq.hand_params(f)).collect();
    let template = CanonicalTemplate::new(&model).unwrap();
    let none = vec![Vec::new(); seq.len()];
    let fitted_betas = |input_shape: f64| {
        let mut config = FitConfig::default();
        config.weights.input_shape = input_shape;
        let (out, _) = toch_fit::fit_window(&model, &template, &none, &init, &config).unwrap();
        out[0].betas.clone()
    };
    let norm = |b: &[f64]| b.iter().map(|v| v * v).sum::<f64>().sqrt();
    let off = |b: &[f64]| {
        let d: Vec<f64> = b.iter().zip(&betas).map(|(a, b)| a - b).collect();
        norm(&d) / norm(&betas)
    };
    // Refine's weight.
    let kept = fitted_betas(0.1);
    assert!(off(&kept) < 0.02, "β {kept:?}, {:.3} off", off(&kept));
    let lost = fitted_betas(0.0);
    assert!(
        norm(&lost) < 0.2 * norm(&betas),
        "without the term: β {lost:?}"
    );
}

/// Weights are refused by name: unknown names, NaN, infinities and negatives.
#[test]
fn weights_are_checked_by_name() {
    let mut w = FitWeights::default();
    w.assign("observability = 10").unwrap();
    assert_eq!(w.observability, 10.0);
    w.set("corr", 3.0).unwrap();
    assert_eq!(w.corr, 3.0);
    for (bad, says) in [
        ("corrr=1", "unknown fitting weight `corrr`"),
        ("pose=-1", "`pose` must be a finite number ≥ 0"),
        ("shape=NaN", "`shape` must be a finite number ≥ 0"),
        (
            "joint_accel=inf",
            "`joint_accel` must be a finite number ≥ 0",
        ),
        ("input_pose=abc", "`input_pose` must be a number"),
        ("corr", "NAME=VALUE"),
    ] {
        let e = w.clone().assign(bad).unwrap_err().to_string();
        assert!(e.contains(says), "{bad}: {e}");
    }
    assert_eq!(w.named().len(), 13);
    let nan = FitWeights {
        penetration: f64::NAN,
        ..FitWeights::default()
    };
    assert!(
        nan.validate()
            .unwrap_err()
            .to_string()
            .contains("`penetration`")
    );
}

/// Default weights with every term of the official objective off and the object's terms
/// at `penetration` and `contact`: the object's terms alone.
fn object_terms_only(penetration: f64, contact: f64) -> FitWeights {
    FitWeights {
        corr: 0.0,
        pose_velocity: 0.0,
        joint_accel: 0.0,
        shape: 0.0,
        pose: 0.0,
        penetration,
        contact,
        ..FitWeights::default()
    }
}

/// The parameter vector of `obj` (axis-angle) holding `seq`'s hand, shape 0.
fn parameters_of(obj: &Objective, model: &HandModel, seq: &toch_field::Sequence) -> Vec<f64> {
    let mut x = vec![0.0; obj.len()];
    let (s, fl) = (model.num_betas(), 6 + model.articulated_len());
    for t in 0..seq.len() {
        let o = s + t * fl;
        x[o..o + 3].copy_from_slice(&seq.hand_global_orient[t].to_array());
        x[o + 3..o + 6].copy_from_slice(&seq.hand_transl[t].to_array());
        x[o + 6..o + fl].copy_from_slice(&seq.hand_pose[t]);
    }
    x
}

/// The gradient of a term through the object's sampled SDF against central differences
/// at parameters `ks`: the SDF is f32 and piecewise trilinear, so coarser steps and a
/// looser bound than [`assert_gradient_matches`]; each error is relative to the larger
/// of the two values, or to `floor` if that is larger.
fn assert_sdf_gradient_matches(obj: &Objective, x: &[f64], ks: &[usize], floor: f64) {
    let g = obj.evaluate(x).gradient;
    let h = 2e-5;
    for &k in ks {
        let f = |d: f64| {
            let mut y = x.to_vec();
            y[k] += d;
            obj.evaluate(&y).cost
        };
        let fd = (f(h) - f(-h)) / (2.0 * h);
        let err = (fd - g[k]).abs() / fd.abs().max(g[k].abs()).max(floor);
        assert!(err < 3e-2, "param {k}: analytic {} vs FD {fd}", g[k]);
    }
}

/// The penetration term's gradient (through the sampled SDF's interpolant) against
/// finite differences, on a hand pushed 8 mm into the apple, and a fit with the term that
/// pulls the hand out while a fit without it leaves it inside.
#[test]
fn penetration_gradient_and_effect() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, mut seq) = ground_truth(&model, 4);
    let grid = toch_fit::penetration_grid(&apple).unwrap();
    let field = field_of(&apple, &seq, &model, 600);
    let template = CanonicalTemplate::new(&model).unwrap();
    let corrs = correspondences(&field, &template);
    // Push the hand toward the apple's centre.
    let push = push_toward(&apple, &seq, &model, 0.008);
    seq.hand_transl.iter_mut().for_each(|t| *t += push);
    let depth = |s: &toch_field::Sequence| -> f64 {
        let v = s.hand_vertices_world(&model).unwrap();
        v.iter()
            .flatten()
            .filter_map(|p| grid.sample(p.as_vec3()).map(|(d, _)| (-d).max(0.0) as f64))
            .fold(0.0, f64::max)
    };
    let before = depth(&seq);
    assert!(before > 0.004, "the pushed hand penetrates ({before} m)");
    let only = object_terms_only(100.0, 0.0);
    let obj = Objective::new(&model, &template.faces, &corrs, only, PoseParam::AxisAngle)
        .with_object(&grid, false);
    let x = parameters_of(&obj, &model, &seq);
    let e = obj.evaluate(&x);
    assert!(e.cost > 0.0);
    let (s, fl) = (model.num_betas(), 6 + model.articulated_len());
    let ks = [s, s + 1, s + 2, s + 3, s + 4, s + 5, s + 8, s + fl + 4];
    assert_sdf_gradient_matches(&obj, &x, &ks, 1e-12);
    // Fitting the pushed hand to the field with and without the term.
    let plain = FitConfig::default();
    let with = FitConfig {
        weights: FitWeights {
            penetration: 100.0,
            ..FitWeights::default()
        },
        ..plain
    };
    assert!(
        fit_sequence(&model, &field, &seq, &with).is_err(),
        "needs the object"
    );
    let (a, _) =
        toch_fit::fit_sequence_with_object(&model, &field, &seq, &plain, Some(&grid)).unwrap();
    let (b, _) =
        toch_fit::fit_sequence_with_object(&model, &field, &seq, &with, Some(&grid)).unwrap();
    let (da, db) = (depth(&a), depth(&b));
    eprintln!(
        "deepest vertex: pushed {:.2} mm, fitted {:.2} mm, with the term {:.2} mm",
        before * 1e3,
        da * 1e3,
        db * 1e3
    );
    assert!(
        db < da,
        "deepest vertex {db} m with the term, {da} m without"
    );
}

/// Ground truth perturbed by the official noise (1 cm translation, 0.05 rad orientation,
/// articulation noise equal in norm to σ = 0.3 on 24 PCA coefficients), fitted to its own
/// field. What the field observes (the vertices of the triangles that carry
/// correspondences) is recovered to 0.5 mm; the whole hand improves at least tenfold. The
/// issue's target of MPVPE ≤ 1 mm over *all* vertices is not met on this placement (a
/// flat hand against an apple): fingers far from the object have no correspondences and
/// are set by the priors (see the closing note of the fitting issue).
#[test]
fn recovers_ground_truth_from_its_own_field() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let t = 8;
    let (apple, gt) = ground_truth(&model, t);
    let field = field_of(&apple, &gt, &model, 2000);
    let template = CanonicalTemplate::new(&model).unwrap();
    let corrs = correspondences(&field, &template);
    let noisy = perturbed(&gt, 7);
    // The official objective: the default's weak pull toward the (noisy) input is
    // measured elsewhere (docs/BENCHMARKS.md); this is recovery from the field alone.
    let cfg = FitConfig {
        stage2: toch_fit::Solver::lbfgs(800),
        weights: FitWeights::official(),
        ..FitConfig::default()
    };
    let (fitted, report) = fit_sequence(&model, &field, &noisy, &cfg).unwrap();
    eprintln!("{report:?}");
    assert!(report.corr_rmse_m < 5e-4, "{report:?}");
    let gt_v = gt.hand_vertices_world(&model).unwrap();
    let fit_v = fitted.hand_verts.as_ref().unwrap();
    let in_v = noisy.hand_vertices_world(&model).unwrap();
    let mpvpe = |a: &[DVec3], b: &[DVec3]| {
        a.iter()
            .zip(b)
            .map(|(x, y)| (*x - *y).length())
            .sum::<f64>()
            / a.len() as f64
    };
    let nv = model.num_vertices();
    for f in 0..t {
        let mut observed = vec![false; nv];
        for c in &corrs[f] {
            for k in template.faces[c.triangle as usize] {
                if (k as usize) < nv {
                    observed[k as usize] = true;
                }
            }
        }
        let obs: Vec<usize> = (0..nv).filter(|i| observed[*i]).collect();
        let obs_err = obs
            .iter()
            .map(|i| (fit_v[f][*i] - gt_v[f][*i]).length())
            .sum::<f64>()
            / obs.len() as f64;
        let (before, after) = (mpvpe(&in_v[f], &gt_v[f]), mpvpe(&fit_v[f], &gt_v[f]));
        eprintln!(
            "frame {f}: {} correspondences, MPVPE {:.2} mm -> {:.2} mm; observed vertices ({}) {:.3} mm",
            corrs[f].len(),
            before * 1e3,
            after * 1e3,
            obs.len(),
            obs_err * 1e3
        );
        assert!(
            obs_err <= 5e-4,
            "frame {f}: observed-vertex error {obs_err:e} m"
        );
        assert!(after * 10.0 <= before, "frame {f}: {before:e} -> {after:e}");
    }
}

/// Mirror equivariance, penetration term included: a left hand on the x-mirrored apple,
/// started from the mirror of the right hand's start, fits to the mirror of the right
/// hand's fit (left hands are fitted in the field's mirrored frame and the object's SDF
/// is then queried mirrored).
#[test]
fn left_hands_fit_as_the_mirror_of_right_hands() {
    use toch_mano::mirror::mirror_params;
    let right = HandModel::builtin(Side::Right).unwrap();
    let left = HandModel::builtin(Side::Left).unwrap();
    // Moved 5 cm along x, so that the mirrored apple is nowhere near the apple.
    let (apple, mut gt) = ground_truth(&right, 4);
    let shift = DVec3::new(0.05, 0.0, 0.0);
    let apple = toch_geom::Mesh::new(
        apple
            .vertices()
            .iter()
            .map(|v| *v + shift.as_vec3())
            .collect(),
        apple.faces().to_vec(),
    )
    .unwrap();
    gt.hand_transl.iter_mut().for_each(|t| *t += shift);
    let mirror_mesh = toch_geom::Mesh::new(
        apple
            .vertices()
            .iter()
            .map(|v| glam::Vec3::new(-v.x, v.y, v.z))
            .collect(),
        apple.faces().iter().map(|[a, b, c]| [*a, *c, *b]).collect(),
    )
    .unwrap();
    let pts = ObjectPoints::sample(&apple, 600, 0).unwrap();
    let mirror_seq = |s: &toch_field::Sequence| {
        let mut m = s.clone();
        m.side = Side::Left;
        for f in 0..s.len() {
            let p = mirror_params(&s.hand_params(f));
            m.hand_global_orient[f] = p.global_orient;
            m.hand_transl[f] = p.transl;
            if let toch_mano::Articulation::AxisAngle(a) = p.articulation {
                m.hand_pose[f] = a;
            }
        }
        m
    };
    // A start pushed 8 mm into the apple, so the penetration term matters.
    let mut start_r = perturbed(&gt, 3);
    let push = push_toward(&apple, &gt, &right, 0.008);
    start_r.hand_transl.iter_mut().for_each(|t| *t += push);
    let (gt_l, start_l) = (mirror_seq(&gt), mirror_seq(&start_r));
    let field_r = field_of(&apple, &gt, &right, 600);
    let field_l = FieldComputer::new(&mirror_mesh, &pts.mirrored(), &left, FieldConfig::default())
        .unwrap()
        .compute(&gt_l.hand_vertices_object_frame(&left).unwrap())
        .unwrap();
    assert!(field_l.mirrored && !field_r.mirrored);
    // A margin that makes the x-span of the grid a whole number of cells, so the two
    // grids' nodes are mirror images of each other (otherwise their interpolations differ
    // by up to the interpolation error, ~0.1 mm in the fit).
    let (pitch, lo, hi) = apple.vertices().iter().fold(
        (0.002f32, f32::INFINITY, f32::NEG_INFINITY),
        |(p, lo, hi), v| (p, lo.min(v.x), hi.max(v.x)),
    );
    let extent = hi - lo;
    let margin = (((extent / pitch).ceil() + 10.0) * pitch - extent) / 2.0;
    let grid_r = toch_geom::SdfGrid::new(&apple, pitch, margin).unwrap();
    let grid_l = toch_geom::SdfGrid::new(&mirror_mesh, pitch, margin).unwrap();
    // Fixed weights with a strong penetration term, then the default objective
    // (observability weighting on) with a light one. (With the weighting on, a weight of
    // 1,000 leaves the trilinear term's kinks nearly alone against the correspondences, and
    // the mirrored grids' f32 rounding then moves the fit by ~0.3 mm.)
    let fixed = FitWeights {
        observability: 0.0,
        ..FitWeights::default()
    };
    for (weights, check_effect) in [
        (
            FitWeights {
                penetration: 1000.0,
                ..fixed
            },
            true,
        ),
        (
            FitWeights {
                penetration: 10.0,
                ..FitWeights::default()
            },
            false,
        ),
    ] {
        let cfg = FitConfig {
            weights,
            ..FitConfig::default()
        };
        let (fit_r, _) =
            toch_fit::fit_sequence_with_object(&right, &field_r, &start_r, &cfg, Some(&grid_r))
                .unwrap();
        let (fit_l, _) =
            toch_fit::fit_sequence_with_object(&left, &field_l, &start_l, &cfg, Some(&grid_l))
                .unwrap();
        if check_effect {
            // The term acts here: without it the right fit differs.
            let plain = FitConfig {
                weights: fixed,
                ..FitConfig::default()
            };
            let (fit_0, _) = fit_sequence(&right, &field_r, &start_r, &plain).unwrap();
            let effect = fit_0
                .hand_verts
                .unwrap()
                .iter()
                .flatten()
                .zip(fit_r.hand_verts.as_ref().unwrap().iter().flatten())
                .map(|(a, b)| (*a - *b).length())
                .fold(0.0, f64::max);
            assert!(
                effect > 1e-4,
                "the penetration term moved the fit by {effect:e} m"
            );
        }
        let (vr, vl) = (fit_r.hand_verts.unwrap(), fit_l.hand_verts.unwrap());
        let mut worst = 0.0f64;
        for (fr, fl) in vr.iter().zip(&vl) {
            for (a, b) in fr.iter().zip(fl) {
                worst = worst.max((DVec3::new(-a.x, a.y, a.z) - *b).length());
            }
        }
        // What remains is the f32 rounding of mirrored grid nodes.
        eprintln!("left fit vs mirrored right fit: {worst:.2e} m");
        assert!(
            worst < 1e-5,
            "left fit is {worst:e} m from the mirrored right fit"
        );
    }
}

/// Degenerate input: a window with no correspondences at all, and one whose
/// correspondences are all the same template point pulled to one target. Both fits
/// finish with finite parameters and a report; without correspondences the hand stays
/// near its start (the data terms to the input hold it).
/// A well-formed correspondence: triangle 100's centroid to a point near the origin.
fn a_correspondence() -> toch_fit::Correspondence {
    toch_fit::Correspondence {
        triangle: 100,
        barycentric: [1.0 / 3.0; 3],
        target: glam::Vec3::new(0.01, 0.02, 0.03),
        weight: 1.0,
    }
}

#[test]
fn degenerate_correspondences_give_finite_fits() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let template = CanonicalTemplate::new(&model).unwrap();
    let (_, gt) = ground_truth(&model, 5);
    let start = perturbed(&gt, 11);
    let init: Vec<toch_mano::HandParams> = (0..start.len()).map(|f| start.hand_params(f)).collect();
    let one = a_correspondence();
    for (label, corrs) in [
        ("no correspondences", vec![Vec::new(); 5]),
        ("one point, one target", vec![vec![one; 200]; 5]),
    ] {
        let (fitted, report) =
            toch_fit::fit_window(&model, &template, &corrs, &init, &FitConfig::default()).unwrap();
        assert_eq!(fitted.len(), 5, "{label}");
        for (p, q) in fitted.iter().zip(&init) {
            let toch_mano::Articulation::AxisAngle(a) = &p.articulation else {
                panic!("{label}: axis-angle out")
            };
            assert!(
                p.global_orient.is_finite()
                    && p.transl.is_finite()
                    && a.iter().all(|v| v.is_finite())
                    && p.betas.iter().all(|v| v.is_finite()),
                "{label}: non-finite parameters"
            );
            if corrs[0].is_empty() {
                assert!(
                    (p.transl - q.transl).length() < 0.02,
                    "{label}: the hand left its start"
                );
            }
        }
        assert!(report.corr_rmse_m.is_finite(), "{label}: {report:?}");
        assert!(report.stage2.cost.is_finite(), "{label}: {report:?}");
    }
}

/// Correspondences no field produces are refused with an error that names them, never a
/// panic or a silent fit: a triangle past the template's, a NaN barycentric coordinate,
/// an infinite target, and weights outside [0, 1] (NaN included); weights 0 and 1 pass.
#[test]
fn impossible_correspondences_are_refused() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let template = CanonicalTemplate::new(&model).unwrap();
    let (_, gt) = ground_truth(&model, 2);
    let init: Vec<toch_mano::HandParams> = (0..gt.len()).map(|f| gt.hand_params(f)).collect();
    let good = a_correspondence();
    let fit = |c: toch_fit::Correspondence| {
        let corrs = vec![vec![good], vec![good, c]];
        toch_fit::fit_window(&model, &template, &corrs, &init, &FitConfig::default())
    };
    for (c, says) in [
        (
            toch_fit::Correspondence {
                triangle: template.faces.len() as u32,
                ..good
            },
            "triangle",
        ),
        (
            toch_fit::Correspondence {
                barycentric: [f32::NAN, 0.5, 0.5],
                ..good
            },
            "barycentric",
        ),
        (
            toch_fit::Correspondence {
                target: glam::Vec3::new(0.0, f32::INFINITY, 0.0),
                ..good
            },
            "target",
        ),
        (
            toch_fit::Correspondence {
                weight: 1.5,
                ..good
            },
            "weight",
        ),
        (
            toch_fit::Correspondence {
                weight: -0.1,
                ..good
            },
            "weight",
        ),
        (
            toch_fit::Correspondence {
                weight: f32::NAN,
                ..good
            },
            "weight",
        ),
    ] {
        let e = fit(c).unwrap_err().to_string();
        assert!(
            e.contains("correspondence 1 of frame 1") && e.contains(says),
            "{says}: {e}"
        );
    }
    for w in [0.0, 1.0] {
        assert!(
            fit(toch_fit::Correspondence { weight: w, ..good }).is_ok(),
            "{w}"
        );
    }
}

/// The template point of `ys` (a frame's, not empty) farthest from `y`: what a network's
/// wrong y is made of in the tests below.
fn farthest(ys: &[glam::Vec3], y: glam::Vec3) -> glam::Vec3 {
    ys.iter()
        .copied()
        .max_by(|a, b| (*a - y).length().total_cmp(&(*b - y).length()))
        .expect("a frame with correspondences")
}

/// Mean distance between the hand vertices of `s` and of `gt` over all frames (metres).
fn mpvpe_m(model: &HandModel, gt: &toch_field::Sequence, s: &toch_field::Sequence) -> f64 {
    let (v, w) = (
        s.hand_vertices_world(model).unwrap(),
        gt.hand_vertices_world(model).unwrap(),
    );
    v.iter()
        .flatten()
        .zip(w.iter().flatten())
        .map(|(p, q)| (*p - *q).length())
        .sum::<f64>()
        / (gt.len() * model.num_vertices()) as f64
}

/// The agreement gate: a field whose correspondences are a fifth wrong (template points
/// swapped for the frame's farthest one, ≥ 5 cm away on the hand, as a network's bad y is) pulls the fit off;
/// gated at 30 mm against the start (ground truth + the official noise), nearly all the
/// wrong ones and few of the right ones are dropped, and the fit is better for it.
#[test]
fn agreement_gate_drops_wrong_template_points() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let t = 6;
    let (apple, gt) = ground_truth(&model, t);
    let mut field = field_of(&apple, &gt, &model, 2000);
    let mut wrong = 0usize;
    for f in 0..t {
        let idx: Vec<usize> = (0..field.c[f].len()).filter(|&i| field.c[f][i]).collect();
        let ys: Vec<glam::Vec3> = idx.iter().map(|&j| field.y[f][j]).collect();
        for &i in idx.iter().step_by(5) {
            let far = Some(farthest(&ys, field.y[f][i]))
                .filter(|y| (*y - field.y[f][i]).length() >= 0.05);
            if let Some(y) = far {
                field.y[f][i] = y;
                wrong += 1;
            }
        }
    }
    let total: usize = field.c.iter().flatten().filter(|&&c| c).count();
    assert!(wrong * 6 > total, "{wrong} of {total} corrupted");
    let start = perturbed(&gt, 7);
    let plain = FitConfig::default();
    let gated = FitConfig {
        gate_m: Some(0.03),
        ..plain
    };
    let (a, ra) = fit_sequence(&model, &field, &start, &plain).unwrap();
    let (b, rb) = fit_sequence(&model, &field, &start, &gated).unwrap();
    assert_eq!(ra.gated, 0);
    assert_eq!(rb.gated + rb.correspondences, ra.correspondences);
    eprintln!("{wrong} of {total} wrong; gate dropped {}", rb.gated);
    assert!(
        rb.gated * 10 >= wrong * 9,
        "dropped {} of {wrong} wrong",
        rb.gated
    );
    assert!(
        rb.gated <= wrong + (total - wrong) / 20,
        "dropped {} for {wrong} wrong",
        rb.gated
    );
    let mpvpe = |s: &toch_field::Sequence| mpvpe_m(&model, &gt, s);
    let (e0, ea, eb) = (mpvpe(&start), mpvpe(&a), mpvpe(&b));
    eprintln!(
        "MPVPE: start {:.2} mm, fit {:.2} mm, gated fit {:.2} mm",
        e0 * 1e3,
        ea * 1e3,
        eb * 1e3
    );
    assert!(eb < ea && eb < e0, "start {e0}, fit {ea}, gated {eb}");
    for bad in [-0.01, f64::NAN] {
        let cfg = FitConfig {
            gate_m: Some(bad),
            ..plain
        };
        assert!(
            fit_sequence(&model, &field, &start, &cfg).is_err(),
            "gate {bad}"
        );
    }
}

/// The distance cap: the correspondences fitted are exactly the field's points within
/// the cap, so template points y made wrong beyond it (as a network's far y are) do not
/// move the hand, while uncapped they pull it off.
#[test]
fn distance_cap_fits_only_near_points() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let t = 6;
    let cap = 0.006f32;
    let (apple, gt) = ground_truth(&model, t);
    let mut field = field_of(&apple, &gt, &model, 2000);
    let template = CanonicalTemplate::new(&model).unwrap();
    let count = |c: &[Vec<toch_fit::Correspondence>]| c.iter().map(Vec::len).sum::<usize>();
    let all = count(&correspondences(&field, &template));
    assert_eq!(
        count(&correspondences_within(&field, &template, f32::INFINITY)),
        all
    );
    let near: usize = (0..t)
        .map(|f| {
            (0..field.c[f].len())
                .filter(|&i| field.c[f][i] && field.d[f][i].abs() <= cap)
                .count()
        })
        .sum();
    assert!(near > 20 * t && near * 2 < all, "{near} of {all} near");
    // Every far template point becomes the one farthest from it in its frame.
    for f in 0..t {
        let ys: Vec<glam::Vec3> = (0..field.c[f].len())
            .filter(|&i| field.c[f][i])
            .map(|i| field.y[f][i])
            .collect();
        for i in 0..field.c[f].len() {
            if field.c[f][i] && field.d[f][i].abs() > cap {
                field.y[f][i] = farthest(&ys, field.y[f][i]);
            }
        }
    }
    let within = correspondences_within(&field, &template, cap);
    assert!(count(&within) <= near && count(&within) * 100 >= near * 99);
    let start = perturbed(&gt, 7);
    let plain = FitConfig::default();
    let capped = FitConfig {
        max_distance_m: Some(cap as f64),
        ..plain
    };
    let (a, ra) = fit_sequence(&model, &field, &start, &plain).unwrap();
    let (b, rb) = fit_sequence(&model, &field, &start, &capped).unwrap();
    assert_eq!(ra.correspondences, all);
    assert_eq!(rb.correspondences, count(&within));
    let mpvpe = |s: &toch_field::Sequence| mpvpe_m(&model, &gt, s);
    let (e0, ea, eb) = (mpvpe(&start), mpvpe(&a), mpvpe(&b));
    eprintln!(
        "MPVPE: start {:.2} mm, fit {:.2} mm, capped fit {:.2} mm",
        e0 * 1e3,
        ea * 1e3,
        eb * 1e3
    );
    assert!(eb < ea && eb < e0, "start {e0}, fit {ea}, capped {eb}");
    for bad in [-0.01, f64::NAN] {
        let cfg = FitConfig {
            max_distance_m: Some(bad),
            ..plain
        };
        assert!(
            fit_sequence(&model, &field, &start, &cfg).is_err(),
            "cap {bad}"
        );
    }
}

/// The contact term: its gradient against finite differences on a hand lifted 4 mm off
/// the apple, and its effect in a fit. While the object rests it is not applied at all
/// (the fit is the one without it, to the bit); once the object is carried, it closes
/// the gap that a fit without it leaves.
#[test]
fn contact_gradient_and_effect() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, mut seq) = ground_truth(&model, 4);
    seq.hand_verts = None;
    let grid = toch_fit::penetration_grid(&apple).unwrap();
    let field = field_of(&apple, &seq, &model, 600);
    let template = CanonicalTemplate::new(&model).unwrap();
    let corrs = correspondences(&field, &template);
    // Per frame, the smallest height above the surface of any vertex (m).
    let heights = |s: &toch_field::Sequence| -> Vec<f64> {
        let v = s.hand_vertices_object_frame(&model).unwrap();
        v.iter()
            .map(|f| {
                f.iter()
                    .filter_map(|p| grid.sample(p.as_vec3()).map(|(d, _)| d as f64))
                    .fold(f64::INFINITY, f64::min)
            })
            .collect()
    };
    let gap = |s: &toch_field::Sequence| -> f64 {
        let h = heights(s);
        h.iter().sum::<f64>() / h.len() as f64
    };
    // The fixture's curled fingers reach into the apple: lift the hand until every
    // frame's closest vertex is at least 4 mm above it.
    for _ in 0..20 {
        let deepest = heights(&seq).into_iter().fold(f64::INFINITY, f64::min);
        if deepest >= 0.004 {
            break;
        }
        let lift = -push_toward(&apple, &seq, &model, 0.0045 - deepest);
        seq.hand_transl.iter_mut().for_each(|t| *t += lift);
    }
    let seq = seq.with_posed_hand(&model).unwrap();
    let before = gap(&seq);
    assert!(
        before > 0.002,
        "the lifted hand is off the apple ({before} m)"
    );
    let only = object_terms_only(0.0, 100.0);
    let obj = Objective::new(&model, &template.faces, &corrs, only, PoseParam::AxisAngle)
        .with_object(&grid, false)
        .with_contact_frames(vec![true; seq.len()]);
    let x = parameters_of(&obj, &model, &seq);
    let e = obj.evaluate(&x);
    assert!(e.cost < 0.0, "vertices within reach sit in the well");
    // Relative to at least 1 % of the largest component checked: the rotations are 100×
    // smaller than the translations here, near a cancellation where f32 SDF rounding shows.
    let (s, fl) = (model.num_betas(), 6 + model.articulated_len());
    let ks = [s, s + 1, s + 2, s + 3, s + 4, s + 5, s + 8, s + fl + 4];
    let scale = ks.iter().map(|&k| e.gradient[k].abs()).fold(0.0, f64::max);
    assert!(scale > 0.0);
    assert_sdf_gradient_matches(&obj, &x, &ks, 1e-2 * scale);
    // No frames flagged: no cost.
    let none = Objective::new(&model, &template.faces, &corrs, only, PoseParam::AxisAngle)
        .with_object(&grid, false)
        .with_contact_frames(vec![false; seq.len()]);
    assert_eq!(none.evaluate(&x).cost, 0.0);

    // Fits with no correspondences (the temporal fit), with and without the term.
    let empty = toch_field::TochField {
        c: vec![vec![false; field.points.len()]; seq.len()],
        ..field.clone()
    };
    let plain = FitConfig {
        weights: FitWeights {
            corr: 0.0,
            penetration: 100.0,
            ..FitWeights::default()
        },
        ..FitConfig::default()
    };
    let with = FitConfig {
        weights: FitWeights {
            contact: 30.0,
            ..plain.weights
        },
        ..plain
    };
    let fit = |s: &toch_field::Sequence, c: &FitConfig| {
        toch_fit::fit_sequence_with_object(&model, &empty, s, c, Some(&grid))
            .unwrap()
            .0
    };
    // A reach beyond the object's grid is refused.
    let wide = FitConfig {
        weights: FitWeights {
            contact_scale_m: 0.005,
            ..with.weights
        },
        ..with
    };
    let e = toch_fit::fit_sequence_with_object(&model, &empty, &seq, &wide, Some(&grid))
        .unwrap_err()
        .to_string();
    assert!(e.contains("contact_scale_m"), "{e}");
    // The object at rest: the term is not applied.
    assert_eq!(fit(&seq, &plain).hand_transl, fit(&seq, &with).hand_transl);
    // Carried at 6 cm/s, the hand with it.
    let mut carried = seq.clone();
    for f in 0..carried.len() {
        let step = DVec3::new(0.0, 0.0, 0.002 * f as f64);
        carried.obj_transl[f] += step;
        carried.hand_transl[f] += step;
    }
    let carried = carried.with_posed_hand(&model).unwrap();
    let (a, b) = (gap(&fit(&carried, &plain)), gap(&fit(&carried, &with)));
    eprintln!(
        "closest vertex above the apple: lifted {:.2} mm, fitted {:.2} mm, with the contact term {:.2} mm",
        before * 1e3,
        a * 1e3,
        b * 1e3
    );
    assert!(b.abs() < 0.25 * a, "gap {b} m with the term, {a} m without");
}

/// A fit started elsewhere (`fit_sequence_from`) minimises the same objective, anchored to
/// the input: started from the input's own fit it stays at that optimum in a fraction of
/// the evaluations, while a fit anchored to another sequence is a different problem.
/// A start whose object poses differ from the input's is refused.
#[test]
fn a_fit_started_elsewhere_keeps_the_input_as_its_anchor() {
    let model = HandModel::builtin(Side::Right).unwrap();
    let (apple, gt) = ground_truth(&model, 6);
    let field = field_of(&apple, &gt, &model, 2000);
    let noisy = perturbed(&gt, 11);
    // Observability weighting is computed at the start, so it would change the objective
    // with the start (refine keeps it off).
    let cfg = FitConfig {
        weights: FitWeights {
            observability: 0.0,
            ..FitWeights::default()
        },
        ..FitConfig::default()
    };
    assert!(cfg.weights.uses_input(), "the test needs the data terms");
    let (cold, cold_report) = fit_sequence(&model, &field, &noisy, &cfg).unwrap();
    let (warm, warm_report) =
        toch_fit::fit_sequence_from(&model, &field, &noisy, Some(&cold), &cfg, None).unwrap();
    let evaluations = |r: &toch_fit::FitReport| r.stage1.evaluations + r.stage2.evaluations;
    eprintln!("cold {cold_report:?}\nwarm {warm_report:?}");
    assert!(
        (warm_report.stage2.cost - cold_report.stage2.cost).abs() <= 1e-4 * cold_report.stage2.cost,
        "{} vs {} (a start that became the anchor would lower it)",
        warm_report.stage2.cost,
        cold_report.stage2.cost
    );
    assert!(evaluations(&warm_report) * 2 < evaluations(&cold_report));
    assert!(mpvpe_m(&model, &cold, &warm) < 1e-4);
    // Anchored to the ground truth instead, the optimum moves.
    let (_, gt_report) = fit_sequence(&model, &field, &gt, &cfg).unwrap();
    assert!(
        (gt_report.stage2.cost - cold_report.stage2.cost).abs() > 1e-3 * cold_report.stage2.cost,
        "{} vs {}",
        gt_report.stage2.cost,
        cold_report.stage2.cost
    );
    let mut moved = cold.clone();
    moved.obj_transl[0].x += 0.01;
    let e = toch_fit::fit_sequence_from(&model, &field, &noisy, Some(&moved), &cfg, None)
        .unwrap_err()
        .to_string();
    assert!(e.contains("object poses"), "{e}");
}
