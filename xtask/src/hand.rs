//! `cargo xtask import-hand`: the built-in hand, converted from the MIT-licensed WebXR
//! generic hand (npm `@webxr-input-profiles/assets@1.0.20`,
//! `dist/profiles/generic-hand/right.glb`) into the MANO model structure; the left model
//! is its exact mirror.
//!
//! What the conversion does (documented in `fixtures/hand/README.md`):
//! 1. vertices merged by exact position (1360 → 1159; the surface is then closed);
//! 2. the 25 WebXR joints mapped onto MANO's 16 (finger metacarpals fold into the wrist,
//!    the thumb metacarpal is thumb 1, tips fold into the distal joints), skin weights
//!    folded and renormalised;
//! 3. joint positions taken from the skin's bind pose; a sparse regressor per joint
//!    (affine, least-norm weights over its 16 nearest vertices) reproduces them exactly;
//! 4. fingertips: the vertex nearest each WebXR tip joint;
//! 5. ten orthogonal shape directions with anatomical meaning (see `SHAPE_NAMES`);
//! 6. no pose blend shapes; the identity as pose "PCA" basis and a zero mean.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail, ensure};
use glam::{DVec3, Mat4};
use toch_formats::{Array, Npz};
use toch_geom::{Mesh, MeshReport};

/// WebXR joint name → MANO joint (0 wrist; 1–3 index; 4–6 middle; 7–9 pinky; 10–12
/// ring; 13–15 thumb).
const JOINT_MAP: [(&str, usize); 25] = [
    ("wrist", 0),
    ("thumb-metacarpal", 13),
    ("thumb-phalanx-proximal", 14),
    ("thumb-phalanx-distal", 15),
    ("thumb-tip", 15),
    ("index-finger-metacarpal", 0),
    ("index-finger-phalanx-proximal", 1),
    ("index-finger-phalanx-intermediate", 2),
    ("index-finger-phalanx-distal", 3),
    ("index-finger-tip", 3),
    ("middle-finger-metacarpal", 0),
    ("middle-finger-phalanx-proximal", 4),
    ("middle-finger-phalanx-intermediate", 5),
    ("middle-finger-phalanx-distal", 6),
    ("middle-finger-tip", 6),
    ("ring-finger-metacarpal", 0),
    ("ring-finger-phalanx-proximal", 10),
    ("ring-finger-phalanx-intermediate", 11),
    ("ring-finger-phalanx-distal", 12),
    ("ring-finger-tip", 12),
    ("pinky-finger-metacarpal", 0),
    ("pinky-finger-phalanx-proximal", 7),
    ("pinky-finger-phalanx-intermediate", 8),
    ("pinky-finger-phalanx-distal", 9),
    ("pinky-finger-tip", 9),
];

/// The WebXR joint whose bind position is each MANO joint's position.
const JOINT_SOURCE: [&str; 16] = [
    "wrist",
    "index-finger-phalanx-proximal",
    "index-finger-phalanx-intermediate",
    "index-finger-phalanx-distal",
    "middle-finger-phalanx-proximal",
    "middle-finger-phalanx-intermediate",
    "middle-finger-phalanx-distal",
    "pinky-finger-phalanx-proximal",
    "pinky-finger-phalanx-intermediate",
    "pinky-finger-phalanx-distal",
    "ring-finger-phalanx-proximal",
    "ring-finger-phalanx-intermediate",
    "ring-finger-phalanx-distal",
    "thumb-metacarpal",
    "thumb-phalanx-proximal",
    "thumb-phalanx-distal",
];

const TIPS: [&str; 5] = [
    "thumb-tip",
    "index-finger-tip",
    "middle-finger-tip",
    "ring-finger-tip",
    "pinky-finger-tip",
];

pub const PARENTS: [i64; 16] = [-1, 0, 1, 2, 0, 4, 5, 0, 7, 8, 0, 10, 11, 0, 13, 14];

/// The shape directions, in order, and the relative change that β = 1 makes.
pub const SHAPE_NAMES: [(&str, f64); 10] = [
    ("overall size", 0.06),
    ("palm width", 0.05),
    ("palm length", 0.05),
    ("thumb length", 0.06),
    ("index finger length", 0.06),
    ("middle finger length", 0.06),
    ("ring finger length", 0.06),
    ("pinky length", 0.06),
    ("hand thickness (dorsal-palmar)", 0.08),
    ("finger girth", 0.08),
];

/// Finger chains (MANO joints) in the order thumb, index, middle, ring, pinky.
const FINGERS: [[usize; 3]; 5] = [[13, 14, 15], [1, 2, 3], [4, 5, 6], [10, 11, 12], [7, 8, 9]];

