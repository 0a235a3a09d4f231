//! Metrics for hand-object interaction sequences, each named by its variant (papers
//! disagree on definitions; see `docs/METRICS.md`), computed alike on predictions, inputs
//! and ground truth (ground truth is not penetration-free).
//!
//! What this crate is for: [`evaluate`] a predicted sequence against a ground truth on
//! one object, and [`plausibility`] of any sequence alone (intersection, penetration,
//! jitter, sliding). Per-frame values are kept, and every figure is also split into
//! contact frames and approach frames (ground-truth hand near the object but not touching
//! it: TOCH's claim is that it does not snap those onto the object).
//!
//! [`FieldAgreement`] scores a denoised TOCH field against the ground-truth field
//! (correspondence precision, recall and IoU; distance and template-point errors, the
//! latter also near contact).
//!
//! What it is not: no refinement, no I/O beyond what callers pass in.

mod field;

pub use field::FieldAgreement;

use glam::{DVec3, Vec3};
use rayon::prelude::*;
use toch_field::Sequence;
use toch_geom::{Aabb, Mesh, MeshBvh, VoxelGridSpec, sample_surface, voxelize};
use toch_mano::HandModel;

/// Errors of the metrics.
#[derive(Debug, thiserror::Error)]
pub enum EvalError {
    /// The object does not bound a solid, so intersection volumes are undefined.
    #[error(
        "the object mesh is not closed ({0}): intersection volumes need a solid; clean it first (`toch_geom::clean`)"
    )]
    OpenObject(String),
    /// Inputs that do not fit together.
    #[error("{0}")]
    Mismatch(String),
    /// From the hand model.
    #[error(transparent)]
    Mano(#[from] toch_mano::ManoError),
    /// From the geometry layer.
    #[error(transparent)]
    Geom(#[from] toch_geom::GeomError),
    /// From sequences.
    #[error(transparent)]
    Field(#[from] toch_field::FieldError),
}

/// Shorthand for results of this crate.
pub type Result<T, E = EvalError> = std::result::Result<T, E>;

/// Voxel pitches of the solid intersection volume, metres: 2 mm (the finer, the one the
/// tables quote) and 5 mm. Fixed, so that every report's keys (`iv_2mm_cm3`,
/// `iv_5mm_cm3`) say which they are.
pub const IV_PITCHES_M: [f32; 2] = [0.002, 0.005];

/// Parameters of the metrics (reported with every result).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct EvalConfig {
    /// Contact threshold of contact IoU and of contact frames, metres (default 2 mm).
    #[serde(serialize_with = "decimal_f32")]
    pub contact_m: f32,
    /// Object surface points of contact IoU (default 2000, seeded).
    pub contact_points: usize,
    /// Seed of those points.
    #[serde(serialize_with = "seed_text")]
    pub seed: u64,
    /// A ground-truth frame not in contact is an approach frame when its hand is within
    /// this of the object, metres (default 5 cm).
    #[serde(serialize_with = "decimal_f32")]
    pub approach_m: f32,
}

/// An `f32` setting as its shortest decimal (0.002, not the 0.0020000000949949026 of its
/// widening to `f64`), so reports read as the settings were written.
fn decimal_f32<S: serde::Serializer>(x: &f32, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_f64(format!("{x}").parse().unwrap_or(*x as f64))
}

/// Seeds as text: JSON readers lose integers beyond 2^53.
fn seed_text<S: serde::Serializer>(x: &u64, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_str(&x.to_string())
}

impl Default for EvalConfig {
    fn default() -> Self {
        EvalConfig {
            contact_m: 0.002,
            contact_points: 2000,
            seed: 0,
            approach_m: 0.05,
        }
    }
}

/// The object, prepared once.
pub struct EvalObject {
    mesh: Mesh,
    bvh: MeshBvh,
    points: Vec<Vec3>,
}

impl EvalObject {
    /// Prepares a closed object mesh (object frame).
    pub fn new(mesh: &Mesh, config: &EvalConfig) -> Result<EvalObject> {
        if let Some(reason) = toch_geom::MeshReport::of(mesh).open_reason() {
            return Err(EvalError::OpenObject(reason));
        }
        let bvh = MeshBvh::new(mesh)?;
        let points = sample_surface(mesh, config.contact_points.max(1), config.seed)?.points;
        Ok(EvalObject {
            mesh: mesh.clone(),
            bvh,
            points,
        })
    }
}

/// Per-frame plausibility of one hand sequence (object frame).
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct FrameValues {
    /// Solid intersection volume at each of [`IV_PITCHES_M`], cm³.
    pub iv_cm3: [f64; 2],
    /// Mean over all hand vertices of their depth inside the object (0 outside), mm
    /// (`pd_mean_all`, surface distance).
    pub pd_mean_mm: f64,
    /// Deepest hand vertex inside the object, mm (`pd_max_surface`).
    pub pd_max_mm: f64,
    /// Closest hand vertex to the object surface (0 when inside), mm.
    pub min_distance_mm: f64,
    /// Object points within the contact threshold of the hand.
    pub contact: Vec<bool>,
}

/// Means of a set of frames.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Summary {
    /// Frames averaged.
    pub frames: usize,
    /// `mpjpe_unaligned` (object frame, 21 joints incl. fingertips), mm.
    pub mpjpe_mm: f64,
    /// `mpjpe_root` (joint 0 subtracted), mm.
    pub mpjpe_root_mm: f64,
    /// `mpjpe_procrustes` (rotation + translation, no scale, per frame), mm.
    pub mpjpe_pa_mm: f64,
    /// `mpvpe_unaligned`, mm.
    pub mpvpe_mm: f64,
    /// `mpvpe_root`, mm.
    pub mpvpe_root_mm: f64,
    /// `mpvpe_procrustes`, mm.
    pub mpvpe_pa_mm: f64,
    /// `iv_solid` at a 2 mm pitch, cm³.
    pub iv_2mm_cm3: f64,
    /// `iv_solid` at a 5 mm pitch, cm³.
    pub iv_5mm_cm3: f64,
    /// `contact_iou` (object points within the threshold; frames where either is in
    /// contact), %. 100 when neither hand touches the object in these frames
    /// ([`Summary::contact_union_points`] is then 0, and tables print it as n/a).
    pub contact_iou_pct: f64,
    /// Object points in contact with either hand, summed over the frames: the IoU's
    /// denominator (0: no contact to compare).
    pub contact_union_points: usize,
    /// `pd_mean_all`, mm.
    pub pd_mean_mm: f64,
    /// `pd_max_surface` (mean over frames of the per-frame max), mm.
    pub pd_max_mm: f64,
    /// Mean closest hand–object distance, mm.
    pub min_distance_mm: f64,
}

