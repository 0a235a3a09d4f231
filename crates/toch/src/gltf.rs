//! Animated glTF binaries (.glb) of an object and hands: what `toch-cli export`, the demo
//! and the Python package write.
//!
//! glTF layout. The project's world is Z-up and glTF's is Y-up, so everything hangs under
//! one root node that turns Z-up into Y-up (−90° about x); positions keep their metres.
//! The object is one mesh (with vertex normals) on a node animated by translation and
//! rotation. Each hand is one skinned mesh: the model's rest hand for the sequence's
//! betas, its joints as a node hierarchy animated by rotation (and the root by
//! translation), skinned with the model's four largest weights per vertex — small files,
//! played by every glTF viewer. The skin is linear blend skinning without the hand model's
//! pose corrective blend shapes (exact for the built-in hand, which has none).
//! [`GlbOptions::hand_meshes`] writes instead one mesh per frame, switched by STEP scale channels: the
//! exact vertices (the sequence's `hand_verts` when it has them), at the cost of size.
//! Further sequences, each with its own colour, overlaid or side by side.

use std::path::Path;

use glam::{DQuat, DVec3, Vec3};
use serde_json::{Value, json};
use toch_field::Sequence;
use toch_geom::Mesh;
use toch_mano::{HandModel, HandParams};

use crate::{Result, TochError};

/// The hands of `seq` in the world frame: its `hand_verts` when it has them.
pub fn world_hands(seq: &Sequence, model: &HandModel) -> Result<Vec<Vec<glam::DVec3>>> {
    Ok(match &seq.hand_verts {
        Some(v) => v.clone(),
        None => seq.hand_vertices_world(model)?,
    })
}

