//! The auto-encoder: sizes, learning, checkpoints, resumption and inference.

mod common;

use candle_core::{Device, Tensor};
use toch_net::data::{FieldDataset, Sampling};
use toch_net::train::{TrainConfig, evaluate, train};
use toch_net::{Checkpoint, InferOptions, NetConfig, Stitch, denoise};

fn cpu() -> Device {
    Device::Cpu
}

/// `tiny` with the residual decoder (it reads the input field at its own points).
fn tiny_residual() -> NetConfig {
    NetConfig {
        name: "tiny-residual".into(),
        query_field: true,
        ..NetConfig::tiny()
    }
}

/// The model's y prediction on `x`, `q`, flattened.
fn predicted_y(ck: &Checkpoint, x: &Tensor, q: &Tensor) -> Vec<f32> {
    ck.model
        .forward(x, q)
        .unwrap()
        .y
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap()
}

/// Asserts that point k's predicted y (`y`, 3 per point) and d (`d`, decimetres) are
/// `want_y` and `want_d` within 1e-5.
fn assert_point_is(y: &[f32], d: &[f32], k: usize, want_y: &[f32], want_d: f32) {
    for (u, v) in y[3 * k..3 * k + 3].iter().zip(want_y) {
        assert!((u - v).abs() < 1e-5, "{k}: {u} {v}");
    }
    assert!((d[k] - want_d).abs() < 1e-5, "{k}: {} {want_d}", d[k]);
}

#[test]
fn parameter_counts_and_output_shapes() {
    let paper = Checkpoint::init(
        &NetConfig::paper(),
        common::meta(&NetConfig::paper()),
        0,
        &cpu(),
    )
    .unwrap();
    // The official model's count, computed by hand from model.py's layer shapes.
    assert_eq!(paper.num_parameters(), 1_506_693);
    let small = Checkpoint::init(
        &NetConfig::small(),
        common::meta(&NetConfig::small()),
        0,
        &cpu(),
    )
    .unwrap();
    assert!(
        small.num_parameters() < paper.num_parameters() / 3,
        "{}",
        small.num_parameters()
    );
    let tiny = Checkpoint::init(
        &NetConfig::tiny(),
        common::meta(&NetConfig::tiny()),
        0,
        &cpu(),
    )
    .unwrap();
    let x = Tensor::zeros((2, 30, 50, 11), candle_core::DType::F32, &cpu()).unwrap();
    let q = Tensor::zeros((2, 30, 40, 6), candle_core::DType::F32, &cpu()).unwrap();
    let z = tiny.model.encode(&x).unwrap();
    assert_eq!(z.dims(), &[2, 30, 16]);
    let p = tiny.model.decode(&z, &q).unwrap();
    assert_eq!(p.c_logit.dims(), &[2, 30, 40]);
    assert_eq!(p.y.dims(), &[2, 30, 40, 3]);
    assert_eq!(p.d_dm.dims(), &[2, 30, 40]);
}

#[test]
fn initialisation_is_deterministic_in_the_seed() {
    let c = NetConfig::tiny();
    let a = Checkpoint::init(&c, common::meta(&c), 5, &cpu()).unwrap();
    let b = Checkpoint::init(&c, common::meta(&c), 5, &cpu()).unwrap();
    let d = Checkpoint::init(&c, common::meta(&c), 6, &cpu()).unwrap();
    let x = Tensor::ones((1, 30, 20, 11), candle_core::DType::F32, &cpu()).unwrap();
    let q = Tensor::ones((1, 30, 20, 6), candle_core::DType::F32, &cpu()).unwrap();
    let out = |k: &Checkpoint| predicted_y(k, &x, &q);
    assert!(out(&a) == out(&b), "same seed differs");
    assert!(out(&a) != out(&d), "seed ignored");
}

fn tiny_run(epochs: usize) -> TrainConfig {
    TrainConfig {
        epochs,
        batch_size: 2,
        lr: 3e-3,
        lr_min: 3e-3,
        restart_epochs: 1e9,
        seed: 1,
        augment: false,
        ..TrainConfig::default()
    }
}

/// Trains `ck` on `data` without validation (quietly, into `out`) and evaluates it there.
fn train_and_evaluate(
    ck: &mut Checkpoint,
    data: &FieldDataset,
    out: &std::path::Path,
    run: &TrainConfig,
) -> toch_net::train::LossParts {
    train(ck, data, None, out, run, false, &cpu(), &mut |_| {}).unwrap();
    evaluate(ck, data, run, &cpu()).unwrap()
}

#[test]
fn a_tiny_model_overfits_a_few_windows() {
    let dir = tempfile::tempdir().unwrap();
    common::dataset(dir.path(), 300, 1, 45);
    let data = FieldDataset::open(dir.path(), "train").unwrap();
    assert_eq!(data.num_windows(), 2);
    let config = NetConfig::tiny();
    let mut ck = Checkpoint::init(&config, common::meta(&config), 0, &cpu()).unwrap();
    let epochs = 300;
    let run = tiny_run(epochs);
    let before = evaluate(&ck, &data, &run, &cpu()).unwrap();
    let log = train(
        &mut ck,
        &data,
        None,
        &dir.path().join("run"),
        &run,
        false,
        &cpu(),
        &mut |_| {},
    )
    .unwrap();
    let after = evaluate(&ck, &data, &run, &cpu()).unwrap();
    assert!(after.total * 10.0 < before.total, "{before:?} -> {after:?}");
    assert_eq!(log.epochs.len(), epochs);
    for f in [
        "best.safetensors",
        "best.json",
        "last.safetensors",
        "last.json",
        "resume.safetensors",
        "log.json",
    ] {
        assert!(dir.path().join("run").join(f).is_file(), "{f}");
    }
}