/// Temporal figures of one sequence.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize)]
pub struct Temporal {
    /// Mean joint acceleration magnitude (second difference × fps²), m/s².
    pub joint_accel_m_s2: f64,
    /// Mean joint speed, m/s.
    pub joint_speed_m_s: f64,
    /// Mean displacement per frame, in the object frame, of hand vertices that are in
    /// contact in two consecutive frames (the hand sliding on the object), mm.
    pub contact_sliding_mm: f64,
}

/// Everything computed for one predicted sequence against its ground truth.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct Report {
    /// The parameters.
    pub config: EvalConfig,
    /// All frames.
    pub all: Summary,
    /// Ground-truth contact frames.
    pub contact_frames: Summary,
    /// Ground-truth approach frames (near, not touching).
    pub approach_frames: Summary,
    /// Temporal figures of the prediction.
    pub temporal: Temporal,
    /// Per-frame MPJPE (unaligned), mm.
    pub per_frame_mpjpe_mm: Vec<f64>,
    /// Per-frame contact IoU, % (NaN-free: frames with no contact on either side are 100;
    /// [`Report::per_frame_contact_union_points`] says which those are).
    pub per_frame_contact_iou_pct: Vec<f64>,
    /// Per frame, the object points in contact with either hand (0: nothing to compare).
    pub per_frame_contact_union_points: Vec<usize>,
    /// Per-frame penetration (max), mm.
    pub per_frame_pd_max_mm: Vec<f64>,
    /// Snapping check: over the ground-truth frames whose hand is 5–30 mm from the object
    /// ([`APPROACH_BAND_MM`]), the mean absolute error of the closest hand–object distance,
    /// mm (0 when there are none). A refiner that pulls approaching hands onto the object
    /// raises it.
    pub approach_distance_error_mm: f64,
    /// Frames in that band.
    pub approach_distance_frames: usize,
}

