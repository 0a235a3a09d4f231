//! `cargo xtask bench-report`: the paper's Table 1 protocol on the synthetic test split
//! (objects the shipped model never saw), written into `docs/BENCHMARKS.md` between
//! markers. Baselines run on the same inputs: no refinement, temporal smoothing of the
//! parameters, fitting the noisy field without the auto-encoder, and, as the ceiling a
//! denoiser can approach, fitting the ground-truth field from the noisy start. With `--split val`
//! or `--checkpoint` the tables are printed only: model selection happens on the
//! validation objects, and the document keeps the shipped checkpoint's test figures.

use std::path::Path;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use toch::{Denoiser, FieldSource, RefineOptions};
use toch_data::dataset::SplitSpec;
use toch_data::grasp::GraspObject;
use toch_data::motion::{MotionConfig, sequence_seed, synthesize_sequence};
use toch_data::perturb::{PerturbConfig, Protocol, perturb};
use toch_eval::{EvalConfig, EvalObject, PreparedTruth, Report};
use toch_field::{ConsensusConfig, FieldComputer, ObjectPoints, Sequence};
use toch_geom::{Mesh, clean, read_mesh};
use toch_mano::{HandModel, LoadOptions, Side};

const BEGIN: &str = "<!-- bench-report:begin -->";
const END: &str = "<!-- bench-report:end -->";

#[derive(Default, Clone, Copy)]
struct Acc {
    n: f64,
    mpjpe: f64,
    mpvpe: f64,
    iv: f64,
    ciou: f64,
    pd: f64,
    /// Approach-band distance error × frames, and the frames.
    ad: f64,
    ad_frames: f64,
    /// MPJPE × frames over all frames, the ground-truth contact frames and the approach
    /// frames, and those frames (the phase breakdown).
    phase_mpjpe: [f64; 3],
    phase_frames: [f64; 3],
    /// MPJPE × frames and frames over the frames hold averaging averages (the object
    /// moves, with the pads).
    held_mpjpe: f64,
    held_frames: f64,
}

impl Acc {
    fn add(&mut self, r: &Report) {
        let s = &r.all;
        self.n += 1.0;
        self.mpjpe += s.mpjpe_mm;
        self.mpvpe += s.mpvpe_mm;
        self.iv += s.iv_2mm_cm3;
        self.ciou += s.contact_iou_pct;
        self.pd += s.pd_max_mm;
        self.ad += r.approach_distance_error_mm * r.approach_distance_frames as f64;
        self.ad_frames += r.approach_distance_frames as f64;
        for (i, p) in [&r.all, &r.contact_frames, &r.approach_frames]
            .into_iter()
            .enumerate()
        {
            self.phase_mpjpe[i] += p.mpjpe_mm * p.frames as f64;
            self.phase_frames[i] += p.frames as f64;
        }
    }

    /// [`Acc::add`], plus the MPJPE over the frames marked `held`.
    fn add_with_holds(&mut self, r: &Report, held: &[bool]) {
        self.add(r);
        for (e, _) in r.per_frame_mpjpe_mm.iter().zip(held).filter(|(_, h)| **h) {
            self.held_mpjpe += e;
            self.held_frames += 1.0;
        }
    }

    /// MPJPE (mm, `None` without frames) and frames of the contact frames, the approach
    /// frames, the rest (the hand far from the object), the held frames and the others.
    fn phases(&self) -> [(Option<f64>, f64); 5] {
        let [all, contact, approach] = self.phase_mpjpe;
        let [n_all, n_contact, n_approach] = self.phase_frames;
        let phase = |sum: f64, n: f64| ((n > 0.0).then(|| sum / n), n);
        [
            phase(contact, n_contact),
            phase(approach, n_approach),
            phase(all - contact - approach, n_all - n_contact - n_approach),
            phase(self.held_mpjpe, self.held_frames),
            phase(all - self.held_mpjpe, n_all - self.held_frames),
        ]
    }