#[test]
fn save_load_round_trip_and_resume_are_exact() {
    let dir = tempfile::tempdir().unwrap();
    common::dataset(dir.path(), 200, 2, 30);
    let data = FieldDataset::open(dir.path(), "train").unwrap();
    let config = NetConfig::tiny();
    // Trains `ck` for `epochs` in `dir/<name>`, resuming there if asked.
    let run = |ck: &mut Checkpoint, name: &str, epochs: usize, resume: bool| {
        train(
            ck,
            &data,
            None,
            &dir.path().join(name),
            &tiny_run(epochs),
            resume,
            &cpu(),
            &mut |_| {},
        )
    };
    // Four epochs straight…
    let mut a = Checkpoint::init(&config, common::meta(&config), 3, &cpu()).unwrap();
    run(&mut a, "a", 4, false).unwrap();
    // …equal two epochs, then two more resumed from the saved state.
    let mut b = Checkpoint::init(&config, common::meta(&config), 3, &cpu()).unwrap();
    run(&mut b, "b", 2, false).unwrap();
    // An interruption during epoch 3 can leave a half-written temporary file; the user may
    // also have deleted or damaged the convenience copies. Resuming reads neither.
    let run_b = dir.path().join("b");
    std::fs::write(run_b.join(".resume.safetensors.999.tmp"), b"half a file").unwrap();
    std::fs::remove_file(run_b.join("last.safetensors")).unwrap();
    std::fs::write(run_b.join("log.json"), b"").unwrap();
    let mut meta2 = common::meta(&config);
    meta2.training = serde_json::json!({ "command": "resumed run" });
    let mut b2 = Checkpoint::init(&config, meta2, 99, &cpu()).unwrap();
    let log = run(&mut b2, "b", 4, true).unwrap();
    assert_eq!(log.epochs.len(), 4);
    // The checkpoints written after the resume record the resumed invocation too.
    let last = Checkpoint::load(&run_b.join("last"), &cpu()).unwrap();
    assert_eq!(
        last.meta.training["resumed"],
        serde_json::json!([{ "after_epoch": 2, "training": { "command": "resumed run" } }]),
        "{}",
        last.meta.training
    );
    let batch = data
        .batch(
            &[0, 1],
            &config,
            Sampling {
                augment: false,
                epoch: 0,
                seed: 0,
            },
        )
        .unwrap();
    let t = batch.to_tensors(&cpu()).unwrap();
    let out = |k: &Checkpoint| {
        k.model
            .forward(&t.input, &t.query)
            .unwrap()
            .c_logit
            .flatten_all()
            .unwrap()
            .to_vec1::<f32>()
            .unwrap()
    };
    assert!(out(&a) == out(&b2), "resumed run differs");
    // Resuming where no epoch has completed yet starts from the beginning.
    let mut c = Checkpoint::init(&config, common::meta(&config), 3, &cpu()).unwrap();
    run(&mut c, "c", 4, true).unwrap();
    assert!(
        out(&a) == out(&c),
        "a resumed run with nothing to resume differs"
    );
    // A resume state of another configuration is refused, naming the file.
    let small = NetConfig::small();
    let mut d = Checkpoint::init(&small, common::meta(&small), 3, &cpu()).unwrap();
    let err = run(&mut d, "a", 5, true).unwrap_err().to_string();
    assert!(
        err.contains("resume.safetensors") && err.contains("tiny"),
        "{err}"
    );
    // Save → load gives identical outputs.
    let loaded = Checkpoint::load(&dir.path().join("a/last.json"), &cpu()).unwrap();
    assert!(out(&a) == out(&loaded), "loaded checkpoint differs");
}

#[test]
fn checkpoints_for_another_model_or_hand_are_refused() {
    let dir = tempfile::tempdir().unwrap();
    let config = NetConfig::tiny();
    let ck = Checkpoint::init(&config, common::meta(&config), 0, &cpu()).unwrap();
    let path = dir.path().join("m");
    ck.save(&path).unwrap();
    // A description claiming other widths.
    let json = dir.path().join("m.json");
    let text = std::fs::read_to_string(&json)
        .unwrap()
        .replace("\"encoder_gru\": 32", "\"encoder_gru\": 64");
    std::fs::write(&json, text).unwrap();
    let e = Checkpoint::load(&path, &cpu()).unwrap_err().to_string();
    assert!(e.contains("m.safetensors") && e.contains("tiny"), "{e}");
    // Missing and corrupt files.
    let e = Checkpoint::load(&dir.path().join("nothing"), &cpu())
        .unwrap_err()
        .to_string();
    assert!(e.contains("nothing.json"), "{e}");
    std::fs::write(dir.path().join("bad.json"), "{").unwrap();
    assert!(
        Checkpoint::load(&dir.path().join("bad"), &cpu())
            .unwrap_err()
            .to_string()
            .contains("bad.json")
    );
    // Truncated weights, weights with a tensor too many and a missing weights file: each
    // refused by the file loader (naming the weights file) and by the bytes loader.
    let good = dir.path().join("g");
    ck.save(&good).unwrap();
    let good_json = std::fs::read_to_string(dir.path().join("g.json")).unwrap();
    let bytes = std::fs::read(dir.path().join("g.safetensors")).unwrap();
    let mut extra = candle_core::safetensors::load_buffer(&bytes, &cpu()).unwrap();
    extra.insert(
        "extra.weight".into(),
        candle_core::Tensor::zeros(3, candle_core::DType::F32, &cpu()).unwrap(),
    );
    let extra_path = dir.path().join("extra.safetensors");
    candle_core::safetensors::save(&extra, &extra_path).unwrap();
    let cases: [(&str, Vec<u8>); 2] = [
        ("truncated", bytes[..bytes.len() / 2].to_vec()),
        ("tensor too many", std::fs::read(&extra_path).unwrap()),
    ];
    for (what, weights) in cases {
        std::fs::write(dir.path().join("g.safetensors"), &weights).unwrap();
        let e = Checkpoint::load(&good, &cpu()).unwrap_err().to_string();
        assert!(e.contains("g.safetensors"), "{what}: {e}");
        assert!(
            Checkpoint::from_bytes(&good_json, &weights, "g", &cpu()).is_err(),
            "{what}"
        );
    }
    let e = Checkpoint::load(&good, &cpu()).unwrap_err().to_string();
    assert!(e.contains("tiny") && e.contains("tensors"), "{e}");
    std::fs::remove_file(dir.path().join("g.safetensors")).unwrap();
    let e = Checkpoint::load(&good, &cpu()).unwrap_err().to_string();
    assert!(
        e.contains("g.safetensors") && e.contains("no such file"),
        "{e}"
    );
    // A field from another canonical space (another hand model).
    let mut f = common::field(&common::points(50), 10, 0.0, 0.0);
    f.space.scale = 3.0;
    let e = denoise(&ck, &f, &InferOptions::default(), &cpu())
        .unwrap_err()
        .to_string();
    assert!(e.contains("canonical space"), "{e}");
}

/// `Checkpoint::average` is the mean of its sources, weight by weight (checked on every
/// tensor against a mean computed here), one checkpoint averages to itself, and models
/// of other layers, another hand space or another input hand are refused.
#[test]
fn averaging_checkpoints_takes_the_mean_of_each_weight_and_refuses_other_models() {
    let config = NetConfig::tiny();
    let a = Checkpoint::init(&config, common::meta(&config), 1, &cpu()).unwrap();
    let b = Checkpoint::init(&config, common::meta(&config), 2, &cpu()).unwrap();
    let c = Checkpoint::init(&config, common::meta(&config), 3, &cpu()).unwrap();
    let training = serde_json::json!({ "averaged": ["a", "b", "c"] });
    let soup = Checkpoint::average(&[&a, &b, &c], training.clone()).unwrap();
    assert_eq!(soup.meta.training, training);
    assert_eq!(soup.meta.config, config);
    let values = |ck: &Checkpoint| -> Vec<(String, Vec<f32>)> {
        ck.named_vars()
            .unwrap()
            .into_iter()
            .map(|(k, v)| (k, v.as_tensor().flatten_all().unwrap().to_vec1().unwrap()))
            .collect()
    };
    let (va, vb, vc, vs) = (values(&a), values(&b), values(&c), values(&soup));
    assert_eq!(vs.len(), va.len());
    let mut differing = 0;
    for (((ka, xa), (_, xb)), ((_, xc), (ks, xs))) in va.iter().zip(&vb).zip(vc.iter().zip(&vs)) {
        assert_eq!(ka, ks);
        for (i, s) in xs.iter().enumerate() {
            let mean = (xa[i] as f64 + xb[i] as f64 + xc[i] as f64) / 3.0;
            assert!(
                (*s as f64 - mean).abs() <= 1e-7 * (1.0 + mean.abs()),
                "{ka}[{i}]"
            );
            differing += usize::from(xa[i] != xb[i]);
        }
    }
    // The sources differ, so the mean is not any one of them.
    assert!(differing > 100, "{differing}");
    let alone = Checkpoint::average(&[&a], serde_json::Value::Null).unwrap();
    assert_eq!(values(&alone), va);

    let refused = |sources: &[&Checkpoint], words: &[&str]| {
        let e = Checkpoint::average(sources, serde_json::Value::Null)
            .unwrap_err()
            .to_string();
        assert!(words.iter().all(|w| e.contains(w)), "{e}");
    };
    let small = NetConfig::small();
    let other = Checkpoint::init(&small, common::meta(&small), 0, &cpu()).unwrap();
    refused(&[&a, &other], &["checkpoint 2 of 2", "layers differ"]);
    let mut far = Checkpoint::init(&config, common::meta(&config), 4, &cpu()).unwrap();
    far.meta.canonical_scale *= 2.0;
    refused(
        &[&a, &b, &far],
        &["checkpoint 3 of 3", "canonical hand space"],
    );
    let mut fitted = Checkpoint::init(&config, common::meta(&config), 5, &cpu()).unwrap();
    fitted.meta.input_hand = "temporal-fit".into();
    refused(&[&a, &fitted], &["temporal-fit"]);
    refused(&[], &["at least one"]);
}

