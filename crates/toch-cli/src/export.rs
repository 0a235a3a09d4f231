//! `toch-cli export`: an animated glTF (.glb) of hand and object, or PLY meshes per frame.
//!
//! glTF layout: the object is one mesh on a node animated by translation and rotation;
//! the hand is one mesh per frame (world coordinates) on its own node, shown only during
//! its frame by a STEP scale animation. Opens in Blender and three.js viewers.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use glam::{DQuat, Vec3};
use serde_json::{Value, json};
use toch_field::Sequence;
use toch_geom::{Mesh, io::write_mesh};
use toch_mano::{HandModel, LoadOptions};

use crate::common::{ObjectUse, load_object};

/// Arguments of `toch-cli export`.
#[derive(clap::Args)]
pub struct Args {
    /// Object mesh.
    #[arg(long)]
    pub object: PathBuf,
    /// Sequence (.npz).
    #[arg(long)]
    pub seq: PathBuf,
    /// Output: a .glb file, or a folder for --format ply.
    #[arg(long)]
    pub out: PathBuf,
    /// glb (animated glTF) or ply (hand_XXXX.ply and object_XXXX.ply per frame, world frame).
    #[arg(long, default_value = "glb", value_parser = ["glb", "ply"])]
    pub format: String,
    /// Hand model: `builtin` or a MANO file.
    #[arg(long, default_value = "builtin")]
    pub hand_model: String,
}

pub fn run(args: &Args) -> Result<()> {
    // The ply form writes a folder of files.
    if args.format == "glb" {
        crate::common::check_output(&args.out)?;
    }
    let seq = crate::common::read_sequence(&args.seq)?;
    let model = HandModel::from_spec(&args.hand_model, Some(seq.side), LoadOptions::default())?;
    let (_, object) = load_object(&args.object, ObjectUse::Display, Some(&seq))?;
    if args.format == "ply" {
        std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
        let hands = world_hands(&seq, &model)?;
        for (f, h) in hands.iter().enumerate() {
            let hand = model.sealed_mesh(h)?;
            write_mesh(args.out.join(format!("hand_{f:04}.ply")), &hand)?;
            let r = seq.object_rotation(f).as_mat3();
            let t = seq.obj_transl[f].as_vec3();
            let o = Mesh::new(
                object.vertices().iter().map(|v| r * *v + t).collect(),
                object.faces().to_vec(),
            )?;
            write_mesh(args.out.join(format!("object_{f:04}.ply")), &o)?;
        }
        return Ok(());
    }
    write_glb(&args.out, &object, &seq, &model)
}

fn world_hands(seq: &Sequence, model: &HandModel) -> Result<Vec<Vec<glam::DVec3>>> {
    Ok(match &seq.hand_verts {
        Some(v) => v.clone(),
        None => seq.hand_vertices_world(model)?,
    })
}

struct Bin {
    data: Vec<u8>,
    views: Vec<Value>,
    accessors: Vec<Value>,
}

impl Bin {
    fn push(&mut self, bytes: &[u8], target: Option<u32>) -> usize {
        while !self.data.len().is_multiple_of(4) {
            self.data.push(0);
        }
        let offset = self.data.len();
        self.data.extend_from_slice(bytes);
        let mut v = json!({ "buffer": 0, "byteOffset": offset, "byteLength": bytes.len() });
        if let Some(t) = target {
            v["target"] = json!(t);
        }
        self.views.push(v);
        self.views.len() - 1
    }

    fn floats(
        &mut self,
        values: &[f32],
        kind: &str,
        count: usize,
        target: Option<u32>,
        bounds: bool,
    ) -> usize {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = self.push(&bytes, target);
        let mut a =
            json!({ "bufferView": view, "componentType": 5126, "count": count, "type": kind });
        if bounds {
            let w = values.len() / count.max(1);
            let (mut lo, mut hi) = (vec![f32::INFINITY; w], vec![f32::NEG_INFINITY; w]);
            for c in values.chunks(w.max(1)) {
                for k in 0..w {
                    lo[k] = lo[k].min(c[k]);
                    hi[k] = hi[k].max(c[k]);
                }
            }
            a["min"] = json!(lo);
            a["max"] = json!(hi);
        }
        self.accessors.push(a);
        self.accessors.len() - 1
    }

    fn indices(&mut self, faces: &[[u32; 3]]) -> usize {
        let bytes: Vec<u8> = faces
            .iter()
            .flatten()
            .flat_map(|v| v.to_le_bytes())
            .collect();
        let view = self.push(&bytes, Some(34963));
        self.accessors.push(json!({ "bufferView": view, "componentType": 5125, "count": faces.len() * 3, "type": "SCALAR" }));
        self.accessors.len() - 1
    }
}

