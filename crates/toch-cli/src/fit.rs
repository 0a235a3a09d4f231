//! `toch-cli fit`: reconstruct a hand motion from a TOCH field.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use toch_field::{Sequence, TochField};
use toch_fit::{FitConfig, FitWeights, Init, Solver, fit_sequence_with_object};
use toch_mano::{HandModel, LoadOptions, Side};

/// Arguments of `fit`.
#[derive(clap::Args)]
pub struct Args {
    /// Object mesh the field was computed on (checked to exist; the field carries its points).
    #[arg(long)]
    pub object: PathBuf,
    /// The field (.npz from `toch-cli field`, or denoised).
    #[arg(long)]
    pub field: PathBuf,
    /// Output sequence (.npz) with `hand_verts` and `hand_joints` in world coordinates.
    #[arg(long)]
    pub out: PathBuf,
    /// Initial sequence (object poses, side, fps, and the hand to start from). Without it,
    /// the object is at the origin and the fit starts from the official random init.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Hand model: `builtin` or a MANO .pkl/.npz.
    #[arg(long, default_value = "builtin")]
    pub hand_model: String,
    /// Iteration caps of the two stages (orientation + translation, then everything).
    #[arg(long, num_args = 2, value_names = ["STAGE1", "STAGE2"], default_values_t = [30u64, 800])]
    pub stages: Vec<u64>,
    /// Convergence threshold of each stage, as a change of the correspondences' RMS
    /// error in millimetres (0: run every iteration of the caps).
    #[arg(long, default_value_t = 0.003)]
    pub tolerance_mm: f64,
    /// Weight of the penetration penalty against the object (default 0: off, as in the
    /// official code). The same as `--weight penetration=W`.
    #[arg(long)]
    pub penetration_weight: Option<f64>,
    /// Seed of the random start (without --init).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    #[command(flatten)]
    pub fit_weights: crate::common::WeightArgs,
}

pub fn run(args: &Args) -> Result<()> {
    crate::common::check_output(&args.out)?;
    if !args.object.exists() {
        bail!("{}: no such object mesh", args.object.display());
    }
    crate::common::require_non_negative(&[
        ("--tolerance-mm", args.tolerance_mm),
        (
            "--penetration-weight",
            args.penetration_weight.unwrap_or(0.0),
        ),
    ])?;
    let weights = args.fit_weights.resolve(
        FitWeights::default(),
        &[("penetration", args.penetration_weight)],
    )?;
    let field = TochField::read(&args.field)?;
    let side = if field.mirrored {
        Side::Left
    } else {
        Side::Right
    };
    let model = HandModel::from_spec(&args.hand_model, Some(side), LoadOptions::default())?;
    let (field, mapped_from) =
        toch::field_for_model(field, &model).with_context(|| args.field.display().to_string())?;
    if let Some(from) = &mapped_from {
        eprintln!(
            "note: the field's y were mapped from hand model `{from}`'s canonical space to `{}`'s (template map)",
            model.name()
        );
    }
    let (init, start) = match &args.init {
        Some(p) => (crate::common::read_sequence(p)?, Init::Input),
        None => {
            let t = field.num_frames();
            let z = glam::DVec3::ZERO;
            let seq = Sequence {
                hand_global_orient: vec![z; t],
                hand_pose: vec![vec![0.0; model.articulated_len()]; t],
                hand_transl: vec![z; t],
                hand_betas: vec![0.0; model.num_betas()],
                side,
                obj_global_orient: vec![z; t],
                obj_transl: vec![z; t],
                fps: 30.0,
                hand_verts: None,
                hand_joints: None,
                contact: None,
                object_name: None,
            };
            (seq, Init::Random { seed: args.seed })
        }
    };
    let config = FitConfig {
        stage1: Solver::Lbfgs {
            max_iters: args.stages[0],
            memory: 10,
            tolerance_m: args.tolerance_mm * 1e-3,
        },
        stage2: Solver::Lbfgs {
            max_iters: args.stages[1],
            memory: 10,
            tolerance_m: args.tolerance_mm * 1e-3,
        },
        init: start,
        weights,
        ..FitConfig::default()
    };
    // The object matters to the fit only through the penetration and contact terms.
    let grid = if config.weights.uses_object() {
        let (_, mesh) =
            crate::common::load_object(&args.object, crate::common::ObjectUse::Compute, None)?;
        Some(toch_fit::penetration_grid(&mesh).with_context(|| args.object.display().to_string())?)
    } else {
        None
    };
    let (seq, report) = fit_sequence_with_object(&model, &field, &init, &config, grid.as_ref())
        .with_context(|| match &args.init {
            Some(p) => format!("{} with {}", args.field.display(), p.display()),
            None => args.field.display().to_string(),
        })?;
    let mut inputs: Vec<(&str, &std::path::Path)> = vec![
        ("field", args.field.as_path()),
        ("object", args.object.as_path()),
    ];
    if let Some(p) = &args.init {
        inputs.push(("init", p.as_path()));
    }
    let provenance = crate::common::json_document(
        "fit",
        &inputs,
        serde_json::json!({
            "init": match config.init {
                Init::Input => "input".to_string(),
                Init::Random { seed } => format!("random (seed {seed})"),
            },
            "fit": {
                "weights": crate::common::weights_json(&config.weights),
                "stage1": report.stage1,
                "stage2": report.stage2,
                "corr_rmse_mm": report.corr_rmse_m * 1000.0,
                "correspondences": report.correspondences,
            },
            "frames": seq.len(),
        }),
    );
    crate::common::write_sequence(&seq, &args.out, &crate::common::provenance_of(&provenance))?;
    eprintln!(
        "fit: {} correspondences, RMSE {:.3} mm; stage 1 {} iterations ({}), stage 2 {} iterations ({})",
        report.correspondences,
        report.corr_rmse_m * 1e3,
        report.stage1.iterations,
        report.stage1.stopped,
        report.stage2.iterations,
        report.stage2.stopped
    );
    Ok(())
}