/// `copy_weights_from` (`train --init`) gives a model with the source's outputs, with
/// other points per window allowed; other widths or another hand space are refused and
/// leave the model as it was.
#[test]
fn warm_start_copies_weights_and_refuses_other_models() {
    let config = NetConfig::tiny();
    let src = Checkpoint::init(&config, common::meta(&config), 1, &cpu()).unwrap();
    let mut fewer_points = config.clone();
    fewer_points.input_points = 16;
    fewer_points.query_points = 16;
    let mut dst = Checkpoint::init(&fewer_points, common::meta(&fewer_points), 2, &cpu()).unwrap();
    let x = Tensor::rand(0f32, 1f32, (1, 30, 40, 11), &cpu()).unwrap();
    let q = Tensor::rand(0f32, 1f32, (1, 30, 40, 6), &cpu()).unwrap();
    let out = |ck: &Checkpoint| predicted_y(ck, &x, &q);
    let before = out(&dst);
    assert_ne!(before, out(&src));
    dst.copy_weights_from(&src).unwrap();
    assert_eq!(out(&dst), out(&src));

    let small = NetConfig::small();
    let other = Checkpoint::init(&small, common::meta(&small), 0, &cpu()).unwrap();
    let mut fresh = Checkpoint::init(&config, common::meta(&config), 2, &cpu()).unwrap();
    let e = fresh.copy_weights_from(&other).unwrap_err().to_string();
    assert!(e.contains("small") && e.contains("layers differ"), "{e}");
    let mut far = Checkpoint::init(&config, common::meta(&config), 1, &cpu()).unwrap();
    far.meta.canonical_scale *= 2.0;
    let e = fresh.copy_weights_from(&far).unwrap_err().to_string();
    assert!(e.contains("canonical hand space"), "{e}");
    assert_eq!(out(&fresh), before);
}

#[test]
fn inference_on_short_and_long_sequences() {
    let config = NetConfig::tiny();
    let ck = Checkpoint::init(&config, common::meta(&config), 0, &cpu()).unwrap();
    let pts = common::points(120);
    for frames in [7, 95] {
        let f = common::field(&pts, frames, 0.3, 0.002);
        for stitch in [Stitch::Blend, Stitch::Owner] {
            let opts = InferOptions {
                stitch,
                threshold: 0.0,
                ..InferOptions::default()
            };
            let out = denoise(&ck, &f, &opts, &cpu()).unwrap();
            assert_eq!(out.num_frames(), frames);
            assert_eq!(out.num_points(), 120);
            assert!(out.d.iter().flatten().all(|d| d.is_finite() && *d <= 0.1));
            assert!(out.y.iter().flatten().all(|y| y.is_finite()));
            // Deterministic.
            assert_eq!(out, denoise(&ck, &f, &opts, &cpu()).unwrap());
        }
    }
    let empty = common::field(&pts, 0, 0.0, 0.0);
    assert!(denoise(&ck, &empty, &InferOptions::default(), &cpu()).is_err());
}

/// One window (a sequence of exactly T frames, and one shorter than T, padded with its
/// last frame) denoises to what the network returns for that window's input, built here
/// as the network reads it: every frame's points `[p, c, y, d, n]` (normalised points)
/// and the queries `[p, n]`, with the field at the query for a residual decoder. So the
/// per-frame features `denoise` gathers are those of the right frames, in order.
#[test]
fn one_window_denoises_to_the_networks_reading_of_it() {
    use toch_net::data::NormalisedPoints;
    for query_field in [false, true] {
        let mut config = NetConfig::tiny();
        config.query_field = query_field;
        let ck = Checkpoint::init(&config, common::meta(&config), 4, &cpu()).unwrap();
        let model = ck.inference_model().unwrap();
        let t = config.window;
        let pts = common::points(150);
        for frames in [5, t] {
            let f = common::field(&pts, frames, 0.7, 0.003);
            let opts = InferOptions {
                stitch: Stitch::Owner,
                threshold: 0.5,
                ..InferOptions::default()
            };
            let out = denoise(&ck, &f, &opts, &cpu()).unwrap();
            let norm = NormalisedPoints::new(&f.points, &f.normals);
            let n = f.num_points();
            let qd = config.query_dim();
            let (mut x, mut q) = (vec![0f32; t * n * 11], vec![0f32; t * n * qd]);
            for ft in 0..t {
                let fr = ft.min(frames - 1);
                for i in 0..n {
                    let (o, oq) = ((ft * n + i) * 11, (ft * n + i) * qd);
                    let (p, nn) = (norm.points[i].to_array(), norm.normals[i].to_array());
                    x[o..o + 3].copy_from_slice(&p);
                    x[o + 8..o + 11].copy_from_slice(&nn);
                    q[oq..oq + 3].copy_from_slice(&p);
                    q[oq + 3..oq + 6].copy_from_slice(&nn);
                    if f.c[fr][i] {
                        let y = f.y[fr][i].to_array();
                        x[o + 3] = 1.0;
                        x[o + 4..o + 7].copy_from_slice(&y);
                        x[o + 7] = f.d[fr][i];
                        if query_field {
                            q[oq + 6] = 1.0;
                            q[oq + 7..oq + 10].copy_from_slice(&y);
                            q[oq + 10] = f.d[fr][i];
                        }
                    }
                }
            }
            let x = Tensor::from_vec(x, (1, t, n, 11), &cpu()).unwrap();
            let q = Tensor::from_vec(q, (1, t, n, qd), &cpu()).unwrap();
            let pred = model.infer(&x, &q).unwrap();
            let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let prob = flat(&candle_nn::ops::sigmoid(&pred.c_logit).unwrap());
            let (y, d) = (flat(&pred.y), flat(&pred.d_dm));
            let mut contacts = 0;
            for fr in 0..frames {
                for i in 0..n {
                    let k = fr * n + i;
                    assert_eq!(
                        out.c[fr][i],
                        prob[k] > 0.5,
                        "{query_field} frame {fr} point {i}"
                    );
                    if out.c[fr][i] {
                        contacts += 1;
                        let yk = glam::Vec3::new(y[3 * k], y[3 * k + 1], y[3 * k + 2]);
                        assert!(
                            (out.y[fr][i] - yk).length() < 1e-6,
                            "{query_field} {fr} {i}"
                        );
                        let dk = (d[k] * 0.1).min(f.cutoff_m);
                        assert!((out.d[fr][i] - dk).abs() < 1e-7, "{query_field} {fr} {i}");
                    }
                }
            }
            assert!(
                contacts > 0,
                "{query_field}, {frames} frames: no contact to compare"
            );
        }
    }
}

