use candle_core::{Device, Tensor, D};
use std::time::Instant;
fn t<F: FnMut()>(name: &str, mut f: F) {
    f();
    let s = Instant::now();
    for _ in 0..5 {
        f();
    }
    println!("{name}: {:.2} ms", s.elapsed().as_secs_f64() * 1e3 / 5.0);
}
fn main() {
    let d = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (1, 552, 256), &d).unwrap();
    let w = Tensor::randn(0f32, 1.0, (1024, 256), &d).unwrap();
    let x2 = x.reshape((552, 256)).unwrap();
    t("matmul 552x256x1024", || {
        x2.matmul(&w.t().unwrap()).unwrap();
    });
    let q = Tensor::randn(0f32, 1.0, (1, 8, 552, 32), &d).unwrap();
    let cos = Tensor::randn(0f32, 1.0, (1, 1, 552, 16), &d).unwrap();
    t("rope", || {
        imle_vla::model::attention::apply_rope(&q, &cos, &cos).unwrap();
    });
    let k = Tensor::randn(0f32, 1.0, (1, 1, 552, 32), &d).unwrap();
    t("attention", || {
        imle_vla::model::attention::attention(
            &q,
            &k,
            &k,
            imle_vla::model::attention::Bias::None,
            0.1,
        )
        .unwrap();
    });
    t("rms", || {
        imle_vla::model::layers::rms_normalize(&x, 1e-6).unwrap();
    });
    let y = Tensor::randn(0f32, 1.0, (1, 552, 1024), &d).unwrap();
    t("gelu 552x1024", || {
        y.gelu().unwrap();
    });
    t("mul 552x1024", || {
        (&y * &y).unwrap();
    });
    let qk = Tensor::randn(0f32, 1.0, (1, 552, 256), &d).unwrap();
    t("split_heads", || {
        imle_vla::model::attention::split_heads(&qk, 8, 32).unwrap();
    });
    let lg = Tensor::randn(0f32, 1.0, (1, 1, 4416, 552), &d).unwrap();
    t("softmax", || {
        candle_nn::ops::softmax_last_dim(&lg).unwrap();
    });
    t("sum_keepdim", || {
        y.sum_keepdim(D::Minus1).unwrap();
    });
    baseline();
}
#[allow(dead_code)]
fn baseline() {
    let v: Vec<f32> = (0..2_437_632).map(|i| (i % 1000) as f32 / 1000.0).collect();
    t("rust exp loop 2.4M", || {
        let o: Vec<f32> = v.iter().map(|x| x.exp()).collect();
        std::hint::black_box(o);
    });
    t("rust mul loop 2.4M", || {
        let o: Vec<f32> = v.iter().zip(&v).map(|(a, b)| a * b).collect();
        std::hint::black_box(o);
    });
    t("rust tanh loop 2.4M", || {
        let o: Vec<f32> = v.iter().map(|x| x.tanh()).collect();
        std::hint::black_box(o);
    });
}
