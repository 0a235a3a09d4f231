//! Grasp synthesis on a closed object mesh, in the spirit of GraspIt's auto-grasp: place
//! the palm facing a surface point, slide the hand along the normal until it touches, then
//! close the fingers joint by joint until each segment touches the surface.

use glam::{DMat3, DVec3, Vec3};
use rand::Rng;
use toch_geom::{Aabb, Mesh, MeshBvh, SurfaceSamples, sample_surface};
use toch_mano::rotation::rotation_vector;
use toch_mano::{Articulation, HandModel, HandParams};

use crate::anatomy::{AnatomicalPose, Digit, HandAnatomy, joint_limits};
use crate::error::Result;

/// An object prepared for grasping and contact queries (object frame = mesh frame).
#[derive(Debug)]
pub struct GraspObject {
    /// A name for reports (the mesh's file stem).
    pub name: String,
    /// The mesh (cleaned, closed).
    pub mesh: Mesh,
    /// Spatial queries on the mesh.
    pub bvh: MeshBvh,
    /// Candidate approach points with their outward normals.
    pub approaches: SurfaceSamples,
    aabb: Aabb,
}

impl GraspObject {
    /// Prepares `mesh` (expected closed and outward-oriented; see `toch_geom::clean`).
    pub fn new(name: &str, mesh: Mesh, seed: u64) -> Result<GraspObject> {
        let bvh = MeshBvh::new(&mesh)?;
        let approaches = sample_surface(&mesh, 4096, seed)?;
        let aabb = bvh.aabb();
        Ok(GraspObject {
            name: name.to_string(),
            mesh,
            bvh,
            approaches,
            aabb,
        })
    }

    /// Signed distance (negative inside), metres, exact within `near` of the bounding box
    /// and a lower bound of at least `near` outside it (saves the query for far points).
    pub fn signed_distance_near(&self, p: DVec3, near: f64) -> f64 {
        let q = p.as_vec3();
        let out = (self.aabb.min - q).max(q - self.aabb.max).max(Vec3::ZERO);
        if out.length() as f64 > near {
            return out.length() as f64;
        }
        self.bvh.signed_distance(q) as f64
    }

    /// The longest side of the bounding box, metres.
    pub fn extent(&self) -> f64 {
        (self.aabb.max - self.aabb.min).max_element() as f64
    }
}

/// Grasp families.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize)]
#[serde(rename_all = "lowercase")]
pub enum GraspFamily {
    /// Fingertips and thumb, palm off the surface.
    Precision,
    /// Palm on the surface, fingers wrapped.
    Power,
}

/// Acceptance thresholds and search settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GraspConfig {
    /// Reject grasps where any hand vertex is deeper than this inside the object (metres).
    pub max_penetration_m: f64,
    /// A segment or digit is in contact when a vertex is within this of the surface
    /// (or inside), metres.
    pub contact_m: f64,
    /// Reject grasps with fewer digits in contact (the thumb must be one of them).
    pub min_digits: usize,
    /// Flexion step while closing, radians.
    pub step_rad: f64,
    /// Approaches tried before giving up.
    pub max_attempts: usize,
}

impl Default for GraspConfig {
    fn default() -> Self {
        GraspConfig {
            max_penetration_m: 0.002,
            contact_m: 0.002,
            min_digits: 3,
            step_rad: 0.035,
            max_attempts: 300,
        }
    }
}

/// An accepted grasp, in the object's frame.
#[derive(Debug, Clone)]
pub struct Grasp {
    /// The family it was synthesised as.
    pub family: GraspFamily,
    /// Hand parameters in the object frame (shape included).
    pub params: HandParams,
    /// The open pre-shape the fingers closed from.
    pub open: AnatomicalPose,
    /// The closed pose.
    pub closed: AnatomicalPose,
    /// Outward object normal at the approach point (the hand came from this side).
    pub approach_normal: DVec3,
    /// Digits in contact (thumb, index, middle, ring, pinky).
    pub digits_in_contact: [bool; 5],
    /// The palm (wrist segment) is in contact.
    pub palm_contact: bool,
    /// Deepest hand vertex inside the object, metres (0 when none is inside).
    pub max_penetration_m: f64,
}

