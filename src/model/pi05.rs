//! The two-expert pi0.5: the VLM prefix pass that fills the K/V cache, the action expert's
//! suffix pass over that cache, and a reference-style joint pass over prefix + suffix.

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::attention::{
    attention, AttentionKernel, Bias, LayerKv, PrefixCache, RotaryTable, MASKED_LOGIT,
};
use super::config::Pi05Config;
use super::dtype::DenseDtype;
use super::gemma::{GemmaLayer, LayerModulation};
use super::layers::{swish, AdaRmsNorm, Linear, Modulation, RmsNorm};
use super::names;
use super::siglip::SiglipVision;

/// The longest sequence the RoPE table covers: three cameras, a generous prompt, the chunk.
fn max_positions(cfg: &Pi05Config) -> usize {
    3 * cfg.vision.num_patches() + 1024 + cfg.action_horizon
}

/// Inputs of one prefix pass, with everything masked already dropped.
pub struct PrefixInputs<'a> {
    /// The present camera images `[N_img, 3, S, S]` in [-1, 1], observation-major, slot order.
    pub images: Option<&'a Tensor>,
    /// How many of those images belong to each observation, in order.
    pub images_per_obs: &'a [usize],
    /// The valid (unpadded) token ids of each observation.
    pub tokens: &'a [Vec<u32>],
}

/// Prefix inputs owned and packed: the present images of all observations in one tensor
/// (observation-major, slot order), their count per observation, each observation's valid
/// tokens. Built by `PrefixInputs::pack` (the engine, the trainer) or `pack_tensors` (tests
/// packing fixture tensors); read through `inputs`.
pub struct PackedPrefix {
    images: Option<Tensor>,
    images_per_obs: Vec<usize>,
    tokens: Vec<Vec<u32>>,
}

impl PackedPrefix {
    /// The packed tensors as the backbone's borrowed input.
    pub fn inputs(&self) -> PrefixInputs<'_> {
        PrefixInputs {
            images: self.images.as_ref(),
            images_per_obs: &self.images_per_obs,
            tokens: &self.tokens,
        }
    }
}

impl PrefixInputs<'_> {
    /// Pack observations given as camera slots (`None`: absent, never computed) of CHW pixels
    /// `3 x image_size x image_size` and valid tokens.
    pub fn pack<'r>(
        rows: impl IntoIterator<Item = (&'r [Option<Vec<f32>>], &'r [u32])>,
        image_size: usize,
        device: &Device,
    ) -> Result<PackedPrefix> {
        let (mut pixels, mut per, mut tokens) = (Vec::new(), Vec::new(), Vec::new());
        for (slots, toks) in rows {
            let present: Vec<&Vec<f32>> = slots.iter().flatten().collect();
            per.push(present.len());
            for p in present {
                pixels.extend_from_slice(p);
            }
            tokens.push(toks.to_vec());
        }
        let n: usize = per.iter().sum();
        let s = image_size;
        let images = (n > 0)
            .then(|| Tensor::from_vec(pixels, (n, 3, s, s), device))
            .transpose()?;
        Ok(PackedPrefix {
            images,
            images_per_obs: per,
            tokens,
        })
    }

    /// Pack observations given as their present images (each `[1, 3, S, S]`) and valid tokens.
    pub fn pack_tensors(rows: Vec<(Vec<Tensor>, Vec<u32>)>) -> Result<PackedPrefix> {
        let per = rows.iter().map(|(imgs, _)| imgs.len()).collect();
        let (imgs, tokens): (Vec<Vec<Tensor>>, Vec<Vec<u32>>) = rows.into_iter().unzip();
        let imgs: Vec<Tensor> = imgs.into_iter().flatten().collect();
        let images = (!imgs.is_empty())
            .then(|| Tensor::cat(&imgs, 0))
            .transpose()?;
        Ok(PackedPrefix {
            images,
            images_per_obs: per,
            tokens,
        })
    }
}

/// What one backbone pass leaves for the heads.
pub struct PrefixOutput {
    /// The prefix's per-layer keys and values, read by every head pass.
    pub cache: PrefixCache,
    /// The VLM's final-norm output `[B, P, W]` over the packed prefix, when asked for.
    pub hidden: Option<Tensor>,
}

