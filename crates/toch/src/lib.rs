//! The whole TOCH job: give it a noisy hand-object sequence from any tracker and the
//! object mesh, get back a refined sequence.
//!
//! [`refine`]: sample object points → TOCH fields of the noisy input, or of its temporal
//! fit when the checkpoint was trained on those (`toch-field`) → denoise them with the
//! auto-encoder (`toch-net`; the shipped cascade checkpoint by default,
//! [`default_checkpoint`]) → fit the hand model to the denoised fields, anchored to the
//! input and started from it (`toch-fit`) → refined
//! parameters, vertices and joints. Left hands run through
//! the right-hand frame by mirroring and come back mirrored. [`transfer`] decodes the
//! source object's fields on another object (paper §4.5). [`smooth_parameters`] is the
//! simple temporal-smoothing baseline the benchmark compares against.
//!
//! [`gltf::write_glb`] writes the animated glTF of an object and its hands.
//!
//! What it is not: no command-line concerns and no file formats beyond the crates below.

pub mod gltf;

use std::time::Instant;

use candle_core::Device;
use toch_field::{
    CanonicalSpace, CanonicalTemplate, ConsensusConfig, CorrespondenceCounts, FieldComputer,
    FieldConfig, ObjectPoints, Sequence, TemplateMap, TochField, temporal_consensus,
};
use toch_fit::{FitConfig, FitReport, fit_sequence_with_object};
use toch_geom::{Mesh, MeshReport};
use toch_mano::{HandModel, Side};
use toch_net::{Checkpoint, InferOptions};

