//! The hand model: template, blend shapes, regressor, skinning weights, kinematic tree.

use glam::DVec3;

use crate::error::{ManoError, Result};

/// Which hand a model describes.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Side {
    /// A right hand.
    Right,
    /// A left hand.
    Left,
}

impl Side {
    /// `"right"` or `"left"`.
    pub fn as_str(&self) -> &'static str {
        match self {
            Side::Right => "right",
            Side::Left => "left",
        }
    }

    /// Parses `"right"`/`"left"` (also `"r"`/`"l"`, any case).
    pub fn parse(s: &str) -> Option<Side> {
        match s.trim().to_ascii_lowercase().as_str() {
            "right" | "r" | "rhand" => Some(Side::Right),
            "left" | "l" | "lhand" => Some(Side::Left),
            _ => None,
        }
    }

    /// The other side.
    pub fn opposite(&self) -> Side {
        match self {
            Side::Right => Side::Left,
            Side::Left => Side::Right,
        }
    }
}

/// Everything a [`HandModel`] is built from, in the MANO layout (row-major, f64).
///
/// `V` vertices, `J` joints, `S` shape components, `K` pose-PCA components.
#[derive(Debug, Clone, PartialEq)]
pub struct HandModelParts {
    /// Identifier stored with results and checkpoints (e.g. `"mano-v1.2-right"`).
    pub name: String,
    /// Which hand.
    pub side: Side,
    /// Mean-shape template, V × 3, metres.
    pub v_template: Vec<DVec3>,
    /// Triangles (V-indexed), outward-facing.
    pub faces: Vec<[u32; 3]>,
    /// Shape blend shapes, flattened V × 3 × S.
    pub shapedirs: Vec<f64>,
    /// Number of shape components S.
    pub num_betas: usize,
    /// Pose blend shapes, flattened V × 3 × 9(J − 1); may be all zero.
    pub posedirs: Vec<f64>,
    /// Joint regressor as (joint, vertex, weight) triplets.
    pub j_regressor: Vec<(u32, u32, f64)>,
    /// Skinning weights, flattened V × J.
    pub weights: Vec<f64>,
    /// Parent of each joint; −1 for the root (joint 0). Parents come before children.
    pub parents: Vec<i32>,
    /// Pose PCA basis, flattened K × 3(J − 1) (rows are components); may be empty.
    pub pca_components: Vec<f64>,
    /// Mean articulated pose, 3(J − 1) (axis-angle); zeros if the model has none.
    pub pca_mean: Vec<f64>,
    /// Fingertip vertices in the order thumb, index, middle, ring, pinky.
    pub fingertips: [u32; 5],
    /// Vertices of the open wrist boundary, in loop order, if the surface is open there.
    pub wrist_ring: Option<Vec<u32>>,
}

/// A MANO-structured hand model (MANO itself, or any model converted to its layout).
///
/// Invariants, checked by [`HandModel::new`]: consistent sizes; joint 0 is the only
/// root and every parent precedes its child; indices in range; all values finite.
/// Nothing assumes 778 vertices or 16 joints.
#[derive(Debug, Clone)]
pub struct HandModel {
    pub(crate) p: HandModelParts,
    /// Sparse joint regressor rows: for each joint, (vertex, weight).
    pub(crate) regressor_rows: Vec<Vec<(u32, f64)>>,
    /// Non-zero skinning weights per vertex: (joint, weight).
    pub(crate) skin: Vec<Vec<(u16, f64)>>,
    /// Regressor applied to the shape blend shapes: J × 3 × S.
    pub(crate) shapedirs_joints: Vec<f64>,
    /// Whether `posedirs` has any non-zero entry.
    pub(crate) has_posedirs: bool,
    /// Template joints, J_regressor · v_template.
    pub(crate) joints_template: Vec<DVec3>,
    /// Warnings found on load (e.g. skinning weights not summing to one).
    pub(crate) warnings: Vec<String>,
}

