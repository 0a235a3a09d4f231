//! The pipeline on short synthetic sequences: both sides, transfer, baselines and the
//! errors a user meets first.

use std::path::Path;

use candle_core::Device;
use toch::{
    Denoiser, FieldSource, RefineOptions, TochError, calibrated_threshold, refine,
    smooth_parameters, transfer,
};
use toch_data::grasp::GraspObject;
use toch_data::motion::{MotionConfig, synthesize_sequence};
use toch_data::perturb::{PerturbConfig, Protocol, perturb};
use toch_geom::{Mesh, clean, read_mesh};
use toch_mano::{HandModel, Side};

fn mesh(name: &str) -> Mesh {
    let p = Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../../fixtures/objects")
        .join(format!("{name}.ply"));
    clean(&read_mesh(&p).unwrap()).unwrap().0
}

fn options() -> RefineOptions {
    RefineOptions {
        num_points: 400,
        ..RefineOptions::default()
    }
}

fn noisy_sequence(object: &Mesh, side: Side) -> (toch_field::Sequence, toch_field::Sequence) {
    let model = HandModel::builtin(side).unwrap();
    let g = GraspObject::new("can", object.clone(), 0).unwrap();
    let config = MotionConfig {
        frames: (40, 45),
        ..MotionConfig::default()
    };
    let gt = synthesize_sequence(&g, &model, &config, 11)
        .unwrap()
        .unwrap()
        .sequence;
    let noisy = perturb(&gt, &model, &PerturbConfig::protocol(Protocol::B, None), 1).unwrap();
    (gt, noisy)
}

#[test]
fn refine_runs_on_both_sides_and_keeps_the_sequence_shape() {
    let can = mesh("005_tomato_soup_can");
    let device = Device::Cpu;
    let ck = toch::default_checkpoint(&device).unwrap();
    for side in [Side::Right, Side::Left] {
        let model = HandModel::builtin(side).unwrap();
        let (_, noisy) = noisy_sequence(&can, side);
        let r = refine(&noisy, &can, &model, &ck, &options(), &device).unwrap();
        assert_eq!(r.sequence.len(), noisy.len());
        assert_eq!(r.sequence.side, side);
        assert_eq!(
            r.target_field.as_ref().unwrap().mirrored,
            side == Side::Left
        );
        assert!(r.input_correspondences.total > 0 && r.input_correspondences.frames > 0);
        assert_eq!(r.target_field.as_ref().unwrap().num_points(), 400);
        let verts = r.sequence.hand_verts.as_ref().unwrap();
        assert!(verts.iter().flatten().all(|v| v.is_finite()));
        // The object poses are the input's.
        assert_eq!(r.sequence.obj_transl, noisy.obj_transl);
        assert!(r.times.total_s >= r.times.fit_s);
    }
}

/// Freeing the fitted field before the fit (`keep_target_field: false`, as the CLI
/// does) changes nothing but what is returned: the same sequence to the bit, the same
/// report, and the field's counts.
#[test]
fn a_refine_that_frees_its_field_fits_the_same_hand() {
    let can = mesh("005_tomato_soup_can");
    let device = Device::Cpu;
    let ck = toch::default_checkpoint(&device).unwrap();
    let model = HandModel::builtin(Side::Right).unwrap();
    let (_, noisy) = noisy_sequence(&can, Side::Right);
    let kept = refine(&noisy, &can, &model, &ck, &options(), &device).unwrap();
    let freeing = RefineOptions {
        keep_target_field: false,
        ..options()
    };
    let freed = refine(&noisy, &can, &model, &ck, &freeing, &device).unwrap();
    let field = kept.target_field.as_ref().unwrap();
    assert!(freed.target_field.is_none());
    assert_eq!(kept.target_correspondences, field.correspondence_counts());
    assert!(kept.target_correspondences.total > 0);
    assert_eq!(freed.target_correspondences, kept.target_correspondences);
    assert_eq!(freed.target_mean_confidence, field.mean_confidence());
    assert_eq!(freed.sequence, kept.sequence);
    assert_eq!(freed.fit, kept.fit);
}

#[test]
fn transfer_decodes_on_the_target_object() {
    let (can, brick) = (mesh("005_tomato_soup_can"), mesh("061_foam_brick"));
    let device = Device::Cpu;
    let ck = toch::transfer_checkpoint(&device).unwrap();
    let model = HandModel::builtin(Side::Right).unwrap();
    let (gt, _) = noisy_sequence(&can, Side::Right);
    let r = transfer(&gt, &can, &brick, &model, &ck, &options(), &device).unwrap();
    assert_eq!(r.sequence.len(), gt.len());
    // The target field lives on the brick's points.
    let bb = brick.aabb();
    assert!(
        r.target_field
            .as_ref()
            .unwrap()
            .points
            .iter()
            .all(|p| p.cmpge(bb.min - 1e-4).all() && p.cmple(bb.max + 1e-4).all())
    );
}