/// Everything that can go wrong in the pipeline, each with what to do about it.
#[derive(Debug, thiserror::Error)]
pub enum TochError {
    /// The object mesh cannot be used as is.
    #[error(
        "the object mesh is not closed ({0}); clean it first (`toch_geom::clean`, which `toch-cli` applies to every mesh it reads)"
    )]
    OpenObject(String),
    /// Inputs that do not fit together.
    #[error("{0}")]
    Mismatch(String),
    /// From the field layer.
    #[error(transparent)]
    Field(#[from] toch_field::FieldError),
    /// From the network.
    #[error(transparent)]
    Net(#[from] toch_net::NetError),
    /// From the fitter.
    #[error(transparent)]
    Fit(#[from] toch_fit::FitError),
    /// From the hand model.
    #[error(transparent)]
    Mano(#[from] toch_mano::ManoError),
    /// From the geometry layer.
    #[error(transparent)]
    Geom(#[from] toch_geom::GeomError),
    /// A file could not be written (an export).
    #[error(transparent)]
    Format(#[from] toch_formats::FormatError),
}

/// Shorthand for results of this crate.
pub type Result<T, E = TochError> = std::result::Result<T, E>;

/// Settings of [`refine`].
#[derive(Debug, Clone, PartialEq)]
pub struct RefineOptions {
    /// Object points sampled for the fields (TOCH: 2000 at inference).
    pub num_points: usize,
    /// Seed of the point sampling.
    pub seed: u64,
    /// Field settings.
    pub field: FieldConfig,
    /// Inference settings.
    pub infer: InferOptions,
    /// Fitting settings (initialised from the input by default). The default is the
    /// fitter's with the observability weighting off
    /// ([`toch_fit::FitWeights::observability`] 0): it trusts a field where the field sees
    /// the hand, which pays for an exact field and costs for a denoised one that is wrong
    /// in places (validation, protocol B: the consensus denoiser's fit 12.5 mm MPJPE with
    /// it off, 17.2 mm at the fitter's default; docs/BENCHMARKS.md). Unlike the
    /// fitter's default, it also turns on the object's terms: the penetration penalty
    /// ([`REFINE_PENETRATION_WEIGHT`]) and contact while the object is carried
    /// ([`REFINE_CONTACT_WEIGHT`]), and holds the input's hand shape
    /// ([`REFINE_INPUT_SHAPE_WEIGHT`]).
    pub fit: FitConfig,
    /// What turns the fields into the fields the hand is fitted to.
    pub denoiser: Denoiser,
    /// Which hand the fields are computed from; `None`: as the checkpoint's training
    /// fields were ([`toch_net::CheckpointMeta::input_hand`]) with the network, the input
    /// otherwise.
    pub field_source: Option<FieldSource>,
    /// Contact snapping (metres; `None`: off): after denoising, every correspondence with
    /// |d| at most this has its d set to 0, so the fit closes small gaps and undoes
    /// shallow penetration.
    pub snap_m: Option<f32>,
    /// Hold averaging ([`toch_fit::average_holds`]; `None`: off): before anything else,
    /// the input hand is averaged in the object's frame over the frames where the object
    /// moves (it is carried), which removes the slow drift of a tracker that the temporal
    /// terms keep. Everything downstream (fields, the temporal fit, the final fit's data
    /// terms) sees the averaged input.
    pub hold: Option<toch_fit::HoldConfig>,
    /// Return the fields the hand was fitted to ([`Refined::target_field`]). With
    /// `false` they are freed before the final fit, and only their counts are returned
    /// ([`Refined::target_correspondences`]): at 2,000 points a field takes ~34 kB a
    /// frame, 136 MB of a 4,000-frame refine's peak.
    pub keep_target_field: bool,
}

/// What turns the fields of the input into the fields the hand is fitted to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Denoiser {
    /// The auto-encoder checkpoint.
    Network,
    /// Per-point robust temporal consensus ([`toch_field::temporal_consensus`]).
    Consensus(ConsensusConfig),
    /// None: the fields as computed.
    None,
}

impl Denoiser {
    /// Its name on the command line and in reports.
    pub fn name(&self) -> &'static str {
        match self {
            Denoiser::Network => "network",
            Denoiser::Consensus(_) => "consensus",
            Denoiser::None => "none",
        }
    }

    /// The denoiser called `name` ([`Denoiser::name`]), the consensus one with `consensus`.
    pub fn parse(name: &str, consensus: ConsensusConfig) -> Option<Denoiser> {
        match name {
            "network" => Some(Denoiser::Network),
            "consensus" => Some(Denoiser::Consensus(consensus)),
            "none" => Some(Denoiser::None),
            _ => None,
        }
    }
}

/// Which hand the fields are computed from.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum FieldSource {
    /// The input (tracked) hand, as TOCH does.
    Input,
    /// The temporal fit of the input: the same fitter with no correspondences, so the
    /// fields start from a hand whose frame-to-frame noise is already smoothed out.
    TemporalFit,
}

impl FieldSource {
    /// Its name on the command line, in reports and in a checkpoint's `input_hand`.
    pub fn name(&self) -> &'static str {
        match self {
            FieldSource::Input => "input",
            FieldSource::TemporalFit => "temporal-fit",
        }
    }

    /// The field source called `name` ([`FieldSource::name`]).
    pub fn parse(name: &str) -> Option<FieldSource> {
        [FieldSource::Input, FieldSource::TemporalFit]
            .into_iter()
            .find(|f| f.name() == name)
    }
}

/// The contact threshold on σ(logit) that corresponds to a calibrated probability of 0.5
/// for a network trained with BCE positive weight `w` (the weight shifts the optimal logit
/// by log w): `w / (1 + w)`. The official code thresholds σ(logit) at 0.5, which with
/// w = 6 marks a point as a correspondence at a calibrated 14 %; an under-trained network
/// that predicts the base rate everywhere then turns every point into a correspondence.
pub fn calibrated_threshold(pos_weight: f64) -> f32 {
    (pos_weight / (1.0 + pos_weight)) as f32
}

impl RefineOptions {
    /// Whether the network would see fields of a temporal fit unlike those it was trained
    /// on: the fields come from the temporal fit, and the checkpoint's training record
    /// (`training.prefit`, written by `train` from the dataset's manifest) names other
    /// settings than [`field_source_settings`] of these options, or none (checkpoints
    /// trained before the prefit was recorded: before hold averaging and the object's
    /// terms).
    pub fn prefit_differs_from_training(&self, checkpoint: &Checkpoint) -> bool {
        self.resolved_field_source(checkpoint) == FieldSource::TemporalFit
            && checkpoint.meta.training.get("prefit") != Some(&field_source_settings(self))
    }

    /// The hand the fields are computed from with `checkpoint` (see
    /// [`RefineOptions::field_source`]).
    pub fn resolved_field_source(&self, checkpoint: &Checkpoint) -> FieldSource {
        match (self.field_source, self.denoiser) {
            (Some(f), _) => f,
            (None, Denoiser::Network)
                if checkpoint.meta.input_hand == FieldSource::TemporalFit.name() =>
            {
                FieldSource::TemporalFit
            }
            (None, _) => FieldSource::Input,
        }
    }

    /// Whether refine's network, with `checkpoint`, only keeps, drops and corrects the
    /// correspondences of the fields it is given and adds none: a residual checkpoint
    /// with [`InferOptions::corrections_only`] (refine's default).
    pub fn network_corrects_only(&self, checkpoint: &Checkpoint) -> bool {
        self.denoiser == Denoiser::Network
            && checkpoint.meta.config.query_field
            && self.infer.corrections_only
    }
}

/// Refine's weight of the penetration term ([`toch_fit::FitWeights::penetration`]).
/// Chosen on the validation object (docs/BENCHMARKS.md, "The object's terms in refine"):
/// under noise B it takes the temporal fit's intersection volume from 0.37 to 0.01 cm³
/// at 0.2 mm lower MPJPE; 1,000 does no better.
pub const REFINE_PENETRATION_WEIGHT: f64 = 100.0;

/// Refine's weight of the contact term while the object is carried
/// ([`toch_fit::FitWeights::contact`]). Chosen on the validation object with the
/// penetration term on: under noise B, contact IoU of the temporal fit 32.5 → 46.8 % and
/// MPJPE 7.3 → 7.0 mm; 5 and more pull vertices through the surface and cost MPJPE.
pub const REFINE_CONTACT_WEIGHT: f64 = 3.0;

/// Refine's weight of the data term to the input's hand shape
/// ([`toch_fit::FitWeights::input_shape`]; the fitter's default is 0). Refine's fields
/// come from the input hand or a denoiser, neither of which knows the shape better than
/// the input does; without the term the temporal fit returned the mean shape. Chosen on
/// the validation object: under noise B the temporal fit's MPJPE 7.0 → 5.4 mm and
/// contact IoU 46.8 → 54.2 %, the same for any weight from 0.01 to 10
/// (docs/BENCHMARKS.md, "The input's hand shape in refine").
pub const REFINE_INPUT_SHAPE_WEIGHT: f64 = 0.1;

impl Default for RefineOptions {
    fn default() -> Self {
        RefineOptions {
            num_points: 2000,
            seed: 0,
            field: FieldConfig::default(),
            infer: InferOptions {
                threshold: calibrated_threshold(6.0),
                corrections_only: true,
                ..InferOptions::default()
            },
            fit: FitConfig {
                weights: toch_fit::FitWeights {
                    observability: 0.0,
                    penetration: REFINE_PENETRATION_WEIGHT,
                    contact: REFINE_CONTACT_WEIGHT,
                    input_shape: REFINE_INPUT_SHAPE_WEIGHT,
                    ..toch_fit::FitWeights::default()
                },
                ..FitConfig::default()
            },
            denoiser: Denoiser::Network,
            field_source: None,
            snap_m: None,
            hold: Some(toch_fit::HoldConfig::default()),
            keep_target_field: true,
        }
    }
}

/// Wall time of each stage, seconds.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct StageTimes {
    /// Sampling points and computing the input fields.
    pub field_s: f64,
    /// The auto-encoder.
    pub network_s: f64,
    /// Hand fitting.
    pub fit_s: f64,
    /// Everything.
    pub total_s: f64,
}