impl HandModel {
    /// Validates the parts and builds the model.
    pub fn new(p: HandModelParts) -> Result<HandModel> {
        let fail = |m: String| ManoError::InvalidModel {
            path: p.name.clone(),
            message: m,
        };
        let v = p.v_template.len();
        let j = p.parents.len();
        let s = p.num_betas;
        if v == 0 || j == 0 {
            return Err(fail("the model has no vertices or no joints".into()));
        }
        if j > u16::MAX as usize {
            return Err(fail(format!("{j} joints is too many")));
        }
        if p.faces.is_empty() {
            return Err(fail("the model has no faces".into()));
        }
        if let Some(f) = p.faces.iter().find(|f| f.iter().any(|k| *k as usize >= v)) {
            return Err(fail(format!("face {f:?} refers to a vertex ≥ {v}")));
        }
        let check_len = |what: &str, got: usize, want: usize| {
            if got == want {
                Ok(())
            } else {
                Err(fail(format!("{what} has {got} values, expected {want}")))
            }
        };
        check_len("shapedirs", p.shapedirs.len(), v * 3 * s)?;
        check_len("posedirs", p.posedirs.len(), v * 3 * 9 * (j - 1))?;
        check_len("weights", p.weights.len(), v * j)?;
        check_len("pca_mean", p.pca_mean.len(), 3 * (j - 1))?;
        if !p.pca_components.len().is_multiple_of((3 * (j - 1)).max(1)) {
            return Err(fail(format!(
                "pca_components has {} values, not a multiple of {}",
                p.pca_components.len(),
                3 * (j - 1)
            )));
        }
        if p.parents[0] != -1 {
            return Err(fail(format!(
                "joint 0 must be the root, its parent is {}",
                p.parents[0]
            )));
        }
        for (k, &par) in p.parents.iter().enumerate().skip(1) {
            if par < 0 || par as usize >= k {
                return Err(fail(format!(
                    "joint {k} has parent {par}: parents must precede their children"
                )));
            }
        }
        if p.fingertips.iter().any(|t| *t as usize >= v) {
            return Err(fail(format!(
                "fingertip ids {:?} out of range",
                p.fingertips
            )));
        }
        if let Some(ring) = &p.wrist_ring
            && (ring.len() < 3 || ring.iter().any(|k| *k as usize >= v))
        {
            return Err(fail(
                "the wrist ring must list at least 3 valid vertices".into(),
            ));
        }
        let finite = |name: &str, xs: &[f64]| {
            if xs.iter().all(|x| x.is_finite()) {
                Ok(())
            } else {
                Err(fail(format!("{name} contains NaN or infinite values")))
            }
        };
        if !p.v_template.iter().all(|x| x.is_finite()) {
            return Err(fail("v_template contains NaN or infinite values".into()));
        }
        finite("shapedirs", &p.shapedirs)?;
        finite("posedirs", &p.posedirs)?;
        finite("weights", &p.weights)?;
        finite("pca_components", &p.pca_components)?;
        finite("pca_mean", &p.pca_mean)?;

        let mut regressor_rows = vec![Vec::new(); j];
        for &(jj, vv, w) in &p.j_regressor {
            if jj as usize >= j || vv as usize >= v || !w.is_finite() {
                return Err(fail(format!("bad J_regressor entry ({jj}, {vv}, {w})")));
            }
            if w != 0.0 {
                regressor_rows[jj as usize].push((vv, w));
            }
        }
        let mut warnings = Vec::new();
        for (k, row) in regressor_rows.iter().enumerate() {
            let sum: f64 = row.iter().map(|(_, w)| w).sum();
            if row.is_empty() {
                return Err(fail(format!("joint {k} has an empty regressor row")));
            }
            if (sum - 1.0).abs() > 1e-4 {
                warnings.push(format!("J_regressor row {k} sums to {sum:.6}, not 1"));
            }
        }
        let mut skin = Vec::with_capacity(v);
        let mut bad_rows = 0;
        for i in 0..v {
            let row = &p.weights[i * j..(i + 1) * j];
            let sum: f64 = row.iter().sum();
            if (sum - 1.0).abs() > 1e-4 || row.iter().any(|w| *w < -1e-9) {
                bad_rows += 1;
            }
            skin.push(
                row.iter()
                    .enumerate()
                    .filter(|(_, w)| **w != 0.0)
                    .map(|(k, w)| (k as u16, *w))
                    .collect::<Vec<_>>(),
            );
        }
        if bad_rows > 0 {
            warnings.push(format!(
                "{bad_rows} skinning-weight rows do not sum to 1 (or have negative weights)"
            ));
        }
        let mut shapedirs_joints = vec![0.0; j * 3 * s];
        for (k, row) in regressor_rows.iter().enumerate() {
            for &(vv, w) in row {
                let src = &p.shapedirs[vv as usize * 3 * s..(vv as usize + 1) * 3 * s];
                let dst = &mut shapedirs_joints[k * 3 * s..(k + 1) * 3 * s];
                for (d, x) in dst.iter_mut().zip(src) {
                    *d += w * x;
                }
            }
        }
        let joints_template = regressor_rows
            .iter()
            .map(|row| {
                row.iter()
                    .map(|(vv, w)| p.v_template[*vv as usize] * *w)
                    .sum()
            })
            .collect();
        let has_posedirs = p.posedirs.iter().any(|x| *x != 0.0);
        Ok(HandModel {
            p,
            regressor_rows,
            skin,
            shapedirs_joints,
            has_posedirs,
            joints_template,
            warnings,
        })
    }

