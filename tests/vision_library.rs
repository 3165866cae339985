//! candle-transformers' SigLIP (`siglip::VisionModel`) against ours and against LeRobot's golden
//! image embeddings of the `pi05-tiny` fixture, on the fixture's own weights: the library tower
//! read through the same checkpoint names computes what LeRobot computes, and so does ours.
//!
//! Tolerance: 1e-4 max abs, the parity bound of tests/parity.rs (all three sides compute in f32;
//! they differ in summation order and transcendental functions only, ~1e-6 here).

use candle_core::{DType, Module, Tensor};
use candle_nn::VarBuilder;
use imle_vla::bench::vision::build_both;
use imle_vla::model::Pi05Config;

mod common_fixture;
use common_fixture::{fixture, max_abs};

const TOL: f32 = 1e-4;

#[test]
fn library_siglip_matches_lerobot_and_ours_on_the_fixture() {
    let dev = common_fixture::device();
    let cfg = Pi05Config::tiny();
    // SAFETY: the fixture file is not modified while mapped.
    let vb = unsafe {
        VarBuilder::from_mmaped_safetensors(&[fixture("model.safetensors")], DType::F32, &dev)
    }
    .unwrap();
    let (ours, library) = build_both(&cfg, vb).unwrap();
    let inputs = candle_core::safetensors::load(fixture("inputs.safetensors"), &dev).unwrap();
    let golden = candle_core::safetensors::load(fixture("outputs.safetensors"), &dev).unwrap();
    for cam in 0..2 {
        let images: &Tensor = &inputs[&format!("image_{cam}")];
        let lib_tower = library.forward(images).unwrap();
        let our_tower = ours.tower(images).unwrap();
        let d_towers = max_abs(&our_tower, &lib_tower);
        let lib_tokens = ours.project(&lib_tower).unwrap();
        let d_lerobot = max_abs(&lib_tokens, &golden[&format!("img_emb_{cam}")]);
        eprintln!("camera {cam}: ours vs library {d_towers:e}, library vs LeRobot {d_lerobot:e}");
        assert!(d_towers <= TOL, "camera {cam}: towers differ by {d_towers}");
        assert!(
            d_lerobot <= TOL,
            "camera {cam}: library vs LeRobot {d_lerobot}"
        );
    }
}