/// What [`refine`] returns.
#[derive(Debug, Clone)]
pub struct Refined {
    /// The refined sequence (world frame, with `hand_verts` and `hand_joints`).
    pub sequence: Sequence,
    /// Correspondences in the fields of the input (the fields themselves are freed before
    /// the fit: at 2,000 points they take ~34 kB a frame).
    pub input_correspondences: CorrespondenceCounts,
    /// Fields the hand was fitted to (denoised, or the input's when not denoising);
    /// `None` when [`RefineOptions::keep_target_field`] is off.
    pub target_field: Option<TochField>,
    /// Correspondences in [`Refined::target_field`] (counted before it is freed).
    pub target_correspondences: CorrespondenceCounts,
    /// Their mean confidence ([`TochField::mean_confidence`]; `None` when the fields
    /// carry none).
    pub target_mean_confidence: Option<f32>,
    /// The checkpoint's hand model, when the fields were mapped into its canonical space
    /// for the network and back ([`SpaceBridge`]); `None` when no map was needed.
    pub mapped_through: Option<String>,
    /// What hold averaging did (no segments when it was off).
    pub hold: toch_fit::HoldReport,
    /// What the fitter did.
    pub fit: FitReport,
    /// Stage timings.
    pub times: StageTimes,
}

// The stems of the shipped checkpoints in `fixtures/checkpoints/`: one literal each, for
// the names below and the files embedded.
macro_rules! default_stem {
    () => {
        "residual-cascade-v2"
    };
}
macro_rules! transfer_stem {
    () => {
        "small"
    };
}
macro_rules! embedded_checkpoint {
    ($stem:expr, $device:expr) => {
        Ok(Checkpoint::from_bytes(
            include_str!(concat!("../../../fixtures/checkpoints/", $stem, ".json")),
            include_bytes!(concat!(
                "../../../fixtures/checkpoints/",
                $stem,
                ".safetensors"
            )),
            concat!("<embedded ", $stem, " checkpoint>"),
            $device,
        )?)
    };
}