    /// The parts the model was built from.
    pub fn parts(&self) -> &HandModelParts {
        &self.p
    }

    /// Identifier (stored with results and checkpoints).
    pub fn name(&self) -> &str {
        &self.p.name
    }

    /// Which hand.
    pub fn side(&self) -> Side {
        self.p.side
    }

    /// Number of vertices V.
    pub fn num_vertices(&self) -> usize {
        self.p.v_template.len()
    }

    /// Number of joints J (16 for MANO).
    pub fn num_joints(&self) -> usize {
        self.p.parents.len()
    }

    /// Number of shape parameters S.
    pub fn num_betas(&self) -> usize {
        self.p.num_betas
    }

    /// Length of the articulated pose, 3(J − 1).
    pub fn articulated_len(&self) -> usize {
        3 * (self.num_joints() - 1)
    }

    /// Number of pose-PCA components K (0 if the model has no basis).
    pub fn num_pca_components(&self) -> usize {
        self.p.pca_components.len() / self.articulated_len().max(1)
    }

    /// Template vertices, metres.
    pub fn v_template(&self) -> &[DVec3] {
        &self.p.v_template
    }

    /// Template joints (J_regressor · v_template), metres.
    pub fn joints_template(&self) -> &[DVec3] {
        &self.joints_template
    }

    /// Triangles.
    pub fn faces(&self) -> &[[u32; 3]] {
        &self.p.faces
    }

    /// Parent of each joint (−1 for the root).
    pub fn parents(&self) -> &[i32] {
        &self.p.parents
    }

    /// Fingertip vertices: thumb, index, middle, ring, pinky.
    pub fn fingertips(&self) -> [u32; 5] {
        self.p.fingertips
    }

    /// The open wrist boundary loop, if any.
    pub fn wrist_ring(&self) -> Option<&[u32]> {
        self.p.wrist_ring.as_deref()
    }

    /// Problems found while loading that did not prevent use.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// Skinning weight of joint `j` on vertex `i`.
    pub fn weight(&self, i: usize, j: usize) -> f64 {
        self.p.weights[i * self.num_joints() + j]
    }
}
