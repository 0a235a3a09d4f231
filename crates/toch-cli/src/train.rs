//! `toch-cli train`: train the denoising auto-encoder on dataset shards.

use std::path::PathBuf;

use anyhow::{Context, Result, anyhow, bail};
use candle_core::Device;
use toch_net::data::FieldDataset;
use toch_net::train::{TrainConfig, train};
use toch_net::{CHECKPOINT_FORMAT, Checkpoint, CheckpointMeta, NetConfig};

/// Arguments of `toch-cli train`.
#[derive(clap::Args)]
pub struct Args {
    /// Dataset folder (manifest.json, objects/, shards/), from `toch-cli dataset build`.
    #[arg(long)]
    pub data: PathBuf,
    /// Output folder: best.{safetensors,json}, last.*, resume.safetensors, log.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Model configuration: paper, small, residual, residual-confidence, residual-anchors,
    /// residual-temporal, residual-neighbours, residual-neighbours-input or tiny
    /// (docs/TRAINING.md).
    #[arg(long, default_value = "small")]
    pub config: String,
    /// Encoder points and query points per training window (default: the
    /// configuration's; stored with the checkpoint). Fewer points make cheaper steps.
    #[arg(long)]
    pub points: Option<usize>,
    /// Epochs.
    #[arg(long, default_value_t = 20)]
    pub epochs: usize,
    /// Windows per batch (official: 32).
    #[arg(long, default_value_t = 8)]
    pub batch_size: usize,
    /// Peak learning rate (official: 8e-4).
    #[arg(long, default_value_t = 8e-4)]
    pub lr: f64,
    /// Cosine cycle length, epochs (official: 50).
    #[arg(long, default_value_t = 50.0)]
    pub restart_epochs: f64,
    /// Cap on training windows per epoch (0: all).
    #[arg(long, default_value_t = 0)]
    pub max_windows_per_epoch: usize,
    /// Weight of the template-point (y) loss (official: 20).
    #[arg(long, default_value_t = TrainConfig::default().y_weight)]
    pub y_weight: f64,
    /// Weight of the distance (d) loss (official: 5).
    #[arg(long, default_value_t = TrainConfig::default().d_weight)]
    pub d_weight: f64,
    /// Weight of the query points whose input c differs from the truth's (contacts to
    /// add or drop), on every loss term; 1 is the official loss. Only residual
    /// configurations see the input's c at their queries.
    #[arg(long, default_value_t = TrainConfig::default().change_weight)]
    pub change_weight: f64,
    /// Score only the query points where the input has a correspondence: train a model
    /// that keeps, drops and corrects the input's correspondences, as refine uses a
    /// residual checkpoint (without `--new-contacts`). Residual configurations only.
    #[arg(long)]
    pub input_correspondences_only: bool,
    /// With --input-correspondences-only: the contact flag's loss still covers every
    /// query point, and only the y and d terms are restricted.
    #[arg(long, requires = "input_correspondences_only")]
    pub contact_loss_everywhere: bool,
    /// The contact flag's target at an input correspondence is whether it is right: the
    /// truth has a contact there and the input's y and d are within --keep-tolerance-mm
    /// of the truth's. Residual configurations only.
    #[arg(long)]
    pub keep_target: bool,
    /// Tolerances of --keep-target on y (on the canonical hand) and d, millimetres.
    #[arg(
        long,
        value_name = "Y_MM,D_MM",
        value_delimiter = ',',
        default_values_t = [9.65, 5.0],
        requires = "keep_target"
    )]
    pub keep_tolerance_mm: Vec<f64>,
    /// Weight of the confidence head's loss (residual-confidence: the probability that a
    /// correspondence's y and d are right, which `refine --confidence` weights it by).
    #[arg(long, default_value_t = TrainConfig::default().confidence_weight)]
    pub confidence_weight: f64,
    /// Weight of the y-anchor classification's cross-entropy (residual-anchors: the
    /// decoder's own y is a choice among anchor points on the hand).
    #[arg(long, default_value_t = TrainConfig::default().anchor_weight)]
    pub anchor_weight: f64,
    /// Train only the confidence head, every other weight frozen at --init's.
    #[arg(long)]
    pub train_only_confidence: bool,
    /// Seed of initialisation, sampling and augmentation.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Continue after the last completed epoch recorded in OUT/resume.safetensors (same
    /// configuration); starts from the beginning when no epoch has completed.
    #[arg(long)]
    pub resume: bool,
    /// Start from this checkpoint's weights (fine-tuning; a fresh optimiser and
    /// schedule): same layer widths and canonical hand space as the run. Ignored when
    /// --resume finds a completed epoch.
    #[arg(long, value_name = "CKPT")]
    pub init: Option<PathBuf>,
    /// Run on the first CUDA device (needs a build with `--features cuda`).
    #[arg(long)]
    pub cuda: bool,
}