pub fn import(from: &Path, out: &Path) -> Result<()> {
    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let glb = find(from, "right.glb")?;
    let (mut npz, summary) = convert(&glb, "right")?;
    let right = toch_mano::HandModel::from_npz(&npz, "builtin_right", None, Default::default())?;
    // The left hand is the exact mirror of the right: one topology and vertex order for
    // both, as with MANO, so that TOCH's canonical (right-hand) space serves both sides.
    // (left.glb has another vertex order and is not used.)
    let mut left = right.mirrored().to_npz();
    left.insert(
        "name",
        Array::from_text("builtin-webxr-generic-hand-left-v1"),
    );
    for z in [&mut npz, &mut left] {
        z.insert("licence", Array::from_text(LICENCE));
    }
    for (side, z) in [("right", &npz), ("left", &left)] {
        let dst = out.join(format!("builtin_{side}.npz"));
        z.write(&dst)?;
        println!("{side}: {summary} -> {}", dst.display());
    }
    Ok(())
}

const LICENCE: &str = "Derived from the WebXR generic hand, @webxr-input-profiles/assets 1.0.20, MIT License, Copyright (c) 2019 Amazon";

fn find(dir: &Path, name: &str) -> Result<PathBuf> {
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).with_context(|| format!("cannot read {}", d.display()))? {
            let p = e?.path();
            if p.is_dir() {
                stack.push(p);
            } else if p.file_name().and_then(|n| n.to_str()) == Some(name)
                && p.parent()
                    .and_then(|q| q.file_name())
                    .and_then(|n| n.to_str())
                    == Some("generic-hand")
            {
                return Ok(p);
            }
        }
    }
    bail!("generic-hand/{name} not found under {}", dir.display())
}

