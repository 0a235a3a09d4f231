//! `toch-cli field`: TOCH fields of a sequence.

use std::path::PathBuf;

use anyhow::{Context, Result};
use toch_field::{FieldComputer, FieldConfig, ObjectPoints};
use toch_mano::{HandModel, LoadOptions};

/// Arguments of `field`.
#[derive(clap::Args)]
pub struct Args {
    /// Object mesh (.ply, .stl, .obj), in the object's own frame; it is cleaned first.
    #[arg(long)]
    pub object: PathBuf,
    /// Sequence file (docs/FORMATS.md).
    #[arg(long)]
    pub seq: PathBuf,
    /// Output field file (.npz).
    #[arg(long)]
    pub out: PathBuf,
    /// Number of object surface points.
    #[arg(long, default_value_t = 2000)]
    pub points: usize,
    /// Seed for sampling the object points.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Correspondences farther than this many millimetres are dropped.
    #[arg(long, default_value_t = 100.0)]
    pub cutoff_mm: f32,
    /// Hand model: `builtin` or a MANO .pkl/.npz (mirrored if it is for the other side).
    #[arg(long, default_value = "builtin")]
    pub hand_model: String,
}

pub fn run(args: &Args) -> Result<()> {
    crate::common::check_output(&args.out)?;
    let seq = crate::common::read_sequence(&args.seq)?;
    let model = HandModel::from_spec(&args.hand_model, Some(seq.side), LoadOptions::default())?;
    let (_, object) =
        crate::common::load_object(&args.object, crate::common::ObjectUse::Compute, Some(&seq))?;
    let points = ObjectPoints::sample(&object, args.points, args.seed)
        .with_context(|| format!("{}: cannot sample object points", args.object.display()))?;
    let config = FieldConfig {
        cutoff_m: args.cutoff_mm / 1000.0,
        ..FieldConfig::default()
    };
    let fc = FieldComputer::new(&object, &points, &model, config)?;
    let hands = seq
        .hand_vertices_object_frame(&model)
        .with_context(|| format!("{}", args.seq.display()))?;
    let field = fc.compute(&hands)?;
    field.write(&args.out)?;
    Ok(())
}
