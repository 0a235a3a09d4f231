//! `toch-cli`: the command-line front end of toch-rs.
//!
//! Subcommands are thin: they parse arguments, call the library crates, and print or
//! write files. All logic lives in the crates below.

mod average;
mod common;
mod dataset;
mod demo;
mod eval;
mod export;
mod field;
mod fit;
mod inspect;
mod mano;
mod perturb;
mod plot;
mod refine;
mod synth;
mod train;

/// mimalloc instead of the system allocator: with glibc, the memory of a long refine's
/// freed fields stayed resident (spread over per-thread arenas), so the peak RSS of a
/// 4,000-frame refine was the sum of its stages' instead of the largest (docs/BENCHMARKS.md).
#[global_allocator]
static ALLOCATOR: mimalloc::MiMalloc = mimalloc::MiMalloc;

/// How long mimalloc keeps freed memory before it returns it to the system, milliseconds.
/// Its default, 10 ms, is shorter than one evaluation of the fitter, so the buffers that
/// each evaluation frees and allocates again (the LBS states, the network's activations)
/// went back to the system and were faulted in again every time: 2.5 M page faults and
/// 13–26 s of system time in a 4,000-frame refine, against 0.2 M and 4 s at one second
/// (docs/BENCHMARKS.md). `MIMALLOC_PURGE_DELAY` in the environment still wins.
const ALLOCATOR_PURGE_DELAY_MS: std::ffi::c_long = 1000;

/// `mi_option_purge_delay` in mimalloc's `mimalloc.h` (v2 and v3 alike).
const MI_OPTION_PURGE_DELAY: libmimalloc_sys::mi_option_t = 15;

fn tune_allocator() {
    if std::env::var_os("MIMALLOC_PURGE_DELAY").is_none() {
        // SAFETY: sets a plain integer option; mimalloc reads it when it schedules a
        // purge, and accepts changes at any time.
        #[allow(unsafe_code)]
        unsafe {
            libmimalloc_sys::mi_option_set(MI_OPTION_PURGE_DELAY, ALLOCATOR_PURGE_DELAY_MS);
        }
    }
}

use std::process::ExitCode;

use clap::{Parser, Subcommand};

/// Refine hand-object interaction sequences with TOCH (ECCV 2022), in Rust.
#[derive(Parser)]
#[command(name = "toch-cli", version, about, long_about = None)]
struct Cli {
    /// Log details of each stage (solver reports, timings) to stderr.
    #[arg(short, long, global = true)]
    verbose: bool,
    /// Accept input that looks wrong and is refused otherwise: sequences with values
    /// outside a human hand's range (shape coefficients beyond ±10 σ, a likely unit or
    /// format error), and an object mesh whose file name is not the sequence's
    /// `object_name`.
    #[arg(long, global = true)]
    force: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Report a mesh's topology and measures (after cleaning, unless --raw).
    Inspect(inspect::Args),
    /// Compute the TOCH fields of a hand-object sequence.
    Field(field::Args),
    /// Reconstruct a hand motion from a TOCH field (L-BFGS over analytic Jacobians).
    Fit(fit::Args),
    /// Generate synthetic grasp sequences on object meshes (with a quality report).
    Synth(synth::Args),
    /// Add synthetic tracking noise to a sequence (protocols T, R, B).
    Perturb(perturb::Args),
    /// Build training datasets (shards of clean and noisy TOCH fields).
    Dataset(dataset::Args),
    /// Train the denoising auto-encoder on dataset shards.
    Train(train::Args),
    /// Average the weights of checkpoints fine-tuned from one warm start (a model soup).
    Average(average::Args),
    /// Refine a noisy sequence: fields, auto-encoder, hand fitting.
    Refine(refine::Args),
    /// Grasp transfer: decode a sequence's fields on another object and fit the hand.
    Transfer(refine::TransferArgs),
    /// Metrics of a predicted sequence against the ground truth.
    Eval(eval::Args),
    /// Export a sequence as an animated glTF (.glb) or PLY meshes per frame.
    Export(export::Args),
    /// Synthesise, perturb, refine and evaluate a sequence: the whole job, no arguments.
    Demo(demo::Args),
    /// Evaluate a hand model (MANO or the built-in hand) on parameters from an .npz.
    Mano(mano::Args),
}

fn main() -> ExitCode {
    tune_allocator();
    let cli = Cli::parse();
    common::set_verbose(cli.verbose);
    common::set_force(cli.force);
    let result = match cli.command {
        Command::Inspect(args) => inspect::run(&args),
        Command::Mano(args) => mano::run(&args),
        Command::Field(args) => field::run(&args),
        Command::Fit(args) => fit::run(&args),
        Command::Synth(args) => synth::run(&args),
        Command::Perturb(args) => perturb::run(&args),
        Command::Dataset(args) => dataset::run(&args),
        Command::Train(args) => train::run(&args),
        Command::Average(args) => average::run(&args),
        Command::Refine(args) => refine::run(&args),
        Command::Transfer(args) => refine::transfer(&args),
        Command::Eval(args) => eval::run(&args),
        Command::Export(args) => export::run(&args),
        Command::Demo(args) => demo::run(&args),
    };
    match result {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", common::error_line(&e));
            ExitCode::FAILURE
        }
    }
}
