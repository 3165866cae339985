//! Properties of the model code that hold for any weights: the prefix-cached suffix pass equals
//! the reference-style joint pass, batching changes nothing, k candidates per observation equal
//! each candidate alone, and bad checkpoints are refused with the tensor named.

use std::collections::HashMap;
use std::path::PathBuf;

mod common_fixture;
use common_fixture::{fixture, max_abs};

use candle_core::{DType, Device, IndexOp, Tensor};
use imle_vla::checkpoint::Checkpoint;
use imle_vla::model::pi05::{joint_forward, JointInputs};
use imle_vla::model::{ActionExpert, Pi05Backbone, Pi05Config, PrefixInputs};

struct Fx {
    t: HashMap<String, Tensor>,
}

impl Fx {
    fn new() -> Self {
        Self {
            t: candle_core::safetensors::load(fixture("inputs.safetensors"), &Device::Cpu).unwrap(),
        }
    }
    fn mask(&self, k: &str) -> Vec<bool> {
        self.t[k]
            .to_vec1::<u8>()
            .unwrap()
            .into_iter()
            .map(|m| m != 0)
            .collect()
    }
    fn tokens(&self) -> (Vec<Vec<u32>>, Vec<Vec<bool>>) {
        let toks = self.t["tokens"].to_vec2::<i64>().unwrap();
        let tm = self.t["masks"].to_vec2::<u8>().unwrap();
        (
            toks.iter()
                .map(|r| r.iter().map(|&x| x as u32).collect())
                .collect(),
            tm.iter()
                .map(|r| r.iter().map(|&m| m != 0).collect())
                .collect(),
        )
    }
    /// Packed prefix inputs of `rows` (present cameras, valid tokens).
    fn packed(&self, rows: &[usize]) -> (Option<Tensor>, Vec<usize>, Vec<Vec<u32>>) {
        let (toks, tm) = self.tokens();
        let masks = [self.mask("img_mask_0"), self.mask("img_mask_1")];
        let (mut imgs, mut per, mut out_t) = (Vec::new(), Vec::new(), Vec::new());
        for &r in rows {
            let mut n = 0;
            for (slot, key) in ["image_0", "image_1"].iter().enumerate() {
                if masks[slot][r] {
                    imgs.push(self.t[*key].i(r..r + 1).unwrap());
                    n += 1;
                }
            }
            per.push(n);
            out_t.push(
                toks[r]
                    .iter()
                    .zip(&tm[r])
                    .filter(|(_, &m)| m)
                    .map(|(&t, _)| t)
                    .collect(),
            );
        }
        (Some(Tensor::cat(&imgs, 0).unwrap()), per, out_t)
    }
}

