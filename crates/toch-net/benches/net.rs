//! Speed of the auto-encoder on the CPU: inference per frame at N = 2000 points (`paper`,
//! `small`, and the residual decoders with and without the per-point temporal context), and a training step (forward + backward + Adam) of `small`.

use candle_core::{DType, Device, Tensor};
use criterion::{Criterion, criterion_group, criterion_main};
use toch_net::train::{Adam, BatchTensors, TrainConfig, loss};
use toch_net::{CHECKPOINT_FORMAT, Checkpoint, CheckpointMeta, NetConfig};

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

criterion_group!(benches, inference, training);
criterion_main!(benches);
