//! Parity with LeRobot's PyTorch pi0.5 on the `pi05-tiny` golden fixture (see
//! tests/fixtures/pi05-tiny/README.md), through the normal checkpoint loading path, for the f32
//! openpi-named file and the bf16 LeRobot-named file.
//!
//! Tolerance: 1e-4 max abs on actions and velocities (the bound). Both sides compute in
//! f32; the differences come only from summation order in matrix products and from f32
//! transcendental functions (RoPE tables, exp, tanh), which are ~1e-6 here.

use std::collections::HashMap;

use candle_core::{DType, IndexOp, Tensor};
use imle_vla::checkpoint::Checkpoint;
use imle_vla::model::heads::{ActionHead, CimleHead, CimleOutput, FlowHead};
use imle_vla::model::pi05::{joint_forward, JointInputs};
use imle_vla::model::{Pi05Config, PrefixInputs};

mod common_fixture;
use common_fixture::fixture;

const TOL: f32 = 1e-4;

/// Flow samples: LeRobot computes each step's time as `1 + k * dt` in double precision; with the
/// same schedule the 10-, 5- and 1-step results agree to ~1e-6 (measured: 9.5e-7 f32, 7.2e-7
/// bf16 file), so 5e-6 leaves room for summation order only. The f32-accumulated schedule we had
/// before gave 5.4e-5 at 10 steps and would fail this bound.
const FLOW_TOL: f32 = 5e-6;

fn load(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture(name), &common_fixture::device()).unwrap()
}

fn max_abs(a: &Tensor, b: &Tensor) -> f32 {
    let r = common_fixture::max_abs(a, b);
    eprintln!("max abs diff {r:e} over {:?}", a.dims());
    r
}

struct Inputs {
    images: Vec<Tensor>,
    image_masks: Vec<Vec<bool>>,
    tokens: Vec<Vec<u32>>,
    token_masks: Vec<Vec<bool>>,
    noise: Tensor,
    actions: Tensor,
    fwd_time: Vec<f32>,
}

fn inputs() -> Inputs {
    inputs_on(&load("inputs.safetensors"))
}

/// The fixture's inputs from its tensors (on whichever device they were loaded).
fn inputs_on(t: &HashMap<String, Tensor>) -> Inputs {
    let mask = |k: &str| -> Vec<bool> {
        t[k].to_vec1::<u8>()
            .unwrap()
            .into_iter()
            .map(|m| m != 0)
            .collect()
    };
    let toks = t["tokens"].to_vec2::<i64>().unwrap();
    let tm = t["masks"].to_vec2::<u8>().unwrap();
    Inputs {
        images: vec![t["image_0"].clone(), t["image_1"].clone()],
        image_masks: vec![mask("img_mask_0"), mask("img_mask_1")],
        tokens: toks
            .iter()
            .map(|r| r.iter().map(|&x| x as u32).collect())
            .collect(),
        token_masks: tm
            .iter()
            .map(|r| r.iter().map(|&m| m != 0).collect())
            .collect(),
        noise: t["noise"].clone(),
        actions: t["actions"].clone(),
        fwd_time: t["fwd_time"].to_vec1::<f32>().unwrap(),
    }
}

/// The packed prefix inputs (present cameras, valid tokens) for rows `rows`.
fn packed(inp: &Inputs, rows: &[usize]) -> (Option<Tensor>, Vec<usize>, Vec<Vec<u32>>) {
    let mut imgs = Vec::new();
    let mut per = Vec::new();
    let mut toks = Vec::new();
    for &r in rows {
        let mut n = 0;
        for (slot, img) in inp.images.iter().enumerate() {
            if inp.image_masks[slot][r] {
                imgs.push(img.i(r..r + 1).unwrap());
                n += 1;
            }
        }
        per.push(n);
        toks.push(
            inp.tokens[r]
                .iter()
                .zip(&inp.token_masks[r])
                .filter(|(_, &m)| m)
                .map(|(&t, _)| t)
                .collect(),
        );
    }
    let imgs = if imgs.is_empty() {
        None
    } else {
        Some(Tensor::cat(&imgs, 0).unwrap())
    };
    (imgs, per, toks)
}

