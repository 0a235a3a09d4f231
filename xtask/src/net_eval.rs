//! `cargo xtask net-eval`: how well a checkpoint denoises TOCH fields, measured on the
//! fields themselves (before any hand is fitted): synthetic sequences of a split's objects
//! are perturbed (protocol B), their fields denoised with each stitching rule and
//! threshold, and each result scored against the clean sequence's field. The noisy input
//! field is scored the same way, as the baseline a network must beat. Choices made from
//! these figures (stitching, threshold) are made on the validation split.
//!
//! A checkpoint trained on the fields of the temporal fit (a cascade) is given those, as
//! refine gives them, and the rows "new" score only the points where that input field
//! has no correspondence: the contacts the denoiser must generate, not copy.
//!
//! With `--fit-ablation` it also fits the hand (refine's fit settings, from the noisy
//! start) to fields that mix the ground truth with the network's output on the
//! correspondences both hold, to say which part of the field (which points, d or y)
//! costs the refinement its accuracy, and to the network's field kept only near the hand.

use std::ops::Range;
use std::path::Path;

use anyhow::Result;
use candle_core::Device;
use toch::RefineOptions;
use toch_eval::{EvalConfig, EvalObject, FieldAgreement, PreparedTruth};
use toch_field::{FieldComputer, ObjectPoints, TochField};
use toch_mano::{HandModel, Side};
use toch_net::{InferOptions, Stitch};

use crate::bench_report::{SplitObject, protocol_row, sequence_flags, split_names, split_objects};
use toch_data::dataset::SplitSpec;
use toch_data::perturb::perturb;

/// The fields of the fit ablation, in table order.
const ABLATION: [&str; 10] = [
    "ground-truth field (the oracle)",
    "ground truth on the true positives only",
    "true positives: network d, true y",
    "true positives: true d, network y",
    "true positives: network d and y",
    "network field (what refine fits)",
    "input field (noisy, or its temporal fit's for a cascade)",
    "network field, \\|d̂\\| ≤ 3 cm",
    "network field, \\|d̂\\| ≤ 1.5 cm",
    "network field, \\|d̂\\| ≤ 0.75 cm",
];

/// `field` with the correspondences farther than `max_m` from the hand dropped.
fn within(field: &TochField, max_m: f32) -> TochField {
    let mut f = field.clone();
    for (c, d) in f.c.iter_mut().zip(&field.d) {
        for (c, d) in c.iter_mut().zip(d) {
            *c &= d.abs() <= max_m;
        }
    }
    f
}

/// `field` without the correspondences `input` holds: what a denoiser added.
fn not_in(field: &TochField, input: &TochField) -> TochField {
    let mut f = field.clone();
    for (c, c_in) in f.c.iter_mut().zip(&input.c) {
        for (c, c_in) in c.iter_mut().zip(c_in) {
            *c &= !c_in;
        }
    }
    f
}

/// The ground-truth field restricted to the correspondences `pred` also holds, with d
/// and/or y taken from `pred` there.
fn on_true_positives(truth: &TochField, pred: &TochField, pred_d: bool, pred_y: bool) -> TochField {
    let mut f = truth.clone();
    for t in 0..f.num_frames() {
        for i in 0..f.num_points() {
            let tp = truth.c[t][i] && pred.c[t][i];
            f.c[t][i] = tp;
            if tp && pred_d {
                f.d[t][i] = pred.d[t][i];
            }
            if tp && pred_y {
                f.y[t][i] = pred.y[t][i];
            }
        }
    }
    f
}

