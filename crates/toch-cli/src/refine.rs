//! `toch-cli refine` and `toch-cli transfer`: the TOCH pipeline on a sequence.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use candle_core::Device;
use toch::{Denoiser, FieldSource, RefineOptions, Refined, TochError};
use toch_field::ConsensusConfig;
use toch_mano::{HandModel, LoadOptions};
use toch_net::Checkpoint;

use crate::common::{ObjectUse, WeightArgs, load_object};

/// Arguments of `toch-cli refine`.
#[derive(clap::Args)]
pub struct Args {
    /// Object mesh (.ply/.obj/.stl), in the sequence's object frame.
    #[arg(long)]
    pub object: PathBuf,
    /// Noisy sequence (.npz).
    #[arg(long)]
    pub seq: PathBuf,
    /// Refined sequence to write (.npz, with hand_verts and hand_joints).
    #[arg(long)]
    pub out: PathBuf,
    /// Checkpoint (.json/.safetensors or their stem); default: the shipped
    /// `residual-cascade-v2`, embedded (a residual decoder on the fields of refine's
    /// temporal fit).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Hand model: `builtin` or a MANO file. A checkpoint trained on another model is
    /// used through a template map between the two (the fields are mapped into its
    /// canonical space and back).
    #[arg(long, default_value = "builtin")]
    pub hand_model: String,
    #[command(flatten)]
    pub pose: crate::common::PoseArgs,
    /// Object points of the fields.
    #[arg(long, default_value_t = 2000)]
    pub points: usize,
    /// What turns the input's fields into the fields the hand is fitted to: `network`
    /// (the checkpoint), `consensus` (per-point robust temporal consensus, no learning)
    /// or `none` (fit the fields as computed, a baseline). `network` is the default: the
    /// shipped checkpoint corrects the fields of refine's temporal fit (`--corr-weight
    /// 0`, the fitter alone), and on held-out sequences it adds contact and removes
    /// intersection under i.i.d. noise at level or lower joint error; under drifting
    /// noise it is level with the temporal fit (docs/BENCHMARKS.md, docs/TRAINING.md).
    #[arg(long, default_value = "network", value_parser = ["network", "consensus", "none"])]
    pub denoiser: String,
    /// Which hand the fields are computed from: `input` (the tracked hand, as TOCH does)
    /// or `temporal-fit` (the input after the fitter's temporal model, no
    /// correspondences). Default: as the checkpoint's training fields were (with
    /// `--denoiser network`), else `input`.
    #[arg(long, value_parser = ["input", "temporal-fit"])]
    pub field_source: Option<String>,
    /// Frames on each side of the consensus window (with `--denoiser consensus`).
    #[arg(long, default_value_t = ConsensusConfig::default().radius)]
    pub consensus_radius: usize,
    /// Share of a window's frames that must have a correspondence at a point for the
    /// consensus to keep one (with `--denoiser consensus`).
    #[arg(long, default_value_t = ConsensusConfig::default().min_share)]
    pub consensus_share: f32,
    /// Hold averaging: `average` (the default) replaces the hand, in the frames where the
    /// object moves (it is carried), by its average in the object's frame over a Gaussian
    /// window (σ 1 s), before the fields and the fit; this removes a tracker's slow drift,
    /// which temporal smoothing keeps (docs/BENCHMARKS.md). `off` for in-hand manipulation,
    /// where the hand moves relative to the object it carries.
    #[arg(long, default_value = "average", value_parser = ["average", "off"])]
    pub hold: String,
    /// Snap contacts: after denoising, set d to 0 for every correspondence with |d| at most
    /// this many millimetres (off by default).
    #[arg(long)]
    pub snap_mm: Option<f32>,
    /// Weight of the correspondence term (default: the official 20). It sets how closely
    /// the hand follows the denoised field against the input and the motion priors:
    /// lower it (0.1–2) for a checkpoint whose fields are no more accurate than the
    /// tracker (see docs/TRAINING.md). The same as `--weight corr=W`.
    #[arg(long)]
    pub corr_weight: Option<f64>,
    /// Weight of the data term to the input translation (default 0.05; 0: off, as in the
    /// official code).
    #[arg(long)]
    pub input_transl_weight: Option<f64>,
    /// Weight of the data term to the input orientation and pose (default 0.005; 0: off,
    /// as in the official code).
    #[arg(long)]
    pub input_pose_weight: Option<f64>,
    /// Weight of the penetration penalty against the object (default 100; 0: off, as in
    /// the official code). It takes the intersection volume of the temporal fit from
    /// 0.37 to 0.01 cm³ under noise B on the validation object (docs/BENCHMARKS.md).
    #[arg(long)]
    pub penetration_weight: Option<f64>,
    /// Weight of the contact term while the object is carried (default 3; 0:
    /// off; not in the official code): in the frames where the object moves, hand
    /// vertices a few millimetres from it are pulled onto it (scale
    /// `--weight contact_scale_m=…`, 3 mm), never in the approach, where the object
    /// rests.
    #[arg(long)]
    pub contact_weight: Option<f64>,
    #[command(flatten)]
    pub fit_weights: WeightArgs,
    /// Drop correspondences whose target the input hand misses by more than this many
    /// millimetres before fitting (off by default, as in the official code): a guard
    /// against template points y a network got wrong (see docs/BENCHMARKS.md).
    #[arg(long)]
    pub gate_mm: Option<f64>,
    /// Fit only the correspondences whose field distance |d| is at most this many
    /// millimetres (off by default, as in the official code): a network's d and y are
    /// most reliable near contact (see docs/BENCHMARKS.md).
    #[arg(long)]
    pub max_distance_mm: Option<f64>,
    /// σ(logit) above which a denoised point is a correspondence (the official code used
    /// 0.5) [default: 6/7 ≈ 0.857, a calibrated 0.5 for the official positive weight 6].
    #[arg(long, value_name = "P")]
    pub threshold: Option<f32>,
    /// Weight each network correspondence by its confidence (0 at the threshold, 1 at
    /// certainty; off by default, as in the official code, where every correspondence
    /// counts fully; see docs/TRAINING.md).
    #[arg(long)]
    pub confidence: bool,
    /// Let the network add correspondences where the field it corrects has none (a
    /// residual checkpoint's own y and d there). Off by default: it keeps, drops and
    /// corrects the field's correspondences only, because the ones the shipped
    /// checkpoint adds changed nothing on the validation object, and not decoding them
    /// took a quarter off the network's time on the demo (docs/TRAINING.md). A
    /// checkpoint without a residual decoder always decodes every point.
    #[arg(long)]
    pub new_contacts: bool,
    /// How overlapping windows are combined: `blend` (triangular weights) or `owner`
    /// (each frame from the window whose centre is nearest, as the official script).
    #[arg(long, default_value = "blend", value_parser = ["blend", "owner"])]
    pub stitch: String,
    /// Print the timings and fit report as JSON.
    #[arg(long)]
    pub json: bool,
}