/// SigLIP + projector + token embedding + the Gemma VLM. Cloning shares the weights.
#[derive(Clone)]
pub struct Pi05Backbone {
    cfg: Pi05Config,
    vision: SiglipVision,
    embed: Tensor,
    layers: Vec<GemmaLayer>,
    norm: RmsNorm,
    rope: RotaryTable,
    device: Device,
    dtype: DType,
    dense: DenseDtype,
    kernel: AttentionKernel,
}

impl Pi05Backbone {
    /// The same backbone (shared weights) running `kernel` for its attention.
    pub fn with_kernel(mut self, kernel: AttentionKernel) -> Self {
        self.kernel = kernel;
        self
    }

    /// `vb` at the checkpoint root (names as in openpi's converted checkpoint); every product
    /// in the dtype of `vb`.
    pub fn new(cfg: &Pi05Config, vb: VarBuilder) -> Result<Self> {
        Self::new_as(cfg, DenseDtype::F32, vb)
    }

    /// As [`Pi05Backbone::new`], the dense layers (SigLIP's, the projector, the VLM's) running
    /// as `dense` says; with [`DenseDtype::Bf16`] the token embedding table is also held in
    /// bf16 (its looked-up rows are widened to the dtype of `vb`).
    pub fn new_as(cfg: &Pi05Config, dense: DenseDtype, vb: VarBuilder) -> Result<Self> {
        let pg = vb.pp(names::PALIGEMMA);
        let vision = SiglipVision::new(&cfg.vision, cfg.vlm.width, dense, pg.clone())?;
        let lm = pg.pp("language_model");
        let embed = lm.get((cfg.vocab_size, cfg.vlm.width), "embed_tokens.weight")?;
        let embed = match dense {
            DenseDtype::Bf16 => embed.to_dtype(DType::BF16)?,
            DenseDtype::F32 => embed,
        };
        let layers = (0..cfg.vlm.depth)
            .map(|i| {
                let vb = lm.pp("layers").pp(i);
                GemmaLayer::new(&cfg.vlm, cfg.rms_norm_eps, false, dense, vb)
            })
            .collect::<Result<_>>()?;
        let norm = RmsNorm::new(cfg.vlm.width, cfg.rms_norm_eps, lm.pp("norm"))?;
        let rope = RotaryTable::new(
            cfg.vlm.head_dim,
            cfg.rope_theta,
            max_positions(cfg),
            vb.device(),
        )?;
        Ok(Self {
            cfg: cfg.clone(),
            vision,
            embed,
            layers,
            norm,
            rope,
            device: vb.device().clone(),
            dtype: vb.dtype(),
            dense,
            kernel: AttentionKernel::default(),
        })
    }

    /// The sizes it was built with.
    pub fn config(&self) -> &Pi05Config {
        &self.cfg
    }

    /// The device its weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// The dtype of the activations and of every tensor but the dense layers' weights.
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// How the dense layers' products run.
    pub fn dense_dtype(&self) -> DenseDtype {
        self.dense
    }

    /// The RoPE tables of the VLM (the expert continues the prefix's positions with them).
    pub fn rope(&self) -> &RotaryTable {
        &self.rope
    }

    /// Projected image tokens `[N, patches, W]` (not scaled).
    pub fn embed_images(&self, images: &Tensor) -> Result<Tensor> {
        self.vision.forward(&images.to_dtype(self.dtype)?)
    }

    /// Token embeddings times `sqrt(W)`: `[n, W]`.
    pub fn embed_tokens(&self, ids: &[u32]) -> Result<Tensor> {
        let idx = Tensor::from_slice(ids, ids.len(), &self.device)?;
        let rows = self.embed.index_select(&idx, 0)?.to_dtype(self.dtype)?;
        rows * (self.cfg.vlm.width as f64).sqrt()
    }