#[test]
fn cached_suffix_pass_equals_joint_pass() {
    let cfg = Pi05Config::tiny();
    let ckpt = Checkpoint::open(&fixture("model.safetensors"), &cfg, None).unwrap();
    let backbone = ckpt.backbone(&cfg, DType::F32, &Device::Cpu).unwrap();
    let expert = ckpt.expert(&cfg, DType::F32, &Device::Cpu).unwrap();
    let fx = Fx::new();
    let (toks, tm) = fx.tokens();
    let images = vec![fx.t["image_0"].clone(), fx.t["image_1"].clone()];
    let masks = vec![fx.mask("img_mask_0"), fx.mask("img_mask_1")];
    let joint = JointInputs {
        images: &images,
        image_masks: &masks,
        tokens: &toks,
        token_masks: &tm,
    };
    let noise = &fx.t["noise"];
    let cond = expert.condition(&[0.3]).unwrap();
    let (joint_prefix, joint_v) = joint_forward(&backbone, &expert, &joint, noise, &cond).unwrap();

    let (imgs, per, packed_toks) = fx.packed(&[0, 1]);
    let prefix = backbone
        .prefix(
            &PrefixInputs {
                images: imgs.as_ref(),
                images_per_obs: &per,
                tokens: &packed_toks,
            },
            true,
        )
        .unwrap();
    let ctx = expert.suffix_context(&prefix.cache, 1).unwrap();
    let v = expert.velocity(&ctx, noise, &cond).unwrap();
    // Same math, different summation order (packed vs padded sequences): f32 rounding only.
    let d = max_abs(&v, &joint_v);
    assert!(d < 1e-5, "cached vs joint velocity differ by {d}");
    // And the prefix output on valid positions (camera 1 of row 1 is masked in the joint pass).
    for b in 0..2 {
        let mut valid = Vec::new();
        for (slot, m) in masks.iter().enumerate() {
            if m[b] {
                valid.extend((slot * 4..slot * 4 + 4).map(|i| i as u32));
            }
        }
        valid.extend(
            tm[b]
                .iter()
                .enumerate()
                .filter(|(_, &m)| m)
                .map(|(i, _)| (8 + i) as u32),
        );
        let idx = Tensor::new(valid.as_slice(), &Device::Cpu).unwrap();
        let j = joint_prefix.i(b).unwrap().index_select(&idx, 0).unwrap();
        let c = prefix
            .hidden
            .as_ref()
            .unwrap()
            .i(b)
            .unwrap()
            .narrow(0, 0, valid.len())
            .unwrap();
        let d = max_abs(&c, &j);
        assert!(d < 1e-5, "prefix row {b}: cached vs joint differ by {d}");
    }
}

/// The fixture's tiny model, backbone and expert, in f32 on the CPU.
fn tiny_fixture_model() -> (Pi05Config, Pi05Backbone, ActionExpert) {
    let cfg = Pi05Config::tiny();
    let ckpt = Checkpoint::open(&fixture("model.safetensors"), &cfg, None).unwrap();
    let backbone = ckpt.backbone(&cfg, DType::F32, &Device::Cpu).unwrap();
    let expert = ckpt.expert(&cfg, DType::F32, &Device::Cpu).unwrap();
    (cfg, backbone, expert)
}

#[test]
fn batch_rows_equal_single_inputs_and_candidates_share_the_prefix() {
    let (cfg, backbone, expert) = tiny_fixture_model();
    let fx = Fx::new();
    let noise = &fx.t["noise"];
    let cond = expert.condition(&[0.7]).unwrap();
    let run = |rows: &[usize], k: usize, z: &Tensor| {
        let (imgs, per, toks) = fx.packed(rows);
        let p = backbone
            .prefix(
                &PrefixInputs {
                    images: imgs.as_ref(),
                    images_per_obs: &per,
                    tokens: &toks,
                },
                false,
            )
            .unwrap();
        let ctx = expert.suffix_context(&p.cache, k).unwrap();
        expert.velocity(&ctx, z, &cond).unwrap()
    };
    let both = run(&[0, 1], 1, noise);
    for r in 0..2 {
        let alone = run(&[r], 1, &noise.i(r..r + 1).unwrap());
        // Rows of different valid length are padded in the batch; padding is masked exactly, so
        // only matmul blocking over a different row count can change the last bits.
        let d = max_abs(&alone, &both.i(r..r + 1).unwrap());
        assert!(d < 1e-5, "row {r}: batch vs alone differ by {d}");
    }
    // Three candidates per observation against one shared cache row each.
    let z = Tensor::randn(
        0f32,
        1.0,
        (6, cfg.action_horizon, cfg.action_dim),
        &Device::Cpu,
    )
    .unwrap();
    let grouped = run(&[0, 1], 3, &z);
    for c in 0..6 {
        let alone = run(&[c / 3], 1, &z.i(c..c + 1).unwrap());
        let d = max_abs(&alone, &grouped.i(c..c + 1).unwrap());
        assert!(d < 1e-5, "candidate {c}: grouped vs alone differ by {d}");
    }
}

