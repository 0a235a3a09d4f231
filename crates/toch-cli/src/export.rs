//! `toch-cli export`: an animated glTF (.glb) of hand and object, or PLY meshes per frame.
//!
//! The glTF layout is `toch::gltf`'s (a skinned hand per sequence, or `--hand-meshes`:
//! one exact mesh per frame); `--compare` adds further sequences, each with its own
//! colour, overlaid or side by side.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use toch_field::Sequence;
use toch_geom::{Mesh, io::write_mesh};
use toch_mano::{HandModel, LoadOptions};

use crate::common::{ObjectUse, load_object};
use toch::gltf::{GlbOptions, world_hands, write_glb};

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
    /// More sequences of the same object to show beside `--seq` (glb only), each hand in
    /// its own colour and named by its file: e.g. the ground truth, the input and the
    /// refined result.
    #[arg(long, num_args = 1..)]
    pub compare: Vec<PathBuf>,
    /// With --compare: `overlay` (all hands on one object) or `side-by-side` (one object
    /// per sequence, spaced along x).
    #[arg(long, default_value = "overlay", value_parser = ["overlay", "side-by-side"])]
    pub layout: String,
    /// One exact hand mesh per frame instead of the skinned hand (larger files).
    #[arg(long)]
    pub hand_meshes: bool,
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
    let mut shown = vec![(label(&args.seq), seq)];
    for p in &args.compare {
        let other = crate::common::read_sequence(p)?;
        if other.side != shown[0].1.side {
            bail!(
                "{}: a {} hand, {} is a {} hand: compare sequences of the same side",
                p.display(),
                other.side.as_str(),
                args.seq.display(),
                shown[0].1.side.as_str()
            );
        }
        shown.push((label(p), other));
    }
    let options = GlbOptions {
        side_by_side: args.layout == "side-by-side",
        hand_meshes: args.hand_meshes,
    };
    let seqs: Vec<(String, &Sequence)> = shown.iter().map(|(l, s)| (l.clone(), s)).collect();
    write_glb(&args.out, &object, &seqs, &model, &options)?;
    println!(
        "wrote {} ({} sequence{}, {} frames, {:.1} MB)",
        args.out.display(),
        seqs.len(),
        if seqs.len() == 1 { "" } else { "s" },
        seqs[0].1.len(),
        std::fs::metadata(&args.out).map_or(0.0, |m| m.len() as f64 / 1e6)
    );
    Ok(())
}

/// A sequence's name in the scene: its file stem.
fn label(path: &Path) -> String {
    path.file_stem()
        .map_or("sequence".into(), |s| s.to_string_lossy().into_owned())
}
