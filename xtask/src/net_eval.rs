//! `cargo xtask net-eval`: how well a checkpoint denoises TOCH fields, measured on the
//! fields themselves (before any hand is fitted): synthetic sequences of a split's objects
//! are perturbed (protocol B), their fields denoised with each stitching rule and
//! threshold, and each result scored against the clean sequence's field. The noisy input
//! field is scored the same way, as the baseline a network must beat. Choices made from
//! these figures (stitching, threshold) are made on the validation split.

use std::path::Path;

use anyhow::{Result, bail};
use candle_core::Device;
use toch_eval::FieldAgreement;
use toch_field::{FieldComputer, FieldConfig, ObjectPoints};
use toch_mano::{HandModel, Side};
use toch_net::{InferOptions, Stitch};

use crate::bench_report::{SplitObject, split_names, split_objects};
use toch_data::dataset::SplitSpec;
use toch_data::perturb::{PerturbConfig, Protocol, perturb};

pub fn run(checkpoint: Option<&Path>, split_name: &str, per_object: usize) -> Result<()> {
    if per_object == 0 {
        bail!("--sequences must be at least 1");
    }
    let device = Device::Cpu;
    let ck = toch::load_checkpoint(checkpoint, &device)?;
    let split = SplitSpec::default();
    let names = split_names(&split, split_name)?;
    let model = HandModel::builtin(Side::Right)?;
    let thresholds = [0.5f32, toch::calibrated_threshold(6.0)];
    let stitches = [Stitch::Blend, Stitch::Owner];
    let mut input = FieldAgreement::default();
    let mut denoised = vec![FieldAgreement::default(); thresholds.len() * stitches.len()];
    let mut sequences = 0;
    for object in split_objects(names)? {
        let SplitObject { name, mesh, .. } = &object;
        // The points and the field computer depend on the object alone.
        let points = ObjectPoints::sample(mesh, 2000, 0)?;
        let fc = FieldComputer::new(mesh, &points, &model, FieldConfig::default())?;
        for (k, seed, gt) in object.sequences(&model, per_object)? {
            eprintln!("{name} #{k}");
            let noisy = perturb(
                &gt,
                &model,
                &PerturbConfig::protocol(Protocol::B, None),
                seed ^ 4,
            )?;
            let truth = fc.compute(&gt.hand_vertices_object_frame(&model)?)?;
            let noisy_field = fc.compute(&noisy.hand_vertices_object_frame(&model)?)?;
            input.add(&noisy_field, &truth)?;
            for (ti, &threshold) in thresholds.iter().enumerate() {
                for (si, &stitch) in stitches.iter().enumerate() {
                    let opts = InferOptions {
                        stitch,
                        threshold,
                        ..InferOptions::default()
                    };
                    let pred = toch_net::denoise(&ck, &noisy_field, &opts, &device)?;
                    denoised[ti * stitches.len() + si].add(&pred, &truth)?;
                }
            }
            sequences += 1;
        }
    }
    let mut md = format!(
        "`cargo xtask net-eval --split {split_name} --sequences {per_object}`: {sequences} sequences ({} frames) on {}, protocol B, 2000 points; checkpoint `{}` ({}).\n\n\
         | field | threshold | stitching | precision [%] | recall [%] | IoU [%] | d MAE [mm] | y error [mm] | y error, \\|d\\| ≤ 1 cm [mm] |\n|---|---|---|---|---|---|---|---|---|\n",
        input.frames,
        names.join(", "),
        checkpoint.map_or("shipped".to_string(), |p| p.display().to_string()),
        ck.meta.config.name,
    );
    let row = |label: &str, t: &str, s: &str, a: &FieldAgreement| {
        format!(
            "| {label} | {t} | {s} | {:.1} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} |\n",
            a.precision_pct(),
            a.recall_pct(),
            a.iou_pct(),
            a.d_mae_mm(),
            a.y_error_mm(),
            a.near_y_error_mm()
        )
    };
    md += &row("noisy input", "—", "—", &input);
    for (ti, threshold) in thresholds.iter().enumerate() {
        for (si, stitch) in stitches.iter().enumerate() {
            md += &row(
                "denoised",
                &format!("{threshold:.3}"),
                &format!("{stitch:?}"),
                &denoised[ti * stitches.len() + si],
            );
        }
    }
    println!("{md}");
    Ok(())
}