/// The name of [`default_checkpoint`] (its files' stem in `fixtures/checkpoints/`).
pub const DEFAULT_CHECKPOINT_NAME: &str = default_stem!();

/// The name of [`transfer_checkpoint`] (its files' stem in `fixtures/checkpoints/`).
pub const TRANSFER_CHECKPOINT_NAME: &str = transfer_stem!();

/// Refine's shipped checkpoint, embedded in the binary: `residual-cascade-v2`
/// (`fixtures/checkpoints/`), a residual decoder trained on the fields of refine's own
/// temporal fit of synthetic sequences with the built-in hand (docs/TRAINING.md). It
/// corrects the field at its own points, so it cannot decode on another object's:
/// [`transfer_checkpoint`] is the one grasp transfer uses.
pub fn default_checkpoint(device: &Device) -> Result<Checkpoint> {
    embedded_checkpoint!(default_stem!(), device)
}

/// Grasp transfer's shipped checkpoint, embedded in the binary: `small`
/// (`fixtures/checkpoints/`), the paper's decoder, which rebuilds a field from the
/// per-frame latent on any object's points.
pub fn transfer_checkpoint(device: &Device) -> Result<Checkpoint> {
    embedded_checkpoint!(transfer_stem!(), device)
}

/// Which checkpoint a run used, for reports: the file's path, or the shipped one the
/// command embeds (`transfer` picks grasp transfer's); `None` when no network ran (refine
/// with a denoiser other than [`Denoiser::Network`]).
pub fn checkpoint_name(
    path: Option<&std::path::Path>,
    options: &RefineOptions,
    transfer: bool,
) -> Option<String> {
    if !transfer && options.denoiser != Denoiser::Network {
        return None;
    }
    Some(match path {
        Some(p) => p.display().to_string(),
        None => format!(
            "the shipped `{}` (embedded)",
            if transfer {
                TRANSFER_CHECKPOINT_NAME
            } else {
                DEFAULT_CHECKPOINT_NAME
            }
        ),
    })
}

/// The checkpoint at `path` (without extension), or refine's shipped one
/// ([`default_checkpoint`]) when `None`.
pub fn load_checkpoint(path: Option<&std::path::Path>, device: &Device) -> Result<Checkpoint> {
    load_or_shipped(path, device, default_checkpoint)
}

/// The checkpoint at `path` (without extension), or grasp transfer's shipped one
/// ([`transfer_checkpoint`]) when `None`.
pub fn load_transfer_checkpoint(
    path: Option<&std::path::Path>,
    device: &Device,
) -> Result<Checkpoint> {
    load_or_shipped(path, device, transfer_checkpoint)
}

/// The checkpoint at `path`, or `shipped`'s when `None`.
fn load_or_shipped(
    path: Option<&std::path::Path>,
    device: &Device,
    shipped: fn(&Device) -> Result<Checkpoint>,
) -> Result<Checkpoint> {
    match path {
        Some(p) => Ok(Checkpoint::load(p, device)?),
        None => shipped(device),
    }
}

fn check_object(object: &Mesh) -> Result<()> {
    match MeshReport::of(object).open_reason() {
        Some(reason) => Err(TochError::OpenObject(reason)),
        None => Ok(()),
    }
}

/// The hand vertices of `seq` in its object frame.
fn hands(seq: &Sequence, model: &HandModel) -> Result<Vec<Vec<glam::DVec3>>> {
    if model.side() != seq.side {
        return Err(TochError::Mismatch(format!(
            "the sequence is a {} hand, the model `{}` a {} hand",
            seq.side.as_str(),
            model.name(),
            model.side().as_str()
        )));
    }
    Ok(seq.hand_vertices_object_frame(model)?)
}

/// The hand model named `name` when this build can rebuild it from the name alone: the
/// built-in hand, either side.
pub fn hand_model_named(name: &str) -> Option<HandModel> {
    [Side::Right, Side::Left]
        .into_iter()
        .filter_map(|side| HandModel::builtin(side).ok())
        .find(|m| m.name() == name)
}

