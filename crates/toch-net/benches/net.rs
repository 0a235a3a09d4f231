//! Speed of the auto-encoder on the CPU: inference per frame at N = 2000 points (`paper`,
//! `small`, and the residual decoders with and without the per-point temporal context),
//! refine's network stage (`toch_net::denoise` over a 111-frame field, corrections only),
//! and a training step (forward + backward + Adam) of `small`.

use candle_core::{DType, Device, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use toch_net::train::{Adam, BatchTensors, TrainConfig, loss};
use toch_net::{CHECKPOINT_FORMAT, Checkpoint, CheckpointMeta, InferOptions, NetConfig};

fn checkpoint(config: &NetConfig) -> Checkpoint {
    let meta = CheckpointMeta {
        format: CHECKPOINT_FORMAT.into(),
        config: config.clone(),
        hand_models: vec![],
        canonical_scale: 1.0,
        canonical_centre: [0.0; 3],
        training: serde_json::Value::Null,
        metrics: serde_json::Value::Null,
        input_hand: "input".into(),
    };
    Checkpoint::init(config, meta, 0, &Device::Cpu).unwrap()
}

fn random(shape: &[usize]) -> Tensor {
    Tensor::rand(0f32, 1f32, shape, &Device::Cpu).unwrap()
}

fn inference(c: &mut Criterion) {
    let mut g = c.benchmark_group("inference_window_30_frames_2000_points");
    g.sample_size(10);
    for config in [
        NetConfig::small(),
        NetConfig::paper(),
        NetConfig::residual(),
        NetConfig::residual_temporal(),
    ] {
        let ck = checkpoint(&config);
        let x = random(&[1, 30, 2000, 11]);
        let q = random(&[1, 30, 2000, config.query_dim()]);
        g.bench_function(&config.name, |b| {
            b.iter(|| ck.model.forward(&x, &q).unwrap())
        });
    }
    g.finish();
}

/// Refine's network stage on the demo's shape: 111 frames of 2,000 points, of which a
/// fixed 8 % have a correspondence in every frame (the demo's fields of the temporal fit
/// have 7 % a frame), denoised as refine does (overlapping windows at stride 15, the
/// decoder on the points with a correspondence only). The weights are random: the
/// arithmetic does not depend on them.
fn denoise(c: &mut Criterion) {
    let mut g = c.benchmark_group("denoise_111_frames_2000_points");
    g.sample_size(10);
    let ck = checkpoint(&NetConfig::residual());
    let (frames, n) = (111, 2000);
    let mut rng = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = move || {
        rng ^= rng << 13;
        rng ^= rng >> 7;
        rng ^= rng << 17;
        (rng >> 40) as f32 / (1u64 << 24) as f32
    };
    let points: Vec<glam::Vec3> = (0..n)
        .map(|_| glam::Vec3::new(next(), next(), next()) * 0.1)
        .collect();
    let normals: Vec<glam::Vec3> = (0..n)
        .map(|_| glam::Vec3::new(next() - 0.5, next() - 0.5, next() - 0.5).normalize())
        .collect();
    let touched: Vec<bool> = (0..n).map(|i| i % 12 == 0).collect();
    let field = toch_field::TochField {
        points,
        normals,
        c: vec![touched.clone(); frames],
        d: (0..frames)
            .map(|_| (0..n).map(|_| 0.01 * next()).collect())
            .collect(),
        y: (0..frames)
            .map(|_| {
                (0..n)
                    .map(|_| glam::Vec3::new(next(), next(), next()))
                    .collect()
            })
            .collect(),
        cutoff_m: 0.1,
        space: toch_field::CanonicalSpace {
            scale: 1.0,
            centre: glam::DVec3::ZERO,
        },
        model: "bench".into(),
        mirrored: false,
        confidence: None,
    };
    let opts = InferOptions {
        corrections_only: true,
        ..InferOptions::default()
    };
    g.bench_function("residual_corrections_only", |b| {
        b.iter(|| toch_net::denoise(&ck, &field, &opts, &Device::Cpu).unwrap())
    });
    g.finish();
}

fn training(c: &mut Criterion) {
    let mut g = c.benchmark_group("train_step_batch_8");
    g.sample_size(10);
    let config = NetConfig::small();
    let ck = checkpoint(&config);
    let (b, t, ne, nq) = (8, 30, config.input_points, config.query_points);
    let batch = BatchTensors {
        input: random(&[b, t, ne, 11]),
        query: random(&[b, t, nq, 6]),
        c: Tensor::rand(0f32, 1f32, (b, t, nq), &Device::Cpu)
            .unwrap()
            .ge(0.8)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap(),
        y: random(&[b, t, nq, 3]),
        d: random(&[b, t, nq]),
        w: Tensor::ones((b, t, nq), DType::F32, &Device::Cpu).unwrap(),
    };
    let vars: Vec<_> = ck
        .vars
        .data()
        .lock()
        .unwrap()
        .iter()
        .map(|(k, v)| (k.clone(), v.clone()))
        .collect();
    let mut opt = Adam::new(vars, 1e-6).unwrap();
    let run = TrainConfig::default();
    g.bench_function("small_forward", |bch| {
        bch.iter(|| ck.model.forward(&batch.input, &batch.query).unwrap())
    });
    g.bench_function("small_step", |bch| {
        bch.iter(|| {
            let pred = ck.model.forward(&batch.input, &batch.query).unwrap();
            let (total, _) = loss(&pred, &batch, &run).unwrap();
            opt.backward_step(&total, 1e-4).unwrap();
        })
    });
    g.finish();
}

criterion_group!(benches, inference, denoise, training);
criterion_main!(benches);
