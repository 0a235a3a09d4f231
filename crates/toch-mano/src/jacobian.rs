//! Analytic derivatives of the forward pass, in closed form.
//!
//! Notation (per frame): `G_j = (R_j^w, c_j)` the world rotation and position of joint j,
//! `q_ij = R_j^w (v̂_i − J_j) + c_j` joint j's image of the blended rest vertex `v̂_i`,
//! `M_i = Σ_j w_ij R_j^w`. A change `δ` of joint k's axis-angle turns every joint below k
//! about `c_k` with world angular velocity `ω = R_parent(k)^w J_l(θ_k) δ`, so
//!
//! - `∂v_i/∂θ_k = Σ_{j ∈ subtree(k)} w_ij [ω] × (q_ij − c_k) + M_i ∂(posedirs·p)/∂θ_k`,
//! - `∂v_i/∂β_b = M_i S_ib + Σ_j w_ij (∂c_j/∂β_b − R_j^w ∂J_j/∂β_b)`,
//! - `∂v_i/∂t = I`,
//!
//! and the same for joints (`∂c_j/∂θ_k = [ω] × (c_j − c_k)`). [`LbsState::jtr`] contracts
//! these with residuals without forming the Jacobian: O(V · weights + J²) work.

use glam::{DMat3, DVec3};

use crate::lbs::LbsState;
use crate::model::HandModel;
use crate::rotation::{left_jacobian, skew};

/// A gradient (or a Jacobian column set) over one frame's parameters.
#[derive(Debug, Clone, PartialEq)]
pub struct ParamGradient {
    /// With respect to the root axis-angle.
    pub global_orient: DVec3,
    /// With respect to the translation.
    pub transl: DVec3,
    /// With respect to the articulation as given: 3(J − 1) axis-angle values, or the k
    /// PCA coefficients.
    pub pose: Vec<f64>,
    /// With respect to every shape coefficient (S values).
    pub betas: Vec<f64>,
}

impl ParamGradient {
    /// Flattened as `[global_orient(3), transl(3), pose, betas]`.
    pub fn to_vec(&self) -> Vec<f64> {
        let mut v = self.global_orient.to_array().to_vec();
        v.extend(self.transl.to_array());
        v.extend(&self.pose);
        v.extend(&self.betas);
        v
    }
}

/// Partial derivatives of one posed point: one 3-vector per parameter.
#[derive(Debug, Clone, PartialEq)]
pub struct PointJacobian {
    /// ∂p/∂global_orient, one column per component.
    pub global_orient: [DVec3; 3],
    /// ∂p/∂pose, one column per articulation parameter (axis-angle or PCA).
    pub pose: Vec<DVec3>,
    /// ∂p/∂betas, one column per shape coefficient.
    pub betas: Vec<DVec3>,
    // ∂p/∂transl is the identity.
}

impl LbsState {
    /// Derivatives of the world joint positions with respect to the betas: `J × S`.
    fn joint_beta_derivatives(&self, model: &HandModel) -> Vec<Vec<DVec3>> {
        let (nj, s) = (model.num_joints(), model.num_betas());
        let sj = |j: usize, b: usize| {
            let base = j * 3 * s;
            DVec3::new(
                model.shapedirs_joints[base + b],
                model.shapedirs_joints[base + s + b],
                model.shapedirs_joints[base + 2 * s + b],
            )
        };
        let mut d: Vec<Vec<DVec3>> = Vec::with_capacity(nj);
        for j in 0..nj {
            let row = (0..s)
                .map(|b| match model.p.parents[j] {
                    -1 => sj(j, b),
                    p => {
                        let p = p as usize;
                        d[p][b] + self.g_rot[p] * (sj(j, b) - sj(p, b))
                    }
                })
                .collect();
            d.push(row);
        }
        d
    }

    /// World rotation of joint k's parent (identity for the root).
    fn parent_rot(&self, model: &HandModel, k: usize) -> DMat3 {
        match model.p.parents[k] {
            -1 => DMat3::IDENTITY,
            p => self.g_rot[p as usize],
        }
    }