/// Arguments of `toch-cli transfer`.
#[derive(clap::Args)]
pub struct TransferArgs {
    /// The object the sequence interacts with.
    #[arg(long)]
    pub source_object: PathBuf,
    /// The object to transfer the grasp to (placed where the source is).
    #[arg(long)]
    pub target_object: PathBuf,
    /// The sequence (.npz).
    #[arg(long)]
    pub seq: PathBuf,
    /// Output sequence (.npz).
    #[arg(long)]
    pub out: PathBuf,
    /// Checkpoint; default: the shipped `small`, embedded (the paper's decoder: it decodes
    /// on any object's points, which refine's residual `residual-cascade-v2` cannot).
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Hand model: `builtin` or a MANO file (mapped to the checkpoint's, as in `refine`).
    #[arg(long, default_value = "builtin")]
    pub hand_model: String,
    /// σ(logit) above which a decoded point is a correspondence [default: refine's, 6/7].
    #[arg(long, value_name = "P")]
    pub threshold: Option<f32>,
    /// Weight each decoded correspondence by its confidence (as `refine --confidence`).
    #[arg(long)]
    pub confidence: bool,
    #[command(flatten)]
    pub pose: crate::common::PoseArgs,
}

/// `--threshold` (refine's and transfer's), checked before any file is read.
fn checked_threshold(threshold: Option<f32>) -> Result<Option<f32>> {
    match threshold {
        // A probability at 0 or 1 keeps every point or none, and the confidence's
        // recalibration divides by it and by 1 − it.
        Some(t) if !(t > 0.0 && t < 1.0) => {
            bail!("--threshold must be a probability strictly between 0 and 1, not {t}")
        }
        t => Ok(t),
    }
}

/// A checked `--threshold` and `--confidence` (refine's and transfer's) into `options`.
fn set_contact_flags(options: &mut RefineOptions, threshold: Option<f32>, confidence: bool) {
    if let Some(t) = threshold {
        options.infer.threshold = t;
    }
    options.infer.confidence = confidence;
}

/// What the fields the hand was fitted to came from, in words.
/// `checkpoint` is [`toch::checkpoint_name`]'s: named where the network ran.
fn denoiser_words(
    options: &RefineOptions,
    source: FieldSource,
    transfer: bool,
    checkpoint: Option<&str>,
    corrections: bool,
) -> String {
    let what = match (transfer, checkpoint) {
        (true, Some(c)) => format!("the network's transfer ({c})"),
        (true, None) => "the network's transfer".to_string(),
        (false, Some(c)) => format!("denoiser `{}` ({c})", options.denoiser.name()),
        (false, None) => format!("denoiser `{}`", options.denoiser.name()),
    };
    let what = match source {
        FieldSource::Input => what,
        FieldSource::TemporalFit => format!("{what} on the fields of the temporal fit"),
    };
    if corrections {
        format!("{what} (it corrects their correspondences and adds none)")
    } else {
        what
    }
}

/// Whether the network only kept, dropped and corrected the correspondences of the field
/// it was given: refine with a residual checkpoint, without `--new-contacts`.
fn corrections_only(options: &RefineOptions, ck: &Checkpoint, transfer: bool) -> bool {
    !transfer && options.network_corrects_only(ck)
}

/// What refine (or transfer) did, as the output's provenance member records it (and
/// `--json` prints it, with the stage times added).
fn report_json(
    r: &Refined,
    options: &RefineOptions,
    ck: &Checkpoint,
    transfer: bool,
    inputs: &[(&str, &Path)],
) -> serde_json::Value {
    let input_c = r.input_correspondences.total;
    let toch_field::CorrespondenceCounts {
        total: target_c,
        frames: target_frames,
    } = r.target_correspondences;
    let field_source = options.resolved_field_source(ck);
    let command = if transfer { "transfer" } else { "refine" };
    crate::common::json_document(
        command,
        inputs,
        serde_json::json!({
            "denoiser": if transfer { "transfer" } else { options.denoiser.name() },
            "field_source": field_source.name(),
            "checkpoint_input_hand": ck.meta.input_hand,
            "checkpoint_prefit_differs": options.prefit_differs_from_training(ck),
            "checkpoint_hand_models": ck.meta.hand_models,
            "corrections_only": corrections_only(options, ck, transfer),
            "template_map_through": r.mapped_through,
            "points": options.num_points,
            "hold": options.hold.map(|cfg| serde_json::json!({"config": cfg, "report": r.hold})),
            "snap_mm": options.snap_m.map(|m| (crate::common::json_f32(m) * 1e6).round() / 1e3),
            "correspondences": {
                "input_field": input_c,
                "fitted_field": target_c,
                "fitted_field_frames": target_frames,
                "fitted_field_mean_confidence": r.target_mean_confidence,
            },
            "fit": {
                "weights": crate::common::weights_json(&options.fit.weights),
                "gate_mm": options.fit.gate_m.map(|m| m * 1000.0),
                "max_distance_mm": options.fit.max_distance_m.map(|m| m * 1000.0),
                "stage1": r.fit.stage1,
                "stage2": r.fit.stage2,
                "corr_rmse_mm": r.fit.corr_rmse_m * 1000.0,
                "correspondences": r.fit.correspondences,
                "gated": r.fit.gated,
                "contact_frames": r.fit.contact_frames,
            },
            "frames": r.sequence.len(),
        }),
    )
}

/// The files a run read, and how the sequence's pose was written.
struct Inputs<'a> {
    files: &'a [(&'a str, &'a Path)],
    pose: serde_json::Value,
    /// `--checkpoint`, `None` for the command's shipped one.
    checkpoint: Option<&'a Path>,
}