pub fn run(args: &Args) -> Result<()> {
    crate::common::require_non_negative(&[
        ("--y-weight", args.y_weight),
        ("--d-weight", args.d_weight),
        ("--confidence-weight", args.confidence_weight),
        ("--anchor-weight", args.anchor_weight),
    ])?;
    if !(args.change_weight.is_finite() && args.change_weight > 0.0) {
        bail!(
            "--change-weight must be a positive number, not {}",
            args.change_weight
        );
    }
    let Some(mut config) = NetConfig::by_name(&args.config) else {
        bail!(
            "--config must be one of {}, not `{}`",
            NetConfig::NAMES.join(", "),
            args.config
        );
    };
    if args.train_only_confidence && !config.confidence_head {
        bail!(
            "--train-only-confidence needs a configuration with the confidence head \
             (residual-confidence); `{}` has none",
            config.name
        );
    }
    if args.train_only_confidence && args.init.is_none() {
        bail!(
            "--train-only-confidence trains the head on a frozen network: name the network \
             with --init"
        );
    }
    let keep_tolerance_mm = &args.keep_tolerance_mm;
    if keep_tolerance_mm.len() != 2 || !keep_tolerance_mm.iter().all(|x| x.is_finite() && *x > 0.0)
    {
        bail!(
            "--keep-tolerance-mm takes two positive numbers, Y_MM,D_MM, not {keep_tolerance_mm:?}"
        );
    }
    let field_options = [
        ("--change-weight", args.change_weight != 1.0),
        ("--keep-target", args.keep_target),
        (
            "--input-correspondences-only",
            args.input_correspondences_only,
        ),
    ];
    if !config.query_field
        && let Some((flag, _)) = field_options.iter().find(|(_, set)| *set)
    {
        bail!(
            "{flag} needs a configuration whose queries see the input field (residual); `{}` \
             does not",
            config.name
        );
    }
    if let Some(n) = args.points {
        if n == 0 {
            bail!("--points must be at least 1");
        }
        config.input_points = n;
        config.query_points = n;
    }
    let device = if args.cuda {
        cuda_device()?
    } else {
        Device::Cpu
    };
    // A broken --init checkpoint fails before the (slow) dataset is read.
    let init = args
        .init
        .as_ref()
        .map(|path| Checkpoint::load(path, &device))
        .transpose()?;
    let loading = std::time::Instant::now();
    let train_set = FieldDataset::open(&args.data, "train")?;
    let val_set = FieldDataset::open(&args.data, "val").ok();
    if val_set.is_none() {
        eprintln!(
            "warning: {} has no validation clips (shards/val), so `best` is chosen by the \
             training loss, which says nothing about held-out sequences; build the dataset \
             with a validation split to choose by validation loss",
            args.data.display()
        );
    }
    eprintln!(
        "loaded the dataset in {:.1} s",
        loading.elapsed().as_secs_f64()
    );
    let m = &train_set.manifest;
    let run = TrainConfig {
        epochs: args.epochs,
        batch_size: args.batch_size,
        lr: args.lr,
        restart_epochs: args.restart_epochs,
        max_windows_per_epoch: args.max_windows_per_epoch,
        seed: args.seed,
        y_weight: args.y_weight,
        d_weight: args.d_weight,
        change_weight: args.change_weight,
        input_correspondences_only: args.input_correspondences_only,
        contact_loss_everywhere: args.contact_loss_everywhere,
        keep_target: args.keep_target,
        // y is compared on the canonical hand, scaled by the dataset's factor.
        keep_tolerance_y: keep_tolerance_mm[0] * 1e-3 * m.canonical_scale,
        keep_tolerance_d_m: keep_tolerance_mm[1] * 1e-3,
        confidence_weight: args.confidence_weight,
        train_only_confidence: args.train_only_confidence,
        anchor_weight: args.anchor_weight,
        ..TrainConfig::default()
    };
    let meta = CheckpointMeta {
        format: CHECKPOINT_FORMAT.into(),
        config: config.clone(),
        hand_models: m.hand_models.clone(),
        canonical_scale: m.canonical_scale,
        canonical_centre: m.canonical_centre,
        training: serde_json::json!({
            "data": args.data.display().to_string(),
            "source": m.source,
            "objects": m.objects.iter().map(|o| (o.name.clone(), o.split.clone())).collect::<Vec<_>>(),
            "counts": m.counts,
            "num_points": m.num_points,
            "noise": m.noise,
            "noisy_variants": m.noisy_variants,
            "prefit": m.prefit,
            "dataset_seed": m.seed,
            "run": run,
            "command": std::env::args().collect::<Vec<_>>().join(" "),
            "init": args.init.as_ref().map(|p| p.display().to_string()),
        }),
        metrics: serde_json::Value::Null,
        input_hand: m.input_hand.clone(),
    };
    let mut ck = Checkpoint::init(&config, meta, args.seed, &device)?;
    if let (Some(path), Some(src)) = (&args.init, &init) {
        ck.copy_weights_from(src)
            .with_context(|| format!("--init {}", path.display()))?;
    }
    // Anchors are placed for a new run only: a resumed one restores its own.
    let resuming = args.resume && args.out.join(toch_net::train::RESUME_FILE).is_file();
    if config.y_anchors > 0
        && !resuming
        && init
            .as_ref()
            .is_none_or(|src| src.meta.config.y_anchors == 0)
    {
        let anchors = toch_net::y_anchors_from(&train_set, &config)?;
        ck.set_y_anchors(&anchors)?;
        eprintln!(
            "placed {} y anchors on the hand (k-means of the training contacts' y)",
            anchors.len()
        );
    }
    eprintln!(
        "training `{}` ({} parameters) on {} windows ({} frames){}",
        config.name,
        ck.num_parameters(),
        train_set.num_windows(),
        train_set.num_frames(),
        val_set.as_ref().map_or(String::new(), |v| format!(
            ", validating on {} windows",
            v.num_windows()
        ))
    );
    let bar = crate::common::progress(0, "epoch");
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{msg} [{bar:30}] {pos}/{len} {elapsed_precise} eta {eta}",
        )
        .unwrap_or_else(|_| indicatif::ProgressStyle::default_bar())
        .progress_chars("=> "),
    );
    let log = train(
        &mut ck,
        &train_set,
        val_set.as_ref(),
        &args.out,
        &run,
        args.resume,
        &device,
        &mut |p| {
            bar.set_length(p.batches as u64);
            bar.set_position(p.batch as u64);
            bar.set_message(format!(
                "epoch {}/{} loss {:.4} {:.1} windows/s",
                p.epoch, args.epochs, p.loss, p.windows_per_s
            ));
        },
    )?;
    bar.finish_and_clear();
    for e in &log.epochs {
        println!(
            "epoch {:>3}: train {:.4} (c {:.4} y {:.4} d {:.4}) val {} lr {:.2e} {:.1} windows/s, input {:.0}%",
            e.epoch,
            e.train.total,
            e.train.c,
            e.train.y,
            e.train.d,
            e.val.map_or("-".into(), |v| format!("{:.4}", v.total)),
            e.lr,
            e.windows_per_s,
            100.0 * e.input_fraction
        );
    }
    if let Some((epoch, loss)) = log.best {
        println!(
            "best: epoch {epoch}, {} loss {loss:.4} -> {}",
            if val_set.is_some() {
                "validation"
            } else {
                "training"
            },
            args.out.join("best.json").display()
        );
    }
    Ok(())
}

/// CUDA device 0 for `--cuda`, or an error naming which of the two obstacles stands in
/// the way: a binary built without CUDA, or no usable device (driver, GPU).
fn cuda_device() -> Result<Device> {
    if !candle_core::utils::cuda_is_available() {
        bail!(
            "--cuda needs a binary built with CUDA: `cargo build --release -p toch-cli --features cuda` (needs a CUDA toolkit)"
        );
    }
    Device::new_cuda(0).map_err(|e| {
        // candle appends a backtrace when RUST_BACKTRACE is set; the cause is the inner error.
        let e = match e {
            candle_core::Error::WithBacktrace { inner, .. } => *inner,
            e => e,
        };
        anyhow!("--cuda: no usable CUDA device 0: {e}")
    })
}