/// `field` in `model`'s canonical space: as it is when it was computed with a model of
/// that space, else mapped from the model it names (which must be one
/// [`hand_model_named`] can rebuild). Returns the name of the model it was mapped from.
pub fn field_for_model(field: TochField, model: &HandModel) -> Result<(TochField, Option<String>)> {
    let space = CanonicalTemplate::new(model)?.space;
    if field.space.same_as(&space) {
        return Ok((field, None));
    }
    let source = hand_model_named(&field.model).ok_or_else(|| {
        TochError::Mismatch(format!(
            "the field was computed with hand model `{}`, whose canonical space is not `{}`'s, and \
             only the built-in hand can be rebuilt to map between them: fit with the model the \
             field was computed with",
            field.model,
            model.name()
        ))
    })?;
    let mapped = TemplateMap::new(&source, model)?.map_field(&field)?;
    Ok((mapped, Some(field.model)))
}

/// Carries fields between a hand model's canonical space and a checkpoint's, when the
/// checkpoint was trained with another model ([`TemplateMap`] each way).
#[derive(Debug, Clone)]
pub struct SpaceBridge {
    into: TemplateMap,
    back: TemplateMap,
}

impl SpaceBridge {
    /// `None` when fields of `model` (canonical space `space`) are already in the
    /// checkpoint's space; else the maps to the checkpoint's hand model and back. Errors
    /// when the checkpoint's model cannot be rebuilt here (only the built-in hand can) or
    /// the two models cannot be mapped.
    pub fn for_checkpoint(
        checkpoint: &Checkpoint,
        model: &HandModel,
        space: &CanonicalSpace,
    ) -> Result<Option<SpaceBridge>> {
        let meta = &checkpoint.meta;
        if meta.has_canonical_space(space.scale, space.centre.to_array()) {
            return Ok(None);
        }
        let trained_on = meta.hand_models.join(", ");
        let ck_model = meta
            .hand_models
            .iter()
            .find_map(|n| hand_model_named(n))
            .ok_or_else(|| {
                TochError::Mismatch(format!(
                    "the checkpoint was trained on hand model {trained_on}, whose canonical space is not \
                     `{}`'s, and only the built-in hand can be rebuilt to map between them: use the \
                     model the checkpoint was trained with, or a checkpoint trained on the built-in hand",
                    model.name()
                ))
            })?;
        let into = TemplateMap::new(model, &ck_model)?;
        let ck_space = into.to_space();
        if !meta.has_canonical_space(ck_space.scale, ck_space.centre.to_array()) {
            return Err(TochError::Mismatch(format!(
                "the checkpoint names hand model {trained_on} but its canonical space is not that \
                 model's in this build; it cannot be mapped to `{}`",
                model.name()
            )));
        }
        Ok(Some(SpaceBridge {
            into,
            back: TemplateMap::new(&ck_model, model)?,
        }))
    }

    /// The name of the checkpoint's hand model.
    pub fn checkpoint_model(&self) -> &str {
        self.into.to_model()
    }

    /// `field` (in the model's space) in the checkpoint's space.
    pub fn to_checkpoint(&self, field: &TochField) -> Result<TochField> {
        Ok(self.into.map_field(field)?)
    }

    /// `field` (in the checkpoint's space, as the network returns it) in the model's.
    pub fn to_model(&self, field: &TochField) -> Result<TochField> {
        Ok(self.back.map_field(field)?)
    }
}

/// The stages of [`refine`] and [`transfer`], in order, as [`refine_with_progress`]
/// reports them.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Stage {
    /// Sampling the object points and computing the fields (and the temporal fit first
    /// when the fields come from it).
    Fields,
    /// The denoiser (or the network's decoding on the target, for transfer).
    Denoising,
    /// Fitting the hand model.
    Fitting,
}

impl Stage {
    /// What the stage does, in words.
    pub fn describe(&self) -> &'static str {
        match self {
            Stage::Fields => "computing the fields",
            Stage::Denoising => "denoising the fields",
            Stage::Fitting => "fitting the hand",
        }
    }
}

/// Refines `noisy` (world frame; the object frame is `object`'s mesh frame).
pub fn refine(
    noisy: &Sequence,
    object: &Mesh,
    model: &HandModel,
    checkpoint: &Checkpoint,
    options: &RefineOptions,
    device: &Device,
) -> Result<Refined> {
    refine_with_progress(noisy, object, model, checkpoint, options, device, &|_| {})
}