fn convert(glb: &Path, side: &str) -> Result<(Npz, String)> {
    let bytes = std::fs::read(glb).with_context(|| format!("cannot read {}", glb.display()))?;
    let gltf =
        gltf::Gltf::from_slice(&bytes).with_context(|| format!("{}: not a glTF", glb.display()))?;
    let blob = gltf.blob.clone().context("the .glb has no binary chunk")?;
    let node = gltf
        .nodes()
        .find(|n| n.mesh().is_some() && n.skin().is_some())
        .context("no skinned mesh node")?;
    let (mesh, skin) = (node.mesh().unwrap(), node.skin().unwrap());
    let prim = mesh
        .primitives()
        .next()
        .context("mesh without primitives")?;
    let reader = prim.reader(|_| Some(&blob[..]));
    let positions: Vec<glam::Vec3> = reader
        .read_positions()
        .context("no POSITION")?
        .map(glam::Vec3::from)
        .collect();
    let joints: Vec<[u16; 4]> = reader
        .read_joints(0)
        .context("no JOINTS_0")?
        .into_u16()
        .collect();
    let weights: Vec<[f32; 4]> = reader
        .read_weights(0)
        .context("no WEIGHTS_0")?
        .into_f32()
        .collect();
    let indices: Vec<u32> = reader
        .read_indices()
        .context("no indices")?
        .into_u32()
        .collect();
    let skin_reader = skin.reader(|_| Some(&blob[..]));
    let ibms: Vec<Mat4> = skin_reader
        .read_inverse_bind_matrices()
        .context("no inverse bind matrices")?
        .map(|m| Mat4::from_cols_array_2d(&m))
        .collect();
    let names: Vec<String> = skin
        .joints()
        .map(|n| n.name().unwrap_or("").to_string())
        .collect();
    ensure!(
        names.len() == 25 && ibms.len() == 25,
        "expected a 25-joint WebXR skin"
    );
    // Bind-pose joint positions in the mesh's coordinates: the origin of each inverse IBM.
    let bind: Vec<DVec3> = ibms
        .iter()
        .map(|m| m.as_dmat4().inverse().w_axis.truncate())
        .collect();
    let pos_of = |name: &str| -> Result<DVec3> {
        let k = names
            .iter()
            .position(|n| n == name)
            .with_context(|| format!("no joint {name}"))?;
        Ok(bind[k])
    };
    let to_mano: Vec<usize> = names
        .iter()
        .map(|n| {
            JOINT_MAP
                .iter()
                .find(|(w, _)| w == n)
                .map(|(_, m)| *m)
                .with_context(|| format!("unknown WebXR joint {n:?}"))
        })
        .collect::<Result<_>>()?;

    // 1. Merge by exact position; keep first-occurrence order.
    let (new_index, src_of_new) = toch_geom::weld_compact(&positions);
    let mut faces: Vec<[u32; 3]> = indices
        .chunks_exact(3)
        .map(|t| {
            [
                new_index[t[0] as usize],
                new_index[t[1] as usize],
                new_index[t[2] as usize],
            ]
        })
        .collect();
    let verts: Vec<glam::Vec3> = src_of_new.iter().map(|&i| positions[i]).collect();
    let mut mesh = Mesh::new(verts.clone(), faces.clone())?;
    if mesh.signed_volume() < 0.0 {
        faces.iter_mut().for_each(|f| f.swap(1, 2));
        mesh = Mesh::new(verts, faces.clone())?;
    }
    let report = MeshReport::of(&mesh);
    ensure!(
        report.watertight && report.manifold && report.euler == 2,
        "{}: merged mesh is not a closed sphere-like surface: {report:?}",
        glb.display()
    );
    let v: Vec<DVec3> = mesh.vertices().iter().map(|p| p.as_dvec3()).collect();
    let nv = v.len();

    // 2. Skin weights folded onto 16 joints.
    let mut w16 = vec![0.0f64; nv * 16];
    for (ni, &src) in src_of_new.iter().enumerate() {
        for k in 0..4 {
            let w = weights[src][k] as f64;
            if w > 0.0 {
                w16[ni * 16 + to_mano[joints[src][k] as usize]] += w;
            }
        }
        let s: f64 = w16[ni * 16..(ni + 1) * 16].iter().sum();
        ensure!(s > 0.0, "vertex {ni} has no skin weight");
        w16[ni * 16..(ni + 1) * 16].iter_mut().for_each(|x| *x /= s);
    }

    // 3. Joints and an exact affine regressor.
    let jpos: Vec<DVec3> = JOINT_SOURCE
        .iter()
        .map(|n| pos_of(n))
        .collect::<Result<_>>()?;
    let mut jreg = vec![0.0f64; 16 * nv];
    for (j, target) in jpos.iter().enumerate() {
        let (idx, w) = affine_weights(&v, *target, 16)?;
        for (i, wi) in idx.iter().zip(w) {
            jreg[j * nv + i] = wi;
        }
    }

    // 4. Fingertips.
    let tips: Vec<i64> = TIPS
        .iter()
        .map(|t| {
            let p = pos_of(t)?;
            Ok((0..nv)
                .min_by(|a, b| (v[*a] - p).length().total_cmp(&(v[*b] - p).length()))
                .unwrap() as i64)
        })
        .collect::<Result<_>>()?;

    // 5. Shape directions.
    let shapedirs = shape_directions(&v, &jpos, &w16);

    let mut npz = Npz::new();
    let flat = |xs: &[DVec3]| xs.iter().flat_map(|p| p.to_array()).collect::<Vec<f64>>();
    npz.insert("v_template", Array::from_f64(&[nv, 3], &flat(&v))?);
    let f: Vec<i64> = faces.iter().flat_map(|t| t.map(|k| k as i64)).collect();
    npz.insert("f", Array::from_i64(&[faces.len(), 3], &f)?);
    npz.insert("shapedirs", Array::from_f64(&[nv, 3, 10], &shapedirs)?);
    npz.insert("J_regressor", Array::from_f64(&[16, nv], &jreg)?);
    npz.insert("J", Array::from_f64(&[16, 3], &flat(&jpos))?);
    npz.insert("weights", Array::from_f64(&[nv, 16], &w16)?);
    let mut kin: Vec<i64> = PARENTS.to_vec();
    kin.extend(0..16);
    npz.insert("kintree_table", Array::from_i64(&[2, 16], &kin)?);
    let mut eye = vec![0.0; 45 * 45];
    (0..45).for_each(|k| eye[k * 45 + k] = 1.0);
    npz.insert("hands_components", Array::from_f64(&[45, 45], &eye)?);
    npz.insert("hands_mean", Array::from_f64(&[45], &[0.0; 45])?);
    npz.insert("fingertips", Array::from_i64(&[5], &tips)?);
    npz.insert("side", Array::from_text(side));
    npz.insert(
        "name",
        Array::from_text(&format!("builtin-webxr-generic-hand-{side}-v1")),
    );
    let extent = mesh.aabb().extents();
    let summary = format!(
        "{nv} vertices, {} faces, watertight, {:.1} × {:.1} × {:.1} cm",
        faces.len(),
        extent.x * 100.0,
        extent.y * 100.0,
        extent.z * 100.0
    );
    Ok((npz, summary))
}

