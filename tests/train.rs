//! Training: Algorithm 1's pieces, what a step may change, learning, resuming, the flow loss
//! against the pi05-tiny fixture, LeRobot v3 round trip, and serving a trained head.

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use imle_vla::checkpoint::Checkpoint;
use imle_vla::engine::{Engine, EngineOptions, InferParams, NoiseSource};
use imle_vla::model::names::{expected_tensors, Part};
use imle_vla::model::pi05::JointInputs;
use imle_vla::model::Pi05Config;
use imle_vla::train::lerobot::{Dataset, ImageStorage};
use imle_vla::train::mini;
use imle_vla::train::sample::Sample;
use imle_vla::train::{loss, TrainConfig, Trainer};
use rand::rngs::StdRng;
use rand::SeedableRng;
use rand_distr::{Distribution, StandardNormal};

/// A miniature dataset (few episodes) and a fresh checkpoint for it.
fn setup(tmp: &Path) -> (PathBuf, Vec<Sample>) {
    let ds = tmp.join("ds");
    mini::make_dataset(&ds, 3, 5).unwrap();
    let ck = tmp.join("ck");
    mini::init_checkpoint(&ck, &ds, 2).unwrap();
    let (_, samples) = imle_vla::train::run::load_samples(&ck, &ds, &[]).unwrap();
    (ck, samples)
}

fn trainer(ck: &Path, tc: TrainConfig) -> Trainer {
    let w = ck.join("model.safetensors");
    Trainer::new(&mini::mini_config(), &w, &w, tc, &Device::Cpu).unwrap()
}

fn snapshot(tr: &Trainer) -> HashMap<String, Vec<f32>> {
    tr.vars()
        .iter()
        .map(|(n, v)| {
            (
                n.clone(),
                v.as_tensor().flatten_all().unwrap().to_vec1().unwrap(),
            )
        })
        .collect()
}

#[test]
fn m1_loss_is_plain_mse_of_the_generator() {
    let tmp = tempfile::tempdir().unwrap();
    let (ck, samples) = setup(tmp.path());
    let tr = trainer(
        &ck,
        TrainConfig {
            m: 1,
            ..Default::default()
        },
    );
    let batch: Vec<&Sample> = samples.iter().step_by(17).take(4).collect();
    let (l, winners) = tr
        .cimle_loss(&batch, &mut StdRng::seed_from_u64(9))
        .unwrap();
    assert_eq!(winners, vec![0; 4]);

    // The same noise, through the expert by hand: mean((z - v(z, 1) - a)^2).
    let cfg = mini::mini_config();
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let mut rng = StdRng::seed_from_u64(9);
    let z: Vec<f32> = (0..4 * h * d)
        .map(|_| StandardNormal.sample(&mut rng))
        .collect();
    let z = Tensor::from_vec(z, (4, h, d), &Device::Cpu).unwrap();
    let cache = tr.prefix(&batch).unwrap();
    let ctx = tr.expert().suffix_context(&cache, 1).unwrap();
    let v = tr
        .expert()
        .velocity(&ctx, &z, &tr.expert().condition(&[1.0]).unwrap())
        .unwrap();
    let a: Vec<f32> = batch.iter().flat_map(|s| s.actions.clone()).collect();
    let pred = (z - v)
        .unwrap()
        .flatten_all()
        .unwrap()
        .to_vec1::<f32>()
        .unwrap();
    let want = pred
        .iter()
        .zip(&a)
        .map(|(p, t)| (p - t).powi(2))
        .sum::<f32>()
        / a.len() as f32;
    let got = l.to_scalar::<f32>().unwrap();
    assert!((got - want).abs() < 1e-5 * want.max(1.0), "{got} vs {want}");
}

#[test]
fn cimle_winners_are_the_nearest_of_the_generated_candidates() {
    let tmp = tempfile::tempdir().unwrap();
    let (ck, samples) = setup(tmp.path());
    let m = 5;
    let tr = trainer(
        &ck,
        TrainConfig {
            m,
            ..Default::default()
        },
    );
    let batch: Vec<&Sample> = samples.iter().step_by(11).take(3).collect();
    let (_, winners) = tr
        .cimle_loss(&batch, &mut StdRng::seed_from_u64(4))
        .unwrap();
    // Regenerate the candidates from the same noise and check each winner by brute force.
    let cfg = mini::mini_config();
    let (h, d) = (cfg.action_horizon, cfg.action_dim);
    let mut rng = StdRng::seed_from_u64(4);
    let z: Vec<f32> = (0..3 * m * h * d)
        .map(|_| StandardNormal.sample(&mut rng))
        .collect();
    let z = Tensor::from_vec(z, (3 * m, h, d), &Device::Cpu).unwrap();
    let cands = tr.generate(&tr.prefix(&batch).unwrap(), &z, m).unwrap();
    let c = cands.flatten_all().unwrap().to_vec1::<f32>().unwrap();
    for (i, s) in batch.iter().enumerate() {
        let dist: Vec<f32> = (0..m)
            .map(|j| {
                let row = &c[(i * m + j) * h * d..(i * m + j + 1) * h * d];
                row.iter()
                    .zip(&s.actions)
                    .map(|(x, y)| (x - y).powi(2))
                    .sum()
            })
            .collect();
        let best = (0..m).min_by(|&a, &b| dist[a].total_cmp(&dist[b])).unwrap();
        assert_eq!(winners[i], best, "sample {i}: distances {dist:?}");
    }
}