fn check_file(model_file: &str, outputs_file: &str) {
    let cfg = Pi05Config::tiny();
    let dev = common_fixture::device();
    let ckpt = Checkpoint::open(&fixture(model_file), &cfg, None).unwrap();
    let backbone = ckpt.backbone(&cfg, DType::F32, &dev).unwrap();
    let inp = inputs();
    let out = load(outputs_file);

    // Image embeddings (the reference also embeds the missing camera's -1 image; so can we).
    for slot in 0..2 {
        let ours = backbone.embed_images(&inp.images[slot]).unwrap();
        let d = max_abs(&ours, &out[&format!("img_emb_{slot}")]);
        assert!(d < TOL, "{model_file}: img_emb_{slot} differs by {d}");
    }

    // Prefix: our packed rows against the reference's valid positions.
    let (imgs, per, toks) = packed(&inp, &[0, 1]);
    let prefix = backbone
        .prefix(
            &PrefixInputs {
                images: imgs.as_ref(),
                images_per_obs: &per,
                tokens: &toks,
            },
            true,
        )
        .unwrap();
    let hidden = prefix.hidden.as_ref().unwrap();
    let pad = out["prefix_pad_masks"].to_vec2::<u8>().unwrap();
    for b in 0..2 {
        let (ours, reference) = valid_prefix_rows(hidden, &out["prefix_out"], &pad[b], b);
        assert_eq!(
            ours.dim(0).unwrap(),
            prefix.cache.valid_len[b],
            "valid prefix length of row {b}"
        );
        let d = max_abs(&ours, &reference);
        assert!(d < TOL, "{model_file}: prefix_out row {b} differs by {d}");
        // Language embeddings (times sqrt(width)) sit after the 8 image positions.
        let n_tok = toks[b].len();
        let lang_ref = out["prefix_embs"]
            .i(b)
            .unwrap()
            .narrow(0, 8, n_tok)
            .unwrap();
        let d = max_abs(&backbone.embed_tokens(&toks[b]).unwrap(), &lang_ref);
        assert!(
            d < TOL,
            "{model_file}: language embeddings row {b} differ by {d}"
        );
    }

    let expert = ckpt.expert(&cfg, DType::F32, &dev).unwrap();
    let ctx = expert.suffix_context(&prefix.cache, 1).unwrap();
    for (t, key) in [(1.0f32, "v_t_1_0"), (0.5, "v_t_0_5")] {
        let v = expert
            .velocity(&ctx, &inp.noise, &expert.condition(&[t]).unwrap())
            .unwrap();
        let d = max_abs(&v, &out[key]);
        assert!(d < TOL, "{model_file}: {key} differs by {d}");
    }

    let flow = FlowHead::new("flow", ckpt.expert(&cfg, DType::F32, &dev).unwrap(), 10, 50).unwrap();
    for steps in [10u32, 5, 1] {
        let a = flow.sample(&ctx, &inp.noise, Some(steps)).unwrap();
        let d = max_abs(&a, &out[&format!("actions_steps{steps}")]);
        eprintln!("{model_file}: flow {steps} steps: {d:e}");
        assert!(
            d < FLOW_TOL,
            "{model_file}: actions_steps{steps} differ by {d}"
        );
    }
    // The authors' one-step head reads the expert's output at t = 1 directly (v(z, 1)).
    let direct = CimleHead::new(
        "cimle",
        ckpt.expert(&cfg, DType::F32, &dev).unwrap(),
        CimleOutput::Direct,
    )
    .unwrap();
    let d = max_abs(
        &direct.sample(&ctx, &inp.noise, None).unwrap(),
        &out["v_t_1_0"],
    );
    assert!(
        d < TOL,
        "{model_file}: direct cimle differs from v_t_1_0 by {d}"
    );
    let cimle = CimleHead::new("cimle", expert, CimleOutput::Residual).unwrap();
    let d = max_abs(
        &cimle.sample(&ctx, &inp.noise, None).unwrap(),
        &out["actions_steps1"],
    );
    assert!(
        d < TOL,
        "{model_file}: cimle z - v(z, 1) differs from actions_steps1 by {d}"
    );

    // The flow-matching training loss through the reference-style joint pass.
    let expert = ckpt.expert(&cfg, DType::F32, &dev).unwrap();
    let t = Tensor::new(inp.fwd_time.as_slice(), &dev)
        .unwrap()
        .reshape((2, 1, 1))
        .unwrap();
    let x_t = (inp.noise.broadcast_mul(&t).unwrap()
        + inp.actions.broadcast_mul(&(1.0 - &t).unwrap()).unwrap())
    .unwrap();
    let u = (&inp.noise - &inp.actions).unwrap();
    let joint = JointInputs {
        images: &inp.images,
        image_masks: &inp.image_masks,
        tokens: &inp.tokens,
        token_masks: &inp.token_masks,
    };
    let (_, v) = joint_forward(
        &backbone,
        &expert,
        &joint,
        &x_t,
        &expert.condition(&inp.fwd_time).unwrap(),
    )
    .unwrap();
    let loss = (u - v).unwrap().sqr().unwrap();
    let d = max_abs(&loss, &out["forward_loss"]);
    assert!(d < TOL, "{model_file}: forward_loss differs by {d}");
}

