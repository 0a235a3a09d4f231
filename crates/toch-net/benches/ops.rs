//! scratch
use candle_core::{D, Device, Tensor};
use std::time::Instant;
fn t(name: &str, f: impl Fn()) {
    f();
    let s = Instant::now();
    for _ in 0..3 {
        f();
    }
    println!("{name}: {:.1} ms", s.elapsed().as_secs_f64() * 1000.0 / 3.0);
}
fn main() {
    let dev = Device::Cpu;
    let x = Tensor::rand(0f32, 1f32, (240, 500, 64), &dev).unwrap();
    let g = x.max(1).unwrap();
    t("broadcast contiguous", || {
        g.unsqueeze(1)
            .unwrap()
            .broadcast_as((240, 500, 64))
            .unwrap()
            .contiguous()
            .unwrap();
    });
    t("cat of contiguous", || {
        let gb = g
            .unsqueeze(1)
            .unwrap()
            .broadcast_as((240, 500, 64))
            .unwrap()
            .contiguous()
            .unwrap();
        Tensor::cat(&[&gb, &x], 2).unwrap();
    });
    t("repeat", || {
        g.unsqueeze(1).unwrap().repeat((1, 500, 1)).unwrap();
    });
    t("cat dim2 two contiguous", || {
        Tensor::cat(&[&x, &x], 2).unwrap();
    });
    let x2 = x.reshape((120000, 64)).unwrap();
    t("cat dim1 2d", || {
        Tensor::cat(&[&x2, &x2], 1).unwrap();
    });
    t("sqr", || {
        x.sqr().unwrap();
    });
    t("sum_keepdim last", || {
        x.sum_keepdim(D::Minus1).unwrap();
    });
    t("broadcast_sub", || {
        x.broadcast_sub(&x.mean_keepdim(D::Minus1).unwrap())
            .unwrap();
    });
    let xt = x.transpose(1, 2).unwrap().contiguous().unwrap();
    t("max last dim (transposed layout)", || {
        xt.max(D::Minus1).unwrap();
    });
}