#[test]
fn a_cimle_step_changes_only_head_weights() {
    let tmp = tempfile::tempdir().unwrap();
    let (ck, samples) = setup(tmp.path());
    // Head-only trainer: every trainable variable is a head tensor.
    let tr = trainer(&ck, TrainConfig::default());
    let head: std::collections::HashSet<String> = expected_tensors(&mini::mini_config())
        .into_iter()
        .filter(|(_, _, p)| *p == Part::Head)
        .map(|(n, _, _)| n)
        .collect();
    assert_eq!(tr.vars().len(), head.len());
    assert!(tr.vars().iter().all(|(n, _)| head.contains(n)));

    // With the backbone held as variables too, the cIMLE step must still leave it untouched
    // (the prefix K/V is cut from the graph), while the head moves.
    let mut tr = trainer(
        &ck,
        TrainConfig {
            train_backbone: true,
            lr: 1e-3,
            warmup: 0,
            batch_size: 4,
            ..Default::default()
        },
    );
    assert!(tr.vars().len() > head.len());
    let before = snapshot(&tr);
    tr.train_step(&samples).unwrap();
    let after = snapshot(&tr);
    let mut head_changed = 0;
    for (n, b) in &before {
        if head.contains(n) {
            head_changed += usize::from(after[n] != *b);
        } else {
            assert!(after[n] == *b, "backbone tensor {n} changed");
        }
    }
    assert!(
        head_changed > head.len() / 2,
        "only {head_changed} head tensors moved"
    );
}

#[test]
fn training_loss_decreases() {
    let tmp = tempfile::tempdir().unwrap();
    let (ck, samples) = setup(tmp.path());
    let data: Vec<Sample> = samples.into_iter().take(12).collect();
    let mut tr = trainer(
        &ck,
        TrainConfig {
            m: 2,
            steps: 60,
            lr: 3e-3,
            warmup: 5,
            batch_size: 8,
            ..Default::default()
        },
    );
    let losses: Vec<f32> = (0..60)
        .map(|_| tr.train_step(&data).unwrap().loss)
        .collect();
    let first = losses[..10].iter().sum::<f32>() / 10.0;
    let last = losses[50..].iter().sum::<f32>() / 10.0;
    assert!(last < 0.5 * first, "loss {first} -> {last}");
}

#[test]
fn resumed_training_continues_from_the_saved_step() {
    let tmp = tempfile::tempdir().unwrap();
    let (ck, samples) = setup(tmp.path());
    let tc = TrainConfig {
        m: 2,
        steps: 8,
        lr: 1e-3,
        warmup: 2,
        batch_size: 4,
        ema: Some(0.9),
        ..Default::default()
    };
    let mut straight = trainer(&ck, tc.clone());
    for _ in 0..8 {
        straight.train_step(&samples).unwrap();
    }
    let mut first = trainer(&ck, tc.clone());
    for _ in 0..4 {
        first.train_step(&samples).unwrap();
    }
    let state = tmp.path().join("state");
    first.save_state(&state).unwrap();
    let mut resumed = trainer(&ck, tc);
    assert_eq!(resumed.step, 0);
    resumed.load_state(&state).unwrap();
    assert_eq!(resumed.step, 4);
    for _ in 0..4 {
        resumed.train_step(&samples).unwrap();
    }
    assert_eq!(resumed.step, 8);
    let (a, b) = (snapshot(&straight), snapshot(&resumed));
    for (n, x) in &a {
        let d = x
            .iter()
            .zip(&b[n])
            .map(|(p, q)| (p - q).abs())
            .fold(0f32, f32::max);
        assert!(d < 1e-6, "{n} differs by {d} after resuming");
    }
    let (pa, pb) = (straight.head_tensors(), resumed.head_tensors());
    for (n, t) in &pa {
        let d = (t - &pb[n])
            .unwrap()
            .abs()
            .unwrap()
            .max_all()
            .unwrap()
            .to_scalar::<f32>()
            .unwrap();
        assert!(d < 1e-6, "EMA of {n} differs by {d}");
    }
}