    /// One VLM pass over the packed valid prefix of each observation; keeps each layer's K/V.
    ///
    /// Masked cameras and padded tokens never enter: each row holds its valid tokens in order
    /// (so `cumsum(mask) - 1` positions become `0..n`), rows are padded to the longest, and the
    /// key bias hides that padding. With `with_output` false the last layer stops after its K/V,
    /// since nothing reads the prefix's final hidden states at inference.
    pub fn prefix(&self, inp: &PrefixInputs, with_output: bool) -> Result<PrefixOutput> {
        let b = inp.tokens.len();
        if inp.images_per_obs.len() != b {
            candle_core::bail!(
                "images_per_obs has {} rows, tokens {b}",
                inp.images_per_obs.len()
            );
        }
        let w = self.cfg.vlm.width;
        let n_img: usize = inp.images_per_obs.iter().sum();
        let patches = self.cfg.vision.num_patches();
        let mut pool = Vec::new();
        if n_img > 0 {
            let images = inp
                .images
                .ok_or_else(|| candle_core::Error::Msg("images missing".into()))?;
            if images.dim(0)? != n_img {
                candle_core::bail!("{} images for {n_img} present cameras", images.dim(0)?);
            }
            pool.push(self.embed_images(images)?.reshape((n_img * patches, w))?);
        }
        let all_ids: Vec<u32> = inp.tokens.iter().flatten().copied().collect();
        if all_ids.iter().any(|&t| t as usize >= self.cfg.vocab_size) {
            candle_core::bail!("token id beyond the vocabulary ({})", self.cfg.vocab_size);
        }
        if !all_ids.is_empty() {
            pool.push(self.embed_tokens(&all_ids)?);
        }
        let pad_row = (n_img * patches + all_ids.len()) as u32;
        pool.push(Tensor::zeros((1, w), self.dtype, &self.device)?);
        let pool = Tensor::cat(&pool, 0)?;

        let valid_len: Vec<usize> = (0..b)
            .map(|i| inp.images_per_obs[i] * patches + inp.tokens[i].len())
            .collect();
        let p = valid_len.iter().copied().max().unwrap_or(0).max(1);
        let mut gather = Vec::with_capacity(b * p);
        let mut bias = Vec::with_capacity(b * p);
        let (mut img_at, mut tok_at) = (0usize, n_img * patches);
        for ((&n_cams, toks), &valid) in inp.images_per_obs.iter().zip(inp.tokens).zip(&valid_len) {
            let n_i = n_cams * patches;
            gather.extend((img_at..img_at + n_i).map(|r| r as u32));
            img_at += n_i;
            gather.extend((tok_at..tok_at + toks.len()).map(|r| r as u32));
            tok_at += toks.len();
            gather.extend(std::iter::repeat_n(pad_row, p - valid));
            bias.extend(std::iter::repeat_n(0f32, valid));
            bias.extend(std::iter::repeat_n(MASKED_LOGIT, p - valid));
        }
        let idx = Tensor::from_vec(gather, b * p, &self.device)?;
        let mut x = pool.index_select(&idx, 0)?.reshape((b, p, w))?;
        let key_bias = Tensor::from_vec(bias, (b, 1, 1, p), &self.device)?;

        let (cos, sin) = self.rope.prefix(p, self.dtype)?;
        let mut kv = Vec::with_capacity(self.layers.len());
        let last = self.layers.len().saturating_sub(1);
        for (li, layer) in self.layers.iter().enumerate() {
            let qkv = layer.project(&x, None, &cos, &sin)?;
            kv.push(LayerKv {
                k: qkv.k.clone(),
                v: qkv.v.clone(),
            });
            if li == last && !with_output {
                break;
            }
            let a = self.kernel.prefix_attention(
                &qkv.q,
                &qkv.k,
                &qkv.v,
                &key_bias,
                &valid_len,
                layer.attn_scale(),
            )?;
            x = layer.finish(&x, &a, None)?;
        }
        let hidden = if with_output {
            Some(self.norm.forward(&x)?)
        } else {
            None
        };
        Ok(PrefixOutput {
            cache: PrefixCache {
                layers: kv,
                key_bias,
                valid_len,
            },
            hidden,
        })
    }
}

impl Pi05Backbone {
    /// The inference prefix (no final hidden states) computed over consecutive groups of
    /// observations holding at most `max_tokens` valid prefix positions each (always at least one
    /// observation), joined into one cache. Batching many observations into one pass buys little
    /// once a pass is compute-bound, and smaller passes keep activations in cache; the result is
    /// the same as one pass over all of them (`PrefixCache::concat`).
    pub fn prefix_grouped(&self, inp: &PrefixInputs, max_tokens: usize) -> Result<PrefixCache> {
        let patches = self.cfg.vision.num_patches();
        let b = inp.tokens.len();
        if inp.images_per_obs.len() != b {
            candle_core::bail!(
                "images_per_obs has {} rows, tokens {b}",
                inp.images_per_obs.len()
            );
        }
        let mut parts = Vec::new();
        let (mut start, mut img_start) = (0usize, 0usize);
        while start < b {
            let (mut end, mut used) = (start, 0usize);
            while end < b {
                let len = inp.images_per_obs[end] * patches + inp.tokens[end].len();
                if end > start && used + len > max_tokens {
                    break;
                }
                used += len;
                end += 1;
            }
            let n_img: usize = inp.images_per_obs[start..end].iter().sum();
            let images = match inp.images {
                Some(t) if n_img > 0 => Some(t.narrow(0, img_start, n_img)?),
                _ => None,
            };
            let group = PrefixInputs {
                images: images.as_ref(),
                images_per_obs: &inp.images_per_obs[start..end],
                tokens: &inp.tokens[start..end],
            };
            parts.push(self.prefix(&group, false)?.cache);
            img_start += n_img;
            start = end;
        }
        PrefixCache::concat(&parts)
    }
}