/// The confidence a denoised field can carry: 0 at the threshold, 1 at certainty,
/// growing with the probability; turning it on changes nothing else; it is 0 where c
/// is false and shrinks for the same correspondence as the threshold rises.
#[test]
fn denoised_correspondences_carry_their_confidence() {
    use toch_net::contact_confidence;
    for thr in [0.5f32, 6.0 / 7.0, 0.95] {
        assert!(contact_confidence(thr, thr).abs() < 1e-6, "{thr}");
        assert_eq!(contact_confidence(1.0, thr), 1.0);
        assert_eq!(contact_confidence(thr * 0.9, thr), 0.0);
        let mut last = 0.0;
        for k in 1..=20 {
            let p = thr + (1.0 - thr) * k as f32 / 20.0;
            let w = contact_confidence(p, thr);
            assert!(w > last && w <= 1.0, "{thr} {p}: {w} after {last}");
            last = w;
        }
    }
    // With the official threshold it is 2p − 1.
    assert!((contact_confidence(0.8, 0.5) - 0.6).abs() < 1e-6);

    let config = NetConfig::tiny();
    let ck = Checkpoint::init(&config, common::meta(&config), 0, &cpu()).unwrap();
    let pts = common::points(120);
    let f = common::field(&pts, 40, 0.3, 0.002);
    let at = |threshold: f32, confidence: bool| {
        let opts = InferOptions {
            threshold,
            confidence,
            ..InferOptions::default()
        };
        denoise(&ck, &f, &opts, &cpu()).unwrap()
    };
    // The untrained model's probabilities sit near 0.5: thresholds either side of it.
    let (lo, hi) = (at(0.45, true), at(0.5, true));
    let plain = at(0.45, false);
    assert_eq!(plain.confidence, None);
    assert_eq!(
        (&plain.c, &plain.d, &plain.y),
        (&lo.c, &lo.d, &lo.y),
        "the confidence changes nothing else"
    );
    let (conf_lo, conf_hi) = (
        lo.confidence.as_ref().unwrap(),
        hi.confidence.as_ref().unwrap(),
    );
    assert_eq!(conf_lo.len(), 40);
    let (mut both, mut only_lo) = (0, 0);
    for t in 0..40 {
        assert_eq!(conf_lo[t].len(), 120);
        for i in 0..120 {
            let (a, b) = (conf_lo[t][i], conf_hi[t][i]);
            if !lo.c[t][i] {
                assert_eq!(a, 0.0);
            } else {
                assert!(a > 0.0 && a <= 1.0, "{a}");
            }
            if hi.c[t][i] {
                assert!(lo.c[t][i], "a higher threshold keeps a subset");
                assert!(b < a, "the same correspondence: {b} at 0.5, {a} at 0.45");
                both += 1;
            } else if lo.c[t][i] {
                only_lo += 1;
            }
        }
    }
    assert!(both > 0 && only_lo > 0, "{both} kept, {only_lo} dropped");
    let mean = lo.mean_confidence().unwrap();
    assert!(mean > 0.0 && mean < 1.0, "{mean}");
}

/// The confidence head: 2·head_width + 1 more parameters; warm-started from a model
/// without it, every other output is the source's and the head starts at a confidence
/// of 0.5, which the denoised field then carries; trained alone, it learns (its loss
/// falls) while every other weight stays where the warm start put it; and a model
/// without the head cannot be trained that way.
#[test]
fn the_confidence_head_is_learned_on_a_frozen_network() {
    let residual = tiny_residual();
    let confident = NetConfig {
        name: "tiny-confident".into(),
        confidence_head: true,
        ..residual.clone()
    };
    let src = Checkpoint::init(&residual, common::meta(&residual), 1, &cpu()).unwrap();
    let mut ck = Checkpoint::init(&confident, common::meta(&confident), 2, &cpu()).unwrap();
    assert_eq!(
        ck.num_parameters(),
        src.num_parameters() + 2 * confident.head_width + 1
    );
    ck.copy_weights_from(&src).unwrap();
    // Only the head is new; the reverse (dropping a head) is refused.
    let mut back = Checkpoint::init(&residual, common::meta(&residual), 3, &cpu()).unwrap();
    assert!(back.copy_weights_from(&ck).is_err());
    let x = Tensor::rand(0f32, 1f32, (1, 30, 40, 11), &cpu()).unwrap();
    let q = Tensor::rand(0f32, 1f32, (1, 30, 40, 11), &cpu()).unwrap();
    let (a, b) = (
        src.model.forward(&x, &q).unwrap(),
        ck.model.forward(&x, &q).unwrap(),
    );
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(a.conf_logit.is_none());
    assert_eq!(flat(&a.c_logit), flat(&b.c_logit));
    assert_eq!(flat(&a.y), flat(&b.y));
    assert_eq!(flat(&a.d_dm), flat(&b.d_dm));
    assert!(
        flat(b.conf_logit.as_ref().unwrap())
            .iter()
            .all(|v| *v == 0.0)
    );

    // Denoised: the head's probability is each correspondence's confidence.
    let pts = common::points(120);
    let f = common::field(&pts, 40, 0.3, 0.002);
    let opts = InferOptions {
        threshold: 0.3,
        confidence: true,
        ..InferOptions::default()
    };
    let out = denoise(&ck, &f, &opts, &cpu()).unwrap();
    let conf = out.confidence.as_ref().unwrap();
    assert_eq!(conf.len(), 40);
    let mut seen = 0;
    for (c, w) in out.c.iter().flatten().zip(conf.iter().flatten()) {
        if *c {
            assert!((w - 0.5).abs() < 1e-6, "{w}");
            seen += 1;
        } else {
            assert_eq!(*w, 0.0);
        }
    }
    assert!(seen > 0);

    // Trained alone.
    let dir = tempfile::tempdir().unwrap();
    common::dataset(dir.path(), 300, 1, 45);
    let data = FieldDataset::open(dir.path(), "train").unwrap();
    let run = TrainConfig {
        train_only_confidence: true,
        ..tiny_run(30)
    };
    let before = evaluate(&ck, &data, &run, &cpu()).unwrap();
    let frozen: Vec<(String, Vec<f32>)> = ck
        .named_vars()
        .unwrap()
        .into_iter()
        .filter(|(k, _)| !k.starts_with("dec_conf."))
        .map(|(k, v)| (k, flat(v.as_tensor())))
        .collect();
    let after = train_and_evaluate(&mut ck, &data, &dir.path().join("run"), &run);
    assert!(
        before.conf > 0.0 && after.conf < 0.9 * before.conf,
        "{before:?} -> {after:?}"
    );
    assert_eq!((after.c, after.y, after.d), (before.c, before.y, before.d));
    let vars: std::collections::HashMap<String, candle_core::Var> =
        ck.named_vars().unwrap().into_iter().collect();
    for (k, v) in &frozen {
        assert_eq!(&flat(vars[k].as_tensor()), v, "{k} moved");
    }
    assert!(
        flat(vars["dec_conf.weight"].as_tensor())
            .iter()
            .any(|w| *w != 0.0)
    );
    // A model without the head refuses the run.
    let mut plain = Checkpoint::init(&residual, common::meta(&residual), 1, &cpu()).unwrap();
    let e = train(
        &mut plain,
        &data,
        None,
        &dir.path().join("run2"),
        &run,
        false,
        &cpu(),
        &mut |_| {},
    )
    .unwrap_err()
    .to_string();
    assert!(e.contains("confidence head"), "{e}");
}