#[test]
fn flow_loss_matches_the_fixture_forward_loss() {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/fixtures/pi05-tiny");
    let cfg = Pi05Config::tiny();
    let dev = Device::Cpu;
    let ck = Checkpoint::open(&dir.join("model.safetensors"), &cfg, None).unwrap();
    let backbone = ck.backbone(&cfg, DType::F32, &dev).unwrap();
    let expert = ck.expert(&cfg, DType::F32, &dev).unwrap();
    let t = candle_core::safetensors::load(dir.join("inputs.safetensors"), &dev).unwrap();
    let out = candle_core::safetensors::load(dir.join("outputs.safetensors"), &dev).unwrap();
    let mask = |k: &str| -> Vec<bool> {
        t[k].to_vec1::<u8>()
            .unwrap()
            .into_iter()
            .map(|m| m != 0)
            .collect()
    };
    let tokens: Vec<Vec<u32>> = t["tokens"]
        .to_vec2::<i64>()
        .unwrap()
        .iter()
        .map(|r| r.iter().map(|&x| x as u32).collect())
        .collect();
    let token_masks: Vec<Vec<bool>> = t["masks"]
        .to_vec2::<u8>()
        .unwrap()
        .iter()
        .map(|r| r.iter().map(|&m| m != 0).collect())
        .collect();
    let images = vec![t["image_0"].clone(), t["image_1"].clone()];
    let image_masks = vec![mask("img_mask_0"), mask("img_mask_1")];
    let inp = JointInputs {
        images: &images,
        image_masks: &image_masks,
        tokens: &tokens,
        token_masks: &token_masks,
    };
    let times = t["fwd_time"].to_vec1::<f32>().unwrap();
    let l = loss::flow_loss_joint(&backbone, &expert, &inp, &t["noise"], &t["actions"], &times)
        .unwrap();
    let d = (l - &out["forward_loss"])
        .unwrap()
        .abs()
        .unwrap()
        .max_all()
        .unwrap()
        .to_scalar::<f32>()
        .unwrap();
    assert!(
        d < 1e-4,
        "per-element flow loss differs from forward_loss by {d}"
    );
}

#[test]
fn lerobot_round_trip_clamps_chunks_at_episode_end() {
    let tmp = tempfile::tempdir().unwrap();
    let ds = tmp.path().join("ds");
    mini::make_dataset(&ds, 2, 1).unwrap();
    let d = Dataset::open(&ds).unwrap();
    assert_eq!(d.episodes.len(), 2);
    let e = &d.episodes[1];
    assert_eq!(e.actions.len(), mini::task::EPISODE_STEPS);
    assert_eq!(e.task, mini::task::TASK);
    let slots = d.slot_map(&[]).unwrap();
    assert_eq!(slots[mini::task::CAMERA_KEY], "base_0_rgb");
    let frames = d.frames(16, &slots);
    assert_eq!(frames.len(), 2 * mini::task::EPISODE_STEPS);
    let last = &frames[frames.len() - 1];
    assert!(last
        .actions
        .iter()
        .all(|a| *a == e.actions[e.actions.len() - 1]));
    let mid = &frames[mini::task::EPISODE_STEPS + 3];
    assert_eq!(mid.actions[0], e.actions[3]);
    assert_eq!(mid.actions[15], e.actions[18]);
    assert_eq!(mid.state, e.states[3]);
    // PNG bytes survive the parquet round trip exactly.
    assert_eq!(
        mid.images["base_0_rgb"],
        mini::task::render([e.states[3][0], e.states[3][1]])
    );
    // A missing dataset is a clear error.
    let err = Dataset::open(&tmp.path().join("nope"))
        .unwrap_err()
        .to_string();
    assert!(err.contains("info.json"), "{err}");
}

/// One request through the engine as a batch of one.
fn infer_one(
    e: &Engine,
    obs: &imle_vla::engine::Observation,
    p: &InferParams,
) -> imle_vla::engine::InferResult {
    e.infer_batch(vec![e.prepare(obs, p).unwrap()])
        .pop()
        .unwrap()
        .unwrap()
}

fn ffmpeg_installed() -> bool {
    std::process::Command::new("ffmpeg")
        .arg("-version")
        .output()
        .is_ok_and(|o| o.status.success())
}