/// The ground-truth hand–object distances (mm) of the frames that
/// [`Report::approach_distance_error_mm`] averages over: near the object but not touching.
pub const APPROACH_BAND_MM: (f64, f64) = (5.0, 30.0);

/// Per-frame point lists.
pub type Frames = Vec<Vec<DVec3>>;

/// Hand vertices and joints (with fingertips) of every frame in the object frame. The
/// sequence is checked against the model first (a `hand_verts` of another model's size is
/// an error naming it, not a broken mesh later).
pub fn object_frame_hand(seq: &Sequence, model: &HandModel) -> Result<(Frames, Frames)> {
    seq.validate(Some(model))?;
    let params: Vec<_> = (0..seq.len()).map(|f| seq.hand_params(f)).collect();
    let outs = model.forward_batch(&params)?;
    let mut verts = Vec::with_capacity(seq.len());
    let mut joints = Vec::with_capacity(seq.len());
    for (f, o) in outs.iter().enumerate() {
        let rt = seq.object_rotation(f).transpose();
        let t = seq.obj_transl[f];
        let v: Vec<DVec3> = match &seq.hand_verts {
            Some(hv) => hv[f].clone(),
            None => o.vertices.clone(),
        };
        verts.push(v.iter().map(|p| rt * (*p - t)).collect());
        joints.push(
            model
                .joints_with_tips(o)
                .iter()
                .map(|p| rt * (*p - t))
                .collect(),
        );
    }
    Ok((verts, joints))
}

/// `iv_solid`: the volume of the voxel cells (pitch in metres, grid anchored at multiples
/// of the pitch) whose centres lie inside both closed meshes, cm³. Only the overlap of the
/// two bounding boxes is voxelised.
pub fn solid_intersection_cm3(a: &Mesh, b: &Mesh, pitch: f32) -> Result<f64> {
    let (ba, bb) = (a.aabb(), b.aabb());
    let overlap = Aabb {
        min: ba.min.max(bb.min),
        max: ba.max.min(bb.max),
    };
    if !overlap.min.cmplt(overlap.max).all() {
        return Ok(0.0);
    }
    let spec = VoxelGridSpec::covering(&overlap, pitch)?;
    let va = voxelize(a, &spec);
    let vb = voxelize(b, &spec);
    Ok(va.intersection_count(&vb)? as f64 * spec.voxel_volume() * 1e6)
}