    /// [`Acc::phases`] as a table row, each MPJPE with its share of the frames.
    fn phase_row(&self, label: &str) -> String {
        let n_all = self.phase_frames[0];
        let cells: Vec<String> = self
            .phases()
            .iter()
            .map(|(mean, n)| match mean {
                Some(m) => format!("{m:.1} ({:.0} %)", 100.0 * n / n_all.max(1.0)),
                None => "n/a".into(),
            })
            .collect();
        format!("| {label} | {} |\n", cells.join(" | "))
    }

    /// Every figure of [`Acc::row`] and [`Acc::phases`] at full precision.
    fn metrics(&self) -> serde_json::Value {
        let n = self.n.max(1.0);
        let [contact, approach, far, held, not_held] = self.phases().map(|(mean, _)| mean);
        serde_json::json!({
            "mpjpe_mm": self.mpjpe / n,
            "mpvpe_mm": self.mpvpe / n,
            "iv_cm3": self.iv / n,
            "contact_iou_pct": self.ciou / n,
            "pd_mm": self.pd / n,
            "ad_mm": (self.ad_frames > 0.0).then(|| self.ad / self.ad_frames),
            "mpjpe_contact_frames_mm": contact,
            "mpjpe_approach_frames_mm": approach,
            "mpjpe_far_frames_mm": far,
            "mpjpe_held_frames_mm": held,
            "mpjpe_not_held_frames_mm": not_held,
        })
    }

    fn row(&self, label: &str) -> String {
        let n = self.n.max(1.0);
        format!(
            "| {label} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} | {:.1} |\n",
            self.mpjpe / n,
            self.mpvpe / n,
            self.iv / n,
            self.ciou / n,
            self.pd / n,
            self.ad / self.ad_frames.max(1.0)
        )
    }
}

/// The object names of split `name` (`val` or `test`).
pub fn split_names<'a>(split: &'a SplitSpec, name: &str) -> Result<&'a [String]> {
    match name {
        "val" => Ok(&split.val),
        "test" => Ok(&split.test),
        other => bail!("--split must be `val` or `test`, not `{other}`"),
    }
}

/// An object of a split, cleaned, ready for grasp synthesis.
pub struct SplitObject {
    /// Its name in `fixtures/objects/`.
    pub name: String,
    /// The cleaned mesh.
    pub mesh: Mesh,
    index: usize,
    grasp: GraspObject,
}

/// The objects `names` of `fixtures/objects/`, in order.
pub fn split_objects(names: &[String]) -> Result<Vec<SplitObject>> {
    names
        .iter()
        .enumerate()
        .map(|(index, name)| {
            let path = Path::new("fixtures/objects").join(format!("{name}.ply"));
            let (mesh, _) =
                clean(&read_mesh(&path)?).with_context(|| format!("{}", path.display()))?;
            let grasp = GraspObject::new(name, mesh.clone(), 0)?;
            Ok(SplitObject {
                name: name.clone(),
                mesh,
                index,
                grasp,
            })
        })
        .collect()
}

impl SplitObject {
    /// Synthetic ground-truth sequences of 90–150 frames numbered `ks` (fewer where a
    /// seed finds no grasp), seeded by the object's place in its split and the sequence
    /// number `k`: `(k, seed, sequence)`. A range that starts later gives sequences that
    /// share no seed with an earlier one (held-out checks).
    pub fn sequences(
        &self,
        model: &HandModel,
        ks: std::ops::Range<usize>,
    ) -> Result<Vec<(usize, u64, Sequence)>> {
        let mut out = Vec::new();
        for k in ks {
            let seed = sequence_seed(20221023, self.index, k);
            let config = MotionConfig {
                frames: (90, 150),
                ..MotionConfig::default()
            };
            match synthesize_sequence(&self.grasp, model, &config, seed)? {
                Some(s) => out.push((k, seed, s.sequence)),
                None => eprintln!("{}: no grasp for seed {seed}; skipped", self.name),
            }
        }
        Ok(out)
    }
}