/// The adaRMS modulations of every expert layer and the final norm for one time value (or one
/// per row).
#[derive(Clone, Debug)]
pub struct TimeConditioning {
    layers: Vec<LayerModulation>,
    final_norm: Modulation,
}

/// What one head pass needs besides the noisy actions: the cache view and the suffix RoPE tables.
/// Built once per head call and reused by every denoising step.
pub struct SuffixContext {
    cache: PrefixCache,
    cos: Tensor,
    sin: Tensor,
    rows_per_obs: usize,
}

impl SuffixContext {
    /// Suffix rows: observations times rows per observation (candidates or flow samples).
    pub fn rows(&self) -> usize {
        self.cache.batch_size() * self.rows_per_obs
    }
}

/// The Gemma action expert with adaRMS time conditioning and its action projections. Cloning
/// shares the weights.
#[derive(Clone)]
pub struct ActionExpert {
    cfg: Pi05Config,
    layers: Vec<GemmaLayer>,
    final_norm: AdaRmsNorm,
    action_in: Linear,
    action_out: Linear,
    time_in: Linear,
    time_out: Linear,
    rope: RotaryTable,
    device: Device,
    dtype: DType,
    dense: DenseDtype,
    kernel: AttentionKernel,
}

impl ActionExpert {
    /// The same expert (shared weights) running `kernel` for its attention.
    pub fn with_kernel(mut self, kernel: AttentionKernel) -> Self {
        self.kernel = kernel;
        self
    }

    /// `vb` at a root holding `paligemma_with_expert.gemma_expert.*`, `action_in_proj`,
    /// `action_out_proj`, `time_mlp_in`, `time_mlp_out` (the checkpoint or a head file); every
    /// product in the dtype of `vb`.
    pub fn new(cfg: &Pi05Config, vb: VarBuilder) -> Result<Self> {
        Self::new_as(cfg, DenseDtype::F32, vb)
    }

    /// As [`ActionExpert::new`], the Gemma layers' attention projections and MLPs running as
    /// `dense` says. The adaRMS modulations, the time MLP and the action projections stay in the
    /// dtype of `vb` (they are small, and LeRobot's bf16 mode keeps them in f32).
    pub fn new_as(cfg: &Pi05Config, dense: DenseDtype, vb: VarBuilder) -> Result<Self> {
        let e = &cfg.expert;
        let m = vb.pp(names::EXPERT);
        let layers = (0..e.depth)
            .map(|i| GemmaLayer::new(e, cfg.rms_norm_eps, true, dense, m.pp("layers").pp(i)))
            .collect::<Result<_>>()?;
        Ok(Self {
            cfg: cfg.clone(),
            layers,
            final_norm: AdaRmsNorm::new(e.width, e.width, m.pp("norm"))?,
            action_in: Linear::new(cfg.action_dim, e.width, true, vb.pp("action_in_proj"))?,
            action_out: Linear::new(e.width, cfg.action_dim, true, vb.pp("action_out_proj"))?,
            time_in: Linear::new(e.width, e.width, true, vb.pp("time_mlp_in"))?,
            time_out: Linear::new(e.width, e.width, true, vb.pp("time_mlp_out"))?,
            rope: RotaryTable::new(e.head_dim, cfg.rope_theta, max_positions(cfg), vb.device())?,
            device: vb.device().clone(),
            dtype: vb.dtype(),
            dense,
            kernel: AttentionKernel::default(),
        })
    }

    /// The sizes it was built with.
    pub fn config(&self) -> &Pi05Config {
        &self.cfg
    }

