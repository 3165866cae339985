use candle_core::{Device, Tensor};
use std::time::Instant;
fn t<F: FnMut()>(name: &str, mut f: F) { f(); let s=Instant::now(); for _ in 0..10 { f(); } println!("{name}: {:.2} ms", s.elapsed().as_secs_f64()*1e3/10.0); }
fn main() {
    let d = Device::Cpu;
    let x = Tensor::randn(0f32, 1.0, (1, 552, 256), &d).unwrap();
    let w = Tensor::randn(0f32, 1.0, (1024, 256), &d).unwrap();
    let x2 = x.reshape((552, 256)).unwrap();
    t("matmul 552x256x1024", || { x2.matmul(&w.t().unwrap()).unwrap(); });
    let q = Tensor::randn(0f32, 1.0, (1, 8, 552, 32), &d).unwrap();
    let cos = Tensor::randn(0f32, 1.0, (1, 1, 552, 16), &d).unwrap();
    t("rope", || { imle_vla::model::attention::apply_rope(&q, &cos, &cos).unwrap(); });
    let k = Tensor::randn(0f32, 1.0, (1, 1, 552, 32), &d).unwrap();
    t("attention", || { imle_vla::model::attention::attention(&q, &k, &k, imle_vla::model::attention::Bias::None, 0.1).unwrap(); });
    let qg = q.reshape((1,1,4416,32)).unwrap();
    t("attn qk matmul", || { qg.matmul(&k.t().unwrap()).unwrap(); });
    t("rms", || { imle_vla::model::layers::rms_normalize(&x, 1e-6).unwrap(); });
    let y = Tensor::randn(0f32, 1.0, (1, 552, 1024), &d).unwrap();
    t("gelu_mul 552x1024", || { imle_vla::model::kernels::gelu_mul(&y, &y).unwrap(); });
    t("mul 552x1024", || { (&y * &y).unwrap(); });
    let lg = Tensor::randn(0f32, 1.0, (1, 1, 4416, 552), &d).unwrap();
    t("softmax", || { imle_vla::model::kernels::softmax_last_dim(&lg).unwrap(); });
    let o = Tensor::randn(0f32, 1.0, (1, 8, 552, 32), &d).unwrap();
    t("transpose-reshape out", || { o.transpose(1, 2).unwrap().reshape((1, 552, 256)).unwrap(); });
    t("scale logits", || { (&lg * 0.1).unwrap(); });
}