/// Writes the result with its provenance, then says what happened.
fn finish(
    r: Refined,
    options: &RefineOptions,
    ck: &Checkpoint,
    transfer: bool,
    inputs: Inputs,
    out: &Path,
    json: bool,
) -> Result<()> {
    let mut rep = report_json(&r, options, ck, transfer, inputs.files);
    rep["input_pose"] = inputs.pose;
    let checkpoint = toch::checkpoint_name(inputs.checkpoint, options, transfer);
    rep["checkpoint"] = serde_json::json!(checkpoint);
    // The file records how it was made, not how long that took: the same input gives
    // the same bytes.
    crate::common::write_sequence(&r.sequence, out, &crate::common::provenance_of(&rep))?;
    rep["times_s"] = serde_json::json!(r.times);
    crate::common::log(|| format!("fit stage 1: {:?}", r.fit.stage1));
    crate::common::log(|| format!("fit stage 2: {:?}", r.fit.stage2));
    let frames = r.sequence.len();
    let source = denoiser_words(
        options,
        options.resolved_field_source(ck),
        transfer,
        checkpoint.as_deref(),
        corrections_only(options, ck, transfer),
    );
    warn_if_empty(&source, r.target_correspondences, frames, options);
    if options.prefit_differs_from_training(ck) {
        eprintln!(
            "warning: the checkpoint was trained on fields of a temporal fit made with \
             other settings (hold averaging, the fit's weights) than this run's{}, so the \
             network sees fields unlike its training fields",
            if ck.meta.training.get("prefit").is_none() {
                " (it records none: it predates hold averaging and the object's terms)"
            } else {
                ""
            }
        );
    }
    if json {
        println!("{}", serde_json::to_string_pretty(&rep)?);
    } else {
        let t = &r.times;
        let n = frames.max(1) as f64;
        if let Some(m) = &r.mapped_through {
            println!(
                "the checkpoint was trained on another hand model: fields were mapped to `{m}`'s canonical space for the network and back (template map)"
            );
        }
        for line in outcome_lines(&r, options, &source) {
            println!("{line}");
        }
        println!(
            "{frames} frames: fields {:.2} s, network {:.2} s, fit {:.2} s, total {:.2} s ({:.1} frames/s); {} correspondences fitted, final RMSE {:.2} mm",
            t.field_s,
            t.network_s,
            t.fit_s,
            t.total_s,
            n / t.total_s.max(1e-9),
            r.fit.correspondences,
            r.fit.corr_rmse_m * 1000.0
        );
    }
    Ok(())
}