    /// How the Gemma layers' products run.
    pub fn dense_dtype(&self) -> DenseDtype {
        self.dense
    }

    /// Sine-cosine embedding of the flow time, computed in f64 and rounded to f32 as the
    /// reference does: periods `min * (max/min)^linspace(0, 1, W/2)`, `[sin, cos](2 pi t / period)`.
    pub fn time_embedding(&self, t: &[f32]) -> Result<Tensor> {
        let half = self.cfg.expert.width / 2;
        let (lo, hi) = (self.cfg.min_period, self.cfg.max_period);
        let mut out = Vec::with_capacity(t.len() * half * 2);
        for &ti in t {
            let mut cos = Vec::with_capacity(half);
            for i in 0..half {
                let frac = if half > 1 {
                    i as f64 / (half - 1) as f64
                } else {
                    0.0
                };
                let period = lo * (hi / lo).powf(frac);
                let a = 1.0 / period * 2.0 * std::f64::consts::PI * ti as f64;
                out.push(a.sin() as f32);
                cos.push(a.cos() as f32);
            }
            out.extend(cos);
        }
        Tensor::from_vec(out, (t.len(), 2 * half), &self.device)?.to_dtype(self.dtype)
    }

    /// `swish(time_mlp_out(swish(time_mlp_in(emb(t)))))` and every norm's modulation from it.
    /// `t` holds one value (shared by all rows) or one per row.
    pub fn condition(&self, t: &[f32]) -> Result<TimeConditioning> {
        let emb = self.time_embedding(t)?;
        let cond = swish(
            &self
                .time_out
                .forward(&swish(&self.time_in.forward(&emb)?)?)?,
        )?;
        Ok(TimeConditioning {
            layers: self
                .layers
                .iter()
                .map(|l| l.modulation(&cond))
                .collect::<Result<_>>()?,
            final_norm: self.final_norm.modulation(&cond)?,
        })
    }

    /// Suffix positions continue from each observation's valid prefix length.
    pub fn suffix_context(
        &self,
        cache: &PrefixCache,
        rows_per_obs: usize,
    ) -> Result<SuffixContext> {
        let h = self.cfg.action_horizon;
        let mut positions = Vec::with_capacity(cache.batch_size() * rows_per_obs * h);
        for &n in &cache.valid_len {
            for _ in 0..rows_per_obs {
                positions.extend((n..n + h).map(|p| p as u32));
            }
        }
        let rows = cache.batch_size() * rows_per_obs;
        let (cos, sin) = self.rope.gather(&positions, rows, self.dtype)?;
        Ok(SuffixContext {
            cache: cache.clone(),
            cos,
            sin,
            rows_per_obs,
        })
    }

    /// The velocity `v(x_t, t)` for `x_t` `[R, H, action_dim]` against the cached prefix.
    pub fn velocity(
        &self,
        ctx: &SuffixContext,
        x_t: &Tensor,
        cond: &TimeConditioning,
    ) -> Result<Tensor> {
        if ctx.cache.layers.len() != self.layers.len() {
            candle_core::bail!(
                "prefix cache has {} layers, expert {}",
                ctx.cache.layers.len(),
                self.layers.len()
            );
        }
        let mut x = self.action_in.forward(&x_t.to_dtype(self.dtype)?)?;
        for (i, layer) in self.layers.iter().enumerate() {
            let m = &cond.layers[i];
            let qkv = layer.project(&x, Some(m), &ctx.cos, &ctx.sin)?;
            let a = self.kernel.attention_with_prefix(
                &qkv.q,
                &qkv.k,
                &qkv.v,
                &ctx.cache,
                i,
                ctx.rows_per_obs,
                layer.attn_scale(),
            )?;
            x = layer.finish(&x, &a, Some(m))?;
        }
        let x = cond.final_norm.apply(&x, self.cfg.rms_norm_eps)?;
        self.action_out.forward(&x)?.to_dtype(DType::F32)
    }
}

/// Inputs of the reference-style joint pass: every camera slot and every token position, with
/// their masks, as the reference implementations lay them out.
pub struct JointInputs<'a> {
    /// One `[B, 3, S, S]` tensor per camera slot.
    pub images: &'a [Tensor],
    /// `[slot][row]` presence.
    pub image_masks: &'a [Vec<bool>],
    /// `[B][L]` token ids and validity.
    pub tokens: &'a [Vec<u32>],
    /// `[B][L]` which token positions are real (the rest is padding).
    pub token_masks: &'a [Vec<bool>],
}

