//! A toy dataset for the network tests: points on a sphere, a "hand" patch sweeping over
//! it; c, d and y vary smoothly with the patch so the fields have temporal structure.

#![allow(dead_code)]

use std::path::Path;

use glam::{DVec3, Vec3};
use toch_field::{
    CanonicalSpace, FieldShard, Manifest, ManifestObject, ManifestShard, ObjectPoints, SparseField,
    SplitCounts, TochField, window_starts,
};
use toch_geom::{sample_surface, shapes::icosphere};

pub const SPACE: CanonicalSpace = CanonicalSpace {
    scale: 5.0,
    centre: DVec3::ZERO,
};

pub fn points(n: usize) -> ObjectPoints {
    let s = sample_surface(&icosphere(0.05, 3), n, 3).unwrap();
    ObjectPoints {
        points: s.points,
        normals: s.normals,
    }
}

/// A field of `frames` frames over `pts`; `phase` shifts the motion, `noise` perturbs d.
pub fn field(pts: &ObjectPoints, frames: usize, phase: f32, noise: f32) -> TochField {
    let n = pts.points.len();
    let mut f = TochField {
        points: pts.points.clone(),
        normals: pts.normals.clone(),
        c: vec![vec![false; n]; frames],
        d: vec![vec![0.0; n]; frames],
        y: vec![vec![Vec3::ZERO; n]; frames],
        cutoff_m: 0.1,
        space: SPACE,
        model: "toy".into(),
        mirrored: false,
        confidence: None,
    };
    for t in 0..frames {
        let a = phase + t as f32 * 0.1;
        let centre = Vec3::new(a.cos(), a.sin(), 0.3).normalize();
        for i in 0..n {
            let dir = pts.normals[i];
            let cos = dir.dot(centre);
            if cos > 0.6 {
                f.c[t][i] = true;
                let wobble = noise * ((i * 7 + t * 3) % 11) as f32 / 11.0;
                f.d[t][i] = 0.02 * (1.0 - cos) + wobble;
                f.y[t][i] = (dir - centre) * 3.0;
            }
        }
    }
    f
}

/// Writes a dataset with `clips` clips of `frames` frames into `dir` (one object).
pub fn dataset(dir: &Path, n: usize, clips: usize, frames: usize) -> Manifest {
    let pts = points(n);
    std::fs::create_dir_all(dir.join("objects")).unwrap();
    std::fs::create_dir_all(dir.join("shards/train")).unwrap();
    pts.write(dir.join("objects/ball.npz")).unwrap();
    let mut shards = Vec::new();
    for k in 0..clips {
        let phase = k as f32;
        let shard = FieldShard {
            object: "ball".into(),
            sequence: format!("clip{k}.npz"),
            first_frame: 0,
            mirrored: false,
            clean: SparseField::from_field(&field(&pts, frames, phase, 0.0)),
            noisy: vec![
                SparseField::from_field(&field(&pts, frames, phase + 0.05, 0.004)),
                SparseField::from_field(&field(&pts, frames, phase - 0.05, 0.004)),
            ],
            windows: window_starts(frames, 30, 15),
            window: 30,
        };
        let file = format!("shards/train/clip{k}.npz");
        shard.write(dir.join(&file)).unwrap();
        shards.push(ManifestShard {
            file,
            object: "ball".into(),
            split: "train".into(),
            frames,
            windows: shard.windows.len(),
            mirrored: false,
        });
    }
    let windows = shards.iter().map(|s| s.windows).sum();
    let m = Manifest {
        format: toch_field::DATASET_FORMAT.into(),
        source: "toy".into(),
        hand_models: vec!["toy".into()],
        canonical_scale: SPACE.scale,
        canonical_centre: [0.0; 3],
        num_points: n,
        window: 30,
        stride: 15,
        cutoff_m: 0.1,
        noisy_variants: 2,
        noise: serde_json::Value::Null,
        input_hand: "input".into(),
        prefit: serde_json::Value::Null,
        seed: 0,
        objects: vec![ManifestObject {
            name: "ball".into(),
            split: "train".into(),
            points_file: "objects/ball.npz".into(),
            mesh: "icosphere".into(),
        }],
        shards,
        counts: [(
            "train".to_string(),
            SplitCounts {
                clips,
                frames: clips * frames,
                windows,
            },
        )]
        .into(),
    };
    m.write(dir).unwrap();
    m
}

pub fn meta(config: &toch_net::NetConfig) -> toch_net::CheckpointMeta {
    toch_net::CheckpointMeta {
        format: toch_net::CHECKPOINT_FORMAT.into(),
        config: config.clone(),
        hand_models: vec!["toy".into()],
        canonical_scale: SPACE.scale,
        canonical_centre: [0.0; 3],
        training: serde_json::Value::Null,
        metrics: serde_json::Value::Null,
        input_hand: "input".into(),
    }
}
