//! `toch-cli eval`: metrics of a prediction against the ground truth.

use std::path::PathBuf;

use anyhow::{Context, Result};
use toch_eval::{EvalConfig, EvalObject, PreparedTruth, Report};
use toch_mano::{HandModel, LoadOptions};

use crate::common::{ObjectUse, load_object};

/// Arguments of `toch-cli eval`.
#[derive(clap::Args)]
pub struct Args {
    /// Object mesh.
    #[arg(long)]
    pub object: PathBuf,
    /// Predicted sequence.
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground-truth sequence.
    #[arg(long)]
    pub gt: PathBuf,
    /// Print the full report (per-frame values included) as JSON instead of the table.
    #[arg(long)]
    pub json: bool,
    /// Also write the full report as JSON to this file (the table is still printed).
    #[arg(long)]
    pub report: Option<PathBuf>,
    /// Hand model: `builtin` or a MANO file.
    #[arg(long, default_value = "builtin")]
    pub hand_model: String,
}

/// How a table row reads its value from a report.
type Row = Box<dyn Fn(&Report) -> f64>;

/// The metric table: one row per metric variant with its parameters, one column per
/// named report.
pub fn table(columns: &[(&str, &Report)]) -> String {
    let Some((_, first)) = columns.first() else {
        return String::new();
    };
    let c = &first.config;
    let [p1, p2] = toch_eval::IV_PITCHES_M.map(|p| p * 1000.0);
    let rows: Vec<(String, Row)> = vec![
        (
            "MPJPE unaligned, object frame, 21 joints [mm]".into(),
            Box::new(|r: &Report| r.all.mpjpe_mm),
        ),
        (
            "MPJPE root-aligned [mm]".into(),
            Box::new(|r: &Report| r.all.mpjpe_root_mm),
        ),
        (
            "MPJPE Procrustes (no scale) [mm]".into(),
            Box::new(|r: &Report| r.all.mpjpe_pa_mm),
        ),
        (
            "MPVPE unaligned [mm]".into(),
            Box::new(|r: &Report| r.all.mpvpe_mm),
        ),
        (
            "MPVPE Procrustes [mm]".into(),
            Box::new(|r: &Report| r.all.mpvpe_pa_mm),
        ),
        (
            format!("IV solid, pitch {p1:.0} mm [cm3]"),
            Box::new(|r: &Report| r.all.iv_2mm_cm3),
        ),
        (
            format!("IV solid, pitch {p2:.0} mm [cm3]"),
            Box::new(|r: &Report| r.all.iv_5mm_cm3),
        ),
        (
            format!(
                "contact IoU, +-{:.0} mm, {} object points [%]",
                c.contact_m * 1000.0,
                c.contact_points
            ),
            Box::new(|r: &Report| r.all.contact_iou_pct),
        ),
        (
            "PD mean over all vertices (GeneOH-style) [mm]".into(),
            Box::new(|r: &Report| r.all.pd_mean_mm),
        ),
        (
            "PD max per frame, surface (GraspTTA-style) [mm]".into(),
            Box::new(|r: &Report| r.all.pd_max_mm),
        ),
        (
            "contact frames: MPJPE [mm]".into(),
            Box::new(|r: &Report| r.contact_frames.mpjpe_mm),
        ),
        (
            "contact frames: contact IoU [%]".into(),
            Box::new(|r: &Report| r.contact_frames.contact_iou_pct),
        ),
        (
            format!(
                "approach frames (<= {:.0} mm): MPJPE [mm]",
                c.approach_m * 1000.0
            ),
            Box::new(|r: &Report| r.approach_frames.mpjpe_mm),
        ),
        (
            "approach frames: hand-object distance [mm]".into(),
            Box::new(|r: &Report| r.approach_frames.min_distance_mm),
        ),
        (
            "joint acceleration [m/s2]".into(),
            Box::new(|r: &Report| r.temporal.joint_accel_m_s2),
        ),
        (
            "sliding while in contact [mm/frame]".into(),
            Box::new(|r: &Report| r.temporal.contact_sliding_mm),
        ),
    ];
    let mut s = format!("{:<52}", "metric");
    for (name, _) in columns {
        s += &format!("{name:>12}");
    }
    s.push('\n');
    let mut any_none = false;
    for (label, f) in &rows {
        s += &format!("{label:<52}");
        for (_, r) in columns {
            // An IoU over no contact at all is not a score: neither hand touches.
            let none = label.contains("contact IoU")
                && if label.starts_with("contact frames") {
                    r.contact_frames.contact_union_points == 0
                } else {
                    r.all.contact_union_points == 0
                };
            if none {
                any_none = true;
                s += &format!("{:>12}", "n/a");
            } else {
                s += &format!("{:>12.3}", f(r));
            }
        }
        s.push('\n');
    }
    if any_none {
        s += "n/a: neither hand touches the object in those frames, so there is no contact to compare\n";
    }
    s += &format!(
        "frames: {} (contact {}, approach {})\n",
        first.all.frames, first.contact_frames.frames, first.approach_frames.frames
    );
    s
}

pub fn run(args: &Args) -> Result<()> {
    if let Some(j) = &args.report {
        crate::common::check_output(j)?;
    }
    let pred = crate::common::read_sequence(&args.pred)?;
    let gt = crate::common::read_sequence(&args.gt)?;
    let model = HandModel::from_spec(&args.hand_model, Some(gt.side), LoadOptions::default())?;
    let (_, mesh) = load_object(&args.object, ObjectUse::Compute, Some(&gt))?;
    let config = EvalConfig::default();
    let object =
        EvalObject::new(&mesh, &config).with_context(|| args.object.display().to_string())?;
    crate::common::stage(|| {
        format!(
            "eval 1/2: the ground truth's contacts and penetration ({} frames)…",
            gt.len()
        )
    });
    let truth = PreparedTruth::new(&object, &gt, &model, &config)
        .with_context(|| args.gt.display().to_string())?;
    crate::common::stage(|| "eval 2/2: scoring the prediction…".to_string());
    let report = truth
        .score(&pred)
        .with_context(|| format!("{} against {}", args.pred.display(), args.gt.display()))?;
    let gt_report = truth.score(&gt)?;
    let doc = crate::common::json_document(
        "eval",
        &[
            ("object", &args.object),
            ("pred", &args.pred),
            ("gt", &args.gt),
        ],
        serde_json::json!({ "prediction": report, "ground_truth": gt_report }),
    );
    if args.json {
        println!("{}", serde_json::to_string_pretty(&doc)?);
    } else {
        print!(
            "{}",
            table(&[("ground truth", &gt_report), ("prediction", &report)])
        );
    }
    if let Some(path) = &args.report {
        toch_formats::write_atomic(path, serde_json::to_string_pretty(&doc)?.as_bytes())?;
    }
    Ok(())
}