/// Per-frame plausibility values of hands given in the object frame.
pub fn frame_values(
    object: &EvalObject,
    model: &HandModel,
    hands: &[Vec<DVec3>],
    config: &EvalConfig,
) -> Result<Vec<FrameValues>> {
    hands
        .par_iter()
        .map(|h| {
            let mesh = model.sealed_mesh(h)?;
            let sd: Vec<f64> = h
                .iter()
                .map(|v| object.bvh.signed_distance(v.as_vec3()) as f64)
                .collect();
            let depth: Vec<f64> = sd.iter().map(|d| (-d).max(0.0)).collect();
            let hand_box = mesh.aabb();
            let iv = [
                solid_intersection_cm3(&mesh, &object.mesh, IV_PITCHES_M[0])?,
                solid_intersection_cm3(&mesh, &object.mesh, IV_PITCHES_M[1])?,
            ];
            let hand_bvh = MeshBvh::new(&mesh)?;
            let near = config.contact_m;
            let contact = object
                .points
                .iter()
                .map(|p| {
                    let q = (hand_box.min - *p).max(*p - hand_box.max).max(Vec3::ZERO);
                    q.length() <= near
                        && hand_bvh
                            .closest_point(*p)
                            .is_some_and(|c| c.inside || c.distance <= near)
                })
                .collect();
            Ok(FrameValues {
                iv_cm3: iv,
                pd_mean_mm: 1000.0 * depth.iter().sum::<f64>() / depth.len().max(1) as f64,
                pd_max_mm: 1000.0 * depth.iter().fold(0.0f64, |m, &d| m.max(d)),
                min_distance_mm: 1000.0 * sd.iter().fold(f64::INFINITY, |m, &d| m.min(d)).max(0.0),
                contact,
            })
        })
        .collect()
}

/// Rotation and translation aligning `a` onto `b` (Kabsch, no scale), applied to `a`.
fn procrustes(a: &[DVec3], b: &[DVec3]) -> Vec<DVec3> {
    let n = a.len().max(1) as f64;
    let ca = a.iter().copied().sum::<DVec3>() / n;
    let cb = b.iter().copied().sum::<DVec3>() / n;
    let x: Vec<DVec3> = a.iter().map(|p| *p - ca).collect();
    let y: Vec<DVec3> = b.iter().map(|q| *q - cb).collect();
    match toch_geom::kabsch_rotation(&x, &y) {
        Some(r) => x.iter().map(|p| r * *p + cb).collect(),
        None => x.iter().map(|p| *p + cb).collect(),
    }
}

fn mean_dist(a: &[DVec3], b: &[DVec3]) -> f64 {
    1000.0
        * a.iter()
            .zip(b)
            .map(|(p, q)| (*p - *q).length())
            .sum::<f64>()
        / a.len().max(1) as f64
}

fn root_aligned(a: &[DVec3], ra: DVec3) -> Vec<DVec3> {
    a.iter().map(|p| *p - ra).collect()
}

/// Plausibility and temporal figures of a sequence alone.
pub fn plausibility(
    object: &EvalObject,
    seq: &Sequence,
    model: &HandModel,
    config: &EvalConfig,
) -> Result<(Vec<FrameValues>, Temporal)> {
    let (verts, joints) = object_frame_hand(seq, model)?;
    let values = frame_values(object, model, &verts, config)?;
    let mut t = temporal(seq, &joints);
    t.contact_sliding_mm = sliding(object, &verts, config.contact_m);
    Ok((values, t))
}

fn temporal(seq: &Sequence, joints_obj: &[Vec<DVec3>]) -> Temporal {
    // Joints in the world for speed and acceleration.
    let world: Vec<Vec<DVec3>> = joints_obj
        .iter()
        .enumerate()
        .map(|(f, js)| {
            let r = seq.object_rotation(f);
            js.iter().map(|p| r * *p + seq.obj_transl[f]).collect()
        })
        .collect();
    let fps = seq.fps;
    let (mut acc, mut na) = (0.0, 0usize);
    for w in world.windows(3) {
        for ((a, b), c) in w[0].iter().zip(&w[1]).zip(&w[2]) {
            acc += (*c - *b * 2.0 + *a).length() * fps * fps;
            na += 1;
        }
    }
    let (mut sp, mut ns) = (0.0, 0usize);
    for w in world.windows(2) {
        for (a, b) in w[0].iter().zip(&w[1]) {
            sp += (*b - *a).length() * fps;
            ns += 1;
        }
    }
    Temporal {
        joint_accel_m_s2: acc / na.max(1) as f64,
        joint_speed_m_s: sp / ns.max(1) as f64,
        contact_sliding_mm: 0.0,
    }
}