/// The joint pass of the reference: the full prefix (masked slots and padding included) and the
/// suffix go through all layers together, each expert on its own tokens, one attention over the
/// concatenation with the prefix-LM mask built from pad and ar masks, positions
/// `cumsum(pad) - 1`. Used by the KV-cache equivalence test and by training that updates the
/// backbone. Returns (prefix final-norm output `[B, P, W]`, velocity `[B, H, D]`).
pub fn joint_forward(
    backbone: &Pi05Backbone,
    expert: &ActionExpert,
    inp: &JointInputs,
    x_t: &Tensor,
    cond: &TimeConditioning,
) -> Result<(Tensor, Tensor)> {
    let cfg = backbone.config();
    let dev = backbone.device();
    let b = inp.tokens.len();
    let patches = cfg.vision.num_patches();
    let h = cfg.action_horizon;
    let mut embs = Vec::new();
    let mut pad: Vec<Vec<bool>> = vec![Vec::new(); b];
    for (slot, img) in inp.images.iter().enumerate() {
        embs.push(backbone.embed_images(img)?);
        for (r, row) in pad.iter_mut().enumerate() {
            row.extend(std::iter::repeat_n(inp.image_masks[slot][r], patches));
        }
    }
    let l = inp.tokens.first().map(|t| t.len()).unwrap_or(0);
    let ids: Vec<u32> = inp.tokens.iter().flatten().copied().collect();
    embs.push(
        backbone
            .embed_tokens(&ids)?
            .reshape((b, l, cfg.vlm.width))?,
    );
    for (r, row) in pad.iter_mut().enumerate() {
        row.extend(inp.token_masks[r].iter().copied());
    }
    let mut xp = Tensor::cat(&embs, 1)?;
    let p = xp.dim(1)?;
    let mut xs = expert.action_in.forward(&x_t.to_dtype(backbone.dtype())?)?;
    // ar mask: prefix all 0, suffix [1, 0, ...]; token i sees j iff cum[j] <= cum[i], both valid.
    let total = p + h;
    let mut bias = Vec::with_capacity(b * total * total);
    let mut positions = Vec::with_capacity(b * total);
    for row in &pad {
        let cum: Vec<u32> = (0..total).map(|i| u32::from(i >= p)).collect();
        let valid: Vec<bool> = row
            .iter()
            .copied()
            .chain(std::iter::repeat_n(true, h))
            .collect();
        for i in 0..total {
            for j in 0..total {
                let ok = cum[j] <= cum[i] && valid[i] && valid[j];
                bias.push(if ok { 0f32 } else { MASKED_LOGIT });
            }
        }
        let mut c = 0i64;
        for &v in &valid {
            c += i64::from(v);
            positions.push((c - 1).max(0) as u32);
        }
    }
    let bias = Tensor::from_vec(bias, (b, 1, 1, total, total), dev)?;
    let (cos, sin) = backbone.rope().gather(&positions, b, backbone.dtype())?;
    let (cos_p, sin_p) = (cos.narrow(2, 0, p)?, sin.narrow(2, 0, p)?);
    let (cos_s, sin_s) = (cos.narrow(2, p, h)?, sin.narrow(2, p, h)?);
    for (li, (vl, el)) in backbone.layers.iter().zip(&expert.layers).enumerate() {
        let m = &cond.layers[li];
        let a = vl.project(&xp, None, &cos_p, &sin_p)?;
        let e = el.project(&xs, Some(m), &cos_s, &sin_s)?;
        let q = Tensor::cat(&[&a.q, &e.q], 2)?;
        let k = Tensor::cat(&[&a.k, &e.k], 2)?;
        let v = Tensor::cat(&[&a.v, &e.v], 2)?;
        let out = attention(&q, &k, &v, Bias::Full(&bias), vl.attn_scale())?;
        xp = vl.finish(&xp, &out.narrow(1, 0, p)?, None)?;
        xs = el.finish(&xs, &out.narrow(1, p, h)?, Some(m))?;
    }
    let prefix_out = backbone.norm.forward(&xp)?;
    let xs = cond.final_norm.apply(&xs, cfg.rms_norm_eps)?;
    Ok((
        prefix_out,
        expert.action_out.forward(&xs)?.to_dtype(DType::F32)?,
    ))
}