/// Loading sets subnormal weights to zero (Adam's L2 decay shrinks idle weights
/// geometrically; `small-continued` as first saved had 3.2 % of them, which made its
/// inference 2.2× slower): a saved checkpoint with subnormals written into two of its
/// tensors loads, from the file and from bytes, with none, and every other weight equal.
#[test]
fn loading_flushes_subnormal_weights() {
    let config = NetConfig::tiny();
    let ck = Checkpoint::init(&config, common::meta(&config), 3, &cpu()).unwrap();
    let dir = tempfile::tempdir().unwrap();
    let stem = dir.path().join("sub");
    ck.save(&stem).unwrap();
    let weights = stem.with_extension("safetensors");
    let mut raw = candle_core::safetensors::load(&weights, &cpu()).unwrap();
    let mut names: Vec<String> = raw.keys().cloned().collect();
    names.sort();
    for name in &names[..2] {
        let t = &raw[name];
        let mut v = t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        for (k, x) in v.iter_mut().enumerate().step_by(3) {
            *x = if k % 2 == 0 { 1e-40 } else { -3e-39 };
        }
        let edited = Tensor::from_vec(v, t.shape(), &cpu()).unwrap();
        raw.insert(name.clone(), edited);
    }
    candle_core::safetensors::save(&raw, &weights).unwrap();
    let subnormal = |x: f32| x != 0.0 && x.abs() < f32::MIN_POSITIVE;
    let json = std::fs::read_to_string(stem.with_extension("json")).unwrap();
    let bytes = std::fs::read(&weights).unwrap();
    for loaded in [
        Checkpoint::load(&stem, &cpu()).unwrap(),
        Checkpoint::from_bytes(&json, &bytes, "sub", &cpu()).unwrap(),
    ] {
        let data = loaded.vars.data().lock().unwrap();
        let mut flushed = 0;
        for (name, var) in data.iter() {
            let got = var
                .as_tensor()
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap();
            let stored = raw[name].flatten_all().unwrap().to_vec1::<f32>().unwrap();
            for (a, b) in got.iter().zip(&stored) {
                assert!(!subnormal(*a), "`{name}` keeps a subnormal weight");
                if subnormal(*b) {
                    assert_eq!(*a, 0.0);
                    flushed += 1;
                } else {
                    assert_eq!(a, b, "`{name}`");
                }
            }
        }
        assert!(flushed > 10, "{flushed} weights flushed");
    }
}

/// The residual decoder: its query carries the input field; freshly initialised, and
/// warm-started from a plain model of the same widths, it outputs the input's own y and d
/// where the input has a correspondence (its correction heads start at zero), and the
/// warm start the plain model's contacts; it decodes only on the input's own points.
#[test]
fn residual_model_corrects_the_input_field() {
    let plain_config = NetConfig::tiny();
    let config = tiny_residual();
    assert_eq!(config.query_dim(), 11);
    assert_eq!(NetConfig::residual().query_dim(), 11);
    assert_eq!(NetConfig::small().query_dim(), 6);
    let plain = Checkpoint::init(&plain_config, common::meta(&plain_config), 1, &cpu()).unwrap();
    let mut ck = Checkpoint::init(&config, common::meta(&config), 2, &cpu()).unwrap();
    // Five more inputs to the first decoder layer (width 16) and the two correction
    // heads on the last block's 16 channels: 80 + 51 + 17 parameters.
    assert_eq!(
        ck.num_parameters(),
        plain.num_parameters() + 5 * 16 + 51 + 17
    );
    ck.copy_weights_from(&plain).unwrap();
    // A plain model cannot start from a residual one.
    let mut back = Checkpoint::init(&plain_config, common::meta(&plain_config), 3, &cpu()).unwrap();
    let e = back.copy_weights_from(&ck).unwrap_err().to_string();
    assert!(e.contains("layers differ"), "{e}");

    let x = Tensor::rand(0f32, 1f32, (1, 30, 40, 11), &cpu()).unwrap();
    let pos = Tensor::rand(0f32, 1f32, (1, 30, 40, 6), &cpu()).unwrap();
    // The input field at the query points: c alternating 1/0, y and d random.
    let c: Vec<f32> = (0..30 * 40).map(|k| (k % 2) as f32).collect();
    let c = Tensor::from_vec(c, (1, 30, 40, 1), &cpu()).unwrap();
    let y_in = Tensor::rand(-1f32, 1f32, (1, 30, 40, 3), &cpu()).unwrap();
    let d_in = Tensor::rand(-0.01f32, 0.05f32, (1, 30, 40, 1), &cpu()).unwrap();
    let q = Tensor::cat(&[&pos, &c, &y_in, &d_in], 3).unwrap();
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // Freshly initialised (no warm start), its correction heads are zero too: where the
    // input has a correspondence it returns the input's y and d from the first step.
    let fresh = Checkpoint::init(&config, common::meta(&config), 4, &cpu()).unwrap();
    let pf = fresh.model.forward(&x, &q).unwrap();
    let (cf, yf, df) = (flat(&c), flat(&y_in), flat(&d_in));
    let (y, d) = (flat(&pf.y), flat(&pf.d_dm));
    for k in (0..cf.len()).filter(|&k| cf[k] == 1.0) {
        for (a, b) in y[3 * k..3 * k + 3].iter().zip(&yf[3 * k..3 * k + 3]) {
            assert!((a - b).abs() < 1e-5, "fresh {k}: {a} {b}");
        }
        assert!((d[k] - 10.0 * df[k]).abs() < 1e-5, "fresh {k}");
    }
    let p = ck.model.forward(&x, &q).unwrap();
    let p0 = plain.model.forward(&x, &pos).unwrap();
    for (a, b) in flat(&p.c_logit).iter().zip(flat(&p0.c_logit)) {
        assert!((a - b).abs() < 1e-5, "{a} {b}");
    }
    // Where c_in = 1 the input's y and d (d in decimetres), elsewhere the plain model's.
    let (y, y0, d, d0) = (flat(&p.y), flat(&p0.y), flat(&p.d_dm), flat(&p0.d_dm));
    for k in 0..cf.len() {
        let (want_y, want_d) = if cf[k] == 1.0 {
            (&yf[3 * k..3 * k + 3], 10.0 * df[k])
        } else {
            (&y0[3 * k..3 * k + 3], d0[k])
        };
        assert_point_is(&y, &d, k, want_y, want_d);
    }

    // Inference: at threshold 0 every point is a correspondence; where the input has one,
    // its y and d come back unchanged (the heads are still zero).
    let pts = common::points(60);
    let f = common::field(&pts, 40, 0.3, 0.002);
    let opts = InferOptions {
        threshold: 0.0,
        ..InferOptions::default()
    };
    let out = denoise(&ck, &f, &opts, &cpu()).unwrap();
    for t in 0..40 {
        for i in 0..60 {
            if f.c[t][i] {
                assert!((out.d[t][i] - f.d[t][i]).abs() < 1e-6);
                assert!((out.y[t][i] - f.y[t][i]).length() < 1e-5);
            }
        }
    }
    let other = common::points(50);
    let e = toch_net::transfer(&ck, &f, &other, &opts, &cpu())
        .unwrap_err()
        .to_string();
    assert!(e.contains("cannot decode on another object"), "{e}");
}