pub fn run(
    checkpoint: Option<&Path>,
    split_name: &str,
    ks: Range<usize>,
    protocol: &str,
    fit_ablation: bool,
) -> Result<()> {
    let (place, row) = protocol_row(protocol)?;
    let device = Device::Cpu;
    let ck = toch::load_checkpoint(checkpoint, &device)?;
    let split = SplitSpec::default();
    let names = split_names(&split, split_name)?;
    let model = HandModel::builtin(Side::Right)?;
    let refine = RefineOptions::default();
    // The official 0.5 and refine's (the calibrated 6/7).
    let thresholds = [0.5f32, refine.infer.threshold];
    let stitches = [Stitch::Blend, Stitch::Owner];
    let mut input = FieldAgreement::default();
    let mut denoised = vec![FieldAgreement::default(); thresholds.len() * stitches.len()];
    let mut denoised_new = denoised.clone();
    // A cascade's input is the temporal fit's field; the tracker's own field is scored
    // beside it, on all points and on those the temporal fit's field lacks: does it hold
    // what the cascade does not see?
    let mut raw = FieldAgreement::default();
    let mut raw_new = FieldAgreement::default();
    let cascade = refine.resolved_field_source(&ck) == toch::FieldSource::TemporalFit;
    let mut sequences = 0;
    let ecfg = EvalConfig::default();
    // Σ MPJPE [mm] and Σ contact IoU [%] per ablation field, over sequences.
    let mut ablation = [(0.0f64, 0.0f64); ABLATION.len()];
    for object in split_objects(names)? {
        let SplitObject { name, mesh, .. } = &object;
        let eobj = if fit_ablation {
            Some(EvalObject::new(mesh, &ecfg)?)
        } else {
            None
        };
        // The points and the field computer depend on the object alone; refine's, so the
        // ablation's "network field" is the field refine fits.
        let points = ObjectPoints::sample(mesh, refine.num_points, refine.seed)?;
        let fc = FieldComputer::new(mesh, &points, &model, refine.field)?;
        let grid = if cascade {
            toch::object_grid(mesh, &refine)?
        } else {
            None
        };
        for (k, seed, gt) in object.sequences(&model, ks.clone())? {
            eprintln!("{name} #{k}");
            // The seed of bench-report's row for this protocol.
            let noisy = perturb(&gt, &model, &row.config, seed ^ place as u64)?;
            let truth = fc.compute(&gt.hand_vertices_object_frame(&model)?)?;
            let source = if cascade {
                toch::field_source_hand(&model, &noisy, grid.as_ref(), &refine)?
            } else {
                noisy.clone()
            };
            let noisy_field = fc.compute(&source.hand_vertices_object_frame(&model)?)?;
            let truth_new = not_in(&truth, &noisy_field);
            if cascade {
                let raw_field = fc.compute(&noisy.hand_vertices_object_frame(&model)?)?;
                raw.add(&raw_field, &truth)?;
                raw_new.add(&not_in(&raw_field, &noisy_field), &truth_new)?;
            }
            input.add(&noisy_field, &truth)?;
            let mut refined_field = None;
            for (ti, &threshold) in thresholds.iter().enumerate() {
                for (si, &stitch) in stitches.iter().enumerate() {
                    let opts = InferOptions {
                        stitch,
                        threshold,
                        ..InferOptions::default()
                    };
                    let pred = toch_net::denoise(&ck, &noisy_field, &opts, &device)?;
                    denoised[ti * stitches.len() + si].add(&pred, &truth)?;
                    denoised_new[ti * stitches.len() + si]
                        .add(&not_in(&pred, &noisy_field), &truth_new)?;
                    if opts == refine.infer {
                        refined_field = Some(pred);
                    }
                }
            }
            if let Some(eobj) = &eobj {
                // Refine's setting is one of the table's (its threshold, Blend): reused.
                let pred = match refined_field {
                    Some(pred) => pred,
                    None => toch_net::denoise(&ck, &noisy_field, &refine.infer, &device)?,
                };
                let scorer = PreparedTruth::new(eobj, &gt, &model, &ecfg)?;
                let fields = [
                    truth.clone(),
                    on_true_positives(&truth, &pred, false, false),
                    on_true_positives(&truth, &pred, true, false),
                    on_true_positives(&truth, &pred, false, true),
                    on_true_positives(&truth, &pred, true, true),
                    pred.clone(),
                    noisy_field.clone(),
                    within(&pred, 0.03),
                    within(&pred, 0.015),
                    within(&pred, 0.0075),
                ];
                for (acc, field) in ablation.iter_mut().zip(&fields) {
                    let (fitted, _) = toch_fit::fit_sequence(&model, field, &noisy, &refine.fit)?;
                    let s = scorer.score(&fitted)?.all;
                    acc.0 += s.mpjpe_mm;
                    acc.1 += s.contact_iou_pct;
                }
            }
            sequences += 1;
        }
    }
    let mut md = format!(
        "`cargo xtask net-eval --split {split_name} {} --protocol {protocol}`: {sequences} sequences ({} frames) on {}, protocol {}, {} points; checkpoint `{}` ({}, {} fields). Rows \"new\": only the points where the input field has no correspondence.\n\n\
         | field | threshold | stitching | precision [%] | recall [%] | IoU [%] | d MAE [mm] | d bias [mm] | y error [mm] | y error, \\|d\\| ≤ 1 cm [mm] | d bias, \\|d\\| ≤ 1 cm [mm] |\n|---|---|---|---|---|---|---|---|---|---|---|\n",
        sequence_flags(&ks),
        input.frames,
        names.join(", "),
        row.label,
        refine.num_points,
        checkpoint.map_or("shipped".to_string(), |p| p.display().to_string()),
        ck.meta.config.name,
        if cascade { "temporal-fit" } else { "input" },
    );
    let line = |label: &str, t: &str, s: &str, a: &FieldAgreement| {
        format!(
            "| {label} | {t} | {s} | {:.1} | {:.1} | {:.1} | {:.2} | {:+.2} | {:.1} | {:.1} | {:+.2} |\n",
            a.precision_pct(),
            a.recall_pct(),
            a.iou_pct(),
            a.d_mae_mm(),
            a.d_bias_mm(),
            a.y_error_mm(),
            a.near_y_error_mm(),
            a.near_d_bias_mm()
        )
    };
    md += &line("input field", "—", "—", &input);
    if cascade {
        md += &line("tracker's field", "—", "—", &raw);
        md += &line("tracker's field, new", "—", "—", &raw_new);
    }
    for (label, table) in [("denoised", &denoised), ("denoised, new", &denoised_new)] {
        for (ti, threshold) in thresholds.iter().enumerate() {
            for (si, stitch) in stitches.iter().enumerate() {
                md += &line(
                    label,
                    &format!("{threshold:.3}"),
                    &format!("{stitch:?}"),
                    &table[ti * stitches.len() + si],
                );
            }
        }
    }
    if fit_ablation {
        md += &format!(
            "\nFit ablation (refine's fit from the noisy start; threshold {:.3}, {:?}; mean over sequences):\n\n| field fitted | MPJPE [mm] | C-IoU [%] |\n|---|---|---|\n",
            refine.infer.threshold, refine.infer.stitch
        );
        let n = sequences.max(1) as f64;
        for (label, (mpjpe, ciou)) in ABLATION.iter().zip(ablation) {
            md += &format!("| {label} | {:.1} | {:.1} |\n", mpjpe / n, ciou / n);
        }
    }
    println!("{md}");
    Ok(())
}
