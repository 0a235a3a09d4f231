//! A correspondence between the canonical templates of two hand models, so that fields
//! computed with one model can be read in the canonical space of another (a checkpoint
//! trained on the built-in hand, refined with MANO).
//!
//! How a template point moves from model A to model B:
//! 1. **Skeleton alignment.** Both rest skeletons share MANO's kinematic tree. Each joint
//!    gets a map from A's rest frame to B's: the wrist by a least-squares similarity of
//!    itself and its children; every other joint by the rotation taking its bone (to its
//!    child, or to its finger's tip vertex for a distal joint) onto B's, a stretch along
//!    the bone by the ratio of the bone lengths, and the hand's overall size ratio across
//!    it. A vertex moves by the blend of its joints' maps with its skinning weights (as
//!    LBS blends bone transforms).
//! 2. **Projection.** The moved vertex is put on B's surface: the nearest surface point
//!    whose normal agrees with the vertex's moved normal (a ray along ∓ the normal when the
//!    nearest point faces the other way, as between two fingers), else the nearest point.
//!
//! A point on A's surface (a field's `y`) maps by its triangle's barycentric blend of the
//! three vertex images, projected onto B. Maps are built once per pair of models
//! (milliseconds) and hold no reference to the models.

use glam::{DMat3, DQuat, DVec3, Vec3};
use toch_mano::{HandModel, HandParams, Side};

use crate::canonical::{CanonicalSpace, CanonicalTemplate};
use crate::error::{FieldError, Result};
use crate::field::TochField;

/// Cosine above which a surface normal counts as agreeing with a moved vertex normal.
const NORMAL_AGREEMENT: f64 = 0.3;
/// How far (metres) the projection looks along the normal for an agreeing surface.
const PROJECTION_REACH_M: f32 = 0.02;

/// The map from one hand model's canonical template to another's.
#[derive(Debug, Clone)]
pub struct TemplateMap {
    from: CanonicalTemplate,
    to: CanonicalTemplate,
    from_model: String,
    to_model: String,
    /// The image of each (sealed) vertex of `from`, in `to`'s canonical coordinates.
    images: Vec<DVec3>,
}

impl TemplateMap {
    /// The map from `from`'s canonical template to `to`'s (both taken on the right side,
    /// as the canonical space is). Errors if the two kinematic trees differ.
    pub fn new(from: &HandModel, to: &HandModel) -> Result<TemplateMap> {
        let (a, b) = (right_side(from), right_side(to));
        if a.parents() != b.parents() {
            return Err(FieldError::Mismatch(format!(
                "hand models `{}` and `{}` have different kinematic trees ({} and {} joints); \
                 their canonical spaces cannot be mapped",
                from.name(),
                to.name(),
                a.num_joints(),
                b.num_joints()
            )));
        }
        let (ta, tb) = (CanonicalTemplate::new(&a)?, CanonicalTemplate::new(&b)?);
        let ra = a.forward(&HandParams::rest(&a))?;
        let rb = b.forward(&HandParams::rest(&b))?;
        let maps = joint_maps(&a, &ra.joints, &b, &rb.joints);

        // Vertices of A's sealed rest surface (metres) and their normals.
        let va: Vec<DVec3> = ta
            .vertices
            .iter()
            .map(|y| ta.space.from_canonical(*y))
            .collect();
        let na = vertex_normals(&va, &ta.faces);
        let images = va
            .iter()
            .zip(&na)
            .enumerate()
            .map(|(i, (p, n))| {
                // The seal's centre vertex (past the model's vertices) follows the wrist.
                let w = |j: usize| {
                    if i < a.num_vertices() {
                        a.weight(i, j)
                    } else {
                        f64::from(j == 0)
                    }
                };
                let (mut q, mut m) = (DVec3::ZERO, DVec3::ZERO);
                for (j, map) in maps.iter().enumerate() {
                    let wj = w(j);
                    if wj != 0.0 {
                        q += wj * map.apply(*p);
                        m += wj * (map.rotation * *n);
                    }
                }
                project_agreeing(&tb, tb.space.to_canonical(q), m.normalize_or_zero())
            })
            .collect();
        Ok(TemplateMap {
            from: ta,
            to: tb,
            from_model: from.name().to_string(),
            to_model: to.name().to_string(),
            images,
        })
    }

