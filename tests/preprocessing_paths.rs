//! Serving and training prepare an observation through one pipeline: the engine's `prepare` and
//! the trainer's `SampleEncoder` must give bit-identical model inputs (resized images, prompt
//! tokens carrying the normalised, discretised state) for the same observation.

use std::collections::BTreeMap;

use imle_vla::engine::demo::write_demo_checkpoint;
use imle_vla::engine::{Engine, EngineOptions, ImageData, InferParams, NoiseSource, Observation};
use imle_vla::preprocess::image::decode;
use imle_vla::train::sample::SampleEncoder;

fn view(h: u32, w: u32, seed: u32) -> ImageData {
    let data = (0..h * w * 3)
        .map(|i| ((i.wrapping_mul(2654435761).wrapping_add(seed)) >> 24) as u8)
        .collect();
    ImageData::Raw {
        height: h,
        width: w,
        data,
    }
}

#[test]
fn serving_and_training_prepare_an_observation_identically() {
    let dir = tempfile::tempdir().unwrap();
    write_demo_checkpoint(dir.path()).unwrap();
    let engine = Engine::load(dir.path(), EngineOptions::default()).unwrap();
    let enc = SampleEncoder::from_checkpoint(dir.path()).unwrap();
    // Non-square views of other sizes than the model's (so resize-with-pad does real work), a
    // state away from the stats' centre and a prompt needing the cleaning rules.
    let mut obs = Observation {
        prompt: "  pick_up the\nred cube ".into(),
        state: vec![0.3, -1.2, 2.0, 0.0, 1.1, -2.4, 0.7, 0.05],
        ..Default::default()
    };
    obs.images.insert("base_0_rgb".into(), view(180, 320, 1));
    obs.images
        .insert("left_wrist_0_rgb".into(), view(96, 128, 2));
    let params = InferParams {
        noise: NoiseSource::Seed(0),
        ..Default::default()
    };
    let prepared = engine.prepare(&obs, &params).unwrap();
    let (served_images, served_tokens) = prepared.model_inputs();

    let rgb: BTreeMap<String, _> = obs
        .images
        .iter()
        .map(|(k, v)| (k.clone(), decode(v, k).unwrap()))
        .collect();
    let (train_images, train_tokens) = enc
        .encode_observation(&rgb, &obs.state, &obs.prompt)
        .unwrap();
    assert_eq!(served_images.len(), 3);
    assert!(served_images[2].is_none(), "the absent camera stays absent");
    for (slot, (a, b)) in served_images.iter().zip(&train_images).enumerate() {
        assert_eq!(a.is_some(), b.is_some(), "slot {slot}");
        if let (Some(a), Some(b)) = (a, b) {
            assert_eq!(a.len(), b.len());
            assert!(
                a.iter().zip(b).all(|(x, y)| x.to_bits() == y.to_bits()),
                "slot {slot}: pixels differ"
            );
        }
    }
    assert_eq!(served_tokens, &train_tokens[..]);
    // The state is in those tokens: another state changes them (so the comparison covers it).
    let mut other = obs.clone();
    other.state[0] = -0.3;
    let p2 = engine.prepare(&other, &params).unwrap();
    assert_ne!(p2.model_inputs().1, served_tokens);
}