/// [`refine`], calling `progress` as each [`Stage`] starts.
pub fn refine_with_progress(
    noisy: &Sequence,
    object: &Mesh,
    model: &HandModel,
    checkpoint: &Checkpoint,
    options: &RefineOptions,
    device: &Device,
    progress: &dyn Fn(Stage),
) -> Result<Refined> {
    pipeline(
        noisy, object, None, model, checkpoint, options, device, progress,
    )
}

/// Grasp transfer (paper §4.5): the fields of `seq` on `source` are encoded and decoded on
/// `target`'s points, and the hand is fitted there. `seq`'s object poses are kept (the
/// target object is placed where the source was).
pub fn transfer(
    seq: &Sequence,
    source: &Mesh,
    target: &Mesh,
    model: &HandModel,
    checkpoint: &Checkpoint,
    options: &RefineOptions,
    device: &Device,
) -> Result<Refined> {
    pipeline(
        seq,
        source,
        Some(target),
        model,
        checkpoint,
        options,
        device,
        &|_| {},
    )
}

/// Fields of `seq` on `source` → decoded on `target` (transfer), or denoised on the same
/// points (refine), or kept (`options.denoise == false`) → fitted.
#[allow(clippy::too_many_arguments)] // the public entry points name each
fn pipeline(
    seq: &Sequence,
    source: &Mesh,
    target: Option<&Mesh>,
    model: &HandModel,
    checkpoint: &Checkpoint,
    options: &RefineOptions,
    device: &Device,
    progress: &dyn Fn(Stage),
) -> Result<Refined> {
    let start = Instant::now();
    progress(Stage::Fields);
    check_object(source)?;
    if let Some(t) = target {
        check_object(t)?;
    }
    seq.validate(Some(model))?;
    let (held, hold) = held_input(seq, model, options)?;
    let seq = held.as_ref().unwrap_or(seq);
    let points = ObjectPoints::sample(source, options.num_points, options.seed)?;
    let fc = FieldComputer::new(source, &points, model, options.field)?;
    // A checkpoint trained on another hand model is reached through a template map; one
    // that cannot be mapped fails before any field is computed.
    let uses_network = target.is_some() || options.denoiser == Denoiser::Network;
    let bridge = if uses_network {
        SpaceBridge::for_checkpoint(checkpoint, model, &fc.template().space)?
    } else {
        None
    };
    // The object's terms (penetration, contact) need the object the hand is fitted to:
    // the source for the temporal fit, the target (when there is one) for the final fit.
    let grid_of = |mesh: &Mesh| object_grid(mesh, options);
    let source_grid = grid_of(source)?;
    // Only one sequence-long field lives at a time before the network (a field is ~34 kB
    // a frame at 2,000 points, a frame's posed vertices 18 kB): of the input's, a prefit
    // needs only its counts, so it is computed and freed before the prefit runs.
    let input_field = fc.compute(&hands(seq, model)?)?;
    let input_correspondences = input_field.correspondence_counts();
    let source_field = match options.resolved_field_source(checkpoint) {
        FieldSource::Input => input_field,
        FieldSource::TemporalFit => {
            drop(input_field);
            // With the temporal fit as the source, this is [`field_source_hand`] (the
            // hold averaging is done above, as the final fit needs it too).
            let prefit = temporal_fit_with_object(model, seq, &options.fit, source_grid.as_ref())?;
            // The prefit's posed vertices (world frame) are not needed beside the
            // object-frame ones the field is computed from.
            let hand = hands(&prefit, model)?;
            drop(prefit);
            fc.compute(&hand)?
        }
    };
    let field_s = start.elapsed().as_secs_f64();
    progress(Stage::Denoising);
    let t1 = Instant::now();
    // The fields the denoiser was given are freed here, before the fit (unless they are
    // the result: `Denoiser::None`).
    let mut target_field = {
        let given = source_field;
        let mapped_source = match &bridge {
            Some(b) => Some(b.to_checkpoint(&given)?),
            None => None,
        };
        let network_input = mapped_source.as_ref().unwrap_or(&given);
        match (target, options.denoiser) {
            (Some(t), _) => {
                let tgt = ObjectPoints::sample(t, options.num_points, options.seed)?;
                // The field lives in the mirrored frame for left hands; so must the target.
                let tgt = if given.mirrored { tgt.mirrored() } else { tgt };
                toch_net::transfer(checkpoint, network_input, &tgt, &options.infer, device)?
            }
            (None, Denoiser::Network) => {
                toch_net::denoise(checkpoint, network_input, &options.infer, device)?
            }
            (None, Denoiser::Consensus(cfg)) => temporal_consensus(&given, &cfg)?,
            (None, Denoiser::None) => given,
        }
    };
    // A bridge exists only when the network ran.
    if let Some(b) = &bridge {
        target_field = b.to_model(&target_field)?;
    }
    if let Some(m) = options.snap_m {
        snap_contacts(&mut target_field, m);
    }
    let network_s = t1.elapsed().as_secs_f64();
    progress(Stage::Fitting);
    let t2 = Instant::now();
    // The final fit is anchored to the input (not the temporal fit): the data terms then
    // weigh the tracker's evidence once, as without a prefit. It starts from the input
    // too. A start from the temporal fit (`toch_fit::fit_sequence_from`) reaches the same
    // optimum in a third of the evaluations on most sequences, but the objective is not
    // convex: under drifting noise it settled in a worse basin on one held-out
    // validation sequence in six, +0.7 mm mean MPJPE (docs/BENCHMARKS.md).
    let grid = match target {
        Some(t) => grid_of(t)?,
        None => source_grid,
    };
    let target_correspondences = target_field.correspondence_counts();
    let target_mean_confidence = target_field.mean_confidence();
    let (sequence, fit, target_field) = if options.keep_target_field {
        let (s, f) =
            fit_sequence_with_object(model, &target_field, seq, &options.fit, grid.as_ref())?;
        (s, f, Some(target_field))
    } else {
        let (s, f) = toch_fit::fit_sequence_with_object_owned(
            model,
            target_field,
            seq,
            &options.fit,
            grid.as_ref(),
        )?;
        (s, f, None)
    };
    Ok(Refined {
        sequence,
        input_correspondences,
        target_field,
        target_correspondences,
        target_mean_confidence,
        mapped_through: bridge.map(|b| b.checkpoint_model().to_string()),
        hold,
        fit,
        times: StageTimes {
            field_s,
            network_s,
            fit_s: t2.elapsed().as_secs_f64(),
            total_s: start.elapsed().as_secs_f64(),
        },
    })
}