    /// `Jᵀ r`: the gradient of `Σ_i r_i · v_i + Σ_j ρ_j · joint_j` with respect to every
    /// parameter, for vertex residuals `r` (V values; zeros allowed) and optional joint
    /// residuals `ρ` (J values).
    pub fn jtr(
        &self,
        model: &HandModel,
        vertex_residuals: &[DVec3],
        joint_residuals: Option<&[DVec3]>,
    ) -> ParamGradient {
        let (nj, s, nv) = (model.num_joints(), model.num_betas(), model.num_vertices());
        assert_eq!(vertex_residuals.len(), nv, "one residual per vertex");
        let mut h = vec![DVec3::ZERO; nj]; // Σ w q × r
        let mut m_vert = vec![DVec3::ZERO; nj]; // Σ w r (vertices)
        let mut m_all = vec![DVec3::ZERO; nj]; // Σ w r (vertices and joints)
        let np = 9 * (nj - 1);
        let mut b_pose = vec![0.0; if model.has_posedirs { np } else { 0 }]; // posedirsᵀ s
        let mut g_beta = vec![0.0; s]; // shapedirsᵀ s
        let mut total = DVec3::ZERO;
        // One pass over the vertices with a residual: s_i = M_iᵀ r_i is what the blend
        // shapes see, M_i = Σ_j w_ij R_j^w the blended skinning rotation.
        for (i, r) in vertex_residuals.iter().enumerate() {
            if *r == DVec3::ZERO {
                continue;
            }
            total += *r;
            let vp = self.v_posed[i];
            let mut m = DMat3::ZERO;
            for &(k, w) in &model.skin[i] {
                let k = k as usize;
                let q = self.g_rot[k] * (vp - self.rest_joints[k]) + self.g_pos[k];
                h[k] += q.cross(*r) * w;
                m_vert[k] += *r * w;
                m += self.g_rot[k] * w;
            }
            let si = m.transpose() * *r;
            if model.has_posedirs {
                // The vertex's three rows at once: one pass over `b_pose`, not three.
                let rows = &model.p.posedirs[i * 3 * np..(i + 1) * 3 * np];
                let (r0, rest) = rows.split_at(np);
                let (r1, r2) = rest.split_at(np);
                for (((bp, a), b), c) in b_pose.iter_mut().zip(r0).zip(r1).zip(r2) {
                    *bp += si.x * a + si.y * b + si.z * c;
                }
            }
            let rows = &model.p.shapedirs[i * 3 * s..(i + 1) * 3 * s];
            for (b, g) in g_beta.iter_mut().enumerate() {
                *g += si.x * rows[b] + si.y * rows[s + b] + si.z * rows[2 * s + b];
            }
        }
        m_all.copy_from_slice(&m_vert);
        if let Some(rj) = joint_residuals {
            assert_eq!(rj.len(), nj, "one residual per joint");
            for (j, r) in rj.iter().enumerate() {
                total += *r;
                h[j] += self.g_pos[j].cross(*r);
                m_all[j] += *r;
            }
        }
        // Sums over each subtree (parents precede children).
        let (mut hs, mut ms) = (h, m_all.clone());
        for j in (1..nj).rev() {
            let p = model.p.parents[j] as usize;
            let (hj, mj) = (hs[j], ms[j]);
            hs[p] += hj;
            ms[p] += mj;
        }
        // Rotation part: g_θk = J_lᵀ R_parentᵀ (H_k − c_k × M_k).
        let mut g_theta: Vec<DVec3> = (0..nj)
            .map(|k| {
                let hk = hs[k] - self.g_pos[k].cross(ms[k]);
                left_jacobian(self.theta[k]).transpose()
                    * (self.parent_rot(model, k).transpose() * hk)
            })
            .collect();
        // Pose blend shapes: B = posedirsᵀ s, then through ∂(R_k − I)/∂θ_k = [u_a]× R_k.
        if model.has_posedirs {
            let b = &b_pose;
            for (k, gk) in g_theta.iter_mut().enumerate().skip(1) {
                let jl = left_jacobian(self.theta[k]);
                for a in 0..3 {
                    let dr = skew(jl.col(a)) * self.rot[k];
                    let rows = dr.transpose().to_cols_array(); // row-major dR
                    gk[a] += (0..9).map(|e| b[9 * (k - 1) + e] * rows[e]).sum::<f64>();
                }
            }
        }
        // Betas: the blend-shape part is in g_beta already; the joints' part here.
        let dj = self.joint_beta_derivatives(model);
        for (bi, g) in g_beta.iter_mut().enumerate() {
            let mut acc = 0.0;
            for j in 0..nj {
                let base = j * 3 * s + bi;
                let sj = DVec3::new(
                    model.shapedirs_joints[base],
                    model.shapedirs_joints[base + s],
                    model.shapedirs_joints[base + 2 * s],
                );
                acc += (dj[j][bi] - self.g_rot[j] * sj).dot(m_vert[j]);
                if let Some(rj) = joint_residuals {
                    acc += dj[j][bi].dot(rj[j]);
                }
            }
            *g += acc;
        }
        let pose_aa: Vec<f64> = g_theta[1..].iter().flat_map(|g| g.to_array()).collect();
        ParamGradient {
            global_orient: g_theta[0],
            transl: total,
            pose: self.pose_gradient(model, &pose_aa),
            betas: g_beta,
        }
    }

    /// Maps an axis-angle articulation gradient to the parameters as given (PCA: `C g`).
    fn pose_gradient(&self, model: &HandModel, g_aa: &[f64]) -> Vec<f64> {
        match self.pca_len {
            None => g_aa.to_vec(),
            Some(k) => {
                let n = model.articulated_len();
                (0..k)
                    .map(|c| {
                        model.p.pca_components[c * n..(c + 1) * n]
                            .iter()
                            .zip(g_aa)
                            .map(|(a, b)| a * b)
                            .sum()
                    })
                    .collect()
            }
        }
    }

