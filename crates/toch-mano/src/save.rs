//! Writing a model as `.npz` in MANO's key names (plus this project's extra keys), the
//! format [`HandModel::load_npz`] reads back exactly.

use toch_formats::{Array, Npz};

use crate::model::HandModel;

impl HandModel {
    /// The model as an `.npz` archive: MANO keys (`J_regressor` dense, `posedirs` only if
    /// non-zero) and `side`, `name`, `fingertips`, `wrist_ring`.
    pub fn to_npz(&self) -> Npz {
        let p = &self.p;
        let (v, j, s) = (self.num_vertices(), self.num_joints(), self.num_betas());
        let n_art = self.articulated_len();
        let ok = "sizes are validated by HandModel::new";
        let mut z = Npz::new();
        let flat: Vec<f64> = p.v_template.iter().flat_map(|x| x.to_array()).collect();
        z.insert("v_template", Array::from_f64(&[v, 3], &flat).expect(ok));
        let f: Vec<i64> = p.faces.iter().flat_map(|t| t.map(|k| k as i64)).collect();
        z.insert("f", Array::from_i64(&[p.faces.len(), 3], &f).expect(ok));
        z.insert(
            "shapedirs",
            Array::from_f64(&[v, 3, s], &p.shapedirs).expect(ok),
        );
        if self.has_posedirs {
            z.insert(
                "posedirs",
                Array::from_f64(&[v, 3, 9 * (j - 1)], &p.posedirs).expect(ok),
            );
        }
        let mut reg = vec![0.0; j * v];
        for (jj, vv, w) in &p.j_regressor {
            reg[*jj as usize * v + *vv as usize] += w;
        }
        z.insert("J_regressor", Array::from_f64(&[j, v], &reg).expect(ok));
        let joints: Vec<f64> = self
            .joints_template
            .iter()
            .flat_map(|x| x.to_array())
            .collect();
        z.insert("J", Array::from_f64(&[j, 3], &joints).expect(ok));
        z.insert("weights", Array::from_f64(&[v, j], &p.weights).expect(ok));
        let mut kin: Vec<i64> = p.parents.iter().map(|x| *x as i64).collect();
        kin.extend(0..j as i64);
        z.insert("kintree_table", Array::from_i64(&[2, j], &kin).expect(ok));
        let k = self.num_pca_components();
        if k > 0 {
            z.insert(
                "hands_components",
                Array::from_f64(&[k, n_art], &p.pca_components).expect(ok),
            );
        }
        z.insert(
            "hands_mean",
            Array::from_f64(&[n_art], &p.pca_mean).expect(ok),
        );
        let tips: Vec<i64> = p.fingertips.iter().map(|t| *t as i64).collect();
        z.insert("fingertips", Array::from_i64(&[5], &tips).expect(ok));
        if let Some(ring) = &p.wrist_ring {
            let r: Vec<i64> = ring.iter().map(|x| *x as i64).collect();
            z.insert("wrist_ring", Array::from_i64(&[r.len()], &r).expect(ok));
        }
        z.insert("side", Array::from_text(p.side.as_str()));
        z.insert("name", Array::from_text(&p.name));
        z
    }
}