/// Counts of one synthesis run.
#[derive(Debug, Clone, Copy, Default, PartialEq, serde::Serialize)]
pub struct GraspTally {
    /// Approaches tried.
    pub tried: usize,
    /// Rejected: the hand missed the object or started inside it.
    pub missed: usize,
    /// Rejected: too deep.
    pub penetrating: usize,
    /// Rejected: too few digits (or no thumb) in contact.
    pub few_contacts: usize,
}

/// Searches for a grasp of `family` with shape `betas`: up to `config.max_attempts`
/// approaches drawn from `rng`. `Ok(None)` when none is accepted.
pub fn synthesize_grasp(
    object: &GraspObject,
    model: &HandModel,
    anatomy: &HandAnatomy,
    family: GraspFamily,
    config: &GraspConfig,
    rng: &mut impl Rng,
) -> Result<(Option<Grasp>, GraspTally)> {
    let mut tally = GraspTally::default();
    for _ in 0..config.max_attempts {
        tally.tried += 1;
        match attempt(object, model, anatomy, family, config, rng)? {
            Attempt::Accepted(g) => return Ok((Some(*g), tally)),
            Attempt::Missed => tally.missed += 1,
            Attempt::Penetrating => tally.penetrating += 1,
            Attempt::FewContacts => tally.few_contacts += 1,
        }
    }
    Ok((None, tally))
}

enum Attempt {
    Accepted(Box<Grasp>),
    Missed,
    Penetrating,
    FewContacts,
}

/// A random open pre-shape for `family`.
pub fn open_pose(anatomy: &HandAnatomy, family: GraspFamily, rng: &mut impl Rng) -> AnatomicalPose {
    let mut p = AnatomicalPose::default();
    let (mcp, pip, dip, thumb) = match family {
        GraspFamily::Precision => ((0.05, 0.3), (0.1, 0.35), (0.05, 0.2), (0.4, 0.9)),
        GraspFamily::Power => ((-0.15, 0.0), (0.0, 0.1), (0.0, 0.1), (-0.15, 0.1)),
    };
    let mut u = |r: (f64, f64)| rng.random_range(r.0..=r.1);
    let spread = u((0.0, 0.2)) * anatomy.toward_thumb;
    for (digit, share) in [
        (Digit::Index, 1.0),
        (Digit::Middle, 0.2),
        (Digit::Ring, -0.5),
        (Digit::Pinky, -1.0),
    ] {
        let [a, b, c] = digit.joints().map(|j| j - 1);
        p.flex[a] = u(mcp);
        p.flex[b] = u(pip);
        p.flex[c] = u(dip);
        p.abduct[a] = spread * share;
    }
    let [a, b, c] = Digit::Thumb.joints().map(|j| j - 1);
    p.flex[a] = u(thumb);
    p.abduct[a] = u((-0.2, 0.3)) * anatomy.toward_thumb;
    p.flex[b] = u((0.0, 0.2));
    p.flex[c] = u((0.0, 0.2));
    p.clamped()
}

/// Rotation taking the hand's palm normal to `-normal` and its finger direction to the
/// tangent `along`.
fn palm_facing(anatomy: &HandAnatomy, normal: DVec3, along: DVec3) -> DMat3 {
    let h = DMat3::from_cols(
        anatomy.finger_direction,
        anatomy.palm_normal,
        anatomy.finger_direction.cross(anatomy.palm_normal),
    );
    let w = DMat3::from_cols(along, -normal, along.cross(-normal));
    w * h.transpose()
}

/// A unit tangent of `n` at angle `roll`.
fn tangent(n: DVec3, roll: f64) -> DVec3 {
    let a = if n.x.abs() < 0.9 { DVec3::X } else { DVec3::Y };
    let t1 = n.cross(a).normalize();
    let t2 = n.cross(t1);
    t1 * roll.cos() + t2 * roll.sin()
}