/// Writes the animated glTF binary.
pub fn write_glb(path: &Path, object: &Mesh, seq: &Sequence, model: &HandModel) -> Result<()> {
    let t = seq.len();
    if t == 0 {
        bail!("{}: the sequence has no frames", path.display());
    }
    let hands = world_hands(seq, model)?;
    let mut bin = Bin {
        data: Vec::new(),
        views: Vec::new(),
        accessors: Vec::new(),
    };
    let obj_pos: Vec<f32> = object
        .vertices()
        .iter()
        .flat_map(|v| v.to_array())
        .collect();
    let obj_acc = bin.floats(&obj_pos, "VEC3", object.num_vertices(), Some(34962), true);
    let obj_idx = bin.indices(object.faces());
    let hand_faces = model.sealed_mesh(&hands[0])?.faces().to_vec();
    let hand_idx = bin.indices(&hand_faces);
    let dt = 1.0 / seq.fps as f32;
    let times: Vec<f32> = (0..t).map(|f| f as f32 * dt).collect();
    let time_acc = bin.floats(&times, "SCALAR", t, None, true);
    let tr: Vec<f32> = seq
        .obj_transl
        .iter()
        .flat_map(|v| v.as_vec3().to_array())
        .collect();
    let tr_acc = bin.floats(&tr, "VEC3", t, None, false);
    let rot: Vec<f32> = (0..t)
        .flat_map(|f| {
            let q = DQuat::from_mat3(&seq.object_rotation(f)).normalize();
            [q.x as f32, q.y as f32, q.z as f32, q.w as f32]
        })
        .collect();
    let rot_acc = bin.floats(&rot, "VEC4", t, None, false);
    let mut meshes = vec![
        json!({ "name": "object", "primitives": [{ "attributes": { "POSITION": obj_acc }, "indices": obj_idx, "material": 0 }] }),
    ];
    let mut nodes = vec![json!({ "name": "object", "mesh": 0 })];
    let mut channels = vec![
        json!({ "sampler": 0, "target": { "node": 0, "path": "translation" } }),
        json!({ "sampler": 1, "target": { "node": 0, "path": "rotation" } }),
    ];
    let mut samplers = vec![
        json!({ "input": time_acc, "output": tr_acc, "interpolation": "LINEAR" }),
        json!({ "input": time_acc, "output": rot_acc, "interpolation": "LINEAR" }),
    ];
    for (f, h) in hands.iter().enumerate() {
        let mesh = model.sealed_mesh(h)?;
        let pos: Vec<f32> = mesh
            .vertices()
            .iter()
            .flat_map(|v: &Vec3| v.to_array())
            .collect();
        let acc = bin.floats(&pos, "VEC3", mesh.num_vertices(), Some(34962), true);
        meshes.push(json!({ "name": format!("hand_{f:04}"), "primitives": [{ "attributes": { "POSITION": acc }, "indices": hand_idx, "material": 1 }] }));
        let node = nodes.len();
        nodes.push(json!({ "name": format!("hand_{f:04}"), "mesh": meshes.len() - 1, "scale": if f == 0 { [1.0, 1.0, 1.0] } else { [0.0, 0.0, 0.0] } }));
        // Visible during [t_f, t_{f+1}) only.
        let (keys, vals): (Vec<f32>, Vec<f32>) = if f == 0 {
            (vec![0.0, dt], vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
        } else {
            (
                vec![0.0, f as f32 * dt, (f + 1) as f32 * dt],
                vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            )
        };
        let ka = bin.floats(&keys, "SCALAR", keys.len(), None, true);
        let va = bin.floats(&vals, "VEC3", keys.len(), None, false);
        samplers.push(json!({ "input": ka, "output": va, "interpolation": "STEP" }));
        channels.push(
            json!({ "sampler": samplers.len() - 1, "target": { "node": node, "path": "scale" } }),
        );
    }
    while !bin.data.len().is_multiple_of(4) {
        bin.data.push(0);
    }
    let doc = json!({
        "asset": { "version": "2.0", "generator": "toch-rs" },
        "scene": 0,
        "scenes": [{ "nodes": (0..nodes.len()).collect::<Vec<_>>() }],
        "nodes": nodes,
        "meshes": meshes,
        "materials": [
            { "name": "object", "pbrMetallicRoughness": { "baseColorFactor": [0.8, 0.7, 0.3, 1.0], "metallicFactor": 0.0 } },
            { "name": "hand", "pbrMetallicRoughness": { "baseColorFactor": [0.9, 0.6, 0.5, 1.0], "metallicFactor": 0.0 } }
        ],
        "animations": [{ "name": "sequence", "channels": channels, "samplers": samplers }],
        "buffers": [{ "byteLength": bin.data.len() }],
        "bufferViews": bin.views,
        "accessors": bin.accessors,
    });
    let mut text = serde_json::to_vec(&doc)?;
    while !text.len().is_multiple_of(4) {
        text.push(b' ');
    }
    let total = 12 + 8 + text.len() + 8 + bin.data.len();
    let mut out = Vec::with_capacity(total);
    out.extend_from_slice(b"glTF");
    out.extend_from_slice(&2u32.to_le_bytes());
    out.extend_from_slice(&(total as u32).to_le_bytes());
    out.extend_from_slice(&(text.len() as u32).to_le_bytes());
    out.extend_from_slice(b"JSON");
    out.extend_from_slice(&text);
    out.extend_from_slice(&(bin.data.len() as u32).to_le_bytes());
    out.extend_from_slice(b"BIN\0");
    out.extend_from_slice(&bin.data);
    toch_formats::write_atomic(path, &out)?;
    Ok(())
}