/// Warns (stderr) when the denoiser produced no correspondence at all, so that the fit
/// was the temporal model alone; logs frames left without any.
fn warn_if_empty(
    source: &str,
    counts: toch_field::CorrespondenceCounts,
    frames: usize,
    options: &RefineOptions,
) {
    if counts.total == 0 && options.denoiser != Denoiser::None {
        eprintln!(
            "warning: {source} produced no correspondences in any of the {frames} frames, so the \
             hand was fitted by the temporal model and the data terms to the input alone \
             (the same as `--denoiser none --corr-weight 0`)"
        );
    } else if counts.frames < frames {
        crate::common::log(|| {
            format!(
                "{} of {frames} frames have no correspondence after the denoiser",
                frames - counts.frames
            )
        });
    }
}

/// What hold averaging and the denoiser did, one line each (the hold line only when
/// hold averaging was on).
fn outcome_lines(r: &Refined, options: &RefineOptions, source: &str) -> Vec<String> {
    let counts = r.target_correspondences;
    let frames = r.sequence.len();
    let input_c = r.input_correspondences.total;
    let mut lines = Vec::new();
    if options.hold.is_some() {
        lines.push(hold_words(&r.hold, frames));
    }
    let confidence = match r.target_mean_confidence {
        Some(w) => format!("mean confidence {w:.2}; "),
        None => String::new(),
    };
    lines.push(format!(
        "{source}: {} correspondences in {} of {frames} frames ({confidence}input field: {input_c})",
        counts.total, counts.frames
    ));
    lines.push(object_terms_words(
        &options.fit.weights,
        r.fit.contact_frames,
        frames,
    ));
    lines
}