/// The per-point temporal context: a residual model with it starts from one without as
/// the identity (its projection at zero, its convolutions at their random start, so that
/// they get a gradient); and it reads exactly its ±r(r + 1) frames of each point's own
/// history: a query changed in one frame changes that point's outputs in the frames
/// within reach and no others.
#[test]
fn a_temporal_context_starts_as_the_identity_and_reads_its_reach() {
    let residual = tiny_residual();
    let r = 2;
    let temporal = NetConfig {
        name: "tiny-temporal".into(),
        point_temporal_radius: r,
        ..residual.clone()
    };
    assert_eq!(NetConfig::residual_temporal().point_temporal_radius, 3);
    assert!(
        NetConfig::NAMES
            .iter()
            .all(|n| NetConfig::by_name(n).is_some())
    );
    let src = Checkpoint::init(&residual, common::meta(&residual), 1, &cpu()).unwrap();
    let mut ck = Checkpoint::init(&temporal, common::meta(&temporal), 2, &cpu()).unwrap();
    // On the third block's 2·16 channels: two convolutions of 5 taps, one projection.
    let c = 2 * temporal.decoder_widths[2];
    assert_eq!(
        ck.num_parameters(),
        src.num_parameters() + 2 * ((2 * r + 1) * c * c + c) + c * c + c
    );
    ck.copy_weights_from(&src).unwrap();
    let mut back = Checkpoint::init(&residual, common::meta(&residual), 3, &cpu()).unwrap();
    let e = back.copy_weights_from(&ck).unwrap_err().to_string();
    assert!(e.contains("layers differ"), "{e}");
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    // The same seed's fresh model: what the convolutions started as.
    let fresh = Checkpoint::init(&temporal, common::meta(&temporal), 2, &cpu()).unwrap();
    let fresh: std::collections::HashMap<String, Vec<f32>> = fresh
        .named_vars()
        .unwrap()
        .into_iter()
        .map(|(k, v)| (k, flat(v.as_tensor())))
        .collect();
    for (name, var) in ck.named_vars().unwrap() {
        let v = flat(var.as_tensor());
        if name.starts_with("dec_tconv.proj") {
            assert!(v.iter().all(|x| *x == 0.0), "{name} starts at zero");
        } else if name.starts_with("dec_tconv.t") {
            assert_eq!(v, fresh[&name], "{name} keeps its random start");
            if name.ends_with("weight") {
                assert!(v.iter().any(|x| *x != 0.0), "{name}");
            }
        }
    }
    let (t, n) = (30, 40);
    let x = Tensor::rand(0f32, 1f32, (1, t, n, 11), &cpu()).unwrap();
    let q = Tensor::rand(0f32, 1f32, (1, t, n, 11), &cpu()).unwrap();
    let (a, b) = (
        src.model.forward(&x, &q).unwrap(),
        ck.model.forward(&x, &q).unwrap(),
    );
    assert_eq!(flat(&a.c_logit), flat(&b.c_logit));
    assert_eq!(flat(&a.y), flat(&b.y));
    assert_eq!(flat(&a.d_dm), flat(&b.d_dm));

    // A model of its own (every weight random): change point 7's query in frame 12.
    let own = Checkpoint::init(&temporal, common::meta(&temporal), 4, &cpu()).unwrap();
    let (t0, p0) = (12, 7);
    let bump = Tensor::zeros((1, t, n, 11), candle_core::DType::F32, &cpu())
        .unwrap()
        .slice_assign(
            &[0..1, t0..t0 + 1, p0..p0 + 1, 0..11],
            &Tensor::ones((1, 1, 1, 11), candle_core::DType::F32, &cpu()).unwrap(),
        )
        .unwrap();
    let before = flat(&own.model.forward(&x, &q).unwrap().c_logit);
    let after = flat(
        &own.model
            .forward(&x, &(&q + bump).unwrap())
            .unwrap()
            .c_logit,
    );
    let reach = r * (r + 1);
    for f in 0..t {
        let changed = before[f * n + p0] != after[f * n + p0];
        assert_eq!(
            changed,
            f.abs_diff(t0) <= reach,
            "frame {f}: {} → {}",
            before[f * n + p0],
            after[f * n + p0]
        );
    }
}

/// The neighbours' field ([`NetConfig::neighbours`]): a model with it starts from a
/// residual one (its first decoder layer widened by zero columns, its neighbour heads at
/// zero). Where the input has a correspondence, or no neighbour has one, every output is
/// then the residual model's; where only neighbours have one, y and d are their mean.
/// Inference builds the neighbours' field from the whole field at the object's points.
#[test]
fn a_neighbour_decoder_starts_from_the_neighbours_mean() {
    let residual = tiny_residual();
    let config = NetConfig {
        name: "tiny-neighbours".into(),
        neighbours: 4,
        neighbour_heads: true,
        ..residual.clone()
    };
    assert_eq!(config.query_dim(), 16);
    assert_eq!(NetConfig::residual_neighbours().query_dim(), 16);
    let src = Checkpoint::init(&residual, common::meta(&residual), 1, &cpu()).unwrap();
    let mut ck = Checkpoint::init(&config, common::meta(&config), 2, &cpu()).unwrap();
    // Five more inputs to the first decoder layer (width 16), two more heads on the last
    // block's 16 channels: 80 + 51 + 17 parameters.
    assert_eq!(ck.num_parameters(), src.num_parameters() + 5 * 16 + 51 + 17);
    ck.copy_weights_from(&src).unwrap();
    let mut back = Checkpoint::init(&residual, common::meta(&residual), 3, &cpu()).unwrap();
    let e = back.copy_weights_from(&ck).unwrap_err().to_string();
    assert!(e.contains("layers differ"), "{e}");

    let (t, n) = (30, 40);
    let rand = |lo: f32, hi: f32, c: usize| Tensor::rand(lo, hi, (1, t, n, c), &cpu()).unwrap();
    let x = rand(0.0, 1.0, 11);
    let pos = rand(0.0, 1.0, 6);
    // The input's c alternates 1/0; the neighbours' fraction is 0 or 0.5 in pairs.
    let c: Vec<f32> = (0..t * n).map(|k| (k % 2) as f32).collect();
    let a: Vec<f32> = (0..t * n).map(|k| ((k / 2) % 2) as f32 * 0.5).collect();
    let c = Tensor::from_vec(c, (1, t, n, 1), &cpu()).unwrap();
    let a = Tensor::from_vec(a, (1, t, n, 1), &cpu()).unwrap();
    let (y_in, d_in) = (rand(-1.0, 1.0, 3), rand(-0.01, 0.05, 1));
    let (y_nb, d_nb) = (rand(-1.0, 1.0, 3), rand(-0.01, 0.05, 1));
    let q11 = Tensor::cat(&[&pos, &c, &y_in, &d_in], 3).unwrap();
    let q16 = Tensor::cat(&[&q11, &a, &y_nb, &d_nb], 3).unwrap();
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    let p = ck.model.forward(&x, &q16).unwrap();
    let p0 = src.model.forward(&x, &q11).unwrap();
    for (u, v) in flat(&p.c_logit).iter().zip(flat(&p0.c_logit)) {
        assert!((u - v).abs() < 1e-5, "{u} {v}");
    }
    let (cf, af, ynb, dnb) = (flat(&c), flat(&a), flat(&y_nb), flat(&d_nb));
    let (y, y0, d, d0) = (flat(&p.y), flat(&p0.y), flat(&p.d_dm), flat(&p0.d_dm));
    let mut from_neighbours = 0;
    for k in 0..cf.len() {
        let (want_y, want_d) = if cf[k] == 0.0 && af[k] > 0.0 {
            from_neighbours += 1;
            (&ynb[3 * k..3 * k + 3], 10.0 * dnb[k])
        } else {
            (&y0[3 * k..3 * k + 3], d0[k])
        };
        assert_point_is(&y, &d, k, want_y, want_d);
    }
    assert_eq!(from_neighbours, t * n / 4);

    // Inference, at threshold 0: a point without a correspondence whose neighbours have
    // some gets their mean y and d.
    let pts = common::points(60);
    let f = common::field(&pts, 40, 0.3, 0.002);
    let opts = InferOptions {
        threshold: 0.0,
        ..InferOptions::default()
    };
    let out = denoise(&ck, &f, &opts, &cpu()).unwrap();
    let table = toch_net::NeighbourTable::new(&pts.points, 4);
    let mut checked = 0;
    for t in 0..40 {
        for i in 0..60 {
            let [share, yx, yy, yz, dm] =
                toch_net::neighbour_field(table.of(i), &f.c[t], &f.y[t], &f.d[t]);
            if f.c[t][i] {
                assert!((out.y[t][i] - f.y[t][i]).length() < 1e-5);
            } else if share > 0.0 {
                checked += 1;
                assert!((out.y[t][i] - glam::Vec3::new(yx, yy, yz)).length() < 1e-5);
                assert!((out.d[t][i] - dm).abs() < 1e-6, "{t} {i}");
            }
        }
    }
    assert!(checked > 100, "{checked}");

    // Without its heads the neighbours' field is only an input: warm-started from the
    // residual model, the model is that model, whatever the neighbours say.
    let input_only = NetConfig {
        neighbour_heads: false,
        ..config.clone()
    };
    let mut ck = Checkpoint::init(&input_only, common::meta(&input_only), 5, &cpu()).unwrap();
    assert_eq!(ck.num_parameters(), src.num_parameters() + 5 * 16);
    ck.copy_weights_from(&src).unwrap();
    let p = ck.model.forward(&x, &q16).unwrap();
    for (u, v) in [
        (&p.c_logit, &p0.c_logit),
        (&p.y, &p0.y),
        (&p.d_dm, &p0.d_dm),
    ] {
        for (u, v) in flat(u).iter().zip(flat(v)) {
            assert!((u - v).abs() < 1e-5, "{u} {v}");
        }
    }
}

