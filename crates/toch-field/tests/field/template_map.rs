//! The template map between two hand models: identity on one model, round-trip accuracy
//! between the built-in hand and its remeshed, reordered MANO-layout derivative
//! (`fixtures/hand/remeshed_right.pkl`), fields mapped and back, and refusals.

use std::path::Path;

use glam::{DVec3, Vec3};
use toch_field::{FieldComputer, FieldConfig, ObjectPoints, TemplateMap};
use toch_geom::shapes;
use toch_mano::{HandModel, HandParams, LoadOptions, Side};

fn remeshed() -> HandModel {
    let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/hand/remeshed_right.pkl");
    HandModel::load(&path, LoadOptions::default()).unwrap()
}

/// Points spread over a canonical template: its vertices and its face centres.
fn surface_points(t: &toch_field::CanonicalTemplate) -> Vec<Vec3> {
    let mut out: Vec<Vec3> = t.vertices.iter().map(|v| v.as_vec3()).collect();
    out.extend(
        t.faces
            .iter()
            .map(|f| (f.iter().map(|k| t.vertices[*k as usize]).sum::<DVec3>() / 3.0).as_vec3()),
    );
    out
}

fn percentile(v: &mut [f64], q: f64) -> f64 {
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * q).round() as usize]
}

#[test]
fn a_model_maps_onto_itself_exactly() {
    let m = HandModel::builtin(Side::Right).unwrap();
    let map = TemplateMap::new(&m, &m).unwrap();
    let t = toch_field::CanonicalTemplate::new(&m).unwrap();
    let worst = surface_points(&t)
        .iter()
        .map(|y| (map.map(*y) - *y).length() as f64 / t.space.scale)
        .fold(0.0, f64::max);
    assert!(worst < 1e-5, "identity map moves a point by {worst} m");
}

#[test]
fn round_trip_through_the_remeshed_hand_is_under_a_millimetre() {
    let (a, b) = (HandModel::builtin(Side::Right).unwrap(), remeshed());
    assert_eq!(b.num_vertices(), 790);
    let there = TemplateMap::new(&a, &b).unwrap();
    let back = TemplateMap::new(&b, &a).unwrap();
    let t = toch_field::CanonicalTemplate::new(&a).unwrap();
    let scale = t.space.scale;
    let mut err: Vec<f64> = surface_points(&t)
        .iter()
        .map(|y| (back.map(there.map(*y)) - *y).length() as f64 / scale)
        .collect();
    // One way: each point's image lies on the other surface, near where it started (both
    // models share the rest skeleton and the decimated surface is within 0.6 mm).
    let tb = toch_field::CanonicalTemplate::new(&b).unwrap();
    let mut one_way: Vec<f64> = surface_points(&t)
        .iter()
        .map(|y| {
            let p = t.space.from_canonical(y.as_dvec3());
            let q = tb.space.from_canonical(there.map(*y).as_dvec3());
            (p - q).length()
        })
        .collect();
    // The worst region: the 95th percentile round trip among the template vertices
    // whose strongest skinning weight is each joint's.
    let nv = a.num_vertices();
    let mut worst = (0usize, 0.0f64);
    for j in 0..a.num_joints() {
        let mut e: Vec<f64> = (0..nv)
            .filter(|&i| {
                (0..a.num_joints()).max_by(|&p, &q| a.weight(i, p).total_cmp(&a.weight(i, q)))
                    == Some(j)
            })
            .map(|i| err[i])
            .collect();
        if !e.is_empty() {
            let q = percentile(&mut e, 0.95);
            println!(
                "joint {j:2}: {} vertices, round trip p95 {:.3} mm",
                e.len(),
                q * 1e3
            );
            if q > worst.1 {
                worst = (j, q);
            }
        }
    }
    println!(
        "worst region: joint {} (p95 {:.3} mm)",
        worst.0,
        worst.1 * 1e3
    );
    let (med, p95, max) = (
        percentile(&mut err, 0.5),
        percentile(&mut err, 0.95),
        percentile(&mut err, 1.0),
    );
    let (om, o95) = (
        percentile(&mut one_way, 0.5),
        percentile(&mut one_way, 0.95),
    );
    println!(
        "round trip built-in → remeshed → built-in over {} points: median {:.3} mm, p95 {:.3} mm, max {:.3} mm; one way: median {:.3} mm, p95 {:.3} mm",
        err.len(),
        med * 1e3,
        p95 * 1e3,
        max * 1e3,
        om * 1e3,
        o95 * 1e3
    );
    assert!(med <= 1e-3, "median round trip {med} m");
    assert!(p95 <= 3e-3, "95th percentile round trip {p95} m");
    assert!(om <= 1e-3, "median one-way displacement {om} m");
}

