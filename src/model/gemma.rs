//! One Gemma decoder layer, split at the attention so two experts can share one softmax.
//!
//! A layer first turns its tokens into RoPE'd queries, keys and values (`project`), the caller
//! runs attention over whatever key set applies (the prefix alone, the cached prefix plus a
//! suffix, or a joint sequence), and the layer finishes with o_proj, residual, norm, MLP and
//! residual (`finish`). The VLM uses plain RMSNorm; the pi0.5 action expert uses adaRMS, whose
//! modulation depends only on the flow time and is therefore computed once per time value.
//!
//! Why not candle-transformers' `gemma` model: it is a causal language model end to end (its own
//! embedding, causal mask and logits), while pi0.5 needs the layer split in two around the
//! attention (the prefix's keys and values are reused by every expert pass, and a joint pass
//! mixes two stacks of different widths in one softmax), a bidirectional prefix mask, and the
//! expert's adaRMS norms conditioned on the flow time. None of these can be expressed through the
//! library's public API without copying it, so the layer is written here against the reference
//! (tests/parity.rs holds it to LeRobot's outputs at 1e-4).

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::attention::{apply_rope, split_heads};
use super::config::GemmaConfig;
use super::dtype::DenseDtype;
use super::layers::{AdaRmsNorm, GatedMlp, Linear, Modulation, RmsNorm};

/// Queries `[B, Hq, T, hd]` and keys/values `[B, Hkv, T, hd]` of one layer, RoPE applied.
pub struct Qkv {
    /// Queries `[B, Hq, T, hd]`.
    pub q: Tensor,
    /// Keys `[B, Hkv, T, hd]`.
    pub k: Tensor,
    /// Values `[B, Hkv, T, hd]`.
    pub v: Tensor,
}

/// A layer's two norms, plain (VLM) or adaptive (action expert).
#[derive(Clone)]
pub enum LayerNorms {
    /// Gemma's RMSNorm with a `1 + w` weight (the VLM).
    Plain {
        /// Before attention.
        input: RmsNorm,
        /// Before the MLP.
        post: RmsNorm,
    },
    /// adaRMS conditioned on the flow time (the pi0.5 action expert).
    Adaptive {
        /// Before attention.
        input: AdaRmsNorm,
        /// Before the MLP.
        post: AdaRmsNorm,
    },
}

/// The adaRMS modulations of one expert layer for one time value.
#[derive(Clone, Debug)]
pub struct LayerModulation {
    /// For the norm before attention (and its gated residual).
    pub input: Modulation,
    /// For the norm before the MLP (and its gated residual).
    pub post: Modulation,
}

/// One Gemma decoder layer: q/k/v/o projections, two norms, the gated GELU MLP.
#[derive(Clone)]
pub struct GemmaLayer {
    q: Linear,
    k: Linear,
    v: Linear,
    o: Linear,
    mlp: GatedMlp,
    norms: LayerNorms,
    cfg: GemmaConfig,
    eps: f64,
}

impl GemmaLayer {
    /// `adaptive`: the action expert's adaRMS (condition width = the expert width). `dense`:
    /// how the attention projections and the MLP run; the norms (adaRMS's own dense layer
    /// included, as LeRobot's bf16 mode keeps it) stay in the dtype of `vb`.
    pub fn new(
        cfg: &GemmaConfig,
        eps: f64,
        adaptive: bool,
        dense: DenseDtype,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (w, hd) = (cfg.width, cfg.head_dim);
        let att = vb.pp("self_attn");
        let norms = if adaptive {
            LayerNorms::Adaptive {
                input: AdaRmsNorm::new(w, w, vb.pp("input_layernorm"))?,
                post: AdaRmsNorm::new(w, w, vb.pp("post_attention_layernorm"))?,
            }
        } else {
            LayerNorms::Plain {
                input: RmsNorm::new(w, eps, vb.pp("input_layernorm"))?,
                post: RmsNorm::new(w, eps, vb.pp("post_attention_layernorm"))?,
            }
        };
        Ok(Self {
            q: Linear::new_as(w, cfg.num_heads * hd, false, dense, att.pp("q_proj"))?,
            k: Linear::new_as(w, cfg.num_kv_heads * hd, false, dense, att.pp("k_proj"))?,
            v: Linear::new_as(w, cfg.num_kv_heads * hd, false, dense, att.pp("v_proj"))?,
            o: Linear::new_as(cfg.num_heads * hd, w, false, dense, att.pp("o_proj"))?,
            mlp: GatedMlp::new(w, cfg.mlp_dim, dense, vb.pp("mlp"))?,
            norms,
            cfg: cfg.clone(),
            eps,
        })
    }

    /// The adaRMS modulation of this layer for condition `cond` (`[rows, width]`).
    pub fn modulation(&self, cond: &Tensor) -> Result<LayerModulation> {
        match &self.norms {
            LayerNorms::Adaptive { input, post } => Ok(LayerModulation {
                input: input.modulation(cond)?,
                post: post.modulation(cond)?,
            }),
            LayerNorms::Plain { .. } => candle_core::bail!("plain RMSNorm layer has no modulation"),
        }
    }

    fn input_norm(&self, x: &Tensor, m: Option<&LayerModulation>) -> Result<Tensor> {
        match (&self.norms, m) {
            (LayerNorms::Plain { input, .. }, _) => input.forward(x),
            (LayerNorms::Adaptive { .. }, Some(m)) => m.input.apply(x, self.eps),
            (LayerNorms::Adaptive { .. }, None) => {
                candle_core::bail!("adaRMS layer needs a modulation")
            }
        }
    }

    /// Input norm, q/k/v and RoPE. `cos`/`sin` broadcast as `[B|1, 1, T, hd/2]`.
    pub fn project(
        &self,
        x: &Tensor,
        m: Option<&LayerModulation>,
        cos: &Tensor,
        sin: &Tensor,
    ) -> Result<Qkv> {
        let h = self.input_norm(x, m)?;
        let hd = self.cfg.head_dim;
        let q = split_heads(&self.q.forward(&h)?, self.cfg.num_heads, hd)?;
        let k = split_heads(&self.k.forward(&h)?, self.cfg.num_kv_heads, hd)?;
        let v = split_heads(&self.v.forward(&h)?, self.cfg.num_kv_heads, hd)?;
        Ok(Qkv {
            q: apply_rope(&q, cos, sin)?,
            k: apply_rope(&k, cos, sin)?,
            v,
        })
    }

    /// o_proj, (gated) residual, post-attention norm, MLP, (gated) residual.
    pub fn finish(&self, x: &Tensor, attn: &Tensor, m: Option<&LayerModulation>) -> Result<Tensor> {
        let o = self.o.forward(attn)?;
        match (&self.norms, m) {
            (LayerNorms::Plain { post, .. }, _) => {
                let x = (x + o)?;
                let h = self.mlp.forward(&post.forward(&x)?)?;
                x + h
            }
            (LayerNorms::Adaptive { .. }, Some(m)) => {
                let x = m.input.residual(x, &o)?;
                let h = self.mlp.forward(&m.post.apply(&x, self.eps)?)?;
                m.post.residual(&x, &h)
            }
            (LayerNorms::Adaptive { .. }, None) => {
                candle_core::bail!("adaRMS layer needs a modulation")
            }
        }
    }

    /// Attention scale `head_dim^-0.5`.
    pub fn attn_scale(&self) -> f64 {
        (self.cfg.head_dim as f64).powf(-0.5)
    }
}