    /// The canonical space points are mapped from.
    pub fn from_space(&self) -> CanonicalSpace {
        self.from.space
    }

    /// The canonical space points are mapped to.
    pub fn to_space(&self) -> CanonicalSpace {
        self.to.space
    }

    /// The name of the model points are mapped to.
    pub fn to_model(&self) -> &str {
        &self.to_model
    }

    /// The name of the model points are mapped from.
    pub fn from_model(&self) -> &str {
        &self.from_model
    }

    /// The image on `to`'s canonical surface of each vertex of `from`'s sealed template.
    pub fn vertex_images(&self) -> &[DVec3] {
        &self.images
    }

    /// Maps a canonical point of `from` (on or near its template surface) to `to`'s
    /// canonical template surface.
    pub fn map(&self, y: Vec3) -> Vec3 {
        let Some((tri, bary)) = self.from.project(y) else {
            return y;
        };
        let f = self.from.faces[tri as usize];
        let q: DVec3 = (0..3)
            .map(|k| self.images[f[k] as usize] * bary[k] as f64)
            .sum();
        match self.to.project(q.as_vec3()) {
            Some((t, b)) => self.to.point(t, b).as_vec3(),
            None => q.as_vec3(),
        }
    }

    /// `field` with every correspondence's `y` mapped into `to`'s canonical space (c and d
    /// kept); errors if the field is not in `from`'s space.
    pub fn map_field(&self, field: &TochField) -> Result<TochField> {
        if !field.space.same_as(&self.from.space) {
            return Err(FieldError::Mismatch(format!(
                "the field (hand model `{}`) is not in the canonical space of `{}`, which \
                 this map starts from",
                field.model, self.from_model
            )));
        }
        let mut out = field.clone();
        for (c, y) in out.c.iter().zip(out.y.iter_mut()) {
            for (c, y) in c.iter().zip(y.iter_mut()) {
                if *c {
                    *y = self.map(*y);
                }
            }
        }
        out.space = self.to.space;
        out.model = self.to_model.clone();
        Ok(out)
    }
}

fn right_side(model: &HandModel) -> HandModel {
    if model.side() == Side::Left {
        model.mirrored()
    } else {
        model.clone()
    }
}

/// A similarity from A's rest frame to B's: `x ↦ b + R S (x − a)` with `S` a stretch
/// along `axis` (in A's frame) and a uniform scale across it.
#[derive(Debug, Clone, Copy)]
struct JointMap {
    a: DVec3,
    b: DVec3,
    rotation: DMat3,
    axis: DVec3,
    along: f64,
    across: f64,
}

impl JointMap {
    fn apply(&self, x: DVec3) -> DVec3 {
        let r = x - self.a;
        let t = r.dot(self.axis);
        let stretched = (r - t * self.axis) * self.across + t * self.along * self.axis;
        self.b + self.rotation * stretched
    }
}