fn attempt(
    object: &GraspObject,
    model: &HandModel,
    anatomy: &HandAnatomy,
    family: GraspFamily,
    config: &GraspConfig,
    rng: &mut impl Rng,
) -> Result<Attempt> {
    let i = rng.random_range(0..object.approaches.points.len());
    let p = object.approaches.points[i].as_dvec3();
    let n = object.approaches.normals[i].as_dvec3().normalize();
    let roll = rng.random_range(0.0..std::f64::consts::TAU);
    let open = open_pose(anatomy, family, rng);
    let r = palm_facing(anatomy, n, tangent(n, roll));
    let root = anatomy.joints[0];
    let c = anatomy.palm_centre;
    let betas = anatomy.betas.clone();
    let params_at = |h: f64, pose: &AnatomicalPose| HandParams {
        global_orient: rotation_vector(r),
        articulation: Articulation::AxisAngle(anatomy.axis_angle(pose)),
        mean: toch_mano::PoseMean::Flat,
        betas: betas.clone(),
        transl: p + n * h - root - r * (c - root),
    };
    // Start well clear of the object, then slide along −n until the first vertex touches:
    // for a rigid translation the contact distance is exactly the shortest ray hit.
    let h0 = object.extent() + 0.3;
    let start = model.forward(&params_at(h0, &open))?;
    let dir = (-n).as_vec3();
    let mut travel = f64::INFINITY;
    let mut travel_palm = f64::INFINITY;
    let mut is_palm = vec![false; start.vertices.len()];
    for &v in &anatomy.segments[0] {
        is_palm[v as usize] = true;
    }
    for (i, v) in start.vertices.iter().enumerate() {
        if object.signed_distance_near(*v, 0.0) <= 0.0 {
            return Ok(Attempt::Missed);
        }
        if let Some(hit) = object.bvh.ray_cast(v.as_vec3(), dir, (2.0 * h0) as f32) {
            travel = travel.min(hit.distance as f64);
            if is_palm[i] {
                travel_palm = travel_palm.min(hit.distance as f64);
            }
        }
    }
    if !travel.is_finite() {
        return Ok(Attempt::Missed);
    }
    let back_off = match family {
        GraspFamily::Power => rng.random_range(0.0005..0.002),
        GraspFamily::Precision => rng.random_range(0.006..0.025),
    };
    let mut h = h0 - travel + back_off;
    // A power grasp puts the palm on the surface: slide until the palm touches, unless the
    // open fingers would then already be inside the object.
    if family == GraspFamily::Power && travel_palm.is_finite() && travel_palm > travel {
        let hp = h0 - travel_palm + back_off;
        let verts = model.forward(&params_at(hp, &open))?.vertices;
        let deepest = verts
            .iter()
            .map(|v| -object.signed_distance_near(*v, 0.001))
            .fold(f64::MIN, f64::max);
        if deepest <= 0.001 {
            h = hp;
        }
    }
    let closed = close_fingers(
        object,
        model,
        anatomy,
        config,
        &|pose| params_at(h, pose),
        &open,
    )?;
    let params = params_at(h, &closed);
    let verts = model.forward(&params)?.vertices;
    let (pen, digits, palm) = contacts(object, anatomy, &verts, config.contact_m);
    if pen > config.max_penetration_m {
        return Ok(Attempt::Penetrating);
    }
    let count = digits.iter().filter(|&&d| d).count();
    if count < config.min_digits || !digits[Digit::Thumb.index()] {
        return Ok(Attempt::FewContacts);
    }
    Ok(Attempt::Accepted(Box::new(Grasp {
        family,
        params,
        open,
        closed,
        approach_normal: n,
        digits_in_contact: digits,
        palm_contact: palm,
        max_penetration_m: pen,
    })))
}

/// Deepest penetration (metres, ≥ 0), digits in contact and palm contact of posed hand
/// vertices `verts` (object frame).
pub fn contacts(
    object: &GraspObject,
    anatomy: &HandAnatomy,
    verts: &[DVec3],
    contact_m: f64,
) -> (f64, [bool; 5], bool) {
    let sd: Vec<f64> = verts
        .iter()
        .map(|v| object.signed_distance_near(*v, contact_m))
        .collect();
    let pen = sd.iter().fold(0.0f64, |m, &d| m.max(-d));
    let touches = |vs: &[u32]| vs.iter().any(|&v| sd[v as usize] <= contact_m);
    let digits = Digit::ALL.map(|d| touches(&anatomy.digit_vertices(d)));
    (pen, digits, touches(&anatomy.segments[0]))
}

