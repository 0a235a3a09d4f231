//! Where a posed vertex can be, bounded from the joints alone: a fitter whose terms act
//! only near an object can then pose just the vertices that may reach it.
//!
//! With convex skinning weights (non-negative, summing to one), a posed vertex is
//! `p = Σ_k w_k (J_k + G_k (v_posed − r_k))`, with `J_k` the posed joints, `G_k` their
//! world rotations and `r_k` the rest joints, and `v_posed = v_template + S·β + P·f`
//! (`S`, `P` the vertex's shape and pose blend-shape rows, `f` the pose feature
//! `(R_k − I)`). So `p` is within `‖S‖·‖β‖ + ‖P‖·‖f‖` of the template vertex skinned
//! without blend shapes, `c = Σ_k w_k (J_k + G_k (v_template − r_k))`, because a convex
//! blend of rotations does not lengthen a vector. `c` costs a few multiply-adds per
//! vertex; the blend shapes it skips are most of a pass (the pose blend shapes alone are
//! 405 per vertex for MANO).

use glam::DVec3;

use crate::lbs::{HandParams, LbsState};
use crate::model::HandModel;

/// Per-vertex constants of the bound (see the module documentation), from
/// [`HandModel::vertex_reach`].
#[derive(Debug, Clone)]
pub struct VertexReach {
    /// ‖S_i‖_F, the vertex's 3 × S shape blend-shape rows.
    shape_norm: Vec<f64>,
    /// ‖P_i‖_F, its 3 × 9(J − 1) pose blend-shape rows (0 without pose blend shapes).
    pose_norm: Vec<f64>,
    /// Whether every vertex's skinning weights are non-negative and sum to one (to
    /// 1e-9): the bound needs it, and without it every vertex is kept.
    convex: bool,
}

impl HandModel {
    /// The constants of [`VertexReach::may_enter`] for this model (one pass over its
    /// blend shapes).
    pub fn vertex_reach(&self) -> VertexReach {
        let (v, s) = (self.num_vertices(), self.num_betas());
        let np = 9 * (self.num_joints() - 1);
        let frobenius = |rows: &[f64]| rows.iter().map(|a| a * a).sum::<f64>().sqrt();
        let shape_norm = (0..v)
            .map(|i| frobenius(&self.p.shapedirs[i * 3 * s..(i + 1) * 3 * s]))
            .collect();
        let pose_norm = (0..v)
            .map(|i| {
                if self.has_posedirs {
                    frobenius(&self.p.posedirs[i * 3 * np..(i + 1) * 3 * np])
                } else {
                    0.0
                }
            })
            .collect();
        let convex = self.skin.iter().all(|ws| {
            ws.iter().all(|(_, w)| *w >= 0.0)
                && (ws.iter().map(|(_, w)| w).sum::<f64>() - 1.0).abs() <= 1e-9
        });
        VertexReach {
            shape_norm,
            pose_norm,
            convex,
        }
    }
}

impl VertexReach {
    /// The vertices that, posed with `params`, may lie in the axis-aligned box
    /// `lo..=hi` (the output's frame, metres), ascending: a superset of those that do.
    /// `state` is any pass with `params` (the joints suffice:
    /// [`HandModel::forward_state_subset`] with no vertices). Every vertex is returned
    /// when the model's skinning weights are not convex.
    pub fn may_enter(
        &self,
        model: &HandModel,
        params: &HandParams,
        state: &LbsState,
        lo: DVec3,
        hi: DVec3,
    ) -> Vec<u32> {
        let v = model.num_vertices();
        if !self.convex {
            return (0..v as u32).collect();
        }
        let s = model.num_betas();
        let beta_norm = (0..s)
            .map(|k| params.betas.get(k).copied().unwrap_or(0.0).powi(2))
            .sum::<f64>()
            .sqrt();
        // ‖f‖: the pose feature is (R_k − I) of every non-root joint.
        let feature_norm = state
            .rot
            .iter()
            .skip(1)
            .map(|r| {
                let d = *r - glam::DMat3::IDENTITY;
                d.x_axis.length_squared() + d.y_axis.length_squared() + d.z_axis.length_squared()
            })
            .sum::<f64>()
            .sqrt();
        let joints = &state.output.joints;
        (0..v)
            .filter(|&i| {
                let vt = model.p.v_template[i];
                let mut centre = DVec3::ZERO;
                for &(k, w) in &model.skin[i] {
                    let k = k as usize;
                    centre += (joints[k] + state.g_rot[k] * (vt - state.rest_joints[k])) * w;
                }
                let radius = self.shape_norm[i] * beta_norm + self.pose_norm[i] * feature_norm;
                // Distance from the centre to the box (0 inside it).
                let gap = (lo - centre).max(centre - hi).max(DVec3::ZERO);
                gap.length() <= radius
            })
            .map(|i| i as u32)
            .collect()
    }
}
