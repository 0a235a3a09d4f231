//! Field behaviour on constructed cases: far hands, points inside the hand, hands inside
//! the object, occlusion by the object, left/right symmetry, determinism, bad input.

use glam::{DVec3, Vec3};
use toch_field::{FieldComputer, FieldConfig, ObjectPoints, TochField};
use toch_geom::{Mesh, shapes};
use toch_mano::mirror::mirror_params;
use toch_mano::{HandModel, HandParams, Side};

fn hand(model: &HandModel, p: &HandParams) -> Vec<DVec3> {
    model.forward(p).unwrap().vertices
}

/// A point between the palm's knuckles and the wrist, and the palm normal.
fn palm(model: &HandModel) -> (DVec3, DVec3) {
    let j = model.joints_template();
    let centre = (j[0] + j[1] + j[4] + j[7] + j[10]) / 5.0;
    let l = (j[4] - j[0]).normalize();
    let w = (j[1] - j[7]).normalize();
    (centre, l.cross(w).normalize())
}

fn ball_at(c: DVec3, r: f32) -> Mesh {
    shapes::icosphere(r, 3).transformed(glam::Mat3::IDENTITY, c.as_vec3())
}

fn compute(model: &HandModel, object: &Mesh, n: usize, hands: &[Vec<DVec3>]) -> TochField {
    let pts = ObjectPoints::sample(object, n, 0).unwrap();
    FieldComputer::new(object, &pts, model, FieldConfig::default())
        .unwrap()
        .compute(hands)
        .unwrap()
}

#[test]
fn far_hands_have_no_correspondences() {
    let m = HandModel::builtin(Side::Right).unwrap();
    let mut p = HandParams::rest(&m);
    p.transl = DVec3::new(2.0, 0.0, 0.0);
    let f = compute(&m, &ball_at(DVec3::ZERO, 0.03), 500, &[hand(&m, &p)]);
    assert!(f.c[0].iter().all(|c| !c));
    assert!(f.d[0].iter().all(|d| *d == 0.0));
}

/// A ball cutting into the palm: points inside the hand get negative distances, and every
/// target lies on the hand surface, on the side the sign says.
#[test]
fn penetration_gives_negative_distances() {
    let m = HandModel::builtin(Side::Right).unwrap();
    let rest = hand(&m, &HandParams::rest(&m));
    let bvh = toch_geom::MeshBvh::new(&m.sealed_mesh(&rest).unwrap()).unwrap();
    let (centre, normal) = palm(&m);
    assert!(
        bvh.contains(centre.as_vec3()),
        "the palm centre is inside the hand"
    );
    // Walk out of the palm along its normal to the surface, then sink a 3 cm ball 5 mm in.
    let mut s = 0.0;
    while bvh.contains((centre + normal * s).as_vec3()) {
        s += 0.0005;
    }
    let obj = ball_at(centre + normal * (s + 0.03 - 0.005), 0.03);
    let f = compute(&m, &obj, 2000, &[rest]);
    let pts = ObjectPoints::sample(&obj, 2000, 0).unwrap();
    let (mut neg, mut pos) = (0, 0);
    for (i, t) in f.targets(0).into_iter().enumerate() {
        let Some(t) = t else { continue };
        assert!(
            bvh.signed_distance(t).abs() < 2e-5,
            "target {i} is on the hand surface"
        );
        let inside = bvh.contains(pts.points[i]);
        assert_eq!(inside, f.d[0][i] < 0.0, "point {i}: d = {}", f.d[0][i]);
        if f.d[0][i] < 0.0 {
            neg += 1;
            assert!(f.d[0][i] > -0.006);
        } else {
            pos += 1;
        }
    }
    assert!(neg > 20 && pos > 100, "penetrating {neg}, outside {pos}");
}

#[test]
fn hand_inside_the_object_has_no_correspondences() {
    let m = HandModel::builtin(Side::Right).unwrap();
    let rest = hand(&m, &HandParams::rest(&m));
    let big = shapes::cuboid(Vec3::splat(0.6));
    let f = compute(&m, &big, 500, &[rest]);
    assert!(
        f.c[0].iter().all(|c| !c),
        "outward rays from a box around the hand hit nothing"
    );
}