/// With `corrections_only` the denoised field keeps, drops and corrects the input's
/// correspondences and adds none: it is the full decoding's wherever the input has a
/// correspondence (only those points are decoded), and has none elsewhere. Models
/// without the residual decoder ignore the option.
#[test]
fn corrections_only_adds_no_correspondence_where_the_input_has_none() {
    let config = tiny_residual();
    let ck = Checkpoint::init(&config, common::meta(&config), 3, &cpu()).unwrap();
    let pts = common::points(120);
    let f = common::field(&pts, 40, 0.3, 0.002);
    let all = InferOptions {
        threshold: 0.3,
        ..InferOptions::default()
    };
    let only = InferOptions {
        corrections_only: true,
        ..all
    };
    let a = denoise(&ck, &f, &all, &cpu()).unwrap();
    let b = denoise(&ck, &f, &only, &cpu()).unwrap();
    let (mut kept, mut refused) = (0, 0);
    for t in 0..40 {
        for i in 0..120 {
            assert_eq!(b.c[t][i], a.c[t][i] && f.c[t][i], "{t} {i}");
            if b.c[t][i] {
                kept += 1;
                assert_eq!((b.y[t][i], b.d[t][i]), (a.y[t][i], a.d[t][i]));
            }
            if a.c[t][i] && !f.c[t][i] {
                refused += 1;
            }
        }
    }
    assert!(kept > 0 && refused > 0, "{kept} {refused}");
    // A field with no correspondence at all decodes nothing and keeps nothing.
    let mut empty = f.clone();
    empty.c.iter_mut().flatten().for_each(|c| *c = false);
    let e = denoise(&ck, &empty, &only, &cpu()).unwrap();
    assert!(e.c.iter().flatten().all(|c| !c));
    assert_eq!(e.num_frames(), 40);
    let plain = NetConfig::tiny();
    let p = Checkpoint::init(&plain, common::meta(&plain), 3, &cpu()).unwrap();
    assert_eq!(
        denoise(&p, &f, &only, &cpu()).unwrap(),
        denoise(&p, &f, &all, &cpu()).unwrap()
    );
}

/// A batch for a model with neighbours carries the residual model's query channels
/// unchanged, then the neighbours' field: a fraction in steps of 1/k, and zeros where no
/// neighbour has a correspondence.
#[test]
fn batches_carry_the_neighbours_field_after_the_residual_channels() {
    let dir = tempfile::tempdir().unwrap();
    common::dataset(dir.path(), 300, 1, 45);
    let data = FieldDataset::open(dir.path(), "train").unwrap();
    let residual = tiny_residual();
    let k = 8;
    let config = NetConfig {
        neighbours: k,
        ..residual.clone()
    };
    let ids: Vec<usize> = (0..data.num_windows()).collect();
    let sampling = Sampling {
        augment: true,
        epoch: 2,
        seed: 5,
    };
    let a = data.batch(&ids, &residual, sampling).unwrap();
    let b = data.batch(&ids, &config, sampling).unwrap();
    assert_eq!((a.query_dim, b.query_dim), (11, 16));
    assert_eq!((&a.c, &a.y, &a.d, &a.input), (&b.c, &b.y, &b.d, &b.input));
    let (mut near, mut far) = (0, 0);
    for (qa, qb) in a.query.chunks(11).zip(b.query.chunks(16)) {
        assert_eq!(qa, &qb[..11]);
        let share = qb[11];
        let steps = share * k as f32;
        assert!((0.0..=1.0).contains(&share) && (steps - steps.round()).abs() < 1e-5);
        if share == 0.0 {
            far += 1;
            assert!(qb[12..].iter().all(|v| *v == 0.0), "{qb:?}");
        } else {
            near += 1;
        }
    }
    assert!(near > 0 && far > 0, "{near} {far}");
}