/// Closes the fingers from `open`: all joints of a digit flex together at fixed rates; a
/// segment that touches the surface stops itself and its proximal joints (the distal ones
/// go on), and a step that would push a digit deeper than 1 mm is bisected and then ends
/// that digit, as in GraspIt's auto-grasp.
fn close_fingers(
    object: &GraspObject,
    model: &HandModel,
    anatomy: &HandAnatomy,
    config: &GraspConfig,
    params_at: &dyn Fn(&AnatomicalPose) -> HandParams,
    open: &AnatomicalPose,
) -> Result<AnatomicalPose> {
    const TOUCH_M: f64 = 0.001;
    const STEP_PENETRATION_M: f64 = 0.001;
    let limits = joint_limits();
    let digit_vertices: Vec<Vec<u32>> = Digit::ALL
        .iter()
        .map(|&d| anatomy.digit_vertices(d))
        .collect();
    let rate = |d: Digit, k: usize| match (d, k) {
        (Digit::Thumb, 0) => 0.7,
        (_, 1) => 1.1,
        (_, 2) => 0.8,
        _ => 1.0,
    };
    let mut pose = *open;
    let mut active = [[true; 3]; 5];
    let max_steps = (std::f64::consts::PI / config.step_rad).ceil() as usize * 2;
    for _ in 0..max_steps {
        if active.iter().all(|a| a.iter().all(|&x| !x)) {
            break;
        }
        let prev = pose;
        let step_pose =
            |frac: f64, which: &[bool; 5], base: &AnatomicalPose, act: &[[bool; 3]; 5]| {
                let mut q = *base;
                for d in Digit::ALL {
                    if !which[d.index()] {
                        continue;
                    }
                    for (k, j) in d.joints().iter().enumerate() {
                        if act[d.index()][k] {
                            let jk = j - 1;
                            q.flex[jk] = limits[jk]
                                .flex
                                .clamp(q.flex[jk] + frac * rate(d, k) * config.step_rad);
                        }
                    }
                }
                q
            };
        let moving = Digit::ALL.map(|d| active[d.index()].iter().any(|&a| a));
        pose = step_pose(1.0, &moving, &prev, &active);
        let mut verts = model.forward(&params_at(&pose))?.vertices;
        let depth = |verts: &[DVec3], d: usize| {
            digit_vertices[d]
                .iter()
                .map(|&v| -object.signed_distance_near(verts[v as usize], TOUCH_M))
                .fold(f64::MIN, f64::max)
        };
        // Bisect the step of digits that went too deep, then stop them.
        let mut over =
            Digit::ALL.map(|d| moving[d.index()] && depth(&verts, d.index()) > STEP_PENETRATION_M);
        if over.iter().any(|&o| o) {
            let mut frac = 1.0;
            let mut best = prev;
            for d in Digit::ALL {
                if !over[d.index()] {
                    let js = d.joints();
                    for j in js {
                        best.flex[j - 1] = pose.flex[j - 1];
                    }
                }
            }
            for _ in 0..3 {
                frac *= 0.5;
                let trial = step_pose(frac, &over, &best, &active);
                let tv = model.forward(&params_at(&trial))?.vertices;
                for d in Digit::ALL {
                    if over[d.index()] && depth(&tv, d.index()) <= STEP_PENETRATION_M {
                        for j in d.joints() {
                            best.flex[j - 1] = trial.flex[j - 1];
                        }
                    }
                }
            }
            for d in Digit::ALL {
                if over[d.index()] {
                    active[d.index()] = [false; 3];
                    over[d.index()] = false;
                }
            }
            pose = best;
            verts = model.forward(&params_at(&pose))?.vertices;
        }
        for d in Digit::ALL {
            let di = d.index();
            for (k, &j) in d.joints().iter().enumerate() {
                if limits[j - 1].flex.max <= pose.flex[j - 1] {
                    active[di][k] = false;
                }
                let touching = anatomy.segments[j]
                    .iter()
                    .any(|&v| object.signed_distance_near(verts[v as usize], TOUCH_M) <= TOUCH_M);
                if touching {
                    for a in active[di].iter_mut().take(k + 1) {
                        *a = false;
                    }
                }
            }
        }
    }
    Ok(pose)
}