    /// The full Jacobian of vertex `i`, in closed form.
    pub fn vertex_jacobian(&self, model: &HandModel, i: usize) -> PointJacobian {
        let nj = model.num_joints();
        let vp = self.v_posed[i];
        // acc_k = Σ_{j ∈ subtree(k)} w_ij (q_ij − c_k)
        let mut acc = vec![DVec3::ZERO; nj];
        let mut wsum = vec![0.0; nj];
        for &(j, w) in &model.skin[i] {
            let j = j as usize;
            let q = self.g_rot[j] * (vp - self.rest_joints[j]) + self.g_pos[j];
            let mut k = j as i32;
            while k >= 0 {
                acc[k as usize] += q * w;
                wsum[k as usize] += w;
                k = model.p.parents[k as usize];
            }
        }
        let np = 9 * (nj - 1);
        // The blended skinning rotation M_i = Σ_j w_ij R_j^w.
        let m_i: DMat3 = model.skin[i]
            .iter()
            .map(|&(j, w)| self.g_rot[j as usize] * w)
            .fold(DMat3::ZERO, |a, b| a + b);
        let mut cols: Vec<DVec3> = Vec::with_capacity(3 * nj);
        for k in 0..nj {
            let arm = acc[k] - self.g_pos[k] * wsum[k];
            let wr = self.parent_rot(model, k) * left_jacobian(self.theta[k]);
            let jl = left_jacobian(self.theta[k]);
            for a in 0..3 {
                let mut col = wr.col(a).cross(arm);
                if k > 0 && model.has_posedirs {
                    let dr = (skew(jl.col(a)) * self.rot[k]).transpose().to_cols_array();
                    let mut d = DVec3::ZERO;
                    for c in 0..3 {
                        let row = &model.p.posedirs[(i * 3 + c) * np..(i * 3 + c + 1) * np];
                        d[c] = (0..9).map(|e| row[9 * (k - 1) + e] * dr[e]).sum();
                    }
                    col += m_i * d;
                }
                cols.push(col);
            }
        }
        let s = model.num_betas();
        let dj = self.joint_beta_derivatives(model);
        let betas = (0..s)
            .map(|b| {
                let base = i * 3 * s + b;
                let sd = DVec3::new(
                    model.p.shapedirs[base],
                    model.p.shapedirs[base + s],
                    model.p.shapedirs[base + 2 * s],
                );
                let mut col = m_i * sd;
                for &(j, w) in &model.skin[i] {
                    let j = j as usize;
                    let jb = j * 3 * s + b;
                    let sj = DVec3::new(
                        model.shapedirs_joints[jb],
                        model.shapedirs_joints[jb + s],
                        model.shapedirs_joints[jb + 2 * s],
                    );
                    col += (dj[j][b] - self.g_rot[j] * sj) * w;
                }
                col
            })
            .collect();
        PointJacobian {
            global_orient: [cols[0], cols[1], cols[2]],
            pose: self.pose_columns(model, cols[3..].to_vec()),
            betas,
        }
    }

    /// The full Jacobian of model joint `j` (before the fingertips; without the
    /// translation, whose derivative is the identity): joint j turns with every strict
    /// ancestor, `∂c_j/∂θ_k = [ω_k] × (c_j − c_k)`, and moves with the shape through the
    /// joint regressor. Pose blend shapes do not move joints.
    pub fn joint_jacobian(&self, model: &HandModel, j: usize) -> PointJacobian {
        let nj = model.num_joints();
        let mut cols = vec![DVec3::ZERO; 3 * nj];
        let mut k = model.p.parents[j];
        while k >= 0 {
            let ku = k as usize;
            let wr = self.parent_rot(model, ku) * left_jacobian(self.theta[ku]);
            let arm = self.g_pos[j] - self.g_pos[ku];
            for a in 0..3 {
                cols[3 * ku + a] = wr.col(a).cross(arm);
            }
            k = model.p.parents[ku];
        }
        let betas = self.joint_beta_derivatives(model).swap_remove(j);
        PointJacobian {
            global_orient: [cols[0], cols[1], cols[2]],
            pose: self.pose_columns(model, cols[3..].to_vec()),
            betas,
        }
    }

    /// Maps axis-angle articulation columns to the parameters as given (PCA: `Cᵀ`-combined).
    fn pose_columns(&self, model: &HandModel, aa: Vec<DVec3>) -> Vec<DVec3> {
        match self.pca_len {
            None => aa,
            Some(k) => {
                let n = model.articulated_len();
                (0..k)
                    .map(|c| {
                        let row = &model.p.pca_components[c * n..(c + 1) * n];
                        row.iter().zip(&aa).map(|(w, col)| *col * *w).sum()
                    })
                    .collect()
            }
        }
    }
}
