//! The SigLIP vision tower (pre-norm ViT without pooling) and PaliGemma's projector.
//!
//! Why not candle-transformers' `siglip::VisionModel`: it reads the same checkpoint names and
//! computes the same function (tests/vision_library.rs: both within 3.3e-7 of each other and of
//! LeRobot's image embeddings on the `pi05-tiny` fixture), but it is slower on the CPU, because
//! it materialises the attention logits and runs the convolution and GELU as generic ops where
//! this tower uses the fused attention kernel, one matrix product for the patches and the fused
//! GELU. Measured side by side, alternating, with `imle-vla bench-vision` (release build, f32, 2
//! cores, 2026-12-18): the full pi0.5 tower (27 layers, width 1152) at batch 1 took 2.00 s here
//! against 2.48 s (1.24x); small-droid's tower 12.4 against 23.1 ms at batch 1 (1.87x) and 105
//! against 179 ms at batch 8 (1.70x). The library also has no bf16 product path of ours
//! ([`DenseDtype`]) and its LayerNorm has no backward pass (training with the tower unfrozen).

use candle_core::{Module, Result, Tensor};
use candle_nn::{LayerNorm, LayerNormConfig, VarBuilder};

use super::attention::{attention, split_heads, Bias};
use super::config::SiglipConfig;
use super::cpu::kernels::gelu;
use super::dtype::DenseDtype;
use super::layers::Linear;

/// LayerNorm that stays differentiable: candle-nn's fused kernel has no backward pass, so when
/// the input carries a gradient graph (training with the vision tower unfrozen) the same
/// formula runs as plain ops instead.
fn layer_norm(ln: &LayerNorm, x: &Tensor) -> Result<Tensor> {
    if !x.track_op() {
        return ln.forward(x);
    }
    let d = candle_core::D::Minus1;
    let mean = x.mean_keepdim(d)?;
    let xc = x.broadcast_sub(&mean)?;
    let var = xc.sqr()?.mean_keepdim(d)?;
    let y = xc
        .broadcast_div(&(var + ln.eps())?.sqrt()?)?
        .broadcast_mul(ln.weight())?;
    match ln.bias() {
        Some(b) => y.broadcast_add(b),
        None => Ok(y),
    }
}

#[derive(Clone)]
struct SiglipLayer {
    ln1: LayerNorm,
    ln2: LayerNorm,
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    fc1: Linear,
    fc2: Linear,
}

impl SiglipLayer {
    fn new(cfg: &SiglipConfig, dense: DenseDtype, vb: VarBuilder) -> Result<Self> {
        let (h, inter) = (cfg.hidden_size, cfg.intermediate_size);
        let ln = LayerNormConfig {
            eps: cfg.layer_norm_eps,
            ..Default::default()
        };
        let att = vb.pp("self_attn");
        Ok(Self {
            ln1: candle_nn::layer_norm(h, ln, vb.pp("layer_norm1"))?,
            ln2: candle_nn::layer_norm(h, ln, vb.pp("layer_norm2"))?,
            q: Linear::new_as(h, h, true, dense, att.pp("q_proj"))?,
            k: Linear::new_as(h, h, true, dense, att.pp("k_proj"))?,
            v: Linear::new_as(h, h, true, dense, att.pp("v_proj"))?,
            o: Linear::new_as(h, h, true, dense, att.pp("out_proj"))?,
            fc1: Linear::new_as(h, inter, true, dense, vb.pp("mlp").pp("fc1"))?,
            fc2: Linear::new_as(inter, h, true, dense, vb.pp("mlp").pp("fc2"))?,
        })
    }

    fn forward(&self, x: &Tensor, heads: usize, head_dim: usize) -> Result<Tensor> {
        let h = layer_norm(&self.ln1, x)?;
        let q = split_heads(&self.q.forward(&h)?, heads, head_dim)?;
        let k = split_heads(&self.k.forward(&h)?, heads, head_dim)?;
        let v = split_heads(&self.v.forward(&h)?, heads, head_dim)?;
        let a = attention(&q, &k, &v, Bias::None, (head_dim as f64).powf(-0.5))?;
        let x = (x + self.o.forward(&a)?)?;
        let h = self
            .fc2
            .forward(&gelu(&self.fc1.forward(&layer_norm(&self.ln2, &x)?)?)?)?;
        x + h
    }
}

