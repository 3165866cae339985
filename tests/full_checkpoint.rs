//! The full pi0.5 tensor list: a correctly shaped random bf16 checkpoint (~6.7 GB, LeRobot
//! naming) is written to a temp dir, loaded through the normal path (mapped, upcast to f32) and
//! run for one forward pass. Too big for CI: run with
//! `cargo test --release --test full_checkpoint -- --ignored --nocapture`.

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor};
use imle_vla::checkpoint::Checkpoint;
use imle_vla::model::names::expected_tensors;
use imle_vla::model::{ActionHead, CimleHead, CimleOutput, Pi05Config, PrefixInputs};

#[test]
#[ignore = "writes and loads a 6.7 GB checkpoint; run by hand"]
fn full_pi05_checkpoint_maps_every_tensor_and_runs() {
    let cfg = Pi05Config::pi05(15);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    {
        let mut tensors = HashMap::new();
        let mut params = 0usize;
        for (name, shape, _) in expected_tensors(&cfg) {
            params += shape.iter().product::<usize>();
            let fan_in = if shape.len() > 1 {
                shape[1..].iter().product::<usize>()
            } else {
                100
            };
            let t = Tensor::randn(0f32, 1.0 / (fan_in as f32).sqrt(), shape, &Device::Cpu)
                .unwrap()
                .to_dtype(DType::BF16)
                .unwrap();
            tensors.insert(format!("model.{name}"), t);
        }
        eprintln!(
            "{} tensors, {:.3} B parameters",
            tensors.len(),
            params as f64 / 1e9
        );
        assert!(
            params > 3_000_000_000,
            "the full model has about 3.35 B parameters in use"
        );
        candle_core::safetensors::save(&tensors, &path).unwrap();
    }
    let t0 = std::time::Instant::now();
    let ck = Checkpoint::open(&path, &cfg, None).unwrap();
    assert!(ck.is_lerobot());
    let backbone = ck.backbone(&cfg, DType::F32, &Device::Cpu).unwrap();
    let head = CimleHead::new(
        "cimle",
        ck.expert(&cfg, DType::F32, &Device::Cpu).unwrap(),
        CimleOutput::Residual,
    )
    .unwrap();
    eprintln!("loaded in {:.1}s", t0.elapsed().as_secs_f64());
    let image = Tensor::zeros((1, 3, 224, 224), DType::F32, &Device::Cpu).unwrap();
    let tokens = vec![vec![2u32, 100, 200, 300]];
    let t1 = std::time::Instant::now();
    let p = backbone
        .prefix(
            &PrefixInputs {
                images: Some(&image),
                images_per_obs: &[1],
                tokens: &tokens,
            },
            false,
        )
        .unwrap();
    assert_eq!(p.cache.valid_len, vec![256 + 4]);
    assert_eq!(p.cache.layers.len(), 18);
    let ctx = head.expert().suffix_context(&p.cache, 1).unwrap();
    let z = Tensor::randn(0f32, 1.0, (1, 15, 32), &Device::Cpu).unwrap();
    let a = head.sample(&ctx, &z, None).unwrap();
    assert_eq!(a.dims(), &[1, 15, 32]);
    let v = a.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    assert!(v.iter().all(|x| x.is_finite()), "actions are finite");
    eprintln!("one forward pass in {:.1}s", t1.elapsed().as_secs_f64());
}
