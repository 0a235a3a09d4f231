//! `toch-cli mano`: evaluate a hand model on parameters from an `.npz`.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use toch_formats::{Array, Npz};
use toch_mano::glam_dvec3;
use toch_mano::{Articulation, HandModel, HandParams, LoadOptions, PoseMean, Side};

/// Arguments of `mano`.
#[derive(clap::Args)]
pub struct Args {
    /// Hand model: `builtin` (the open WebXR hand) or a MANO `.pkl` / `.npz` file
    /// (`--model` is an alias).
    #[arg(
        long = "hand-model",
        visible_alias = "model",
        default_value = "builtin"
    )]
    pub model: String,
    /// Which hand. A model of the other side is mirrored.
    #[arg(long, value_parser = ["right", "left"])]
    pub side: Option<String>,
    /// Whether the model's mean pose is added to `hand_pose` (`flat`: nothing added, as
    /// GRAB/TOCH/HO-3D use; `model`: smplx's `flat_hand_mean=False`).
    #[arg(long, value_parser = ["flat", "model"], default_value = "flat")]
    pub mean: String,
    /// Parameters: `global_orient` (B,3), `hand_pose` (B,3(J−1)) axis-angle, `betas`
    /// (B,S), `transl` (B,3); absent arrays are zeros.
    #[arg(long)]
    pub params: PathBuf,
    /// Output `.npz`: `vertices` (B,V,3), `joints` (B,J,3), `joints21` (B,J+5,3) f32 metres,
    /// and `faces` (F,3) int32.
    #[arg(long)]
    pub out: PathBuf,
}

pub fn run(args: &Args) -> Result<()> {
    crate::common::check_output(&args.out)?;
    let side = args.side.as_deref().and_then(Side::parse);
    let model = HandModel::from_spec(&args.model, side, LoadOptions::default())?;
    let mean = if args.mean == "model" {
        PoseMean::Model
    } else {
        PoseMean::Flat
    };
    let npz = Npz::read_members(
        &args.params,
        &[
            "global_orient",
            "hand_pose",
            "betas",
            "transl",
            "hand_global_orient",
            "hand_transl",
        ],
    )?;
    let p = args.params.display();
    // An interaction sequence shares `hand_pose` with this layout but keeps its
    // orientation, translation and shape under other names: posing it from `hand_pose`
    // alone would silently drop them.
    if npz.get("hand_global_orient").is_some() || npz.get("hand_transl").is_some() {
        bail!(
            "{p} is an interaction sequence (it has `hand_global_orient` / `hand_transl`), \
             not hand-model parameters (`global_orient`, `hand_pose`, `betas`, `transl`): \
             to get its posed hand use `toch-cli export --format ply` (meshes per frame), \
             or `refine`/`fit`, whose outputs hold `hand_verts` and `hand_joints`"
        );
    }
    let widths = [
        ("global_orient", 3),
        ("hand_pose", model.articulated_len()),
        ("betas", model.num_betas()),
        ("transl", 3),
    ];
    let mut batch: Option<usize> = None;
    let mut data = Vec::new();
    for (key, width) in widths {
        match npz.get(key) {
            None => data.push(None),
            Some(a) => {
                let v = a.to_f64().with_context(|| format!("{p}: `{key}`"))?;
                let (b, w) = match a.shape.as_slice() {
                    [w] => (1, *w),
                    [b, w] => (*b, *w),
                    s => bail!("{p}: `{key}` has shape {s:?}, expected (B, {width})"),
                };
                if key == "betas" && w > width {
                    bail!("{p}: `betas` has {w} columns, the model has {width}");
                } else if key != "betas" && w != width {
                    bail!("{p}: `{key}` has {w} columns, expected {width}");
                }
                if let Some(prev) = batch
                    && prev != b
                {
                    bail!("{p}: `{key}` has {b} frames, other arrays have {prev}");
                }
                if v.iter().any(|x| !x.is_finite()) {
                    bail!("{p}: `{key}` contains NaN or infinite values");
                }
                batch = Some(b);
                data.push(Some((v, w)));
            }
        }
    }
    let b = batch.with_context(|| {
        format!("{p}: none of global_orient, hand_pose, betas, transl is present")
    })?;
    let row = |k: usize, f: usize, width: usize| -> Vec<f64> {
        match &data[k] {
            Some((v, w)) => {
                let mut r = v[f * w..(f + 1) * w].to_vec();
                r.resize(width, 0.0);
                r
            }
            None => vec![0.0; width],
        }
    };
    let params: Vec<HandParams> = (0..b)
        .map(|f| HandParams {
            global_orient: glam_dvec3(&row(0, f, 3)),
            articulation: Articulation::AxisAngle(row(1, f, model.articulated_len())),
            mean,
            betas: row(2, f, model.num_betas()),
            transl: glam_dvec3(&row(3, f, 3)),
        })
        .collect();
    let outs = model.forward_batch(&params)?;
    let (nv, nj) = (model.num_vertices(), model.num_joints());
    let flat = |pts: &mut Vec<f32>, xs: &[toch_mano::glam::DVec3]| {
        pts.extend(xs.iter().flat_map(|p| p.as_vec3().to_array()));
    };
    let (mut verts, mut joints, mut j21) = (Vec::new(), Vec::new(), Vec::new());
    for o in &outs {
        flat(&mut verts, &o.vertices);
        flat(&mut joints, &o.joints);
        flat(&mut j21, &model.joints_with_tips(o));
    }
    let faces: Vec<i32> = model
        .faces()
        .iter()
        .flat_map(|f| f.map(|k| k as i32))
        .collect();
    let mut out = Npz::new();
    out.insert("vertices", Array::from_f32(&[b, nv, 3], &verts)?);
    out.insert("joints", Array::from_f32(&[b, nj, 3], &joints)?);
    out.insert("joints21", Array::from_f32(&[b, nj + 5, 3], &j21)?);
    out.insert("faces", Array::from_i32(&[model.faces().len(), 3], &faces)?);
    out.insert("model", Array::from_text(model.name()));
    out.write(&args.out)?;
    Ok(())
}