/// Refine settings that differ from refine's defaults (`None`: refine's).
#[derive(Default)]
pub struct Overrides {
    /// `--gate-mm`.
    pub gate_mm: Option<f64>,
    /// `--corr-weight`.
    pub corr_weight: Option<f64>,
    /// `--max-distance-mm`.
    pub max_distance_mm: Option<f64>,
    /// `--corr-scale-mm`.
    pub corr_scale_mm: Option<f64>,
    /// `--denoiser`.
    pub denoiser: Option<String>,
    /// `--field-source`.
    pub field_source: Option<String>,
    /// `--snap-mm`.
    pub snap_mm: Option<f64>,
    /// `--threshold` (σ(logit) of a correspondence).
    pub threshold: Option<f64>,
    /// `--stride` (frames between the network's windows).
    pub stride: Option<usize>,
    /// `--confidence` (weight network correspondences by their confidence).
    pub confidence: bool,
    /// `--new-contacts` (the network may add correspondences).
    pub new_contacts: bool,
    /// `--hold` (`average` or `off`).
    pub hold: Option<String>,
    /// `--consensus-radius`.
    pub consensus_radius: Option<usize>,
    /// `--consensus-share`.
    pub consensus_share: Option<f64>,
    /// `--weight NAME=VALUE`, in order.
    pub weights: Vec<String>,
}

impl Overrides {
    /// Refine's options with these changes, and the flags that make them.
    fn apply(&self) -> Result<(RefineOptions, String)> {
        let mut o = RefineOptions::default();
        let mut flags = String::new();
        for (flag, value) in [
            ("--gate-mm", self.gate_mm),
            ("--corr-weight", self.corr_weight),
            ("--max-distance-mm", self.max_distance_mm),
            ("--corr-scale-mm", self.corr_scale_mm),
            ("--snap-mm", self.snap_mm),
            ("--consensus-share", self.consensus_share),
        ] {
            if let Some(v) = value {
                if !(v >= 0.0 && v.is_finite()) {
                    bail!("{flag} must be a finite number ≥ 0, not {v}");
                }
                flags += &format!(" {flag} {v}");
            }
        }
        if let Some(g) = self.gate_mm {
            o.fit.gate_m = Some(g * 1e-3);
        }
        if let Some(w) = self.corr_weight {
            o.fit.weights.corr = w;
        }
        if let Some(m) = self.max_distance_mm {
            o.fit.max_distance_m = Some(m * 1e-3);
        }
        if let Some(m) = self.corr_scale_mm {
            o.fit.weights.corr_scale_m = m * 1e-3;
        }
        if let Some(m) = self.snap_mm {
            o.snap_m = Some(m as f32 * 1e-3);
        }
        if let Some(t) = self.threshold {
            if !(t > 0.0 && t < 1.0) {
                bail!("--threshold must be a probability in (0, 1), not {t}");
            }
            o.infer.threshold = t as f32;
            flags += &format!(" --threshold {t}");
        }
        if let Some(s) = self.stride {
            if s == 0 {
                bail!("--stride must be at least 1 frame");
            }
            o.infer.stride = s;
            flags += &format!(" --stride {s}");
        }
        if self.confidence {
            o.infer.confidence = true;
            flags += " --confidence";
        }
        if self.new_contacts {
            o.infer.corrections_only = false;
            flags += " --new-contacts";
        }
        for w in &self.weights {
            o.fit.weights.assign(w)?;
            flags += &format!(" --weight {w}");
        }
        match self.hold.as_deref() {
            None | Some("average") => {}
            Some("off") => {
                o.hold = None;
                flags += " --hold off";
            }
            Some(h) => bail!("--hold must be average or off, not `{h}`"),
        }
        let mut consensus = ConsensusConfig::default();
        if let Some(r) = self.consensus_radius {
            consensus.radius = r;
            flags += &format!(" --consensus-radius {r}");
        }
        if let Some(q) = self.consensus_share {
            consensus.min_share = q as f32;
        }
        consensus.validate()?;
        if let Some(d) = &self.denoiser {
            let Some(denoiser) = Denoiser::parse(d, consensus) else {
                bail!("--denoiser must be network, consensus or none, not `{d}`");
            };
            o.denoiser = denoiser;
            flags += &format!(" --denoiser {d}");
        }
        if let Some(f) = &self.field_source {
            let Some(source) = FieldSource::parse(f) else {
                bail!("--field-source must be input or temporal-fit, not `{f}`");
            };
            o.field_source = Some(source);
            flags += &format!(" --field-source {f}");
        }
        Ok((o, flags))
    }
}

