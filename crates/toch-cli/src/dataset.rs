//! `toch-cli dataset build`: training shards from sequence files.

use std::path::PathBuf;

use anyhow::{Result, bail};
use toch_data::dataset::{BuildConfig, DatasetObject, Prefit, SplitSpec, build_dataset_with};
use toch_data::perturb::PerturbConfig;
use toch_mano::{HandModel, LoadOptions, Side};

use crate::common::{ObjectUse, load_object, mesh_files, npz_files, progress};

/// Arguments of `toch-cli dataset`.
#[derive(clap::Args)]
pub struct Args {
    #[command(subcommand)]
    pub command: Command,
}

/// Dataset subcommands.
#[derive(clap::Subcommand)]
pub enum Command {
    /// Build (or resume building) shards of clean and noisy TOCH fields.
    Build(BuildArgs),
}

/// Arguments of `toch-cli dataset build`.
#[derive(clap::Args)]
pub struct BuildArgs {
    /// Folder of sequence files (each names its object in `object_name`).
    #[arg(long)]
    pub sequences: PathBuf,
    /// Object meshes, or folders of them.
    #[arg(long, num_args = 1.., required = true)]
    pub objects: Vec<PathBuf>,
    /// Output dataset folder (manifest.json, objects/, shards/).
    #[arg(long)]
    pub out: PathBuf,
    /// Points sampled per object.
    #[arg(long, default_value_t = 8000)]
    pub points: usize,
    /// Window length, frames.
    #[arg(long, default_value_t = 30)]
    pub window: usize,
    /// Window stride, frames.
    #[arg(long, default_value_t = 15)]
    pub stride: usize,
    /// Noisy variants per clip (independent noise draws).
    #[arg(long, default_value_t = 4)]
    pub variants: usize,
    /// Noise protocols of the variants, comma-separated: T, R or B, each with a `c` for
    /// its tracker-like correlated form (AR(1) drift, ρ = 0.9 per frame at 30 fps, the
    /// same marginal σ); variant k uses the (k mod count)-th. Example: `B,Bc`.
    #[arg(long, default_value = "B", value_delimiter = ',')]
    pub protocol: Vec<String>,
    /// Which hand the noisy fields are computed from: `input` (the perturbed hand, as
    /// TOCH) or `temporal-fit` (what refine computes its fields from with
    /// `--field-source temporal-fit`, with refine's defaults: hold averaging, then the
    /// fitter with no correspondences and the object's terms; the training data of a
    /// cascade checkpoint).
    #[arg(long, default_value = "input", value_parser = ["input", "temporal-fit"])]
    pub field_source: String,
    /// Seed of point sampling and noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Object split preset: `fixtures` (the 13 YCB fixtures) or `grab` (GRAB's and TOCH's).
    #[arg(long, default_value = "fixtures", value_parser = ["fixtures", "grab"])]
    pub split: String,
    /// Test objects (comma-separated names; overrides the preset's).
    #[arg(long, value_delimiter = ',')]
    pub test: Option<Vec<String>>,
    /// Validation objects (comma-separated names).
    #[arg(long, value_delimiter = ',')]
    pub val: Option<Vec<String>>,
    /// Hand model: `builtin` or a MANO file (the other side is loaded alongside).
    #[arg(long, default_value = "builtin")]
    pub hand_model: String,
    /// Rebuild an --out folder that holds a dataset made with other settings (its
    /// shards, object points and manifest are removed first); without it such a folder
    /// is refused, naming the settings that differ.
    #[arg(long)]
    pub overwrite: bool,
}

pub fn run(args: &Args) -> Result<()> {
    match &args.command {
        Command::Build(b) => build(b),
    }
}

fn build(args: &BuildArgs) -> Result<()> {
    let noise = args
        .protocol
        .iter()
        .map(|p| match PerturbConfig::parse_protocol(p) {
            Some(n) => Ok(n),
            None => bail!("--protocol: `{p}` is not T, R or B (with an optional `c`: Bc)"),
        })
        .collect::<Result<Vec<_>>>()?;
    let objects = mesh_files(&args.objects)?
        .iter()
        .map(|f| {
            let (name, mesh) = load_object(f, ObjectUse::Compute, None)?;
            Ok(DatasetObject {
                name,
                mesh,
                mesh_path: f.display().to_string(),
            })
        })
        .collect::<Result<Vec<_>>>()?;
    let sequences = npz_files(&args.sequences)?;
    if sequences.is_empty() {
        bail!("{}: no sequence files (.npz)", args.sequences.display());
    }
    let right = HandModel::from_spec(&args.hand_model, Some(Side::Right), LoadOptions::default())?;
    let left = HandModel::from_spec(&args.hand_model, Some(Side::Left), LoadOptions::default())?;
    let mut split = if args.split == "grab" {
        SplitSpec {
            test: toch_data::grab::GRAB_TEST_OBJECTS
                .map(String::from)
                .to_vec(),
            val: toch_data::grab::GRAB_VAL_OBJECTS.map(String::from).to_vec(),
        }
    } else {
        SplitSpec::default()
    };
    if let Some(t) = &args.test {
        split.test = t.clone();
    }
    if let Some(v) = &args.val {
        split.val = v.clone();
    }
    // The prefit is refine's own (toch::field_source_hand with refine's defaults), so
    // that a cascade checkpoint is trained on the fields refine will give it.
    let refine = toch::RefineOptions::default();
    let temporal = args.field_source == "temporal-fit";
    let config = BuildConfig {
        num_points: args.points,
        window: args.window,
        stride: args.stride,
        noise,
        input_hand: args.field_source.clone(),
        prefit_settings: if temporal {
            toch::field_source_settings(&refine)
        } else {
            serde_json::Value::Null
        },
        noisy_variants: args.variants,
        seed: args.seed,
        overwrite: args.overwrite,
        split,
        source: format!(
            "{} (sequences from {})",
            toch_data::motion::GENERATOR_VERSION,
            args.sequences.display()
        ),
        ..BuildConfig::default()
    };
    // One signed-distance grid per object, shared by its sequences (lazy: each node is
    // computed once, by whichever fit reaches it first).
    let grids = if temporal {
        objects
            .iter()
            .map(|o| Ok((o.name.clone(), toch::object_grid(&o.mesh, &refine)?)))
            .collect::<Result<std::collections::HashMap<_, _>>>()?
    } else {
        Default::default()
    };
    let temporal_fit = |seq: &toch_field::Sequence, model: &HandModel| {
        // build_one has matched the sequence's object_name to an object already.
        let name = seq.object_name.as_deref().unwrap_or_default();
        let grid = grids
            .get(name)
            .ok_or_else(|| format!("no object named `{name}`"))?;
        toch::field_source_hand(model, seq, grid.as_ref(), &refine).map_err(|e| e.to_string())
    };
    let prefit: Option<Prefit> = temporal.then_some(&temporal_fit);
    let bar = progress(sequences.len(), "shards");
    let manifest = build_dataset_with(
        &sequences,
        &objects,
        &right,
        &left,
        &args.out,
        &config,
        prefit,
        &|| bar.inc(1),
    )
    .map_err(|e| match e {
        toch_data::DataError::SettingsDiffer { .. } => {
            anyhow::anyhow!("{e} (a new --out folder, or --overwrite)")
        }
        other => other.into(),
    })?;
    bar.finish_and_clear();
    for (split, c) in &manifest.counts {
        println!(
            "{split:>5}: {} clips, {} frames, {} windows",
            c.clips, c.frames, c.windows
        );
    }
    println!("wrote {}", args.out.join("manifest.json").display());
    Ok(())
}
