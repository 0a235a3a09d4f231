//! `toch-cli average`: the mean of several checkpoints' weights (a model soup).

use std::path::PathBuf;

use anyhow::Result;
use candle_core::Device;
use toch_net::Checkpoint;

/// Arguments of `toch-cli average`.
#[derive(clap::Args)]
pub struct Args {
    /// The checkpoints (each STEM, STEM.json or STEM.safetensors), at least two: runs of
    /// one recipe fine-tuned from one warm start (`train --init`) with different seeds.
    /// Only then is their mean a model.
    #[arg(required = true, num_args = 2..)]
    pub checkpoints: Vec<PathBuf>,
    /// Output checkpoint: writes OUT.safetensors and OUT.json.
    #[arg(long)]
    pub out: PathBuf,
}

/// Runs `toch-cli average`.
pub fn run(args: &Args) -> Result<()> {
    let device = Device::Cpu;
    let (weights, json) = toch_net::checkpoint::checkpoint_paths(&args.out);
    crate::common::check_output(&weights)?;
    crate::common::check_output(&json)?;
    let sources = args
        .checkpoints
        .iter()
        .map(|p| Checkpoint::load(p, &device))
        .collect::<Result<Vec<_>, _>>()?;
    let init = |ck: &Checkpoint| {
        ck.meta
            .training
            .get("init")
            .and_then(|v| v.as_str())
            .map(str::to_owned)
    };
    let first_init = init(&sources[0]);
    let training = serde_json::json!({
        "averaged": args
            .checkpoints
            .iter()
            .zip(&sources)
            .map(|(p, s)| serde_json::json!({
                "checkpoint": p.display().to_string(),
                "training": s.meta.training,
            }))
            .collect::<Vec<_>>(),
        "command": std::env::args().collect::<Vec<_>>().join(" "),
        "init": first_init,
    });
    let refs: Vec<&Checkpoint> = sources.iter().collect();
    let soup = Checkpoint::average(&refs, training)?;
    // The mean of runs from different starts is not a model: say so when the sources
    // do not name one warm start.
    if first_init.is_none() || sources.iter().any(|s| init(s) != first_init) {
        eprintln!(
            "warning: these checkpoints do not all name one warm start (`init` in their \
             JSON). The mean of runs from different starts is no model: evaluate it before \
             use"
        );
    }
    soup.save(&args.out)?;
    println!(
        "averaged {} checkpoints of `{}` ({} parameters) -> {}",
        sources.len(),
        soup.meta.config.name,
        soup.num_parameters(),
        json.display()
    );
    Ok(())
}