/// A noise protocol of the table: its label, its key for `--protocols`, the config.
pub struct ProtocolRow {
    pub label: &'static str,
    pub key: &'static str,
    pub config: PerturbConfig,
}

/// The keys of the table's rows (`--methods`), in the order of the table.
const METHOD_KEYS: [&str; 9] = [
    "input",
    "smoothing",
    "unheld",
    "objectless",
    "temporal",
    "noisy",
    "consensus",
    "refine",
    "oracle",
];

/// The comma-separated `keys` of flag `flag`, each one of `known` (else an error naming
/// the first `what` that is not).
fn selected_keys<'a>(
    flag: &str,
    what: &str,
    keys: &'a str,
    known: &[&str],
) -> Result<Vec<&'a str>> {
    let want: Vec<&str> = keys.split(',').map(str::trim).collect();
    if let Some(bad) = want.iter().find(|k| !known.contains(k)) {
        bail!("{flag}: unknown {what} `{bad}` ({})", known.join(", "));
    }
    Ok(want)
}

/// The table's protocol named `key`, with its place among all six (the seed of each
/// protocol's noise is its place, so that any subset sees the same noise).
pub fn protocol_row(key: &str) -> Result<(usize, ProtocolRow)> {
    protocol_rows()
        .into_iter()
        .enumerate()
        .find(|(_, r)| r.key == key)
        .ok_or_else(|| anyhow::anyhow!("unknown protocol `{key}` (T1, T2, R3, R5, B, Bc)"))
}

/// The table's protocols: the paper's five and tracker-like correlated B (AR(1) drift
/// with ρ = 0.9 per frame at 30 fps, B's marginal σ, no white jitter).
fn protocol_rows() -> Vec<ProtocolRow> {
    vec![
        ProtocolRow {
            label: "T 0.01 m",
            key: "T1",
            config: PerturbConfig::protocol(Protocol::T, Some(0.01)),
        },
        ProtocolRow {
            label: "T 0.02 m",
            key: "T2",
            config: PerturbConfig::protocol(Protocol::T, Some(0.02)),
        },
        ProtocolRow {
            label: "R 0.3",
            key: "R3",
            config: PerturbConfig::protocol(Protocol::R, Some(0.3)),
        },
        ProtocolRow {
            label: "R 0.5",
            key: "R5",
            config: PerturbConfig::protocol(Protocol::R, Some(0.5)),
        },
        ProtocolRow {
            label: "B 0.01 m & 0.3",
            key: "B",
            config: PerturbConfig::protocol(Protocol::B, None),
        },
        ProtocolRow {
            label: "B correlated (AR(1) drift, ρ = 0.9 per frame)",
            key: "Bc",
            config: PerturbConfig::protocol(Protocol::B, None).drifting(),
        },
    ]
}