fn sliding(object: &EvalObject, verts: &[Vec<DVec3>], contact_m: f32) -> f64 {
    let (mut sum, mut n) = (0.0, 0usize);
    let touching = |v: &DVec3| object.bvh.signed_distance(v.as_vec3()) <= contact_m;
    for f in 1..verts.len() {
        for (a, b) in verts[f - 1].iter().zip(&verts[f]) {
            if touching(a) && touching(b) {
                sum += (*b - *a).length();
                n += 1;
            }
        }
    }
    1000.0 * sum / n.max(1) as f64
}

/// Evaluates `pred` against `gt` (same object, same frames, same side) with `model`. To
/// score several predictions against one ground truth, prepare it once with
/// [`PreparedTruth`].
pub fn evaluate(
    object: &EvalObject,
    pred: &Sequence,
    gt: &Sequence,
    model: &HandModel,
    config: &EvalConfig,
) -> Result<Report> {
    PreparedTruth::new(object, gt, model, config)?.score(pred)
}

/// The ground truth of an evaluation, prepared once — its hand in the object frame and
/// its per-frame values (voxelised intersection, contacts, distances) — so that several
/// predictions are scored against it without recomputing them.
pub struct PreparedTruth<'a> {
    object: &'a EvalObject,
    gt: &'a Sequence,
    model: &'a HandModel,
    config: &'a EvalConfig,
    verts: Frames,
    joints: Frames,
    values: Vec<FrameValues>,
    /// Frames where the ground truth touches the object (within `contact_m`).
    contact_frames: Vec<usize>,
    /// Frames where it is near but not touching (within `approach_m`).
    approach_frames: Vec<usize>,
}

