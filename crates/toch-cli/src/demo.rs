//! `toch-cli demo`: the whole job on embedded defaults, no arguments, no network.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use candle_core::Device;
use toch::RefineOptions;
use toch_data::grasp::GraspObject;
use toch_data::motion::{MotionConfig, synthesize_sequence};
use toch_data::perturb::{PerturbConfig, Protocol, perturb};
use toch_eval::{EvalConfig, EvalObject, PreparedTruth};
use toch_mano::{HandModel, Side};

use crate::common::{ObjectUse, load_object};
use crate::plot::{Panel, Series, write_png};

/// Arguments of `toch-cli demo`.
#[derive(clap::Args)]
pub struct Args {
    /// Output folder.
    #[arg(long, default_value = "toch-demo")]
    pub out: PathBuf,
    /// Object mesh [default: the source tree's fixtures/objects/006_mustard_bottle.ply, a
    /// test-split object the shipped model never saw].
    #[arg(long)]
    pub object: Option<PathBuf>,
    /// Seed of the synthetic sequence and its noise.
    #[arg(long, default_value_t = 7)]
    pub seed: u64,
}

pub fn run(args: &Args) -> Result<()> {
    let object_path = args.object.clone().unwrap_or_else(|| {
        PathBuf::from(concat!(
            env!("CARGO_MANIFEST_DIR"),
            "/../../fixtures/objects/006_mustard_bottle.ply"
        ))
    });
    if !object_path.is_file() {
        bail!("{}: not found (pass --object MESH)", object_path.display());
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("{}", args.out.display()))?;
    let (name, mesh) = load_object(&object_path, ObjectUse::Compute, None)?;
    let model = HandModel::builtin(Side::Right)?;
    eprintln!("1/4 synthesising a grasp sequence on {name} (built-in hand)…");
    let grasp_object = GraspObject::new(&name, mesh.clone(), 0)?;
    let config = MotionConfig {
        frames: (90, 120),
        ..MotionConfig::default()
    };
    let Some(synth) = synthesize_sequence(&grasp_object, &model, &config, args.seed)? else {
        bail!("no grasp found on {name}; try another --seed");
    };
    let gt = synth.sequence;
    eprintln!(
        "2/4 perturbing it (protocol B: 1 cm translation, 0.3 PCA-σ articulation, 0.05 rad orientation)…"
    );
    let noisy = perturb(
        &gt,
        &model,
        &PerturbConfig::protocol(Protocol::B, None),
        args.seed,
    )?;
    eprintln!(
        "3/4 refining ({} frames: fields, auto-encoder, fit)…",
        gt.len()
    );
    let device = Device::Cpu;
    let ck = toch::default_checkpoint(&device)?;
    let options = RefineOptions::default();
    let toch::Comparison {
        smoothed, refined, ..
    } = toch::compare_with_baselines(&noisy, &mesh, &model, &ck, &options, &device, false)?;
    eprintln!("4/4 evaluating…");
    let ecfg = EvalConfig::default();
    let eobj = EvalObject::new(&mesh, &ecfg)?;
    let truth = PreparedTruth::new(&eobj, &gt, &model, &ecfg)?;
    let r_gt = truth.score(&gt)?;
    let r_in = truth.score(&noisy)?;
    let r_sm = truth.score(&smoothed)?;
    let r_out = truth.score(&refined.sequence)?;
    println!();
    print!(
        "{}",
        crate::eval::table(&[
            ("ground truth", &r_gt),
            ("input", &r_in),
            ("smoothed", &r_sm),
            ("refined", &r_out)
        ])
    );
    crate::refine::print_outcome(
        &refined,
        &options,
        &ck,
        toch::checkpoint_name(None, &options, false).as_deref(),
    );
    let t = &refined.times;
    println!(
        "refine: fields {:.2} s, network {:.2} s, fit {:.2} s, total {:.2} s for {} frames",
        t.field_s,
        t.network_s,
        t.fit_s,
        t.total_s,
        gt.len()
    );
    gt.clone()
        .with_posed_hand(&model)?
        .write(args.out.join("ground_truth.npz"))?;
    noisy
        .clone()
        .with_posed_hand(&model)?
        .write(args.out.join("input.npz"))?;
    refined.sequence.write(args.out.join("refined.npz"))?;
    let shown = [
        ("ground_truth", &gt),
        ("input", &noisy),
        ("refined", &refined.sequence),
    ];
    let options = toch::gltf::GlbOptions::default();
    for (name, seq) in shown {
        toch::gltf::write_glb(
            &args.out.join(format!("{name}.glb")),
            &mesh,
            &[(name.to_string(), seq)],
            &model,
            &options,
        )?;
    }
    // All three on one object, each hand in its own colour.
    let all: Vec<(String, &toch_field::Sequence)> =
        shown.iter().map(|(n, s)| (n.to_string(), *s)).collect();
    toch::gltf::write_glb(&args.out.join("compare.glb"), &mesh, &all, &model, &options)?;
    let report = crate::common::json_document(
        "demo",
        &[("object", &object_path)],
        serde_json::json!({
            "object": name, "seed": args.seed.to_string(), "frames": gt.len(),
            "ground_truth": r_gt, "input": r_in, "smoothed": r_sm, "refined": r_out,
            "times_s": refined.times,
        }),
    );
    toch_formats::write_atomic(
        &args.out.join("report.json"),
        serde_json::to_string_pretty(&report)?.as_bytes(),
    )?;
    // The ground truth last and widest, so that it is on top.
    let line = |label: &str, colour: [u8; 3], width: u32, values: &[f64]| Series {
        label: label.into(),
        colour,
        width,
        values: values.to_vec(),
    };
    let (red, orange, blue, grey) = ([215, 45, 40], [240, 150, 30], [30, 90, 220], [90, 90, 90]);
    let three = |f: &dyn Fn(&toch_eval::Report) -> Vec<f64>| {
        vec![
            line("input (noisy)", red, 2, &f(&r_in)),
            line("smoothed (±2 frames)", orange, 2, &f(&r_sm)),
            line("refined", blue, 2, &f(&r_out)),
        ]
    };
    // Contact IoU is undefined where neither hand touches: a gap, not 100 %.
    let iou = |r: &toch_eval::Report| -> Vec<f64> {
        r.per_frame_contact_iou_pct
            .iter()
            .zip(&r.per_frame_contact_union_points)
            .map(|(v, u)| if *u == 0 { f64::NAN } else { *v })
            .collect()
    };
    let mut pen = three(&|r| r.per_frame_pd_max_mm.clone());
    pen.push(line("ground truth", grey, 3, &r_gt.per_frame_pd_max_mm));
    write_png(
        &args.out.join("per_frame.png"),
        &format!(
            "{name}, {} frames, protocol B: the input, a moving average and refine, per frame",
            gt.len()
        ),
        &[
            Panel {
                title: "Joint error (MPJPE, unaligned; lower is better)".into(),
                y_label: "MPJPE [mm]".into(),
                series: three(&|r| r.per_frame_mpjpe_mm.clone()),
            },
            Panel {
                title: "Contact IoU against the ground truth, ±2 mm (higher is better; gaps: no contact)".into(),
                y_label: "contact IoU [%]".into(),
                series: three(&iou),
            },
            Panel {
                title: "Deepest hand vertex inside the object (lower is better)".into(),
                y_label: "max penetration [mm]".into(),
                series: pen,
            },
        ],
        1000,
        300,
    )?;
    println!(
        "wrote {}: ground_truth/input/refined .npz and .glb, report.json, per_frame.png (per-frame MPJPE, contact IoU and penetration of the input, a moving average and refine)",
        args.out.display()
    );
    Ok(())
}