#[derive(Default)]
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

    /// A mesh's positions (with bounds) and area-weighted vertex normals, as a
    /// primitive's `attributes`.
    fn surface(&mut self, mesh: &Mesh) -> Value {
        let flat = |v: &[Vec3]| v.iter().flat_map(|p| p.to_array()).collect::<Vec<f32>>();
        let n = mesh.num_vertices();
        json!({
            "POSITION": self.floats(&flat(mesh.vertices()), "VEC3", n, Some(34962), true),
            "NORMAL": self.floats(&flat(&mesh.compute_vertex_normals()), "VEC3", n, Some(34962), false),
        })
    }

    fn u16s(&mut self, values: &[u16], kind: &str, count: usize, target: Option<u32>) -> usize {
        let bytes: Vec<u8> = values.iter().flat_map(|v| v.to_le_bytes()).collect();
        let view = self.push(&bytes, target);
        self.accessors.push(
            json!({ "bufferView": view, "componentType": 5123, "count": count, "type": kind }),
        );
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

/// How [`write_glb`] lays out its scene.
#[derive(Debug, Clone, Copy, Default)]
pub struct GlbOptions {
    /// One object per sequence, spaced along x, instead of every hand on one object.
    pub side_by_side: bool,
    /// One exact mesh per frame instead of a skinned hand.
    pub hand_meshes: bool,
}

/// Hand colours in order: the first sequence, then each one compared with it.
const HAND_COLOURS: [[f32; 4]; 5] = [
    [0.90, 0.62, 0.50, 1.0],
    [0.35, 0.55, 0.90, 1.0],
    [0.40, 0.75, 0.40, 1.0],
    [0.85, 0.35, 0.35, 1.0],
    [0.65, 0.45, 0.80, 1.0],
];

/// glTF's +Y is up, the project's +Z: a rotation of −90° about x, as a quaternion.
const Z_UP_TO_Y_UP: [f64; 4] = [
    -std::f64::consts::FRAC_1_SQRT_2,
    0.0,
    0.0,
    std::f64::consts::FRAC_1_SQRT_2,
];

/// Writes the animated glTF binary: the object and one hand per sequence (see the module
/// documentation for the layout).
pub fn write_glb(
    path: &Path,
    object: &Mesh,
    seqs: &[(String, &Sequence)],
    model: &HandModel,
    options: &GlbOptions,
) -> Result<()> {
    if seqs.is_empty() || seqs.iter().any(|(_, s)| s.is_empty()) {
        return Err(TochError::Mismatch(format!(
            "{}: nothing to export (no frames)",
            path.display()
        )));
    }
    let mut g = Gltf::default();
    let obj_primitive = json!({
        "attributes": g.bin.surface(object),
        "indices": g.bin.indices(object.faces()),
        "material": 0,
    });
    g.meshes
        .push(json!({ "name": "object", "primitives": [obj_primitive] }));
    g.materials.push(json!({ "name": "object", "pbrMetallicRoughness": { "baseColorFactor": [0.8, 0.7, 0.3, 1.0], "metallicFactor": 0.0, "roughnessFactor": 0.8 } }));
    let world = g.node(json!({ "name": "world (Z-up)", "rotation": Z_UP_TO_Y_UP }));
    let extent = object.aabb().max - object.aabb().min;
    let spacing = (extent.x.max(extent.y) as f64 + 0.25).max(0.3);
    for (k, (name, seq)) in seqs.iter().enumerate() {
        let parent = if options.side_by_side && k > 0 {
            g.child(world, json!({ "name": format!("{name} (offset)"), "translation": [spacing * k as f64, 0.0, 0.0] }))
        } else {
            world
        };
        let times: Vec<f32> = (0..seq.len()).map(|f| f as f32 / seq.fps as f32).collect();
        let time_acc = g.bin.floats(&times, "SCALAR", times.len(), None, true);
        if k == 0 || options.side_by_side {
            let node = g.child(
                parent,
                json!({ "name": format!("object ({name})"), "mesh": 0 }),
            );
            let tr: Vec<f32> = seq
                .obj_transl
                .iter()
                .flat_map(|v| v.as_vec3().to_array())
                .collect();
            let rot: Vec<f32> = (0..seq.len())
                .flat_map(|f| quat(DQuat::from_mat3(&seq.object_rotation(f))))
                .collect();
            g.animate(node, "translation", time_acc, &tr, "VEC3", "LINEAR");
            g.animate(node, "rotation", time_acc, &rot, "VEC4", "LINEAR");
        }
        let material = g.materials.len();
        g.materials.push(json!({ "name": format!("hand ({name})"), "pbrMetallicRoughness": { "baseColorFactor": HAND_COLOURS[k % HAND_COLOURS.len()], "metallicFactor": 0.0, "roughnessFactor": 0.6 } }));
        if options.hand_meshes {
            hand_meshes(&mut g, parent, name, seq, model, material)?;
        } else {
            skinned_hand(&mut g, parent, name, seq, model, material, time_acc)?;
        }
    }
    g.write(path)
}

fn quat(q: DQuat) -> [f32; 4] {
    let q = q.normalize();
    [q.x as f32, q.y as f32, q.z as f32, q.w as f32]
}

/// The hand as one skinned mesh: the rest hand for the sequence's betas, bound to the
/// model's joints, which the animation poses frame by frame.
fn skinned_hand(
    g: &mut Gltf,
    parent: usize,
    name: &str,
    seq: &Sequence,
    model: &HandModel,
    material: usize,
    time_acc: usize,
) -> Result<()> {
    let rest = model.forward(&HandParams {
        betas: seq.hand_betas.clone(),
        ..HandParams::rest(model)
    })?;
    let rest_mesh = Mesh::new(
        rest.vertices.iter().map(|v| v.as_vec3()).collect(),
        model.faces().to_vec(),
    )?;
    let nv = model.num_vertices();
    let nj = model.num_joints();
    // The four largest skinning weights of each vertex, renormalised.
    let mut joints_0 = Vec::with_capacity(nv * 4);
    let mut weights_0 = Vec::with_capacity(nv * 4);
    for i in 0..nv {
        let mut w: Vec<(usize, f64)> = (0..nj).map(|j| (j, model.weight(i, j))).collect();
        w.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
        let top = &w[..4.min(nj)];
        let sum: f64 = top.iter().map(|(_, x)| x).sum::<f64>().max(1e-12);
        for slot in 0..4 {
            let (j, x) = top.get(slot).copied().unwrap_or((0, 0.0));
            let w = (x / sum) as f32;
            // An unused slot names joint 0, as glTF asks.
            joints_0.push(if w > 0.0 { j as u16 } else { 0 });
            weights_0.push(w);
        }
    }
    let mut attributes = g.bin.surface(&rest_mesh);
    attributes["JOINTS_0"] = json!(g.bin.u16s(&joints_0, "VEC4", nv, Some(34962)));
    attributes["WEIGHTS_0"] = json!(g.bin.floats(&weights_0, "VEC4", nv, Some(34962), false));
    let primitive = json!({
        "attributes": attributes,
        "indices": g.bin.indices(model.faces()),
        "material": material,
    });
    g.meshes
        .push(json!({ "name": format!("hand ({name})"), "primitives": [primitive] }));
    let mesh = g.meshes.len() - 1;
    // Joints: each node's translation is its rest offset from its parent (the root's is
    // its rest position plus the frame's translation), its rotation the frame's.
    let rj = &rest.joints;
    let parents = model.parents();
    let mut joint_nodes = vec![0usize; nj];
    for j in 0..nj {
        let (up, offset) = match usize::try_from(parents[j]) {
            Ok(p) if p < j => (joint_nodes[p], rj[j] - rj[p]),
            _ => (parent, rj[j]),
        };
        joint_nodes[j] = g.child(
            up,
            json!({ "name": format!("{name} joint {j}"), "translation": offset.to_array() }),
        );
    }
    let frames = seq.len();
    let pose_of = |f: usize, j: usize| -> DVec3 {
        if j == 0 {
            seq.hand_global_orient[f]
        } else {
            let p = &seq.hand_pose[f];
            DVec3::new(p[3 * (j - 1)], p[3 * (j - 1) + 1], p[3 * (j - 1) + 2])
        }
    };
    for (j, &node) in joint_nodes.iter().enumerate() {
        let rot: Vec<f32> = (0..frames)
            .flat_map(|f| quat(DQuat::from_scaled_axis(pose_of(f, j))))
            .collect();
        g.animate(node, "rotation", time_acc, &rot, "VEC4", "LINEAR");
    }
    let root_tr: Vec<f32> = (0..frames)
        .flat_map(|f| (rj[0] + seq.hand_transl[f]).as_vec3().to_array())
        .collect();
    g.animate(
        joint_nodes[0],
        "translation",
        time_acc,
        &root_tr,
        "VEC3",
        "LINEAR",
    );
    // Inverse bind matrices: the rest joints are unrotated, so each is a translation by
    // −J (column-major 4×4).
    let ibm: Vec<f32> = rj
        .iter()
        .flat_map(|p| {
            let t = -p.as_vec3();
            [
                1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 0.0, 1.0, 0.0, t.x, t.y, t.z, 1.0,
            ]
        })
        .collect();
    let ibm_acc = g.bin.floats(&ibm, "MAT4", nj, None, false);
    g.skins.push(json!({ "name": format!("hand ({name})"), "joints": joint_nodes, "skeleton": joint_nodes[0], "inverseBindMatrices": ibm_acc }));
    // glTF ignores a skinned mesh's own transform (the joints carry it), and asks for its
    // node at the scene root.
    let skin = g.skins.len() - 1;
    g.node(json!({ "name": format!("hand ({name})"), "mesh": mesh, "skin": skin }));
    Ok(())
}

/// The hand as one mesh per frame, each visible during its frame only (STEP scale).
fn hand_meshes(
    g: &mut Gltf,
    parent: usize,
    name: &str,
    seq: &Sequence,
    model: &HandModel,
    material: usize,
) -> Result<()> {
    let hands = world_hands(seq, model)?;
    let faces = model.faces().to_vec();
    let idx = g.bin.indices(&faces);
    let dt = 1.0 / seq.fps as f32;
    for (f, h) in hands.iter().enumerate() {
        let mesh = Mesh::new(h.iter().map(|v| v.as_vec3()).collect(), faces.clone())?;
        let primitive = json!({
            "attributes": g.bin.surface(&mesh),
            "indices": idx,
            "material": material,
        });
        g.meshes
            .push(json!({ "name": format!("hand ({name}) {f:04}"), "primitives": [primitive] }));
        let node = g.child(parent, json!({ "name": format!("hand ({name}) {f:04}"), "mesh": g.meshes.len() - 1, "scale": if f == 0 { [1.0, 1.0, 1.0] } else { [0.0, 0.0, 0.0] } }));
        // Visible during [t_f, t_{f+1}) only.
        let (keys, vals): (Vec<f32>, Vec<f32>) = if f == 0 {
            (vec![0.0, dt], vec![1.0, 1.0, 1.0, 0.0, 0.0, 0.0])
        } else {
            (
                vec![0.0, f as f32 * dt, (f + 1) as f32 * dt],
                vec![0.0, 0.0, 0.0, 1.0, 1.0, 1.0, 0.0, 0.0, 0.0],
            )
        };
        let ka = g.bin.floats(&keys, "SCALAR", keys.len(), None, true);
        g.animate(node, "scale", ka, &vals, "VEC3", "STEP");
    }
    Ok(())
}

/// A glTF document being built: nodes (with children), meshes, materials, skins, one
/// animation and the binary buffer.
#[derive(Default)]
struct Gltf {
    bin: Bin,
    nodes: Vec<Value>,
    roots: Vec<usize>,
    meshes: Vec<Value>,
    materials: Vec<Value>,
    skins: Vec<Value>,
    channels: Vec<Value>,
    samplers: Vec<Value>,
}

impl Gltf {
    /// A node at the scene's root.
    fn node(&mut self, n: Value) -> usize {
        self.nodes.push(n);
        self.roots.push(self.nodes.len() - 1);
        self.nodes.len() - 1
    }

    /// A node under `parent`.
    fn child(&mut self, parent: usize, n: Value) -> usize {
        self.nodes.push(n);
        let k = self.nodes.len() - 1;
        let kids = self.nodes[parent]
            .as_object_mut()
            .expect("nodes are objects")
            .entry("children")
            .or_insert_with(|| json!([]));
        kids.as_array_mut()
            .expect("children is a list")
            .push(json!(k));
        k
    }

    /// Animates `path` of `node` with one value per key time.
    fn animate(
        &mut self,
        node: usize,
        path: &str,
        times: usize,
        values: &[f32],
        kind: &str,
        interpolation: &str,
    ) {
        let width = match kind {
            "VEC4" => 4,
            "VEC3" => 3,
            _ => 1,
        };
        let out = self
            .bin
            .floats(values, kind, values.len() / width, None, false);
        self.samplers
            .push(json!({ "input": times, "output": out, "interpolation": interpolation }));
        self.channels.push(
            json!({ "sampler": self.samplers.len() - 1, "target": { "node": node, "path": path } }),
        );
    }

    fn write(mut self, path: &Path) -> Result<()> {
        while !self.bin.data.len().is_multiple_of(4) {
            self.bin.data.push(0);
        }
        let mut doc = json!({
            "asset": { "version": "2.0", "generator": "toch-rs", "extras": { "up": "the scene root turns the data's +Z up into glTF's +Y up" } },
            "scene": 0,
            "scenes": [{ "nodes": self.roots }],
            "nodes": self.nodes,
            "meshes": self.meshes,
            "materials": self.materials,
            "animations": [{ "name": "sequence", "channels": self.channels, "samplers": self.samplers }],
            "buffers": [{ "byteLength": self.bin.data.len() }],
            "bufferViews": self.bin.views,
            "accessors": self.bin.accessors,
        });
        if !self.skins.is_empty() {
            doc["skins"] = json!(self.skins);
        }
        let mut text = doc.to_string().into_bytes();
        while !text.len().is_multiple_of(4) {
            text.push(b' ');
        }
        let data = &self.bin.data;
        let total = 12 + 8 + text.len() + 8 + data.len();
        let mut out = Vec::with_capacity(total);
        out.extend_from_slice(b"glTF");
        out.extend_from_slice(&2u32.to_le_bytes());
        out.extend_from_slice(&(total as u32).to_le_bytes());
        out.extend_from_slice(&(text.len() as u32).to_le_bytes());
        out.extend_from_slice(b"JSON");
        out.extend_from_slice(&text);
        out.extend_from_slice(&(data.len() as u32).to_le_bytes());
        out.extend_from_slice(b"BIN\0");
        out.extend_from_slice(data);
        toch_formats::write_atomic(path, &out)?;
        Ok(())
    }
}