/// `seq` after refine's hold averaging (`options.hold`; `None` when it is off, so that
/// the input is not copied), with what it did.
fn held_input(
    seq: &Sequence,
    model: &HandModel,
    options: &RefineOptions,
) -> Result<(Option<Sequence>, toch_fit::HoldReport)> {
    Ok(match &options.hold {
        Some(cfg) => {
            let (s, r) = toch_fit::average_holds(seq, model, cfg)?;
            (Some(s), r)
        }
        None => (None, toch_fit::HoldReport::default()),
    })
}

/// The signed-distance grid of `object` that refine's fits need for the object's terms
/// ([`toch_fit::penetration_grid`]), or `None` when `options.fit` weights neither.
pub fn object_grid(object: &Mesh, options: &RefineOptions) -> Result<Option<toch_geom::SdfGrid>> {
    Ok(if options.fit.weights.uses_object() {
        Some(toch_fit::penetration_grid(object)?)
    } else {
        None
    })
}

/// The hand refine computes its fields from with [`FieldSource::TemporalFit`]: `seq`
/// after hold averaging (`options.hold`), then its temporal fit with `options.fit`
/// and, for the object's terms, `object` ([`object_grid`] of the object `seq` holds).
/// `dataset build --field-source temporal-fit` calls it, so that a cascade checkpoint
/// is trained on the fields refine gives it.
pub fn field_source_hand(
    model: &HandModel,
    seq: &Sequence,
    object: Option<&toch_geom::SdfGrid>,
    options: &RefineOptions,
) -> Result<Sequence> {
    seq.validate(Some(model))?;
    let (held, _) = held_input(seq, model, options)?;
    temporal_fit_with_object(model, held.as_ref().unwrap_or(seq), &options.fit, object)
}

/// What [`field_source_hand`] does with `options`, as JSON (the fit's settings in Rust's
/// exact notation, and hold averaging's): recorded by `dataset build` and carried into a
/// checkpoint, so that fields from two different prefits are never mixed unnoticed. The
/// correspondence settings (their weight and scale, the gate, the distance cap) are
/// recorded as the fitter's defaults whatever `options` say: the temporal fit has no
/// correspondences, so they do not shape it.
pub fn field_source_settings(options: &RefineOptions) -> serde_json::Value {
    let d = FitConfig::default();
    let fit = FitConfig {
        weights: toch_fit::FitWeights {
            corr: d.weights.corr,
            corr_scale_m: d.weights.corr_scale_m,
            ..options.fit.weights
        },
        gate_m: d.gate_m,
        max_distance_m: d.max_distance_m,
        ..options.fit
    };
    serde_json::json!({
        "fit": format!("{fit:?}"),
        "hold": options.hold,
    })
}