/// Cameras stored as videos (LeRobot v3's usual layout: one mp4 per camera, episodes back to
/// back, located through `meta/episodes`) decode through ffmpeg to exactly the frames the PNG
/// layout stores (the test writes lossless H.264 RGB, so any difference is a reader bug).
/// Without ffmpeg (CI installs it) the reader must say that ffmpeg is what is missing.
#[test]
fn lerobot_video_cameras_decode_to_the_same_frames() {
    let tmp = tempfile::tempdir().unwrap();
    let (png, vid) = (tmp.path().join("png"), tmp.path().join("vid"));
    mini::make_dataset(&png, 3, 4).unwrap();
    if !ffmpeg_installed() {
        // The same dataset claiming video cameras: the error names ffmpeg and how to get it.
        let info_path = png.join("meta/info.json");
        let info = std::fs::read_to_string(&info_path).unwrap();
        std::fs::write(&info_path, info.replace("\"image\"", "\"video\"")).unwrap();
        let err = format!("{:#}", Dataset::open(&png).unwrap_err());
        assert!(err.contains("ffmpeg") && err.contains("install"), "{err}");
        eprintln!("ffmpeg is not installed: only the missing-ffmpeg error was checked");
        return;
    }
    mini::make_dataset_as(&vid, 3, 4, ImageStorage::Video).unwrap();
    let info = std::fs::read_to_string(vid.join("meta/info.json")).unwrap();
    assert!(info.contains("\"video\""), "{info}");
    let (a, b) = (Dataset::open(&png).unwrap(), Dataset::open(&vid).unwrap());
    let sa = a.slot_map(&[]).unwrap();
    let sb = b.slot_map(&[]).unwrap();
    let (fa, fb) = (a.frames(16, &sa), b.frames(16, &sb));
    assert_eq!(fa.len(), 3 * mini::task::EPISODE_STEPS);
    assert_eq!(fa.len(), fb.len());
    for (i, (x, y)) in fa.iter().zip(&fb).enumerate() {
        assert_eq!(x.state, y.state, "frame {i}");
        assert_eq!(x.actions, y.actions, "frame {i}");
        assert!(
            x.images["base_0_rgb"] == y.images["base_0_rgb"],
            "frame {i}: the decoded video frame differs from the PNG"
        );
    }
    // A corrupt video file is a clear error naming ffmpeg, not a panic.
    let mp4 = vid.join(format!(
        "videos/{}/chunk-000/file-000.mp4",
        mini::task::CAMERA_KEY
    ));
    std::fs::write(&mp4, b"not a video").unwrap();
    let err = format!("{:#}", Dataset::open(&vid).unwrap_err());
    assert!(err.contains("ffmpeg failed"), "{err}");
}

#[test]
fn a_trained_head_file_serves_as_the_cimle_head() {
    let tmp = tempfile::tempdir().unwrap();
    let (ck, samples) = setup(tmp.path());
    let mut tr = trainer(
        &ck,
        TrainConfig {
            batch_size: 4,
            lr: 1e-2,
            warmup: 0,
            ..Default::default()
        },
    );
    for _ in 0..3 {
        tr.train_step(&samples).unwrap();
    }
    let head = tmp.path().join("head.safetensors");
    candle_core::safetensors::save(&tr.head_tensors(), &head).unwrap();
    Checkpoint::open(&head, &mini::mini_config(), Some(Part::Head)).unwrap();
    let run = |cimle: Option<PathBuf>| {
        let e = Engine::load(
            &ck,
            EngineOptions {
                cimle_weights: cimle,
                force_cpu: true,
                ..Default::default()
            },
        )
        .unwrap();
        let mut obs = e.example_observation();
        obs.state = vec![0.5, 0.1];
        let p = InferParams {
            head: Some("cimle".into()),
            noise: NoiseSource::Seed(3),
            ..Default::default()
        };
        let r = infer_one(&e, &obs, &p);
        assert_eq!(r.actions.len(), 16 * 2);
        assert!(r.actions.iter().all(|x| x.is_finite()));
        r.actions
    };
    assert_ne!(
        run(None),
        run(Some(head)),
        "the trained head file was not used"
    );
}

#[test]
fn the_default_model_loads_and_answers_with_both_heads() {
    let dir = imle_vla::engine::default_model_dir();
    let e = Engine::load(
        &dir,
        EngineOptions {
            force_cpu: true,
            ..Default::default()
        },
    )
    .unwrap();
    assert_eq!(e.metadata().default_head, "cimle");
    assert_eq!(e.metadata().robot, "point2d");
    let mut obs = e.example_observation();
    obs.state = vec![0.5, 0.1];
    obs.images.insert(
        "base_0_rgb".into(),
        imle_vla::engine::ImageData::Raw {
            height: 32,
            width: 32,
            data: mini::task::render([0.5, 0.1]).into_raw(),
        },
    );
    obs.prompt = mini::task::TASK.into();
    for head in ["cimle", "flow"] {
        let p = InferParams {
            head: Some(head.into()),
            noise: NoiseSource::Seed(1),
            ..Default::default()
        };
        let r = infer_one(&e, &obs, &p);
        assert_eq!((r.horizon, r.action_dim), (16, 2));
        // Actions are positions in the unit square (unnormalised with the shipped stats).
        assert!(
            r.actions
                .iter()
                .all(|x| x.is_finite() && (-0.5..1.5).contains(x)),
            "{head}: {:?}",
            r.actions
        );
    }
}
