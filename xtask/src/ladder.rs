//! `cargo xtask field-ladder`: what a denoiser has to get right for refine to gain. The
//! fields of refine's temporal fit, with pieces of the ground-truth field put in, fitted
//! from the noisy input as refine's final fit is, with the observability weighting off
//! (refine's default) and on (the fitter's default, 1e5), without hold averaging and the
//! object's terms (as its table was measured). Validation objects only; the table is
//! printed (docs/TRAINING-HISTORY.md keeps the figures).

use anyhow::Result;
use toch::RefineOptions;
use toch_data::perturb::perturb;
use toch_eval::{EvalConfig, EvalObject, PreparedTruth};
use toch_field::{FieldComputer, ObjectPoints, TochField};
use toch_mano::{HandModel, Side};

use crate::bench_report::{protocol_row, sequence_flags, split_names, split_objects};

/// What a rung builds its field from: the temporal fit's field, the truth's, and for
/// every frame and object point the canonical template point of the temporal fit's hand
/// surface nearest to it (a y that needs no learning).
struct Pieces {
    tf: TochField,
    gt: TochField,
    nearest_y: Vec<Vec<glam::Vec3>>,
}

/// One rung: a name and how it builds the fitted field.
type Rung = (&'static str, fn(&Pieces) -> TochField);

fn rungs() -> Vec<Rung> {
    /// The truth's field with y replaced where the truth has a correspondence.
    fn with_y(p: &Pieces, y: impl Fn(usize, usize) -> Option<glam::Vec3>) -> TochField {
        let mut f = p.gt.clone();
        for t in 0..f.c.len() {
            for i in 0..f.c[t].len() {
                if f.c[t][i]
                    && let Some(v) = y(t, i)
                {
                    f.y[t][i] = v;
                }
            }
        }
        f
    }
    vec![
        ("the temporal fit's field, as is", |p| p.tf.clone()),
        (
            "… its correspondences with the true c and d (y its own)",
            |p| {
                let mut f = p.tf.clone();
                for t in 0..f.c.len() {
                    for i in 0..f.c[t].len() {
                        if f.c[t][i] {
                            f.c[t][i] = p.gt.c[t][i];
                            f.d[t][i] = p.gt.d[t][i];
                        }
                    }
                }
                f
            },
        ),
        (
            "true c and d everywhere; y its own where it has one, true elsewhere",
            |p| with_y(p, |t, i| p.tf.c[t][i].then(|| p.tf.y[t][i])),
        ),
        (
            "true c and y everywhere; d its own where it has one, true elsewhere",
            |p| {
                let mut f = p.gt.clone();
                for t in 0..f.c.len() {
                    for i in 0..f.c[t].len() {
                        if f.c[t][i] && p.tf.c[t][i] {
                            f.d[t][i] = p.tf.d[t][i];
                        }
                    }
                }
                f
            },
        ),
        (
            "true c and d everywhere; y its own where it has one, else its hand's nearest point",
            |p| {
                with_y(p, |t, i| {
                    Some(if p.tf.c[t][i] {
                        p.tf.y[t][i]
                    } else {
                        p.nearest_y[t][i]
                    })
                })
            },
        ),
        (
            "true c and d everywhere; y its hand's nearest point everywhere",
            |p| with_y(p, |t, i| Some(p.nearest_y[t][i])),
        ),
        ("the ground-truth field (oracle)", |p| p.gt.clone()),
    ]
}

#[derive(Default, Clone, Copy)]
struct Mean {
    n: f64,
    mpjpe: f64,
    ciou: f64,
    iv: f64,
}

impl Mean {
    fn add(&mut self, r: &toch_eval::Report) {
        self.n += 1.0;
        self.mpjpe += r.all.mpjpe_mm;
        self.ciou += r.all.contact_iou_pct;
        self.iv += r.all.iv_2mm_cm3;
    }

    fn cell(&self) -> String {
        let n = self.n.max(1.0);
        format!(
            "{:.1} / {:.1} / {:.2}",
            self.mpjpe / n,
            self.ciou / n,
            self.iv / n
        )
    }
}

/// Runs the ladder on the validation objects' sequences `ks` under `protocols`.
pub fn run(ks: std::ops::Range<usize>, protocols: &str) -> Result<()> {
    let model = HandModel::builtin(Side::Right)?;
    // The ladder's table (docs/TRAINING-HISTORY.md) was measured before hold averaging and the
    // object's terms; without both, the command reproduces it (and its fits need no
    // object grid).
    let mut options = RefineOptions {
        hold: None,
        ..RefineOptions::default()
    };
    options.fit.weights.penetration = 0.0;
    options.fit.weights.contact = 0.0;
    let split = toch_data::dataset::SplitSpec::default();
    let names = split_names(&split, "val")?;
    let keys: Vec<&str> = protocols.split(',').map(str::trim).collect();
    let lambdas = [0.0, toch_fit::FitWeights::default().observability];
    let rungs = rungs();
    // [protocol][row][λ]; row 0 is the temporal fit itself.
    let mut table = vec![vec![[Mean::default(); 2]; rungs.len() + 1]; keys.len()];
    let ecfg = EvalConfig::default();
    let template = toch_field::CanonicalTemplate::new(&model)?;
    let mut frames = 0;
    for object in split_objects(names)? {
        let eobj = EvalObject::new(&object.mesh, &ecfg)?;
        let points = ObjectPoints::sample(&object.mesh, options.num_points, options.seed)?;
        let fc = FieldComputer::new(&object.mesh, &points, &model, options.field)?;
        for (k, seed, gt) in object.sequences(&model, ks.clone())? {
            frames += gt.len();
            let truth = PreparedTruth::new(&eobj, &gt, &model, &ecfg)?;
            let gt_field = fc.compute(&gt.hand_vertices_object_frame(&model)?)?;
            for (pi, key) in keys.iter().enumerate() {
                let (place, row) = protocol_row(key)?;
                eprintln!("{} #{k}: {}", object.name, row.label);
                let noisy = perturb(&gt, &model, &row.config, seed ^ place as u64)?;
                let tf = toch::temporal_fit(&model, &noisy, &options.fit)?;
                let tf_hands = tf.hand_vertices_object_frame(&model)?;
                let tf_field = fc.compute(&tf_hands)?;
                let nearest_y = tf_hands
                    .iter()
                    .map(|h| -> Result<Vec<glam::Vec3>> {
                        let bvh = toch_geom::MeshBvh::new(&model.sealed_mesh(h)?)?;
                        Ok(points
                            .points
                            .iter()
                            .map(|p| {
                                bvh.closest_point(*p).map_or(glam::Vec3::ZERO, |c| {
                                    template.point(c.triangle, c.barycentric).as_vec3()
                                })
                            })
                            .collect())
                    })
                    .collect::<Result<Vec<_>>>()?;
                let pieces = Pieces {
                    tf: tf_field,
                    gt: gt_field.clone(),
                    nearest_y,
                };
                let score = truth.score(&tf)?;
                for cell in &mut table[pi][0] {
                    cell.add(&score);
                }
                for (ri, (_, build)) in rungs.iter().enumerate() {
                    let field = build(&pieces);
                    for (li, lambda) in lambdas.iter().enumerate() {
                        let mut fit = options.fit;
                        fit.weights.observability = *lambda;
                        let (seq, _) = toch_fit::fit_sequence(&model, &field, &noisy, &fit)?;
                        table[pi][ri + 1][li].add(&truth.score(&seq)?);
                    }
                }
            }
        }
    }
    println!(
        "`cargo xtask field-ladder {} --protocols {protocols}`: validation objects {}, {frames} frames; MPJPE [mm] / C-IoU [%] / IV [cm³]\n",
        sequence_flags(&ks),
        names.join(", ")
    );
    for (pi, key) in keys.iter().enumerate() {
        println!(
            "**{key}**\n\n| field fitted | observability 0 (refine) | observability {:e} (fit) |\n|---|---|---|",
            lambdas[1]
        );
        println!(
            "| temporal fit (no correspondences) | {} | — |",
            table[pi][0][0].cell()
        );
        for (ri, (name, _)) in rungs.iter().enumerate() {
            println!(
                "| {name} | {} | {} |",
                table[pi][ri + 1][0].cell(),
                table[pi][ri + 1][1].cell()
            );
        }
        println!();
    }
    Ok(())
}