#[test]
fn a_field_maps_into_the_other_space_and_back() {
    let (a, b) = (HandModel::builtin(Side::Right).unwrap(), remeshed());
    // A ball in the palm of the rest hand.
    let rest = a.forward(&HandParams::rest(&a)).unwrap();
    let j = &rest.joints;
    let centre = (j[0] + j[4]) / 2.0;
    let ball = shapes::icosphere(0.03, 3).transformed(glam::Mat3::IDENTITY, centre.as_vec3());
    let pts = ObjectPoints::sample(&ball, 300, 1).unwrap();
    let field = FieldComputer::new(&ball, &pts, &a, FieldConfig::default())
        .unwrap()
        .compute(std::slice::from_ref(&rest.vertices))
        .unwrap();
    let n = field.correspondence_counts();
    assert!(n.total > 50, "{n:?}");
    let there = TemplateMap::new(&a, &b).unwrap();
    let back = TemplateMap::new(&b, &a).unwrap();
    let mapped = there.map_field(&field).unwrap();
    assert_eq!(mapped.space, there.to_space());
    assert_eq!(mapped.model, b.name());
    assert_eq!(mapped.c, field.c);
    assert_eq!(mapped.d, field.d);
    // Mapping a field twice from the wrong space is refused.
    assert!(there.map_field(&mapped).is_err());
    let round = back.map_field(&mapped).unwrap();
    assert_eq!(round.space, field.space);
    let scale = field.space.scale as f32;
    let mut errs: Vec<f64> = field.y[0]
        .iter()
        .zip(&round.y[0])
        .zip(&field.c[0])
        .filter(|(_, c)| **c)
        .map(|((p, q), _)| ((*p - *q).length() / scale) as f64)
        .collect();
    assert!(percentile(&mut errs, 0.5) < 1e-3);
}

#[test]
fn a_left_model_maps_like_its_right_mirror() {
    let (a, b) = (HandModel::builtin(Side::Left).unwrap(), remeshed());
    let left = TemplateMap::new(&a, &b).unwrap();
    let right = TemplateMap::new(&HandModel::builtin(Side::Right).unwrap(), &b).unwrap();
    for (p, q) in left.vertex_images().iter().zip(right.vertex_images()) {
        assert!((*p - *q).length() < 1e-9);
    }
}

/// A second model whose rest pose and proportions differ from the built-in hand's (as
/// MANO's flat, larger hand differs): the built-in hand's own surface reshaped and
/// re-posed, made its template. Vertex i of one is vertex i of the other, so the map's
/// one-way error against that known correspondence measures the skeleton alignment.
#[test]
fn the_skeleton_alignment_follows_a_reposed_reshaped_hand() {
    use toch_mano::{Articulation, HandModelParts, PoseMean};
    let a = HandModel::builtin(Side::Right).unwrap();
    let n = a.articulated_len();
    // Fingers flexed and spread differently, the thumb swung, a bigger, wider hand.
    let mut pose = vec![0.0; n];
    for j in 0..15 {
        pose[3 * j + 2] = if j % 3 == 0 { -0.35 } else { -0.25 };
        pose[3 * j] = 0.08 * (j as f64 % 4.0 - 1.5);
    }
    pose[3 * 12 + 1] = 0.4;
    let mut betas = vec![0.0; a.num_betas()];
    betas[0] = 1.5;
    betas[1] = 1.0;
    betas[3] = -1.0;
    let posed = a
        .forward(&HandParams {
            articulation: Articulation::AxisAngle(pose),
            mean: PoseMean::Flat,
            betas,
            ..HandParams::rest(&a)
        })
        .unwrap();
    let b = HandModel::new(HandModelParts {
        name: "reposed-reshaped".into(),
        v_template: posed.vertices.clone(),
        ..a.parts().clone()
    })
    .unwrap();
    let map = TemplateMap::new(&a, &b).unwrap();
    let ta = toch_field::CanonicalTemplate::new(&a).unwrap();
    let tb = toch_field::CanonicalTemplate::new(&b).unwrap();
    let mut err: Vec<f64> = (0..a.num_vertices())
        .map(|i| {
            let q = tb
                .space
                .from_canonical(map.map(ta.vertices[i].as_vec3()).as_dvec3());
            (q - posed.vertices[i]).length()
        })
        .collect();
    // Without the alignment (the nearest point of B to A's point, same metric frame), for
    // scale.
    let mut naive: Vec<f64> = (0..a.num_vertices())
        .map(|i| {
            let p = ta.space.from_canonical(ta.vertices[i]);
            let (t, bary) = tb.project(tb.space.to_canonical(p).as_vec3()).unwrap();
            (tb.space.from_canonical(tb.point(t, bary)) - posed.vertices[i]).length()
        })
        .collect();
    let (med, p95) = (percentile(&mut err, 0.5), percentile(&mut err, 0.95));
    let (nmed, np95) = (percentile(&mut naive, 0.5), percentile(&mut naive, 0.95));
    println!(
        "re-posed, reshaped hand: mapped vertex vs its true counterpart: median {:.2} mm, p95 {:.2} mm (nearest point without alignment: {:.2} / {:.2} mm)",
        med * 1e3,
        p95 * 1e3,
        nmed * 1e3,
        np95 * 1e3
    );
    assert!(med < 1.5e-3 && p95 < 8e-3, "median {med} m, p95 {p95} m");
    assert!(
        med < 0.5 * nmed,
        "alignment {med} m against nearest point {nmed} m"
    );
}

/// A model in official MANO's layout and size (the golden Python-2 chumpy pickle, random
/// values) maps from the built-in hand into TOCH's own MANO canonical space, which is
/// what a real `MANO_RIGHT.pkl` gets.
#[test]
fn a_mano_sized_model_maps_into_tochs_mano_space() {
    let path =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/golden/mano/mano_py2.pkl");
    let mano = HandModel::load(&path, LoadOptions::default()).unwrap();
    assert_eq!(mano.num_vertices(), 778);
    let map = TemplateMap::new(&HandModel::builtin(Side::Right).unwrap(), &mano).unwrap();
    assert_eq!(map.to_space().scale, toch_field::TOCH_MANO_SCALE);
    assert_eq!(
        map.to_space().centre.to_array(),
        toch_field::TOCH_MANO_CENTRE
    );
    assert!(map.vertex_images().iter().all(|p| p.is_finite()));
}