/// The prefix computed in groups (one observation per pass, or both in one) and joined gives the
/// same suffix pass as one prefix pass over the batch. The fixture's two observations have
/// different valid lengths, so the join pads the shorter group's keys (masked, contributing
/// exact zeros); only the summation layout over a longer row can move the last bits.
#[test]
fn a_prefix_in_groups_equals_one_pass() {
    let (_, backbone, expert) = tiny_fixture_model();
    let fx = Fx::new();
    let noise = &fx.t["noise"];
    let cond = expert.condition(&[0.3]).unwrap();
    let (imgs, per, toks) = fx.packed(&[0, 1]);
    let inputs = PrefixInputs {
        images: imgs.as_ref(),
        images_per_obs: &per,
        tokens: &toks,
    };
    let one = backbone.prefix(&inputs, false).unwrap().cache;
    assert_ne!(
        one.valid_len[0], one.valid_len[1],
        "the fixture rows differ in length"
    );
    let reference = expert
        .velocity(&expert.suffix_context(&one, 1).unwrap(), noise, &cond)
        .unwrap();
    for budget in [1, usize::MAX] {
        let grouped = backbone.prefix_grouped(&inputs, budget).unwrap();
        assert_eq!(grouped.valid_len, one.valid_len);
        assert_eq!(grouped.padded_len(), one.padded_len());
        let v = expert
            .velocity(&expert.suffix_context(&grouped, 1).unwrap(), noise, &cond)
            .unwrap();
        let d = max_abs(&v, &reference);
        assert!(d < 1e-5, "budget {budget}: grouped prefix differs by {d}");
    }
}

fn write_variant(edit: impl FnOnce(&mut HashMap<String, Tensor>)) -> (tempfile::TempDir, PathBuf) {
    let mut t = candle_core::safetensors::load(fixture("model.safetensors"), &Device::Cpu).unwrap();
    edit(&mut t);
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("model.safetensors");
    candle_core::safetensors::save(&t, &path).unwrap();
    (dir, path)
}

fn open_err(path: &std::path::Path) -> String {
    match Checkpoint::open(path, &Pi05Config::tiny(), None) {
        Ok(_) => panic!("checkpoint {path:?} was accepted"),
        Err(e) => e.to_string(),
    }
}

#[test]
fn bad_checkpoints_are_refused_naming_the_tensor() {
    let q = "paligemma_with_expert.paligemma.model.language_model.layers.1.self_attn.q_proj.weight";
    let (_d, p) = write_variant(|t| {
        t.remove(q);
    });
    let e = open_err(&p);
    assert!(
        e.contains(&format!("missing tensor {q}")) && e.contains("[128, 64]"),
        "{e}"
    );

    let (_d, p) = write_variant(|t| {
        t.insert(
            q.into(),
            Tensor::zeros((128, 32), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let e = open_err(&p);
    assert!(
        e.contains(q) && e.contains("expected shape [128, 64], found [128, 32]"),
        "{e}"
    );

    let extra = "paligemma_with_expert.paligemma.model.language_model.layers.2.mlp.up_proj.weight";
    let (_d, p) = write_variant(|t| {
        t.insert(
            extra.into(),
            Tensor::zeros((128, 64), DType::F32, &Device::Cpu).unwrap(),
        );
    });
    let e = open_err(&p);
    assert!(e.contains(&format!("unexpected tensor {extra}")), "{e}");

    // The tied embedding may be stored only as lm_head.
    let (_d, p) = write_variant(|t| {
        t.remove("paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight");
    });
    let cfg = Pi05Config::tiny();
    let ck = Checkpoint::open(&p, &cfg, None).expect("lm_head accepted as the tied embedding");
    ck.backbone(&cfg, DType::F32, &Device::Cpu).unwrap();

    let dir = tempfile::tempdir().unwrap();
    let garbage = dir.path().join("model.safetensors");
    std::fs::write(&garbage, b"this is not a safetensors file").unwrap();
    let e = open_err(&garbage);
    assert!(e.contains("cannot open checkpoint"), "{e}");
    let e = open_err(&dir.path().join("absent.safetensors"));
    assert!(e.contains("cannot open checkpoint"), "{e}");
}