/// The y anchors: a residual model with them starts from one without (the anchor head at
/// zero, so until the anchors are set every output but y is the source's); wherever the
/// input has no correspondence y is then a convex combination of the anchors (their mean
/// from the zero head), elsewhere the input's own y corrected as before; the anchors
/// are checked for number; and the weights carry the anchors through a save and load.
#[test]
fn y_anchors_make_the_decoders_own_y_a_point_among_them() {
    let residual = tiny_residual();
    let k = 4;
    let anchored = NetConfig {
        name: "tiny-anchored".into(),
        y_anchors: k,
        ..residual.clone()
    };
    let src = Checkpoint::init(&residual, common::meta(&residual), 1, &cpu()).unwrap();
    let mut ck = Checkpoint::init(&anchored, common::meta(&anchored), 2, &cpu()).unwrap();
    let hw = anchored.head_width;
    assert_eq!(
        ck.num_parameters(),
        src.num_parameters() + (2 * hw + 1) * k + 3 * k
    );
    ck.copy_weights_from(&src).unwrap();
    assert!(
        ck.set_y_anchors(&[[0.0; 3]; 3]).is_err(),
        "three anchors for four"
    );
    let anchors = [
        [0.1f32, 0.0, 0.0],
        [0.0, 0.3, 0.0],
        [0.0, 0.0, -0.2],
        [0.5, 0.5, 0.5],
    ];
    ck.set_y_anchors(&anchors).unwrap();
    let x = Tensor::rand(0f32, 1f32, (1, 30, 40, 11), &cpu()).unwrap();
    // Query channel 6 is the input's c: 0 on the first 20 points, 1 on the rest.
    let q = Tensor::rand(0f32, 1f32, (1, 30, 40, 11), &cpu()).unwrap();
    let c_in = Tensor::cat(
        &[
            Tensor::zeros((1, 30, 20, 1), candle_core::DType::F32, &cpu()).unwrap(),
            Tensor::ones((1, 30, 20, 1), candle_core::DType::F32, &cpu()).unwrap(),
        ],
        2,
    )
    .unwrap();
    let q = Tensor::cat(
        &[q.narrow(3, 0, 6).unwrap(), c_in, q.narrow(3, 7, 4).unwrap()],
        3,
    )
    .unwrap();
    let (a, b) = (
        src.model.forward(&x, &q).unwrap(),
        ck.model.forward(&x, &q).unwrap(),
    );
    let flat = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert_eq!(flat(&a.c_logit), flat(&b.c_logit));
    assert_eq!(flat(&a.d_dm), flat(&b.d_dm));
    let (ya, yb) = (flat(&a.y), flat(&b.y));
    let mean: Vec<f32> = (0..3)
        .map(|j| anchors.iter().map(|p| p[j]).sum::<f32>() / k as f32)
        .collect();
    for p in 0..30 * 40 {
        for j in 0..3 {
            if p % 40 < 20 {
                assert!(
                    (yb[3 * p + j] - mean[j]).abs() < 1e-6,
                    "point {p}: {}",
                    yb[3 * p + j]
                );
            } else {
                assert_eq!(ya[3 * p + j], yb[3 * p + j], "point {p}: the input's own y");
            }
        }
    }
    let (logits, got) = b.y_anchor_logit.as_ref().unwrap();
    assert_eq!(logits.dims(), &[1, 30, 40, k]);
    assert_eq!(
        flat(got),
        anchors.iter().flatten().copied().collect::<Vec<_>>()
    );
    assert!(ck.model.infer(&x, &q).unwrap().y_anchor_logit.is_none());

    let dir = tempfile::tempdir().unwrap();
    ck.save(&dir.path().join("a")).unwrap();
    let back = Checkpoint::load(&dir.path().join("a"), &cpu()).unwrap();
    assert_eq!(
        flat(back.model.y_anchors().unwrap()),
        flat(ck.model.y_anchors().unwrap())
    );

    // Anchors from data: deterministic, distinct, inside the box of the contacts' y;
    // trained from there, the classification learns (its cross-entropy falls).
    common::dataset(dir.path(), 300, 1, 45);
    let data = FieldDataset::open(dir.path(), "train").unwrap();
    let placed = toch_net::y_anchors_from(&data, &anchored).unwrap();
    assert_eq!(placed, toch_net::y_anchors_from(&data, &anchored).unwrap());
    assert_eq!(placed.len(), k);
    let batch = data
        .batch(
            &(0..data.num_windows()).collect::<Vec<_>>(),
            &anchored,
            Sampling {
                augment: false,
                epoch: 1,
                seed: 0,
            },
        )
        .unwrap();
    for j in 0..3 {
        let ys = batch
            .c
            .iter()
            .enumerate()
            .filter(|(_, c)| **c > 0.5)
            .map(|(i, _)| batch.y[3 * i + j]);
        let (lo, hi) = ys.fold((f32::MAX, f32::MIN), |(a, b), v| (a.min(v), b.max(v)));
        assert!(
            placed.iter().all(|a| a[j] >= lo && a[j] <= hi),
            "{placed:?}"
        );
    }
    for (i, a) in placed.iter().enumerate() {
        assert!(placed[..i].iter().all(|b| b != a), "{placed:?}");
    }
    ck.set_y_anchors(&placed).unwrap();
    // Two windows, one step an epoch; from a zero head the cross-entropy moves slowly.
    let run = TrainConfig {
        anchor_weight: 10.0,
        ..tiny_run(80)
    };
    let before = evaluate(&ck, &data, &run, &cpu()).unwrap();
    let after = train_and_evaluate(&mut ck, &data, &dir.path().join("run"), &run);
    assert!(
        before.anchor > 0.0 && after.anchor < 0.8 * before.anchor,
        "{before:?} -> {after:?}"
    );
}

/// Inference runs the per-frame layers in passes of ~16 k points; the result must be the
/// one-pass forward's to the bit, for the paper's decoder, the residual one, the residual
/// one with the confidence head, and with it and y anchors; and so must inference from
/// per-frame encoder features computed in passes of their own.
#[test]
fn inference_in_passes_is_the_forward_to_the_bit() {
    for (query_field, confidence_head, y_anchors, point_temporal_radius, neighbours) in [
        (false, false, 0, 0, 0),
        (true, false, 0, 0, 0),
        (true, true, 0, 0, 0),
        (true, true, 6, 0, 0),
        (true, false, 0, 2, 0),
        (true, false, 0, 0, 4),
    ] {
        let mut config = NetConfig::tiny();
        config.neighbours = neighbours;
        config.neighbour_heads = neighbours > 0;
        config.query_field = query_field;
        config.confidence_head = confidence_head;
        config.y_anchors = y_anchors;
        config.point_temporal_radius = point_temporal_radius;
        let ck = Checkpoint::init(&config, common::meta(&config), 3, &cpu()).unwrap();
        // 2 windows × 30 frames × 1,000 points: 16 frames per pass, 4 passes.
        let n = 1000;
        assert!(toch_net::INFER_POINTS_PER_PASS / n < 2 * 30);
        let x = Tensor::rand(0f32, 1f32, (2, 30, n, 11), &cpu()).unwrap();
        let q = Tensor::rand(0f32, 1f32, (2, 30, n, config.query_dim()), &cpu()).unwrap();
        let one = ck.model.forward(&x, &q).unwrap();
        let passes = ck.model.infer(&x, &q).unwrap();
        // Denoising computes each frame's encoder feature once, in passes of its own (7
        // frames here), and decodes the windows from them.
        let features = ck
            .model
            .frame_features_in_passes(&x.reshape((60, n, 11)).unwrap(), 7)
            .unwrap()
            .reshape((2, 30, ()))
            .unwrap();
        let from_features = ck.model.infer_from_features(&features, &q).unwrap();
        let bits = |t: &Tensor| -> Vec<u32> {
            t.flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .map(|v| v.to_bits())
                .collect()
        };
        assert_eq!(
            bits(&one.c_logit),
            bits(&passes.c_logit),
            "c, {query_field}"
        );
        assert_eq!(bits(&one.y), bits(&passes.y), "y, {query_field}");
        assert_eq!(bits(&one.d_dm), bits(&passes.d_dm), "d, {query_field}");
        assert_eq!(
            one.conf_logit.as_ref().map(bits),
            passes.conf_logit.as_ref().map(bits),
            "confidence, {query_field}"
        );
        assert_eq!(one.conf_logit.is_some(), confidence_head);
        for (a, b, what) in [
            (&one.c_logit, &from_features.c_logit, "c"),
            (&one.y, &from_features.y, "y"),
            (&one.d_dm, &from_features.d_dm, "d"),
        ] {
            assert_eq!(
                bits(a),
                bits(b),
                "{what} from the frame features, {query_field}"
            );
        }
        assert_eq!(
            one.conf_logit.as_ref().map(bits),
            from_features.conf_logit.as_ref().map(bits),
            "confidence from the frame features"
        );
    }
}
