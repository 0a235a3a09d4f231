//! Mirroring a model to the other side, and mirroring poses.
//!
//! The mirror is M = diag(−1, 1, 1). A mirrored model has template M·v, shape blend
//! shapes with x negated, pose blend shapes `posedirs[v, k, 9(j−1) + 3a + b]` multiplied
//! by s_k·s_a·s_b (s = (−1, 1, 1), since the mirrored rotation is M R M), reversed faces,
//! and the same weights and regressor. Axis-angle vectors are pseudovectors:
//! (x, y, z) ↦ (x, −y, −z); so are the PCA components and the mean pose.
//!
//! Poses map exactly: the mirrored model with `mirror_params(p)` produces the mirror image
//! of the original model with `p` (translation t ↦ M t; the root rotates about M·J₀).

use glam::DVec3;

use crate::lbs::{Articulation, HandParams};
use crate::model::{HandModel, HandModelParts};

const S: [f64; 3] = [-1.0, 1.0, 1.0];

/// Mirrors an axis-angle vector through the x = 0 plane.
pub fn mirror_axis_angle(v: DVec3) -> DVec3 {
    DVec3::new(v.x, -v.y, -v.z)
}

/// Mirrors a point through the x = 0 plane.
pub fn mirror_point(v: DVec3) -> DVec3 {
    DVec3::new(-v.x, v.y, v.z)
}

fn mirror_pose_vec(v: &[f64]) -> Vec<f64> {
    v.iter()
        .enumerate()
        .map(|(i, x)| if i % 3 == 0 { *x } else { -*x })
        .collect()
}

/// The parameters that pose the mirrored model into the mirror image of `p`.
/// PCA coefficients stay as they are (the mirrored model's components are mirrored).
pub fn mirror_params(p: &HandParams) -> HandParams {
    HandParams {
        global_orient: mirror_axis_angle(p.global_orient),
        articulation: match &p.articulation {
            Articulation::AxisAngle(a) => Articulation::AxisAngle(mirror_pose_vec(a)),
            Articulation::Pca(c) => Articulation::Pca(c.clone()),
        },
        mean: p.mean,
        betas: p.betas.clone(),
        transl: mirror_point(p.transl),
    }
}

impl HandModel {
    /// The same model for the other hand (see the module docs).
    pub fn mirrored(&self) -> HandModel {
        let p = &self.p;
        let (v, s, nj) = (self.num_vertices(), self.num_betas(), self.num_joints());
        let np = 9 * (nj - 1);
        let mut shapedirs = p.shapedirs.clone();
        let mut posedirs = p.posedirs.clone();
        for i in 0..v {
            for b in 0..s {
                shapedirs[i * 3 * s + b] *= -1.0;
            }
            for c in 0..3 {
                for q in 0..np {
                    let e = q % 9;
                    let (ra, rb) = (e / 3, e % 3);
                    posedirs[(i * 3 + c) * np + q] *= S[c] * S[ra] * S[rb];
                }
            }
        }
        let parts = HandModelParts {
            name: format!("{}-mirrored", p.name),
            side: p.side.opposite(),
            v_template: p.v_template.iter().map(|x| mirror_point(*x)).collect(),
            faces: p.faces.iter().map(|f| [f[0], f[2], f[1]]).collect(),
            shapedirs,
            num_betas: s,
            posedirs,
            j_regressor: p.j_regressor.clone(),
            weights: p.weights.clone(),
            parents: p.parents.clone(),
            pca_components: mirror_pose_vec(&p.pca_components),
            pca_mean: mirror_pose_vec(&p.pca_mean),
            fingertips: p.fingertips,
            wrist_ring: p.wrist_ring.clone(),
        };
        HandModel::new(parts).expect("mirroring keeps a valid model valid")
    }
}