#[test]
fn the_object_in_the_way_drops_correspondences() {
    let m = HandModel::builtin(Side::Right).unwrap();
    let rest = hand(&m, &HandParams::rest(&m));
    let (centre, normal) = palm(&m);
    // Ball A 6 cm from the palm; a thin 10 x 10 cm plate B between A and the hand.
    let a = centre + normal * 0.06;
    let only_a = ball_at(a, 0.01);
    let both = {
        let ma = ball_at(a, 0.01);
        let rot = glam::Mat3::from_quat(glam::Quat::from_rotation_arc(Vec3::Z, normal.as_vec3()));
        let mb = shapes::cuboid(Vec3::new(0.1, 0.1, 0.004))
            .transformed(rot, (centre + normal * 0.035).as_vec3());
        let off = ma.num_vertices() as u32;
        let mut v = ma.vertices().to_vec();
        v.extend_from_slice(mb.vertices());
        let mut f = ma.faces().to_vec();
        f.extend(mb.faces().iter().map(|t| t.map(|k| k + off)));
        Mesh::new(v, f).unwrap()
    };
    // The same points on A in both cases: sample A, use them for both objects.
    let pts = ObjectPoints::sample(&only_a, 400, 1).unwrap();
    let fa = FieldComputer::new(&only_a, &pts, &m, FieldConfig::default())
        .unwrap()
        .compute(std::slice::from_ref(&rest))
        .unwrap();
    let fb = FieldComputer::new(&both, &pts, &m, FieldConfig::default())
        .unwrap()
        .compute(&[rest])
        .unwrap();
    let ca = fa.c[0].iter().filter(|c| **c).count();
    let cb = fb.c[0].iter().filter(|c| **c).count();
    assert!(ca > 50, "{ca}");
    assert!(
        cb * 10 < ca,
        "the plate hides A from the hand: {cb} of {ca} left"
    );
    for i in 0..pts.points.len() {
        assert!(!fb.c[0][i] || fa.c[0][i], "occlusion only removes");
    }
}

#[test]
fn left_hands_mirror_to_the_right_field() {
    let right = HandModel::builtin(Side::Right).unwrap();
    let left = HandModel::builtin(Side::Left).unwrap();
    let (centre, normal) = palm(&right);
    let mut p = HandParams::rest(&right);
    p.articulation = toch_mano::Articulation::AxisAngle(
        (0..45)
            .map(|k| if k % 3 == 2 { 0.3 } else { 0.0 })
            .collect(),
    );
    let obj = ball_at(centre + normal * 0.035, 0.04);
    let pts = ObjectPoints::sample(&obj, 600, 3).unwrap();
    let fr = FieldComputer::new(&obj, &pts, &right, FieldConfig::default())
        .unwrap()
        .compute(&[hand(&right, &p)])
        .unwrap();
    // The mirror image: mirrored object and points, left hand with mirrored parameters.
    let mir = |v: Vec3| Vec3::new(-v.x, v.y, v.z);
    let obj_l = Mesh::new(
        obj.vertices().iter().map(|v| mir(*v)).collect(),
        obj.faces().iter().map(|f| [f[0], f[2], f[1]]).collect(),
    )
    .unwrap();
    let pts_l = ObjectPoints {
        points: pts.points.iter().map(|v| mir(*v)).collect(),
        normals: pts.normals.iter().map(|v| mir(*v)).collect(),
    };
    let fl = FieldComputer::new(&obj_l, &pts_l, &left, FieldConfig::default())
        .unwrap()
        .compute(&[hand(&left, &mirror_params(&p))])
        .unwrap();
    assert!(fl.mirrored && !fr.mirrored);
    let contacts = fr.c[0].iter().filter(|c| **c).count();
    assert!(contacts > 100, "{contacts}");
    let agree = (0..600).filter(|i| fr.c[0][*i] == fl.c[0][*i]).count();
    assert!(agree >= 598, "{agree}/600");
    for i in 0..600 {
        if fr.c[0][i] && fl.c[0][i] {
            assert!((fr.d[0][i] - fl.d[0][i]).abs() < 1e-5);
            assert!((fr.y[0][i] - fl.y[0][i]).length() < 1e-4);
        }
    }
}

