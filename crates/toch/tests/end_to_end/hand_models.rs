//! Refinement with a hand model the checkpoint was not trained on: the remeshed,
//! reordered MANO-layout derivative of the built-in hand (`fixtures/hand/
//! remeshed_right.pkl`), whose fields reach the checkpoint through the template map,
//! against the native run on the same noisy parameters.

use std::path::Path;

use candle_core::Device;
use toch::{RefineOptions, refine};
use toch_data::grasp::GraspObject;
use toch_data::motion::{MotionConfig, synthesize_sequence};
use toch_data::perturb::{PerturbConfig, Protocol, perturb};
use toch_field::Sequence;
use toch_geom::{clean, read_mesh};
use toch_mano::{HandModel, LoadOptions, Side};

fn root() -> &'static Path {
    Path::new(concat!(env!("CARGO_MANIFEST_DIR"), "/../.."))
}

/// Mean joint error (mm) of `pred` against `gt`, both posed with `model` (world frame).
fn mpjpe_mm(model: &HandModel, pred: &Sequence, gt: &Sequence) -> f64 {
    let mut sum = 0.0;
    let mut n = 0usize;
    for f in 0..gt.len() {
        let a = model.forward(&pred.hand_params(f)).unwrap().joints;
        let b = model.forward(&gt.hand_params(f)).unwrap().joints;
        sum += a
            .iter()
            .zip(&b)
            .map(|(p, q)| (*p - *q).length())
            .sum::<f64>();
        n += a.len();
    }
    1000.0 * sum / n as f64
}

#[test]
fn a_remeshed_model_refines_within_ten_percent_of_the_native_run() {
    let can = clean(&read_mesh(root().join("fixtures/objects/005_tomato_soup_can.ply")).unwrap())
        .unwrap()
        .0;
    let native = HandModel::builtin(Side::Right).unwrap();
    let other = HandModel::load(
        root().join("fixtures/hand/remeshed_right.pkl"),
        LoadOptions::default(),
    )
    .unwrap();
    // Both models share the skeleton and the shape space, so one set of parameters is the
    // same motion for both.
    let g = GraspObject::new("can", can.clone(), 0).unwrap();
    let config = MotionConfig {
        frames: (50, 55),
        ..MotionConfig::default()
    };
    let gt = synthesize_sequence(&g, &native, &config, 4)
        .unwrap()
        .unwrap()
        .sequence;
    let noisy = perturb(&gt, &native, &PerturbConfig::protocol(Protocol::B, None), 2).unwrap();
    // A checkpoint that produces correspondences, so that the map is exercised both ways.
    let device = Device::Cpu;
    let ck = toch_net::Checkpoint::load(
        &root().join("fixtures/checkpoints/residual-cascade"),
        &device,
    )
    .unwrap();
    let mut options = RefineOptions {
        num_points: 1000,
        ..RefineOptions::default()
    };
    options.fit.max_distance_m = Some(0.01);
    let a = refine(&noisy, &can, &native, &ck, &options, &device).unwrap();
    let b = refine(&noisy, &can, &other, &ck, &options, &device).unwrap();
    assert_eq!(a.mapped_through, None);
    assert_eq!(b.mapped_through.as_deref(), Some(native.name()));
    assert!(b.target_correspondences.total > 0);
    assert!(
        b.target_field
            .as_ref()
            .unwrap()
            .space
            .same_as(&toch_field::CanonicalTemplate::new(&other).unwrap().space)
    );
    let (ea, eb) = (
        mpjpe_mm(&native, &a.sequence, &gt),
        mpjpe_mm(&other, &b.sequence, &gt),
    );
    let input = mpjpe_mm(&native, &noisy, &gt);
    println!("MPJPE: input {input:.2} mm, native {ea:.2} mm, remeshed through the map {eb:.2} mm");
    assert!(ea < input && eb < input);
    assert!(
        (eb - ea).abs() <= 0.1 * ea,
        "native {ea} mm, remeshed {eb} mm"
    );
}