#[test]
fn parity_f32_openpi_names() {
    check_file("model.safetensors", "outputs.safetensors");
}

#[test]
fn parity_bf16_lerobot_names() {
    check_file("model_lerobot_bf16.safetensors", "outputs_bf16.safetensors");
}

/// Row `b` of our packed prefix output and of LeRobot's padded `prefix_out`, each cut to the
/// positions its pad mask marks valid (ours packs them first, LeRobot keeps them in place).
fn valid_prefix_rows(
    hidden: &Tensor,
    reference: &Tensor,
    pad: &[u8],
    b: usize,
) -> (Tensor, Tensor) {
    let valid: Vec<u32> = (0..pad.len() as u32)
        .filter(|&i| pad[i as usize] != 0)
        .collect();
    let idx = Tensor::new(valid.as_slice(), reference.device()).unwrap();
    let reference = reference.i(b).unwrap().index_select(&idx, 0).unwrap();
    let ours = hidden.i(b).unwrap().narrow(0, 0, valid.len()).unwrap();
    (ours, reference)
}

/// Largest |value| of a tensor (the scale the bf16 bound is relative to).
fn max_mag(t: &Tensor) -> f32 {
    t.abs()
        .unwrap()
        .flatten_all()
        .unwrap()
        .max(0)
        .unwrap()
        .to_scalar::<f32>()
        .unwrap()
}

/// bf16 unit roundoff: 8 significant bits, round to nearest even.
const BF16_U: f32 = 1.0 / 256.0;