#[test]
fn identical_for_any_thread_count_and_round_trips() {
    let m = HandModel::builtin(Side::Right).unwrap();
    let (centre, normal) = palm(&m);
    let obj = ball_at(centre + normal * 0.03, 0.04);
    let pts = ObjectPoints::sample(&obj, 800, 5).unwrap();
    let fc = FieldComputer::new(&obj, &pts, &m, FieldConfig::default()).unwrap();
    let hands: Vec<Vec<DVec3>> = (0..12)
        .map(|k| {
            let mut p = HandParams::rest(&m);
            p.transl = normal * (k as f64 * 0.003 - 0.01);
            p.global_orient = DVec3::new(0.0, 0.02 * k as f64, 0.0);
            hand(&m, &p)
        })
        .collect();
    let run = |threads: usize| {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(|| fc.compute(&hands).unwrap())
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
    assert!(
        one.c.iter().flatten().any(|c| *c) && one.d.iter().flatten().any(|d| *d < 0.0),
        "contact and penetration occur"
    );
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("f.npz");
    one.write(&path).unwrap();
    assert_eq!(TochField::read(&path).unwrap(), one);
    assert_eq!(
        one.confidence, None,
        "a computed field trusts every correspondence"
    );
    assert_eq!(one.mean_confidence(), None);

    // A confidence travels through the file; values outside [0, 1] or of the wrong shape
    // are refused by name.
    let (t, n) = (one.num_frames(), one.num_points());
    let mut weighted = one.clone();
    weighted.confidence = Some(
        (0..t)
            .map(|f| (0..n).map(|i| ((f * n + i) % 7) as f32 / 6.0).collect())
            .collect(),
    );
    weighted.write(&path).unwrap();
    let back = TochField::read(&path).unwrap();
    assert_eq!(back, weighted);
    let (mut sum, mut k) = (0.0, 0);
    for f in 0..t {
        for i in 0..n {
            if one.c[f][i] {
                sum += weighted.confidence_of(f, i);
                k += 1;
            }
        }
    }
    let mean = back.mean_confidence().unwrap();
    assert!((mean - sum / k as f32).abs() < 1e-5, "{mean}");
    for (bad, says) in [
        (
            toch_formats::Array::from_f32(&[t, n], &vec![1.5; t * n]).unwrap(),
            "outside [0, 1]",
        ),
        (
            toch_formats::Array::from_f32(&[t, n], &vec![f32::NAN; t * n]).unwrap(),
            "NaN",
        ),
        (
            toch_formats::Array::from_f32(&[t + 1, n], &vec![0.5; (t + 1) * n]).unwrap(),
            "confidence",
        ),
    ] {
        let mut z = weighted.to_npz().unwrap();
        z.insert("confidence", bad);
        let e = TochField::from_npz(&z, "w.npz").unwrap_err().to_string();
        assert!(e.contains(says), "{says}: {e}");
    }
}

#[test]
fn bad_inputs_are_errors() {
    let m = HandModel::builtin(Side::Right).unwrap();
    let obj = ball_at(DVec3::ZERO, 0.03);
    let pts = ObjectPoints::sample(&obj, 100, 0).unwrap();
    let fc = FieldComputer::new(&obj, &pts, &m, FieldConfig::default()).unwrap();
    let e = fc.compute(&[vec![DVec3::ZERO; 10]]).unwrap_err();
    assert!(e.to_string().contains("hand vertices"), "{e}");
    let mut nan = hand(&m, &HandParams::rest(&m));
    nan[3].y = f64::NAN;
    assert!(fc.compute(&[nan]).is_err());
    assert!(ObjectPoints::sample(&obj, 0, 0).is_err());
    let bad = ObjectPoints {
        points: vec![Vec3::ZERO],
        normals: vec![Vec3::ZERO],
    };
    assert!(FieldComputer::new(&obj, &bad, &m, FieldConfig::default()).is_err());
    let cfg = FieldConfig {
        cutoff_m: -1.0,
        ..FieldConfig::default()
    };
    assert!(FieldComputer::new(&obj, &pts, &m, cfg).is_err());
    assert!(fc.compute(&[]).unwrap().num_frames() == 0);
}

/// Rays aimed exactly at hand vertices and edge midpoints (the grazing cases): each finds
/// the hand at the expected distance, the inside/outside decision matches the exact
/// winding number, and Proj_Y maps every stored y back onto the template surface.
#[test]
fn rays_through_hand_vertices_and_edges() {
    let m = HandModel::builtin(Side::Right).unwrap();
    let rest = hand(&m, &HandParams::rest(&m));
    let sealed = m.sealed_mesh(&rest).unwrap();
    let normals = sealed.compute_vertex_normals();
    let mut points = Vec::new();
    let mut dirs = Vec::new();
    for (k, f) in sealed.faces().iter().enumerate().step_by(7).take(150) {
        // a vertex, then the midpoint of an edge
        let targets = [
            (sealed.vertices()[f[0] as usize], normals[f[0] as usize]),
            (
                (sealed.vertices()[f[1] as usize] + sealed.vertices()[f[2] as usize]) * 0.5,
                (normals[f[1] as usize] + normals[f[2] as usize]).normalize(),
            ),
        ];
        for (t, n) in targets {
            // Outside, 5 mm off along the normal, looking back at the target; or inside.
            let sign = if k % 2 == 0 { 1.0 } else { -1.0 };
            let o = t + n * (0.005 * sign);
            points.push(o);
            dirs.push(-n * sign); // the field's +n direction points at the hand from outside
        }
    }
    let pts = ObjectPoints {
        points: points.clone(),
        normals: dirs,
    };
    // The "object" is only used for occlusion: a far-away ball never occludes.
    let far = ball_at(DVec3::new(5.0, 5.0, 5.0), 0.01);
    let fc = FieldComputer::new(&far, &pts, &m, FieldConfig::default()).unwrap();
    let f = fc.compute(&[rest]).unwrap();
    let mut found = 0;
    for (i, p) in points.iter().enumerate() {
        let inside = toch_geom::winding_number(&sealed, *p) > 0.5;
        if !f.c[0][i] {
            continue;
        }
        found += 1;
        assert_eq!(
            f.d[0][i] < 0.0,
            inside,
            "point {i}: d {} vs winding",
            f.d[0][i]
        );
        // Outside points look straight at their target: the hit is at most 5 mm away.
        if !inside {
            assert!(f.d[0][i] <= 0.005 + 1e-5, "point {i}: d {}", f.d[0][i]);
        }
        let y = f.y[0][i];
        let (tri, bary) = fc.template().project(y).unwrap();
        let back = fc.template().point(tri, bary).as_vec3();
        assert!((back - y).length() < 1e-5, "Proj_Y of a stored y stays put");
    }
    assert!(found > 250, "{found} of {}", points.len());
}