/// SigLIP over `[N, 3, S, S]` images in [-1, 1], then the projector: `[N, patches, vlm_width]`.
#[derive(Clone)]
pub struct SiglipVision {
    cfg: SiglipConfig,
    /// The stride = kernel patch convolution as one matrix product over flattened patches.
    patch: Linear,
    position: Tensor,
    layers: Vec<SiglipLayer>,
    post_ln: LayerNorm,
    projector: Linear,
}

impl SiglipVision {
    /// `vb` at `...paligemma.model` (holds `vision_tower` and `multi_modal_projector`). `dense`:
    /// how the encoder layers' products and the projector run; the patch and position
    /// embeddings and the layer norms stay in the dtype of `vb` (LeRobot's bf16 mode keeps them
    /// in f32 too).
    pub fn new(
        cfg: &SiglipConfig,
        vlm_width: usize,
        dense: DenseDtype,
        vb: VarBuilder,
    ) -> Result<Self> {
        let vm = vb.pp("vision_tower").pp("vision_model");
        let emb = vm.pp("embeddings");
        let (h, p) = (cfg.hidden_size, cfg.patch_size);
        let conv_w = emb.pp("patch_embedding").get((h, 3, p, p), "weight")?;
        let conv_b = emb.pp("patch_embedding").get(h, "bias")?;
        let patch = Linear::from_parts(conv_w.reshape((h, 3 * p * p))?, Some(conv_b));
        let position = emb
            .pp("position_embedding")
            .get((cfg.num_patches(), h), "weight")?;
        let layers = (0..cfg.num_hidden_layers)
            .map(|i| SiglipLayer::new(cfg, dense, vm.pp("encoder").pp("layers").pp(i)))
            .collect::<Result<_>>()?;
        let ln = LayerNormConfig {
            eps: cfg.layer_norm_eps,
            ..Default::default()
        };
        let post_ln = candle_nn::layer_norm(h, ln, vm.pp("post_layernorm"))?;
        let projector = Linear::new_as(
            h,
            vlm_width,
            true,
            dense,
            vb.pp("multi_modal_projector").pp("linear"),
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            patch,
            position,
            layers,
            post_ln,
            projector,
        })
    }

    /// The projected image tokens `[N, patches, vlm_width]` the language model reads.
    pub fn forward(&self, images: &Tensor) -> Result<Tensor> {
        self.project(&self.tower(images)?)
    }

    /// PaliGemma's projector over the tower's output: `[N, patches, vlm_width]`.
    pub fn project(&self, tower_out: &Tensor) -> Result<Tensor> {
        // pi0 feeds the projected tokens unscaled (HF PaliGemma would divide by sqrt(width)).
        self.projector.forward(tower_out)
    }

    /// The vision tower alone, through its final LayerNorm: `[N, patches, hidden]`, the output
    /// of candle-transformers' `siglip::VisionModel` without its pooling head (the benchmark
    /// and the cross-check against that library compare this).
    pub fn tower(&self, images: &Tensor) -> Result<Tensor> {
        let (n, c, hgt, wid) = images.dims4()?;
        let p = self.cfg.patch_size;
        if c != 3 || hgt != self.cfg.image_size || wid != self.cfg.image_size {
            candle_core::bail!(
                "vision tower expects [N, 3, {s}, {s}] images, got [{n}, {c}, {hgt}, {wid}]",
                s = self.cfg.image_size
            );
        }
        let (gh, gw) = (hgt / p, wid / p);
        // [N, 3, gh, p, gw, p] -> [N, gh, gw, 3, p, p]: each patch flattened as (channel, y, x),
        // the order of the convolution kernel, tokens in row-major patch order.
        let patches = images
            .reshape(vec![n, c, gh, p, gw, p])?
            .permute(vec![0, 2, 4, 1, 3, 5])?
            .contiguous()?
            .reshape((n, gh * gw, c * p * p))?;
        let mut x = self
            .patch
            .forward(&patches)?
            .broadcast_add(&self.position)?;
        let heads = self.cfg.num_attention_heads;
        let hd = self.cfg.head_dim();
        for layer in &self.layers {
            x = layer.forward(&x, heads, hd)?;
        }
        layer_norm(&self.post_ln, &x)
    }
}