impl<'a> PreparedTruth<'a> {
    /// Prepares `gt` (posed by `model`, which must be of its side) on `object`.
    pub fn new(
        object: &'a EvalObject,
        gt: &'a Sequence,
        model: &'a HandModel,
        config: &'a EvalConfig,
    ) -> Result<PreparedTruth<'a>> {
        if model.side() != gt.side {
            return Err(EvalError::Mismatch(
                "the ground truth and the hand model disagree on the side".into(),
            ));
        }
        if gt.is_empty() {
            return Err(EvalError::Mismatch("empty sequences".into()));
        }
        let (verts, joints) = object_frame_hand(gt, model)?;
        let values = frame_values(object, model, &verts, config)?;
        let contact_mm = config.contact_m as f64 * 1000.0;
        let approach_mm = config.approach_m as f64 * 1000.0;
        let frames_where = |keep: &dyn Fn(f64) -> bool| -> Vec<usize> {
            (0..values.len())
                .filter(|&f| keep(values[f].min_distance_mm))
                .collect()
        };
        let contact_frames = frames_where(&|d| d <= contact_mm);
        let approach_frames = frames_where(&|d| d > contact_mm && d <= approach_mm);
        Ok(PreparedTruth {
            object,
            gt,
            model,
            config,
            verts,
            joints,
            values,
            contact_frames,
            approach_frames,
        })
    }

    /// Scores `pred` against the prepared ground truth.
    pub fn score(&self, pred: &Sequence) -> Result<Report> {
        let (object, gt, model, config) = (self.object, self.gt, self.model, self.config);
        if pred.len() != gt.len() {
            return Err(EvalError::Mismatch(format!(
                "the prediction has {} frames, the ground truth {}",
                pred.len(),
                gt.len()
            )));
        }
        if pred.side != gt.side {
            return Err(EvalError::Mismatch(
                "the prediction, the ground truth and the hand model disagree on the side".into(),
            ));
        }
        let (gv, gj, gvals) = (&self.verts, &self.joints, &self.values);
        let (pv, pj) = object_frame_hand(pred, model)?;
        let pvals = frame_values(object, model, &pv, config)?;
        let mut temporal = temporal(pred, &pj);
        temporal.contact_sliding_mm = sliding(object, &pv, config.contact_m);
        let t = gt.len();
        let mpjpe: Vec<f64> = (0..t).map(|f| mean_dist(&pj[f], &gj[f])).collect();
        let (iou, union): (Vec<f64>, Vec<usize>) = (0..t)
            .map(|f| {
                let (mut i, mut u) = (0usize, 0usize);
                for (a, b) in pvals[f].contact.iter().zip(&gvals[f].contact) {
                    i += (*a && *b) as usize;
                    u += (*a || *b) as usize;
                }
                let iou = if u == 0 {
                    100.0
                } else {
                    100.0 * i as f64 / u as f64
                };
                (iou, u)
            })
            .unzip();
        let summarise = |frames: &[usize]| -> Summary {
            let n = frames.len().max(1) as f64;
            let m = |g: &dyn Fn(usize) -> f64| frames.iter().map(|&f| g(f)).sum::<f64>() / n;
            let (mut ci, mut cu) = (0usize, 0usize);
            for &f in frames {
                for (a, b) in pvals[f].contact.iter().zip(&gvals[f].contact) {
                    ci += (*a && *b) as usize;
                    cu += (*a || *b) as usize;
                }
            }
            Summary {
                frames: frames.len(),
                mpjpe_mm: m(&|f| mpjpe[f]),
                mpjpe_root_mm: m(&|f| {
                    mean_dist(
                        &root_aligned(&pj[f], pj[f][0]),
                        &root_aligned(&gj[f], gj[f][0]),
                    )
                }),
                mpjpe_pa_mm: m(&|f| mean_dist(&procrustes(&pj[f], &gj[f]), &gj[f])),
                mpvpe_mm: m(&|f| mean_dist(&pv[f], &gv[f])),
                mpvpe_root_mm: m(&|f| {
                    mean_dist(
                        &root_aligned(&pv[f], pj[f][0]),
                        &root_aligned(&gv[f], gj[f][0]),
                    )
                }),
                mpvpe_pa_mm: m(&|f| mean_dist(&procrustes(&pv[f], &gv[f]), &gv[f])),
                iv_2mm_cm3: m(&|f| pvals[f].iv_cm3[0]),
                iv_5mm_cm3: m(&|f| pvals[f].iv_cm3[1]),
                contact_iou_pct: if cu == 0 {
                    100.0
                } else {
                    100.0 * ci as f64 / cu as f64
                },
                contact_union_points: cu,
                pd_mean_mm: m(&|f| pvals[f].pd_mean_mm),
                pd_max_mm: m(&|f| pvals[f].pd_max_mm),
                min_distance_mm: m(&|f| pvals[f].min_distance_mm),
            }
        };
        let all: Vec<usize> = (0..t).collect();
        let band: Vec<usize> = (0..t)
            .filter(|&f| {
                let d = gvals[f].min_distance_mm;
                d >= APPROACH_BAND_MM.0 && d <= APPROACH_BAND_MM.1
            })
            .collect();
        let approach_distance_error_mm = band
            .iter()
            .map(|&f| (pvals[f].min_distance_mm - gvals[f].min_distance_mm).abs())
            .sum::<f64>()
            / band.len().max(1) as f64;
        Ok(Report {
            config: config.clone(),
            all: summarise(&all),
            contact_frames: summarise(&self.contact_frames),
            approach_frames: summarise(&self.approach_frames),
            temporal,
            per_frame_mpjpe_mm: mpjpe,
            per_frame_contact_iou_pct: iou,
            per_frame_contact_union_points: union,
            per_frame_pd_max_mm: pvals.iter().map(|v| v.pd_max_mm).collect(),
            approach_distance_error_mm,
            approach_distance_frames: band.len(),
        })
    }
}