/// Sequences `first..first + count` of each object (`--first-sequence`, `--sequences`).
pub fn sequence_range(first: usize, count: usize) -> Result<std::ops::Range<usize>> {
    if count == 0 {
        bail!("--sequences must be at least 1");
    }
    match first.checked_add(count) {
        Some(end) => Ok(first..end),
        None => bail!(
            "--first-sequence {first} with --sequences {count} is past the last sequence number"
        ),
    }
}

/// The command-line flags that select the sequences `ks` (the inverse of
/// [`sequence_range`]), for the commands the reports print.
pub fn sequence_flags(ks: &std::ops::Range<usize>) -> String {
    match ks.start {
        0 => format!("--sequences {}", ks.len()),
        k => format!("--sequences {} --first-sequence {k}", ks.len()),
    }
}

/// Runs the report; returns every row's metrics at full precision (for `--json`).
pub fn run(
    ks: std::ops::Range<usize>,
    split_name: &str,
    checkpoint: Option<&Path>,
    overrides: &Overrides,
    protocols: Option<&str>,
    only_methods: Option<&str>,
    hand_model: &str,
) -> Result<serde_json::Value> {
    let (options, flags) = overrides.apply()?;
    let wanted: Vec<bool> = match only_methods {
        None => vec![true; METHOD_KEYS.len()],
        Some(keys) => {
            let want = selected_keys("--methods", "row", keys, &METHOD_KEYS)?;
            METHOD_KEYS.iter().map(|k| want.contains(k)).collect()
        }
    };
    let mut rows = protocol_rows();
    if let Some(keys) = protocols {
        let known: Vec<&str> = rows.iter().map(|r| r.key).collect();
        let want = selected_keys("--protocols", "protocol", keys, &known)?;
        rows.retain(|r| want.contains(&r.key));
    }
    let model = HandModel::from_spec(hand_model, Some(Side::Right), LoadOptions::default())?;
    let device = Device::Cpu;
    let ck = toch::load_checkpoint(checkpoint, &device)?;
    let split = SplitSpec::default();
    let names = split_names(&split, split_name)?;
    let write_doc = split_name == "test"
        && checkpoint.is_none()
        && ks.start == 0
        && protocols.is_none()
        && only_methods.is_none()
        && hand_model == "builtin"
        && options == RefineOptions::default();
    let ecfg = EvalConfig::default();
    let temporal = RefineOptions {
        denoiser: Denoiser::None,
        field_source: Some(FieldSource::Input),
        snap_m: None,
        ..options.clone()
    };
    let mut temporal_fit_options = temporal.clone();
    temporal_fit_options.fit.weights.corr = 0.0;
    // The same without hold averaging: what the hold contributes.
    let unheld_fit_options = RefineOptions {
        hold: None,
        ..temporal_fit_options.clone()
    };
    // The same without the object's terms (penetration, contact while carried): what
    // they contribute.
    let mut objectless_fit_options = temporal_fit_options.clone();
    objectless_fit_options.fit.weights.penetration = 0.0;
    objectless_fit_options.fit.weights.contact = 0.0;
    let consensus = RefineOptions {
        denoiser: Denoiser::Consensus(ConsensusConfig::default()),
        ..temporal.clone()
    };
    let refine_label = format!(
        "TOCH refine ({}{})",
        match (checkpoint, options.denoiser) {
            (_, Denoiser::Consensus(_)) => "consensus denoiser".to_string(),
            (_, Denoiser::None) => "no denoiser".to_string(),
            (Some(p), Denoiser::Network) => format!("checkpoint {}", p.display()),
            (None, Denoiser::Network) => "shipped checkpoint".to_string(),
        },
        match options.resolved_field_source(&ck) {
            FieldSource::Input => "",
            FieldSource::TemporalFit => ", fields of the temporal fit",
        }
    );
    // A perfect field deserves the trust the fitter's default gives one (refine's default
    // withholds it from denoised fields), unless the user set it.
    let mut oracle_fit = options.fit;
    if !overrides
        .weights
        .iter()
        .any(|w| w.trim_start().starts_with("observability"))
    {
        oracle_fit.weights.observability = toch_fit::FitWeights::default().observability;
    }
    let oracle_label = format!(
        "fit to the ground-truth field (oracle; observability {:e})",
        oracle_fit.weights.observability
    );
    // The labels of METHOD_KEYS' rows, in its order.
    let methods: [&str; METHOD_KEYS.len()] = [
        "input (no refinement)",
        "temporal smoothing (±2 frames)",
        "temporal fit without hold averaging",
        "temporal fit without the object's terms (penetration, contact)",
        "temporal fit (no correspondences)",
        "fit to the noisy field (no denoiser)",
        "consensus denoiser (no learning)",
        refine_label.as_str(),
        oracle_label.as_str(),
    ];
    let mut table = vec![vec![Acc::default(); methods.len()]; rows.len()];
    let mut gt_acc = Acc::default();
    let mut frames = 0usize;
    for object in split_objects(names)? {
        let SplitObject { name, mesh, .. } = &object;
        let eobj = EvalObject::new(mesh, &ecfg)?;
        // The points refine samples, so the oracle's field is the one a perfect
        // denoiser would output.
        let points = ObjectPoints::sample(mesh, options.num_points, options.seed)?;
        let fc = FieldComputer::new(mesh, &points, &model, options.field)?;
        let grid = if oracle_fit.weights.uses_object() {
            Some(toch_fit::penetration_grid(mesh)?)
        } else {
            None
        };
        for (k, seed, gt) in object.sequences(&model, ks.clone())? {
            frames += gt.len();
            let truth = PreparedTruth::new(&eobj, &gt, &model, &ecfg)?;
            let truth_field = fc.compute(&gt.hand_vertices_object_frame(&model)?)?;
            gt_acc.add(&truth.score(&gt)?);
            // The frames hold averaging averages, from the true object poses (the
            // input's are the same).
            let mut held = vec![false; gt.len()];
            for r in toch_fit::hold_segments(&gt, &toch_fit::HoldConfig::default())? {
                held[r].fill(true);
            }
            for (pi, row) in rows.iter().enumerate() {
                eprintln!("{name} #{k}: {}", row.label);
                // The seed of each protocol is its place among all six, so that a
                // `--protocols` subset sees the same noise as the full table.
                let (place, _) = protocol_row(row.key)?;
                let noisy = perturb(&gt, &model, &row.config, seed ^ place as u64)?;
                let run = |o: &RefineOptions| {
                    toch::refine(&noisy, mesh, &model, &ck, o, &device).map(|r| r.sequence)
                };
                // Each row's sequence, computed only when the row is asked for.
                for (mi, key) in METHOD_KEYS.iter().enumerate().filter(|(mi, _)| wanted[*mi]) {
                    let seq = match *key {
                        "input" => noisy.clone(),
                        "smoothing" => toch::smooth_parameters(&noisy, 2),
                        "unheld" => run(&unheld_fit_options)?,
                        "objectless" => run(&objectless_fit_options)?,
                        "temporal" => run(&temporal_fit_options)?,
                        "noisy" => run(&temporal)?,
                        "consensus" => run(&consensus)?,
                        "refine" => run(&options)?,
                        // "oracle"
                        _ => {
                            toch_fit::fit_sequence_with_object(
                                &model,
                                &truth_field,
                                &noisy,
                                &oracle_fit,
                                grid.as_ref(),
                            )?
                            .0
                        }
                    };
                    table[pi][mi].add_with_holds(&truth.score(&seq)?, &held);
                }
            }
        }
    }
    let mut command = format!("cargo xtask bench-report {}", sequence_flags(&ks));
    if split_name != "test" {
        command += &format!(" --split {split_name}");
    }
    if let Some(p) = checkpoint {
        command += &format!(" --checkpoint {}", p.display());
    }
    command += &flags;
    if let Some(p) = protocols {
        command += &format!(" --protocols {p}");
    }
    if let Some(m) = only_methods {
        command += &format!(" --methods {m}");
    }
    if hand_model != "builtin" {
        command += &format!(" --hand-model {hand_model}");
    }
    let (b0, b1) = toch_eval::APPROACH_BAND_MM;
    let mut md = format!(
        "{BEGIN}\n\nGenerated by `{command}`: {} sequences ({frames} frames) on the {split_name} objects {}, hand model `{}` (right); metrics over all frames (MPJPE/MPVPE unaligned in the object frame, IV solid at 2 mm, contact IoU at ±2 mm on 2000 object points, PD max-surface per frame; AD: mean error of the closest hand–object distance over the frames whose true hand is {b0}–{b1} mm from the object, the snapping check). Ground truth itself: IV {:.2} cm³, PD {:.1} mm.\n\n",
        gt_acc.n,
        names.join(", "),
        model.name(),
        gt_acc.iv / gt_acc.n.max(1.0),
        gt_acc.pd / gt_acc.n.max(1.0)
    );
    for (pi, row) in rows.iter().enumerate() {
        md += &format!(
            "**{}**\n\n| method | MPJPE [mm] | MPVPE [mm] | IV [cm³] | C-IoU [%] | PD [mm] | AD [mm] |\n|---|---|---|---|---|---|---|\n",
            row.label
        );
        for (mi, m) in methods.iter().enumerate().filter(|(mi, _)| wanted[*mi]) {
            md += &table[pi][mi].row(m);
        }
        md.push('\n');
    }
    // Where the error sits: by phase of the ground truth (the document keeps the issue's
    // two target protocols, a printed run every protocol).
    for (pi, row) in rows.iter().enumerate() {
        if write_doc && !matches!(row.key, "B" | "Bc") {
            continue;
        }
        md += &format!(
            "**{}**, MPJPE [mm] by phase of the ground truth (share of the frames)\n\n| method | contact (≤ {:.0} mm) | approach (≤ {:.0} mm) | far | held (the object moves, ± the pads) | not held |\n|---|---|---|---|---|---|\n",
            row.label,
            ecfg.contact_m * 1000.0,
            ecfg.approach_m * 1000.0
        );
        for (mi, m) in methods.iter().enumerate().filter(|(mi, _)| wanted[*mi]) {
            md += &table[pi][mi].phase_row(m);
        }
        md.push('\n');
    }
    md += "The paper's own GRAB-B numbers, for reference (real GRAB, the paper's model): MPJPE 17.3 → 10.3 mm, IV 2.20 → 1.78 cm³, C-IoU 1.76 → 26.6 %.\n\n";
    md += END;
    let protocols: serde_json::Map<String, serde_json::Value> = rows
        .iter()
        .enumerate()
        .map(|(pi, row)| {
            let by_method: serde_json::Map<String, serde_json::Value> = METHOD_KEYS
                .iter()
                .enumerate()
                .filter(|(mi, _)| wanted[*mi])
                .map(|(mi, key)| (key.to_string(), table[pi][mi].metrics()))
                .collect();
            (row.key.to_string(), by_method.into())
        })
        .collect();
    let metrics =
        serde_json::json!({ "command": command, "frames": frames, "protocols": protocols });
    if !write_doc {
        println!("{md}");
        return Ok(metrics);
    }
    let doc_path = Path::new("docs/BENCHMARKS.md");
    let doc = std::fs::read_to_string(doc_path)?;
    let new = match (doc.find(BEGIN), doc.find(END)) {
        (Some(a), Some(b)) if b > a => format!("{}{}{}", &doc[..a], md, &doc[b + END.len()..]),
        _ => format!("{doc}\n## Table 1 protocol on the synthetic test split\n\n{md}\n"),
    };
    toch_formats::write_atomic(doc_path, new.as_bytes())?;
    println!("{md}");
    Ok(metrics)
}
