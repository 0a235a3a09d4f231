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
use toch::RefineOptions;
use toch_data::dataset::SplitSpec;
use toch_data::grasp::GraspObject;
use toch_data::motion::{MotionConfig, sequence_seed, synthesize_sequence};
use toch_data::perturb::{PerturbConfig, Protocol, perturb};
use toch_eval::{EvalConfig, EvalObject, PreparedTruth, Summary};
use toch_field::{FieldComputer, ObjectPoints, Sequence};
use toch_geom::{Mesh, clean, read_mesh};
use toch_mano::{HandModel, Side};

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
}

impl Acc {
    fn add(&mut self, s: &Summary) {
        self.n += 1.0;
        self.mpjpe += s.mpjpe_mm;
        self.mpvpe += s.mpvpe_mm;
        self.iv += s.iv_cm3;
        self.ciou += s.contact_iou_pct;
        self.pd += s.pd_max_mm;
    }

    fn row(&self, label: &str) -> String {
        let n = self.n.max(1.0);
        format!(
            "| {label} | {:.1} | {:.1} | {:.2} | {:.1} | {:.1} |\n",
            self.mpjpe / n,
            self.mpvpe / n,
            self.iv / n,
            self.ciou / n,
            self.pd / n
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

/// Fit settings that differ from refine's defaults (`None`: refine's).
pub struct FitOverrides {
    /// `--gate-mm`.
    pub gate_mm: Option<f64>,
    /// `--corr-weight`.
    pub corr_weight: Option<f64>,
    /// `--max-distance-mm`.
    pub max_distance_mm: Option<f64>,
    /// `--corr-scale-mm`.
    pub corr_scale_mm: Option<f64>,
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

pub fn run(
    ks: std::ops::Range<usize>,
    split_name: &str,
    checkpoint: Option<&Path>,
    overrides: FitOverrides,
) -> Result<()> {
    let FitOverrides {
        gate_mm,
        corr_weight,
        max_distance_mm,
        corr_scale_mm,
    } = overrides;
    for (flag, value) in [
        ("--gate-mm", gate_mm),
        ("--corr-weight", corr_weight),
        ("--max-distance-mm", max_distance_mm),
        ("--corr-scale-mm", corr_scale_mm),
    ] {
        if let Some(v) = value
            && !(v >= 0.0 && v.is_finite())
        {
            bail!("{flag} must be a finite number ≥ 0, not {v}");
        }
    }
    let model = HandModel::builtin(Side::Right)?;
    let device = Device::Cpu;
    let ck = toch::load_checkpoint(checkpoint, &device)?;
    let split = SplitSpec::default();
    let names = split_names(&split, split_name)?;
    let mut options = RefineOptions::default();
    if let Some(g) = gate_mm {
        options.fit.gate_m = Some(g * 1e-3);
    }
    if let Some(w) = corr_weight {
        options.fit.weights.corr = w;
    }
    if let Some(m) = max_distance_mm {
        options.fit.max_distance_m = Some(m * 1e-3);
    }
    if let Some(m) = corr_scale_mm {
        options.fit.weights.corr_scale_m = m * 1e-3;
    }
    let write_doc = split_name == "test"
        && checkpoint.is_none()
        && ks.start == 0
        && options == RefineOptions::default();
    let ecfg = EvalConfig::default();
    let protocols: [(&str, Protocol, Option<f64>); 5] = [
        ("T 0.01 m", Protocol::T, Some(0.01)),
        ("T 0.02 m", Protocol::T, Some(0.02)),
        ("R 0.3", Protocol::R, Some(0.3)),
        ("R 0.5", Protocol::R, Some(0.5)),
        ("B 0.01 m & 0.3", Protocol::B, None),
    ];
    let methods = [
        "input (no refinement)",
        "temporal smoothing (±2 frames)",
        "fit to the noisy field (no network)",
        if checkpoint.is_some() {
            "TOCH refine (given checkpoint)"
        } else {
            "TOCH refine (shipped checkpoint)"
        },
        "fit to the ground-truth field (oracle)",
    ];
    let mut table = vec![vec![Acc::default(); methods.len()]; protocols.len()];
    let mut gt_acc = Acc::default();
    let mut frames = 0usize;
    for object in split_objects(names)? {
        let SplitObject { name, mesh, .. } = &object;
        let eobj = EvalObject::new(mesh, &ecfg)?;
        // The points refine samples, so the oracle's field is the one a perfect
        // denoiser would output.
        let points = ObjectPoints::sample(mesh, options.num_points, options.seed)?;
        let fc = FieldComputer::new(mesh, &points, &model, options.field)?;
        for (k, seed, gt) in object.sequences(&model, ks.clone())? {
            frames += gt.len();
            let truth = PreparedTruth::new(&eobj, &gt, &model, &ecfg)?;
            let truth_field = fc.compute(&gt.hand_vertices_object_frame(&model)?)?;
            gt_acc.add(&truth.score(&gt)?.all);
            for (pi, (label, p, level)) in protocols.iter().enumerate() {
                eprintln!("{name} #{k}: {label}");
                let noisy = perturb(
                    &gt,
                    &model,
                    &PerturbConfig::protocol(*p, *level),
                    seed ^ pi as u64,
                )?;
                let c = toch::compare_with_baselines(
                    &noisy, mesh, &model, &ck, &options, &device, true,
                )?;
                let plain = c.fitted_noisy.expect("asked for").sequence;
                let (oracle, _) =
                    toch_fit::fit_sequence(&model, &truth_field, &noisy, &options.fit)?;
                for (mi, seq) in [&noisy, &c.smoothed, &plain, &c.refined.sequence, &oracle]
                    .into_iter()
                    .enumerate()
                {
                    table[pi][mi].add(&truth.score(seq)?.all);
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
    if let Some(g) = gate_mm {
        command += &format!(" --gate-mm {g}");
    }
    if let Some(w) = corr_weight {
        command += &format!(" --corr-weight {w}");
    }
    if let Some(m) = max_distance_mm {
        command += &format!(" --max-distance-mm {m}");
    }
    if let Some(m) = corr_scale_mm {
        command += &format!(" --corr-scale-mm {m}");
    }
    let mut md = format!(
        "{BEGIN}\n\nGenerated by `{command}`: {} sequences ({frames} frames) on the {split_name} objects {}, built-in right hand; metrics over all frames (MPJPE/MPVPE unaligned in the object frame, IV solid at 2 mm, contact IoU at ±2 mm on 2000 object points, PD max-surface per frame). Ground truth itself: IV {:.2} cm³, PD {:.1} mm.\n\n",
        gt_acc.n,
        names.join(", "),
        gt_acc.iv / gt_acc.n.max(1.0),
        gt_acc.pd / gt_acc.n.max(1.0)
    );
    for (pi, (label, _, _)) in protocols.iter().enumerate() {
        md += &format!(
            "**{label}**\n\n| method | MPJPE [mm] | MPVPE [mm] | IV [cm³] | C-IoU [%] | PD [mm] |\n|---|---|---|---|---|---|\n"
        );
        for (mi, m) in methods.iter().enumerate() {
            md += &table[pi][mi].row(m);
        }
        md.push('\n');
    }
    md += "The paper's own GRAB-B numbers, for reference (real GRAB, the paper's model): MPJPE 17.3 → 10.3 mm, IV 2.20 → 1.78 cm³, C-IoU 1.76 → 26.6 %.\n\n";
    md += END;
    if !write_doc {
        println!("{md}");
        return Ok(());
    }
    let doc_path = Path::new("docs/BENCHMARKS.md");
    let doc = std::fs::read_to_string(doc_path)?;
    let new = match (doc.find(BEGIN), doc.find(END)) {
        (Some(a), Some(b)) if b > a => format!("{}{}{}", &doc[..a], md, &doc[b + END.len()..]),
        _ => format!("{doc}\n## Table 1 protocol on the synthetic test split\n\n{md}\n"),
    };
    toch_formats::write_atomic(doc_path, new.as_bytes())?;
    println!("{md}");
    Ok(())
}