#[test]
fn open_meshes_and_mismatched_models_are_refused_with_advice() {
    let can = mesh("005_tomato_soup_can");
    let device = Device::Cpu;
    let ck = toch::default_checkpoint(&device).unwrap();
    let (_, noisy) = noisy_sequence(&can, Side::Right);
    let open = Mesh::new(can.vertices().to_vec(), can.faces()[1..].to_vec()).unwrap();
    let right = HandModel::builtin(Side::Right).unwrap();
    let e = refine(&noisy, &open, &right, &ck, &options(), &device).unwrap_err();
    assert!(
        matches!(e, TochError::OpenObject(_)) && e.to_string().contains("clean"),
        "{e}"
    );
    let left = HandModel::builtin(Side::Left).unwrap();
    assert!(refine(&noisy, &can, &left, &ck, &options(), &device).is_err());
}

#[test]
fn smoothing_averages_and_the_threshold_is_calibrated() {
    let can = mesh("005_tomato_soup_can");
    let (gt, noisy) = noisy_sequence(&can, Side::Right);
    let s = smooth_parameters(&noisy, 2);
    assert_eq!(s.len(), noisy.len());
    let rough = |q: &toch_field::Sequence| {
        q.hand_transl
            .windows(2)
            .map(|w| (w[1] - w[0]).length())
            .sum::<f64>()
    };
    assert!(
        rough(&s) < 0.5 * rough(&noisy),
        "{} vs {}",
        rough(&s),
        rough(&noisy)
    );
    assert_eq!(smooth_parameters(&gt, 0).hand_pose, gt.hand_pose);
    assert!((calibrated_threshold(6.0) - 6.0 / 7.0).abs() < 1e-7);
}

#[test]
fn the_dataset_prefit_is_the_hand_refine_computes_its_fields_from() {
    // `dataset build --field-source temporal-fit` trains a cascade on the fields of
    // field_source_hand; refine must give the network the same fields.
    let can = mesh("005_tomato_soup_can");
    let device = Device::Cpu;
    let ck = toch::default_checkpoint(&device).unwrap();
    let model = HandModel::builtin(Side::Right).unwrap();
    let (_, noisy) = noisy_sequence(&can, Side::Right);
    let options = RefineOptions {
        denoiser: Denoiser::None,
        field_source: Some(FieldSource::TemporalFit),
        ..options()
    };
    let r = refine(&noisy, &can, &model, &ck, &options, &device).unwrap();
    // Both parts of the prefit are exercised: hold averaging and the object's terms.
    assert!(r.hold.frames() > 0, "{:?}", r.hold);
    let grid = toch::object_grid(&can, &options).unwrap();
    assert!(grid.is_some());
    let hand = toch::field_source_hand(&model, &noisy, grid.as_ref(), &options).unwrap();
    let points = toch_field::ObjectPoints::sample(&can, options.num_points, options.seed).unwrap();
    let fc = toch_field::FieldComputer::new(&can, &points, &model, options.field).unwrap();
    let field = fc
        .compute(&hand.hand_vertices_object_frame(&model).unwrap())
        .unwrap();
    assert!(field.correspondence_counts().total > 0);
    assert_eq!(field.c, r.target_field.as_ref().unwrap().c);
    assert_eq!(field.d, r.target_field.as_ref().unwrap().d);
    assert_eq!(field.y, r.target_field.as_ref().unwrap().y);
    // Without the hold averaging the prefit is another hand.
    let plain =
        toch::temporal_fit_with_object(&model, &noisy, &options.fit, grid.as_ref()).unwrap();
    assert_ne!(plain.hand_pose, hand.hand_pose);
    // And its settings say what it was.
    let settings = toch::field_source_settings(&options);
    assert!(settings["fit"].as_str().unwrap().contains("contact: 3.0"));
    assert_eq!(settings["hold"]["window_s"], 1.0);
    let off = RefineOptions {
        hold: None,
        ..options.clone()
    };
    assert!(toch::field_source_settings(&off)["hold"].is_null());
    // The correspondence settings do not shape a fit without correspondences; the
    // object's terms do.
    let mut capped = options.clone();
    capped.fit.max_distance_m = Some(0.01);
    capped.fit.weights.corr = 5.0;
    assert_eq!(toch::field_source_settings(&capped), settings);
    let mut no_contact = options.clone();
    no_contact.fit.weights.contact = 0.0;
    assert_ne!(toch::field_source_settings(&no_contact), settings);
    // A cascade checkpoint is compared with what refine would give it.
    let cascade =
        Path::new(env!("CARGO_MANIFEST_DIR")).join("../../fixtures/checkpoints/residual-cascade");
    let mut ck = toch::load_checkpoint(Some(&cascade), &device).unwrap();
    let network = RefineOptions {
        field_source: None,
        denoiser: Denoiser::Network,
        ..options.clone()
    };
    assert!(ck.meta.training.get("prefit").is_none());
    assert!(network.prefit_differs_from_training(&ck));
    ck.meta.training["prefit"] = settings.clone();
    assert!(!network.prefit_differs_from_training(&ck));
    assert!(no_contact.prefit_differs_from_training(&ck));
    // Refine's shipped checkpoint was trained on the fields of refine's own default
    // prefit; transfer's reads the input's, with nothing to compare.
    let shipped = toch::default_checkpoint(&device).unwrap();
    assert_eq!(shipped.meta.input_hand, "temporal-fit");
    assert!(!network.prefit_differs_from_training(&shipped));
    assert!(no_contact.prefit_differs_from_training(&shipped));
    let transfer = toch::transfer_checkpoint(&device).unwrap();
    assert!(!network.prefit_differs_from_training(&transfer));
}
