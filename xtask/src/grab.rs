//! `cargo xtask preprocess-grab`: GRAB → TOCH clips (see `toch_data::grab`).

use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use toch_data::grab::{GrabConfig, grab_sequence_files, preprocess_grab};
use toch_mano::{HandModel, LoadOptions, Side};

/// Parses `i/n`.
pub fn parse_shard(s: &str) -> Result<(usize, usize)> {
    let (i, n) = s
        .split_once('/')
        .with_context(|| format!("--shard `{s}`: expected i/n, e.g. 3/16"))?;
    let (i, n): (usize, usize) = (
        i.trim().parse().with_context(|| format!("--shard `{s}`"))?,
        n.trim().parse().with_context(|| format!("--shard `{s}`"))?,
    );
    if n == 0 || i >= n {
        bail!("--shard `{s}`: need 0 <= i < n");
    }
    Ok((i, n))
}

/// MANO right and left models from a folder holding `MANO_RIGHT.pkl` and `MANO_LEFT.pkl`
/// (the official `mano_v1_2/models` layout), or from the right file with the left beside it.
fn mano_models(path: &Path) -> Result<(HandModel, HandModel)> {
    let (r, l) = if path.is_dir() {
        (path.join("MANO_RIGHT.pkl"), path.join("MANO_LEFT.pkl"))
    } else {
        (path.to_path_buf(), path.with_file_name("MANO_LEFT.pkl"))
    };
    let load = |p: &Path, side| {
        HandModel::load(
            p,
            LoadOptions {
                side: Some(side),
                ..LoadOptions::default()
            },
        )
        .with_context(|| format!("{}", p.display()))
    };
    Ok((load(&r, Side::Right)?, load(&l, Side::Left)?))
}

pub fn run(grab: &Path, mano: &Path, out: &Path, shard: &str) -> Result<()> {
    let shard = parse_shard(shard)?;
    let (right, left) = mano_models(mano)?;
    let total = grab_sequence_files(grab)?.len();
    let mine = (0..total).filter(|k| k % shard.1 == shard.0).count();
    eprintln!(
        "preprocess-grab: {mine} of {total} sequences (shard {}/{}) -> {}",
        shard.0,
        shard.1,
        out.display()
    );
    let done = std::sync::atomic::AtomicUsize::new(0);
    let report = preprocess_grab(
        grab,
        &right,
        &left,
        out,
        shard,
        &GrabConfig::default(),
        &|| {
            let k = done.fetch_add(1, std::sync::atomic::Ordering::Relaxed) + 1;
            eprint!("\r  {k}/{mine} sequences");
        },
    )?;
    eprintln!();
    let frames: usize = report.clips.iter().map(|c| c.frames).sum();
    println!(
        "{} clips, {frames} frames at 30 fps; manifest {}",
        report.clips.len(),
        out.join(format!("import_{}_of_{}.json", shard.0, shard.1))
            .display()
    );
    Ok(())
}

/// Absolute form of a user path (xtask changes into the workspace root).
pub fn absolute(p: &Path) -> Result<PathBuf> {
    std::path::absolute(p).with_context(|| format!("{}", p.display()))
}
