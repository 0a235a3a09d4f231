//! `toch-cli perturb`: synthetic tracking noise (protocols T, R, B).

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use toch_data::perturb::{NoiseMode, PerturbConfig, Protocol, perturb};
use toch_mano::{HandModel, LoadOptions};

/// Arguments of `toch-cli perturb`.
#[derive(clap::Args)]
pub struct Args {
    /// Clean sequence (.npz).
    #[arg(long)]
    pub seq: PathBuf,
    /// Noisy sequence to write (.npz).
    #[arg(long)]
    pub out: PathBuf,
    /// T (translation), R (articulation) or B (both, plus 0.05 rad root orientation).
    #[arg(long, default_value = "B")]
    pub protocol: String,
    /// Override the protocol's main σ (metres for T and B's translation, PCA σ for R).
    #[arg(long)]
    pub level: Option<f64>,
    /// Temporally correlated (tracker-like drift + jitter) instead of i.i.d. noise.
    #[arg(long)]
    pub correlated: bool,
    /// Correlation time of the drift, seconds (with --correlated).
    #[arg(long, default_value_t = 0.5)]
    pub correlation_s: f64,
    /// Share of the variance that is per-frame jitter (with --correlated).
    #[arg(long, default_value_t = 0.3)]
    pub jitter_fraction: f64,
    /// Noise seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Hand model: `builtin` or a MANO file.
    #[arg(long, default_value = "builtin")]
    pub hand_model: String,
}

pub fn run(args: &Args) -> Result<()> {
    crate::common::check_output(&args.out)?;
    let Some(protocol) = Protocol::parse(&args.protocol) else {
        bail!("--protocol must be T, R or B, not `{}`", args.protocol);
    };
    let seq = crate::common::read_sequence(&args.seq)?;
    let model = HandModel::from_spec(&args.hand_model, Some(seq.side), LoadOptions::default())?;
    let mut config = PerturbConfig::protocol(protocol, args.level);
    if args.correlated {
        config.mode = NoiseMode::Correlated {
            correlation_s: args.correlation_s,
            jitter_fraction: args.jitter_fraction,
        };
    }
    let noisy = perturb(&seq, &model, &config, args.seed)
        .with_context(|| format!("{}", args.seq.display()))?;
    noisy.write(&args.out)?;
    println!(
        "wrote {}: {} frames, protocol {}{}{}, seed {}",
        args.out.display(),
        noisy.len(),
        args.protocol,
        args.level.map_or(String::new(), |l| format!(" at σ {l}")),
        if args.correlated {
            ", correlated"
        } else {
            ", i.i.d."
        },
        args.seed
    );
    Ok(())
}