/// Least-norm weights over the `k` vertices nearest `target` with Σw = 1 and Σ w v = target.
fn affine_weights(v: &[DVec3], target: DVec3, k: usize) -> Result<(Vec<usize>, Vec<f64>)> {
    let mut idx: Vec<usize> = (0..v.len()).collect();
    idx.sort_by(|a, b| {
        (v[*a] - target)
            .length()
            .total_cmp(&(v[*b] - target).length())
    });
    idx.truncate(k);
    // A = [v_i − target; 1] (4 × k): solve (A Aᵀ) λ = e₄, w = Aᵀ λ. Centring on the target
    // keeps the system well conditioned.
    let cols: Vec<[f64; 4]> = idx
        .iter()
        .map(|i| {
            let d = v[*i] - target;
            [d.x, d.y, d.z, 1.0]
        })
        .collect();
    let mut m = [[0.0f64; 4]; 4];
    for c in &cols {
        for r in 0..4 {
            for s in 0..4 {
                m[r][s] += c[r] * c[s];
            }
        }
    }
    let lambda = solve4(m, [0.0, 0.0, 0.0, 1.0]).context("degenerate vertex neighbourhood")?;
    let w: Vec<f64> = cols
        .iter()
        .map(|c| (0..4).map(|r| c[r] * lambda[r]).sum())
        .collect();
    let rebuilt: DVec3 = idx.iter().zip(&w).map(|(i, wi)| v[*i] * *wi).sum();
    ensure!(
        (rebuilt - target).length() < 1e-12,
        "regressor does not reproduce its joint"
    );
    Ok((idx, w))
}

fn solve4(mut a: [[f64; 4]; 4], mut b: [f64; 4]) -> Option<[f64; 4]> {
    for c in 0..4 {
        let p = (c..4).max_by(|x, y| a[*x][c].abs().total_cmp(&a[*y][c].abs()))?;
        if a[p][c].abs() < 1e-300 {
            return None;
        }
        a.swap(c, p);
        b.swap(c, p);
        let pivot_row = a[c];
        for r in 0..4 {
            if r != c {
                let f = a[r][c] / pivot_row[c];
                for (x, p) in a[r].iter_mut().zip(pivot_row) {
                    *x -= f * p;
                }
                b[r] -= f * b[c];
            }
        }
    }
    Some([
        b[0] / a[0][0],
        b[1] / a[1][1],
        b[2] / a[2][2],
        b[3] / a[3][3],
    ])
}

/// The ten raw displacement fields (per unit relative change), orthogonalised in order by
/// Gram–Schmidt and scaled by each direction's σ. Returns V × 3 × 10, flattened.
fn shape_directions(v: &[DVec3], j: &[DVec3], w16: &[f64]) -> Vec<f64> {
    let nv = v.len();
    let wrist = j[0];
    // Palm frame: L towards the middle knuckle, W across the knuckles, N the palm normal.
    let l = (j[4] - wrist).normalize();
    let w = {
        let across = j[1] - j[7];
        (across - l * across.dot(l)).normalize()
    };
    let n = l.cross(w);
    let palm_len = (j[4] - wrist).dot(l);
    let membership =
        |i: usize, chain: &[usize; 3]| chain.iter().map(|k| w16[i * 16 + k]).sum::<f64>();
    let mut raw: Vec<Vec<DVec3>> = Vec::new();
    raw.push(v.iter().map(|p| *p - wrist).collect()); // overall size
    raw.push(v.iter().map(|p| w * (*p - wrist).dot(w)).collect()); // palm width
    raw.push(
        v.iter()
            .map(|p| l * (*p - wrist).dot(l).clamp(0.0, palm_len))
            .collect(),
    ); // palm length
    for chain in FINGERS {
        let base = j[chain[0]];
        let u = (j[chain[2]] - base).normalize();
        raw.push(
            (0..nv)
                .map(|i| u * ((v[i] - base).dot(u).max(0.0) * membership(i, &chain)))
                .collect(),
        );
    }
    raw.push(v.iter().map(|p| n * (*p - wrist).dot(n)).collect()); // thickness
    raw.push(
        (0..nv)
            .map(|i| {
                FINGERS
                    .iter()
                    .map(|chain| {
                        let base = j[chain[0]];
                        let u = (j[chain[2]] - base).normalize();
                        let d = v[i] - base;
                        (d - u * d.dot(u)) * membership(i, chain)
                    })
                    .sum()
            })
            .collect(),
    ); // finger girth
    // Gram–Schmidt (in order, so "overall size" stays pure).
    let dot = |a: &[DVec3], b: &[DVec3]| a.iter().zip(b).map(|(x, y)| x.dot(*y)).sum::<f64>();
    let mut ortho: Vec<Vec<DVec3>> = Vec::new();
    for r in raw {
        let mut e = r.clone();
        for q in &ortho {
            let c = dot(&e, q) / dot(q, q);
            e.iter_mut().zip(q).for_each(|(x, y)| *x -= *y * c);
        }
        ortho.push(e);
    }
    let mut out = vec![0.0; nv * 3 * 10];
    for (b, (e, (_, sigma))) in ortho.iter().zip(SHAPE_NAMES).enumerate() {
        for i in 0..nv {
            for c in 0..3 {
                out[(i * 3 + c) * 10 + b] = e[i][c] * sigma;
            }
        }
    }
    out
}