/// What the fit's object terms (penetration, contact while carried) did, in words.
fn object_terms_words(w: &toch_fit::FitWeights, contact_frames: usize, frames: usize) -> String {
    let penetration = if w.penetration > 0.0 {
        format!("penetration penalty {} in every frame", w.penetration)
    } else {
        "no penetration penalty".to_string()
    };
    let contact = match (w.contact > 0.0, contact_frames) {
        (false, _) => "no contact term".to_string(),
        (true, 0) => "contact term off: the object does not move in any frame".to_string(),
        (true, n) => format!(
            "contact term {} in the {n} of {frames} frames where the object moves",
            w.contact
        ),
    };
    format!("fit to the object: {penetration}; {contact}")
}

/// Says what a refine run with `options` and the checkpoint `ck` did (the demo's
/// summary; `refine` prints the same lines): the warning when the denoiser produced no
/// correspondences, then [`outcome_lines`].
pub(crate) fn print_outcome(
    r: &Refined,
    options: &RefineOptions,
    ck: &Checkpoint,
    checkpoint: Option<&str>,
) {
    let source = denoiser_words(
        options,
        options.resolved_field_source(ck),
        false,
        checkpoint,
        corrections_only(options, ck, false),
    );
    let frames = r.sequence.len();
    warn_if_empty(&source, r.target_correspondences, frames, options);
    for line in outcome_lines(r, options, &source) {
        println!("{line}");
    }
}

/// What hold averaging did, in words.
fn hold_words(report: &toch_fit::HoldReport, frames: usize) -> String {
    match report.segments.len() {
        0 => "hold averaging: the object does not move in any frame, nothing averaged".into(),
        k => format!(
            "hold averaging: {} of {frames} frames, where the object moves, averaged in its frame ({k} segment{}: {})",
            report.frames(),
            if k == 1 { "" } else { "s" },
            report
                .segments
                .iter()
                .map(|s| format!("{}–{}", s.start, s.end - 1))
                .collect::<Vec<_>>()
                .join(", ")
        ),
    }
}

/// Names the file an error is about: the object for an open mesh, else the sequence.
fn blame(e: TochError, object: String, seq: &Path) -> anyhow::Error {
    let file = match e {
        TochError::OpenObject(_) => object,
        _ => seq.display().to_string(),
    };
    anyhow::Error::new(e).context(file)
}