/// The bf16 compute path (`DenseDtype::Bf16`: bf16 weights, activations rounded to bf16 at each
/// dense layer's input, f32 accumulation, everything else f32) against `outputs_bf16`, which
/// LeRobot computed in f32 from the same bf16 weights. Runs on the CPU whatever
/// `IMLE_VLA_TEST_DEVICE` says: the bf16 dense kernel is the CPU's.
///
/// Why it cannot be exact: the weights are bf16 already, so packing them loses nothing, and the
/// only difference from the reference is the rounding of every dense layer's input, a relative
/// error of at most u = 2^-8 per element. One product then errs by at most u sum_i |x_i w_i|
/// (its f32 accumulation adds ~2^-24 per term, negligible), and each later layer carries the
/// error forward. To first order an output is off by at most (number of roundings on its path)
/// x u x its own scale, taking max |reference| as the scale of sum |x_i w_i| (the layers here
/// have no heavy cancellation). Roundings on the path: a SigLIP layer rounds four inputs (q/k/v,
/// out_proj, fc1, fc2), the projector one, a Gemma layer four (q/k/v, o_proj, gate/up, down);
/// pi05-tiny has 2 SigLIP layers, 2 VLM layers and 2 expert layers, so image embeddings 9, the
/// prefix output 9 + 8 = 17, a velocity 17 + 8 = 25 (the expert attends to the VLM's K/V). A flow
/// sample is the noise minus sum_k |dt| v_k with sum |dt| = 1, so it carries a velocity's bound
/// (with the velocities' scale), and so does the one-step head (v(z, 1) read directly). The
/// bound is `depth x u x scale`.
///
/// Measured on this fixture (2026-12-18, an AMD EPYC without AMX, so the widened fallback, whose
/// numbers are the AMX kernel's up to f32 summation order), max abs error and in brackets
/// error / (u x scale) against the bound's depth: img_emb 8.2e-4 and 1.2e-3 (0.39, 0.57 of 9),
/// prefix_out rows 1.40e-2 and 1.31e-2 (1.10, 1.07 of 17), v(t=1) 6.6e-3 (0.39 of 25), v(t=0.5)
/// 4.3e-3 (0.25 of 25), flow 10/5/1 steps 2.3e-3, 2.3e-3, 6.6e-3 (0.13, 0.14, 0.39 of 25), the
/// one-step head 6.6e-3 (0.39 of 25). The worst, prefix_out, sits at 6.5% of its bound: the
/// roundings' errors are signed and partly cancel instead of all adding up worst-case. For
/// comparison the f32 path on the same file is within 1e-4 (asserted below). A wrong weight,
/// layer or dtype gives errors of order the scale itself (a ratio of order 1/u = 256), which the
/// bound catches.
#[test]
fn parity_bf16_compute_path_within_the_rounding_bound() {
    use imle_vla::model::DenseDtype;
    let cfg = Pi05Config::tiny();
    let dev = candle_core::Device::Cpu;
    let ckpt = Checkpoint::open(&fixture("model_lerobot_bf16.safetensors"), &cfg, None).unwrap();
    let backbone = ckpt
        .backbone_as(&cfg, DType::F32, DenseDtype::Bf16, &dev)
        .unwrap();
    let expert = ckpt
        .expert_as(&cfg, DType::F32, DenseDtype::Bf16, &dev)
        .unwrap();
    assert_eq!(backbone.dense_dtype(), DenseDtype::Bf16);
    assert_eq!(expert.dense_dtype(), DenseDtype::Bf16);
    let f32_expert = ckpt.expert(&cfg, DType::F32, &dev).unwrap();
    let f32_backbone = ckpt.backbone(&cfg, DType::F32, &dev).unwrap();
    let t = candle_core::safetensors::load(fixture("inputs.safetensors"), &dev).unwrap();
    let out = candle_core::safetensors::load(fixture("outputs_bf16.safetensors"), &dev).unwrap();
    let inp = inputs_on(&t);

    let mut report = Vec::new();
    // `scale`: max |reference| of the output itself, or for the heads of the velocities they sum.
    let mut check = |what: String, ours: &Tensor, reference: &Tensor, depth: f32, scale: f32| {
        let d = common_fixture::max_abs(ours, reference);
        let bound = depth * BF16_U * scale;
        report.push(format!(
            "{what}: {d:.3e} = {:.3} u*scale (bound {depth} u*scale = {bound:.3e})",
            d / (BF16_U * scale)
        ));
        assert!(
            d <= bound,
            "{what}: bf16 path off by {d:e}, bound {bound:e}"
        );
        d
    };

    for slot in 0..2 {
        let ours = backbone.embed_images(&inp.images[slot]).unwrap();
        let reference = &out[&format!("img_emb_{slot}")];
        check(
            format!("img_emb_{slot}"),
            &ours,
            reference,
            9.0,
            max_mag(reference),
        );
    }
    let (imgs, per, toks) = packed(&inp, &[0, 1]);
    let prefix_inputs = PrefixInputs {
        images: imgs.as_ref(),
        images_per_obs: &per,
        tokens: &toks,
    };
    let prefix = backbone.prefix(&prefix_inputs, true).unwrap();
    let hidden = prefix.hidden.as_ref().unwrap();
    let pad = out["prefix_pad_masks"].to_vec2::<u8>().unwrap();
    for (b, row) in pad.iter().enumerate() {
        let (ours, reference) = valid_prefix_rows(hidden, &out["prefix_out"], row, b);
        let scale = max_mag(&reference);
        check(
            format!("prefix_out row {b}"),
            &ours,
            &reference,
            17.0,
            scale,
        );
    }
    let ctx = expert.suffix_context(&prefix.cache, 1).unwrap();
    let mut vs = Vec::new();
    let v_scale = max_mag(&out["v_t_1_0"]).max(max_mag(&out["v_t_0_5"]));
    for (t, key) in [(1.0f32, "v_t_1_0"), (0.5, "v_t_0_5")] {
        let v = expert
            .velocity(&ctx, &inp.noise, &expert.condition(&[t]).unwrap())
            .unwrap();
        let d = check(key.to_string(), &v, &out[key], 25.0, max_mag(&out[key]));
        vs.push(d);
    }
    let flow = FlowHead::new("flow", expert.clone(), 10, 50).unwrap();
    for steps in [10u32, 5, 1] {
        let a = flow.sample(&ctx, &inp.noise, Some(steps)).unwrap();
        let key = format!("actions_steps{steps}");
        check(key.clone(), &a, &out[&key], 25.0, v_scale);
    }
    let direct = CimleHead::new("cimle", expert, CimleOutput::Direct).unwrap();
    check(
        "cimle direct".into(),
        &direct.sample(&ctx, &inp.noise, None).unwrap(),
        &out["v_t_1_0"],
        25.0,
        v_scale,
    );
    for line in &report {
        eprintln!("bf16 compute: {line}");
    }

    // The rounding really happens: the f32 path on the same file meets the 1e-4 parity bound,
    // the bf16 path misses it by far (else this test would compare the f32 path twice).
    let f32_prefix = f32_backbone.prefix(&prefix_inputs, false).unwrap();
    let f32_ctx = f32_expert.suffix_context(&f32_prefix.cache, 1).unwrap();
    let f32_v = f32_expert
        .velocity(&f32_ctx, &inp.noise, &f32_expert.condition(&[1.0]).unwrap())
        .unwrap();
    let f32_d = common_fixture::max_abs(&f32_v, &out["v_t_1_0"]);
    assert!(f32_d < TOL, "f32 path on the bf16 file: {f32_d:e}");
    assert!(
        vs[0] > 10.0 * TOL,
        "bf16 path no different from f32: {:e}",
        vs[0]
    );
}