/// The temporal fit of `seq`: the fitter with no correspondences, so only the data terms
/// to the input and the motion and shape priors shape the hand (`fit`'s correspondence
/// settings do not matter).
pub fn temporal_fit(model: &HandModel, seq: &Sequence, fit: &FitConfig) -> Result<Sequence> {
    temporal_fit_with_object(model, seq, fit, None)
}

/// [`temporal_fit`] with the object's signed distance for the penetration and contact
/// terms ([`toch_fit::fit_sequence_with_object`]; needed when `fit` weights either).
pub fn temporal_fit_with_object(
    model: &HandModel,
    seq: &Sequence,
    fit: &FitConfig,
    object: Option<&toch_geom::SdfGrid>,
) -> Result<Sequence> {
    let t = seq.len();
    let empty = TochField {
        points: Vec::new(),
        normals: Vec::new(),
        c: vec![Vec::new(); t],
        d: vec![Vec::new(); t],
        y: vec![Vec::new(); t],
        cutoff_m: FieldConfig::default().cutoff_m,
        space: toch_field::CanonicalTemplate::new(model)?.space,
        model: model.name().into(),
        mirrored: seq.side == toch_mano::Side::Left,
        confidence: None,
    };
    Ok(fit_sequence_with_object(model, &empty, seq, fit, object)?.0)
}

/// Sets d to 0 for every correspondence with |d| ≤ `max_m` (see [`RefineOptions::snap_m`]).
pub fn snap_contacts(field: &mut TochField, max_m: f32) {
    for (c, d) in field.c.iter().zip(field.d.iter_mut()) {
        for (c, d) in c.iter().zip(d.iter_mut()) {
            if *c && d.abs() <= max_m {
                *d = 0.0;
            }
        }
    }
}

/// One noisy sequence through refinement and its baselines, as the demo and the
/// benchmark report compare them (the input itself is the first baseline).
#[derive(Debug, Clone)]
pub struct Comparison {
    /// The smoothing baseline: [`smooth_parameters`] over ±2 frames.
    pub smoothed: Sequence,
    /// The fit to the input's own (noisy) fields, no network, when asked for.
    pub fitted_noisy: Option<Refined>,
    /// The full refinement with `options`.
    pub refined: Refined,
}

/// Runs [`refine`] on `noisy`, the smoothing baseline, and (with `fit_without_network`)
/// the same refinement with the auto-encoder skipped.
pub fn compare_with_baselines(
    noisy: &Sequence,
    object: &Mesh,
    model: &HandModel,
    checkpoint: &Checkpoint,
    options: &RefineOptions,
    device: &Device,
    fit_without_network: bool,
) -> Result<Comparison> {
    let fitted_noisy = if fit_without_network {
        let plain = RefineOptions {
            denoiser: Denoiser::None,
            ..options.clone()
        };
        Some(refine(noisy, object, model, checkpoint, &plain, device)?)
    } else {
        None
    };
    Ok(Comparison {
        smoothed: smooth_parameters(noisy, 2),
        fitted_noisy,
        refined: refine(noisy, object, model, checkpoint, options, device)?,
    })
}

/// The temporal-smoothing baseline: a centred moving average of the hand parameters
/// over `radius` frames on each side (axis-angles averaged component-wise, which is
/// accurate for the small frame-to-frame changes of a tracked hand).
pub fn smooth_parameters(seq: &Sequence, radius: usize) -> Sequence {
    let t = seq.len();
    let mut out = seq.clone();
    for f in 0..t {
        let (a, b) = (f.saturating_sub(radius), (f + radius + 1).min(t));
        let n = (b - a) as f64;
        out.hand_transl[f] = seq.hand_transl[a..b].iter().copied().sum::<glam::DVec3>() / n;
        out.hand_global_orient[f] = seq.hand_global_orient[a..b]
            .iter()
            .copied()
            .sum::<glam::DVec3>()
            / n;
        for k in 0..seq.hand_pose[f].len() {
            out.hand_pose[f][k] = seq.hand_pose[a..b].iter().map(|p| p[k]).sum::<f64>() / n;
        }
    }
    out.hand_verts = None;
    out.hand_joints = None;
    out.contact = None;
    out
}