/// One map per joint (see the module docs).
fn joint_maps(a: &HandModel, ja: &[DVec3], b: &HandModel, jb: &[DVec3]) -> Vec<JointMap> {
    let parents = a.parents();
    let children = |j: usize| -> Vec<usize> {
        (0..parents.len())
            .filter(|&c| parents[c] == j as i32)
            .collect()
    };
    // A bone's far end: its (first) child, or for a leaf the fingertip vertex nearest it.
    let tip = |m: &HandModel, js: &[DVec3], j: usize| -> DVec3 {
        match children(j).first() {
            Some(&c) => js[c],
            None => {
                let rest = &m.v_template();
                m.fingertips()
                    .iter()
                    .map(|&v| rest[v as usize])
                    .min_by(|p, q| p.distance(js[j]).total_cmp(&q.distance(js[j])))
                    .unwrap_or(js[j])
            }
        }
    };
    // Overall size ratio: the summed bone lengths.
    let length = |m: &HandModel, js: &[DVec3]| -> f64 {
        (0..js.len()).map(|j| tip(m, js, j).distance(js[j])).sum()
    };
    let size = length(b, jb) / length(a, ja).max(1e-12);
    (0..ja.len())
        .map(|j| {
            if parents[j] < 0 {
                let mut set = vec![j];
                set.extend(children(j));
                let (rotation, scale) = similarity(
                    &set.iter().map(|&k| ja[k] - ja[j]).collect::<Vec<_>>(),
                    &set.iter().map(|&k| jb[k] - jb[j]).collect::<Vec<_>>(),
                );
                JointMap {
                    a: ja[j],
                    b: jb[j],
                    rotation,
                    axis: DVec3::X,
                    along: scale,
                    across: scale,
                }
            } else {
                let (da, db) = (tip(a, ja, j) - ja[j], tip(b, jb, j) - jb[j]);
                let (la, lb) = (da.length(), db.length());
                let rotation = if la > 1e-9 && lb > 1e-9 {
                    DMat3::from_quat(DQuat::from_rotation_arc(da / la, db / lb))
                } else {
                    DMat3::IDENTITY
                };
                JointMap {
                    a: ja[j],
                    b: jb[j],
                    rotation,
                    axis: if la > 1e-9 { da / la } else { DVec3::X },
                    along: if la > 1e-9 { lb / la } else { size },
                    across: size,
                }
            }
        })
        .collect()
}

/// Rotation R and scale s of the similarity taking offsets `p` onto `q` (both from a
/// common joint): R by Kabsch, with the normals of consecutive offset pairs added so that
/// a nearly planar set (a palm's joints) still fixes the rotation; s the ratio of the
/// sets' RMS sizes.
fn similarity(p: &[DVec3], q: &[DVec3]) -> (DMat3, f64) {
    let with_normals = |v: &[DVec3]| -> Vec<DVec3> {
        let mut out = v.to_vec();
        for w in v.windows(2) {
            let n = w[0].cross(w[1]).normalize_or_zero() * w[0].length().max(w[1].length());
            out.push(n);
        }
        out
    };
    let rotation =
        toch_geom::kabsch_rotation(&with_normals(p), &with_normals(q)).unwrap_or(DMat3::IDENTITY);
    let size = |v: &[DVec3]| v.iter().map(|x| x.length_squared()).sum::<f64>();
    let scale = if size(p) > 1e-18 {
        (size(q) / size(p)).sqrt()
    } else {
        1.0
    };
    (rotation, scale)
}

/// Area-weighted vertex normals of a triangle list.
fn vertex_normals(v: &[DVec3], faces: &[[u32; 3]]) -> Vec<DVec3> {
    let mut n = vec![DVec3::ZERO; v.len()];
    for f in faces {
        let [a, b, c] = f.map(|k| v[k as usize]);
        let w = (b - a).cross(c - a);
        for k in f {
            n[*k as usize] += w;
        }
    }
    n.iter().map(|x| x.normalize_or_zero()).collect()
}

/// The point of `t` (canonical coordinates) for `q`: the nearest surface point if its
/// normal agrees with `n`, else the nearest agreeing hit along ∓n, else the nearest point.
fn project_agreeing(t: &CanonicalTemplate, q: DVec3, n: DVec3) -> DVec3 {
    let normal = |tri: u32| {
        let [a, b, c] = t.faces[tri as usize].map(|k| t.vertices[k as usize]);
        (b - a).cross(c - a).normalize_or_zero()
    };
    let Some((tri, bary)) = t.project(q.as_vec3()) else {
        return q;
    };
    let nearest = t.point(tri, bary);
    if n == DVec3::ZERO || normal(tri).dot(n) >= NORMAL_AGREEMENT {
        return nearest;
    }
    let reach = PROJECTION_REACH_M * t.space.scale as f32;
    let hits = [-n, n].into_iter().filter_map(|dir| {
        let hit = t.ray_cast(q.as_vec3(), dir.as_vec3(), reach)?;
        (normal(hit.triangle).dot(n) >= NORMAL_AGREEMENT)
            .then(|| (hit.distance, t.point(hit.triangle, hit.barycentric)))
    });
    hits.min_by(|a, b| a.0.total_cmp(&b.0))
        .map(|(_, p)| p)
        .unwrap_or(nearest)
}