pub fn run(args: &Args) -> Result<()> {
    crate::common::check_output(&args.out)?;
    crate::common::require_non_negative(&[
        ("--corr-weight", args.corr_weight.unwrap_or(0.0)),
        (
            "--input-transl-weight",
            args.input_transl_weight.unwrap_or(0.0),
        ),
        ("--input-pose-weight", args.input_pose_weight.unwrap_or(0.0)),
        (
            "--penetration-weight",
            args.penetration_weight.unwrap_or(0.0),
        ),
        ("--contact-weight", args.contact_weight.unwrap_or(0.0)),
        ("--gate-mm", args.gate_mm.unwrap_or(0.0)),
        ("--max-distance-mm", args.max_distance_mm.unwrap_or(0.0)),
        ("--snap-mm", args.snap_mm.unwrap_or(0.0) as f64),
    ])?;
    let threshold = checked_threshold(args.threshold)?;
    if args.confidence && args.denoiser != "network" {
        bail!(
            "--confidence weights the network's correspondences by its confidence; the \
             `{}` denoiser gives none",
            args.denoiser
        );
    }
    if args.new_contacts && args.denoiser != "network" {
        bail!(
            "--new-contacts lets the network add correspondences; the `{}` denoiser is not \
             the network",
            args.denoiser
        );
    }
    let weights = args.fit_weights.resolve(
        RefineOptions::default().fit.weights,
        &[
            ("corr", args.corr_weight),
            ("input_transl", args.input_transl_weight),
            ("input_pose", args.input_pose_weight),
            ("penetration", args.penetration_weight),
            ("contact", args.contact_weight),
        ],
    )?;
    let seq = crate::common::read_sequence(&args.seq)?;
    let model = HandModel::from_spec(&args.hand_model, Some(seq.side), LoadOptions::default())?;
    let (seq, input_pose) = args
        .pose
        .standardise(seq, &model)
        .with_context(|| args.seq.display().to_string())?;
    let (_, object) = load_object(&args.object, ObjectUse::Compute, Some(&seq))?;
    let device = Device::Cpu;
    let ck = toch::load_checkpoint(args.checkpoint.as_deref(), &device)?;
    let mut options = RefineOptions {
        num_points: args.points,
        // clap has checked the names against the same lists.
        denoiser: Denoiser::parse(
            &args.denoiser,
            ConsensusConfig {
                radius: args.consensus_radius,
                min_share: args.consensus_share,
            },
        )
        .unwrap_or(Denoiser::Network),
        field_source: args.field_source.as_deref().and_then(FieldSource::parse),
        snap_m: args.snap_mm.map(|m| m * 1e-3),
        hold: (args.hold == "average").then(toch_fit::HoldConfig::default),
        // Only the fields' counts are reported: their ~34 kB a frame is freed before the
        // fit.
        keep_target_field: false,
        ..RefineOptions::default()
    };
    options.fit.weights = weights;
    options.fit.gate_m = args.gate_mm.map(|g| g * 1e-3);
    options.fit.max_distance_m = args.max_distance_mm.map(|m| m * 1e-3);
    set_contact_flags(&mut options, threshold, args.confidence);
    options.infer.corrections_only = !args.new_contacts;
    options.infer.stitch = match args.stitch.as_str() {
        "owner" => toch_net::Stitch::Owner,
        _ => toch_net::Stitch::Blend,
    };
    let frames = seq.len();
    let stages = |stage: toch::Stage| {
        let k = stage as usize + 1;
        crate::common::stage(|| format!("refine {k}/3: {} ({frames} frames)…", stage.describe()));
    };
    let r = toch::refine_with_progress(&seq, &object, &model, &ck, &options, &device, &stages)
        .map_err(|e| blame(e, args.object.display().to_string(), &args.seq))?;
    finish(
        r,
        &options,
        &ck,
        false,
        Inputs {
            files: &[("object", &args.object), ("seq", &args.seq)],
            pose: input_pose,
            checkpoint: args.checkpoint.as_deref(),
        },
        &args.out,
        args.json,
    )
}

pub fn transfer(args: &TransferArgs) -> Result<()> {
    crate::common::check_output(&args.out)?;
    let threshold = checked_threshold(args.threshold)?;
    let seq = crate::common::read_sequence(&args.seq)?;
    let model = HandModel::from_spec(&args.hand_model, Some(seq.side), LoadOptions::default())?;
    let (seq, input_pose) = args
        .pose
        .standardise(seq, &model)
        .with_context(|| args.seq.display().to_string())?;
    let (_, source) = load_object(&args.source_object, ObjectUse::Compute, Some(&seq))?;
    let (_, target) = load_object(&args.target_object, ObjectUse::Compute, None)?;
    let device = Device::Cpu;
    let ck = toch::load_transfer_checkpoint(args.checkpoint.as_deref(), &device)?;
    let mut options = RefineOptions {
        keep_target_field: false,
        ..RefineOptions::default()
    };
    set_contact_flags(&mut options, threshold, args.confidence);
    let r =
        toch::transfer(&seq, &source, &target, &model, &ck, &options, &device).map_err(|e| {
            let objects = format!(
                "{} or {}",
                args.source_object.display(),
                args.target_object.display()
            );
            blame(e, objects, &args.seq)
        })?;
    finish(
        r,
        &options,
        &ck,
        true,
        Inputs {
            files: &[
                ("source_object", &args.source_object),
                ("target_object", &args.target_object),
                ("seq", &args.seq),
            ],
            pose: input_pose,
            checkpoint: args.checkpoint.as_deref(),
        },
        &args.out,
        false,
    )
}
