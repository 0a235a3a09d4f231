//! `toch-cli synth`: synthetic grasp sequences on object meshes.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use toch_data::grasp::GraspObject;
use toch_data::motion::{MotionConfig, QualityReport, synthesize_set};
use toch_mano::{HandModel, LoadOptions, Side};

use crate::common::{ObjectUse, load_object, mesh_files, progress};

/// Arguments of `toch-cli synth`.
#[derive(clap::Args)]
pub struct Args {
    /// Object meshes (.ply/.obj/.stl), or folders of them.
    #[arg(long, num_args = 1.., required = true)]
    pub objects: Vec<PathBuf>,
    /// Sequences per object (and per side).
    #[arg(long, default_value_t = 4)]
    pub sequences: usize,
    /// Output folder: one sequence `.npz` per sequence and `report.json`.
    #[arg(long)]
    pub out: PathBuf,
    /// Seed of the whole set (each sequence gets its own stream).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Hands to generate: right, left or both.
    #[arg(long, default_value = "right", value_parser = ["right", "left", "both"])]
    pub side: String,
    /// Hand model: `builtin` or a MANO file (.pkl/.npz); a model of the other side is
    /// mirrored, so one `MANO_RIGHT.pkl` serves `--side both`.
    #[arg(long, default_value = "builtin")]
    pub hand_model: String,
    /// Shortest sequence, frames.
    #[arg(long, default_value_t = 60)]
    pub min_frames: usize,
    /// Longest sequence, frames.
    #[arg(long, default_value_t = 300)]
    pub max_frames: usize,
    /// Probability that a sequence ends with release and retreat.
    #[arg(long, default_value_t = 0.5)]
    pub release_probability: f64,
    /// Also store posed hand vertices and joints (world frame) in every sequence, so tools
    /// without a hand model can use them.
    #[arg(long)]
    pub vertices: bool,
    /// Print the report as JSON instead of the summary.
    #[arg(long)]
    pub json: bool,
}

pub fn run(args: &Args) -> Result<()> {
    if args.min_frames > args.max_frames || args.min_frames < 30 {
        bail!("--min-frames must be at least 30 and not above --max-frames");
    }
    if !(0.0..=1.0).contains(&args.release_probability) {
        bail!("--release-probability must be in [0, 1]");
    }
    let files = mesh_files(&args.objects)?;
    let objects = files
        .iter()
        .map(|f| {
            let (name, mesh) = load_object(f, ObjectUse::Compute, None)?;
            GraspObject::new(&name, mesh, 0).with_context(|| format!("{}", f.display()))
        })
        .collect::<Result<Vec<_>>>()?;
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
    let sides: Vec<Side> = match args.side.as_str() {
        "left" => vec![Side::Left],
        "both" => vec![Side::Right, Side::Left],
        _ => vec![Side::Right],
    };
    let config = MotionConfig {
        frames: (args.min_frames, args.max_frames),
        release_probability: args.release_probability,
        ..MotionConfig::default()
    };
    let mut reports: Vec<QualityReport> = Vec::new();
    for side in sides {
        let model = HandModel::from_spec(&args.hand_model, Some(side), LoadOptions::default())?;
        let bar = progress(objects.len() * args.sequences, side.as_str());
        // Left hands get their own seed stream so that `both` is not two mirrored copies.
        let seed = args.seed ^ if side == Side::Left { 0x5bd1_e995 } else { 0 };
        let (seqs, report) =
            synthesize_set(&objects, &model, &config, args.sequences, seed, &|| {
                bar.inc(1)
            })?;
        bar.finish_and_clear();
        let mut count = std::collections::HashMap::new();
        for s in &seqs {
            let k = count.entry(s.stats.object.clone()).or_insert(0usize);
            let path = args.out.join(format!(
                "{}_{}_{:03}.npz",
                s.stats.object,
                side.as_str(),
                *k
            ));
            *k += 1;
            if args.vertices {
                s.sequence.clone().with_posed_hand(&model)?.write(&path)?;
            } else {
                s.sequence.write(&path)?;
            }
        }
        reports.push(report);
    }
    let inputs: Vec<(&str, &std::path::Path)> =
        files.iter().map(|f| ("object", f.as_path())).collect();
    let json = serde_json::to_string_pretty(&crate::common::json_document(
        "synth",
        &inputs,
        serde_json::json!({ "seed": args.seed.to_string(), "reports": reports }),
    ))?;
    toch_formats::write_atomic(&args.out.join("report.json"), json.as_bytes())?;
    if args.json {
        println!("{json}");
        return Ok(());
    }
    for r in &reports {
        println!(
            "{} hand: {}/{} sequences, {} frames; grasps tried {} accepted {} (rejected: {} missed, {} penetrating, {} few contacts)",
            r.side,
            r.sequences_generated,
            r.sequences_requested,
            r.frames,
            r.grasps_tried,
            r.grasps_accepted,
            r.rejected_missed,
            r.rejected_penetrating,
            r.rejected_few_contacts
        );
        println!(
            "  power {} precision {}; digits in contact {:.2} (thumb {:.0}%, index {:.0}%, middle {:.0}%, ring {:.0}%, pinky {:.0}%), palm {:.0}%",
            r.power_grasps,
            r.precision_grasps,
            r.mean_contact_digits,
            100.0 * r.digit_contact_rate[0],
            100.0 * r.digit_contact_rate[1],
            100.0 * r.digit_contact_rate[2],
            100.0 * r.digit_contact_rate[3],
            100.0 * r.digit_contact_rate[4],
            100.0 * r.palm_contact_rate
        );
        println!(
            "  max penetration: grasps {:.2} mm, all frames {:.2} mm; mean hand-object distance while approaching {:.1} mm",
            r.max_grasp_penetration_mm, r.max_penetration_mm, r.mean_approach_distance_mm
        );
    }
    println!("wrote {} and report.json", args.out.display());
    Ok(())
}
