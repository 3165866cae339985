//! Rotary position embedding, scaled dot-product attention with grouped KV heads, and the
//! per-layer key/value cache of the prefix.

use candle_core::{DType, Device, Result, Tensor, D};

use super::cpu::fused_attention::{self, KeySet};

/// Logit offset of masked keys, the value the reference implementations add (a finite number, so
/// a fully masked row softmaxes to uniform instead of NaN, exactly as theirs does).
pub const MASKED_LOGIT: f32 = -2.381_976_3e38;

/// cos/sin tables for half-split RoPE, `inv_freq_i = theta^(-2i/head_dim)`, computed in f32 the
/// way Gemma's rotary embedding computes them.
#[derive(Clone, Debug)]
pub struct RotaryTable {
    cos: Tensor,
    sin: Tensor,
    max_positions: usize,
}

impl RotaryTable {
    /// Tables for positions `0..max_positions` of heads `head_dim` wide, base `theta`.
    pub fn new(head_dim: usize, theta: f64, max_positions: usize, device: &Device) -> Result<Self> {
        let half = head_dim / 2;
        let theta = theta as f32;
        let inv_freq: Vec<f32> = (0..half)
            .map(|i| 1.0 / theta.powf((2 * i) as f32 / head_dim as f32))
            .collect();
        let mut cos = Vec::with_capacity(max_positions * half);
        let mut sin = Vec::with_capacity(max_positions * half);
        for p in 0..max_positions {
            for f in &inv_freq {
                let a = p as f32 * f;
                cos.push(a.cos());
                sin.push(a.sin());
            }
        }
        Ok(Self {
            cos: Tensor::from_vec(cos, (max_positions, half), device)?,
            sin: Tensor::from_vec(sin, (max_positions, half), device)?,
            max_positions,
        })
    }

    /// Positions the tables cover.
    pub fn max_positions(&self) -> usize {
        self.max_positions
    }

    /// Tables for `rows x len` positions: `[rows, 1, len, half]` each, broadcasting over heads.
    pub fn gather(&self, positions: &[u32], rows: usize, dtype: DType) -> Result<(Tensor, Tensor)> {
        let len = positions.len() / rows.max(1);
        if let Some(&p) = positions.iter().max() {
            if p as usize >= self.max_positions {
                candle_core::bail!(
                    "position {p} beyond the RoPE table ({})",
                    self.max_positions
                );
            }
        }
        let idx = Tensor::from_slice(positions, positions.len(), self.cos.device())?;
        let half = self.cos.dim(1)?;
        let c = self
            .cos
            .index_select(&idx, 0)?
            .reshape((rows, 1, len, half))?;
        let s = self
            .sin
            .index_select(&idx, 0)?
            .reshape((rows, 1, len, half))?;
        Ok((c.to_dtype(dtype)?, s.to_dtype(dtype)?))
    }

    /// Positions `0..len` for every row: `[1, 1, len, half]`.
    pub fn prefix(&self, len: usize, dtype: DType) -> Result<(Tensor, Tensor)> {
        let positions: Vec<u32> = (0..len as u32).collect();
        self.gather(&positions, 1, dtype)
    }
}

/// Half-split rotation: `[x1*c - x2*s, x2*c + x1*s]`, i.e. `x*cos + rotate_half(x)*sin` with
/// `cos = [c, c]`. `x` is `[B, heads, T, head_dim]`.
pub fn apply_rope(x: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
    // candle-nn's fused kernel (no backward pass) when no gradient is wanted.
    if !x.track_op() && x.is_contiguous() {
        let (b, _, t, _) = x.dims4()?;
        let (cb, _, ct, half) = cos.dims4()?;
        if ct == t && (cb == b || cb == 1) {
            let shape = if cb == 1 {
                vec![t, half]
            } else {
                vec![b, t, half]
            };
            let c = cos.contiguous()?.reshape(shape.clone())?;
            let s = sin.contiguous()?.reshape(shape)?;
            return candle_nn::rotary_emb::rope(x, &c, &s);
        }
    }
    let half = x.dim(D::Minus1)? / 2;
    let x1 = x.narrow(D::Minus1, 0, half)?;
    let x2 = x.narrow(D::Minus1, half, half)?;
    let a = (x1.broadcast_mul(cos)? - x2.broadcast_mul(sin)?)?;
    let b = (x2.broadcast_mul(cos)? + x1.broadcast_mul(sin)?)?;
    Tensor::cat(&[a, b], D::Minus1)
}

/// `[B, T, heads*hd]` -> `[B, heads, T, hd]`, contiguous.
pub fn split_heads(x: &Tensor, heads: usize, head_dim: usize) -> Result<Tensor> {
    let (b, t, _) = x.dims3()?;
    x.reshape((b, t, heads, head_dim))?
        .transpose(1, 2)?
        .contiguous()
}

/// Additive attention bias.
pub enum Bias<'a> {
    /// No bias: every key visible (SigLIP).
    None,
    /// Key padding, `[B, 1, 1, S]`: 0 for a valid key, `MASKED_LOGIT` otherwise.
    Keys(&'a Tensor),
    /// A full mask, `[B, 1, 1, T, S]` (one row per query, shared by all heads).
    Full(&'a Tensor),
}

/// Softmax attention. `q` is `[B, Hq, T, hd]` (RoPE applied), `k`, `v` are `[B, Hkv, S, hd]`.
/// Query heads `g*n_rep .. (g+1)*n_rep` share KV head `g`. Logits and softmax in f32.
/// Returns `[B, T, Hq*hd]`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor, bias: Bias, scale: f64) -> Result<Tensor> {
    let (b, hq, t, hd) = q.dims4()?;
    let (_, hkv, s, _) = k.dims4()?;
    let n_rep = hq / hkv;
    let qg = q.reshape((b, hkv, n_rep * t, hd))?;
    let mut logits = (qg.matmul(&k.t()?)? * scale)?.to_dtype(DType::F32)?;
    logits = match bias {
        Bias::None => logits,
        Bias::Keys(m) => logits.broadcast_add(m)?,
        Bias::Full(m) => logits
            .reshape((b, hkv, n_rep, t, s))?
            .broadcast_add(m)?
            .reshape((b, hkv, n_rep * t, s))?,
    };
    let probs = super::cpu::kernels::softmax_last_dim(&logits)?.to_dtype(v.dtype())?;
    let out = probs.matmul(v)?; // [B, Hkv, n_rep*T, hd]
    out.reshape((b, hq, t, hd))?
        .transpose(1, 2)?
        .reshape((b, t, hq * hd))
}

/// Keys and values of one layer over the prefix, after RoPE: `[B, Hkv, P, hd]` each.
#[derive(Clone, Debug)]
pub struct LayerKv {
    /// Keys after RoPE.
    pub k: Tensor,
    /// Values.
    pub v: Tensor,
}

/// The prefix's per-layer K/V, computed once per observation and only ever read afterwards.
#[derive(Clone, Debug)]
pub struct PrefixCache {
    /// One entry per VLM layer.
    pub layers: Vec<LayerKv>,
    /// `[B, 1, 1, P]` key-padding bias (rows are padded only to the longest valid prefix).
    pub key_bias: Tensor,
    /// Valid prefix tokens per observation: the first suffix position of that observation.
    pub valid_len: Vec<usize>,
}

impl PrefixCache {
    /// Observations in the cache.
    pub fn batch_size(&self) -> usize {
        self.valid_len.len()
    }

    /// Prefix positions per row, padding included.
    pub fn padded_len(&self) -> usize {
        self.key_bias.dim(3).unwrap_or(0)
    }

    /// Caches of consecutive groups of observations as one: keys and values padded along the
    /// prefix axis to the longest (the padding masked in the key bias, so attention over it is
    /// exactly what each group's own cache gives).
    pub fn concat(parts: &[PrefixCache]) -> Result<PrefixCache> {
        if parts.len() == 1 {
            return Ok(parts[0].clone());
        }
        let first = parts
            .first()
            .ok_or_else(|| candle_core::Error::Msg("no prefix caches to join".into()))?;
        let p = parts.iter().map(|c| c.padded_len()).max().unwrap_or(0);
        let pad_to = |t: &Tensor, axis: usize, value: f32| -> Result<Tensor> {
            let have = t.dim(axis)?;
            if have == p {
                return Ok(t.clone());
            }
            let mut dims = t.dims().to_vec();
            dims[axis] = p - have;
            let fill = (Tensor::ones(dims, DType::F32, t.device())? * value as f64)?
                .to_dtype(t.dtype())?;
            Tensor::cat(&[t, &fill], axis)
        };
        let mut layers = Vec::with_capacity(first.layers.len());
        for li in 0..first.layers.len() {
            let ks = parts
                .iter()
                .map(|c| pad_to(&c.layers[li].k, 2, 0.0))
                .collect::<Result<Vec<_>>>()?;
            let vs = parts
                .iter()
                .map(|c| pad_to(&c.layers[li].v, 2, 0.0))
                .collect::<Result<Vec<_>>>()?;
            layers.push(LayerKv {
                k: Tensor::cat(&ks, 0)?,
                v: Tensor::cat(&vs, 0)?,
            });
        }
        let biases = parts
            .iter()
            .map(|c| pad_to(&c.key_bias, 3, MASKED_LOGIT))
            .collect::<Result<Vec<_>>>()?;
        Ok(PrefixCache {
            layers,
            key_bias: Tensor::cat(&biases, 0)?,
            valid_len: parts.iter().flat_map(|c| c.valid_len.clone()).collect(),
        })
    }

    /// Observations `start .. start+len` as a view (no copy: candle narrows share storage).
    pub fn narrow(&self, start: usize, len: usize) -> Result<PrefixCache> {
        Ok(PrefixCache {
            layers: self
                .layers
                .iter()
                .map(|l| {
                    Ok(LayerKv {
                        k: l.k.narrow(0, start, len)?,
                        v: l.v.narrow(0, start, len)?,
                    })
                })
                .collect::<Result<_>>()?,
            key_bias: self.key_bias.narrow(0, start, len)?,
            valid_len: self.valid_len[start..start + len].to_vec(),
        })
    }
}

/// Which attention implementation a model runs, chosen when it is built (as candle-transformers'
/// Gemma takes `use_flash_attn`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum AttentionKernel {
    /// The fused CPU kernel ([`fused_attention`]) wherever it applies (CPU, f32, head dims up to
    /// 64, no gradient tracking), candle's ops elsewhere.
    #[default]
    Fused,
    /// Always candle's ops (what `imle-vla bench` compares the fused kernel against).
    Ops,
}

impl AttentionKernel {
    /// Attention of the prefix over itself: each row's queries over that row's first `valid_len[row]`
    /// keys (the packed valid prefix; `key_bias` masks the rest). On the CPU in f32 at inference this
    /// runs as one fused pass (`fused_attention`), otherwise as `attention` with the key bias.
    /// Returns `[B, T, Hq*hd]`.
    pub fn prefix_attention(
        self,
        q: &Tensor,
        k: &Tensor,
        v: &Tensor,
        key_bias: &Tensor,
        valid_len: &[usize],
        scale: f64,
    ) -> Result<Tensor> {
        let own = [KeySet {
            k,
            v,
            valid: Some(valid_len),
            rows_per_key_row: 1,
        }];
        if self == AttentionKernel::Fused && fused_attention::applies(q, &own) {
            return fused_attention::attention(q, &own, scale);
        }
        attention(q, k, v, Bias::Keys(key_bias), scale)
    }

    /// Attention of suffix queries over the cached prefix (layer `layer` of `cache`) plus their own
    /// suffix keys, as one softmax over the concatenation (so it equals attention over
    /// `[prefix, suffix]` exactly).
    ///
    /// `q`: `[R, Hq, Ts, hd]`; `k_s`, `v_s`: `[R, Hkv, Ts, hd]`; the cache holds `Bo` observations and
    /// suffix rows `o*rows_per_obs .. (o+1)*rows_per_obs` belong to observation `o`. On the CPU in f32
    /// at inference this runs as one fused pass (`fused_attention`, which reads each observation's
    /// `valid_len` keys); otherwise, and whenever gradients are tracked, as candle ops
    /// (`attention_with_prefix_ops`). Returns `[R, Ts, Hq*hd]`.
    #[allow(clippy::too_many_arguments)] // the attention's own inputs; a struct would only rename them
    pub fn attention_with_prefix(
        self,
        q: &Tensor,
        k_s: &Tensor,
        v_s: &Tensor,
        cache: &PrefixCache,
        layer: usize,
        rows_per_obs: usize,
        scale: f64,
    ) -> Result<Tensor> {
        let kv = cache.layers.get(layer).ok_or_else(|| {
            candle_core::Error::Msg(format!(
                "prefix cache has {} layers, no layer {layer}",
                cache.layers.len()
            ))
        })?;
        let sets = [
            KeySet {
                k: &kv.k,
                v: &kv.v,
                valid: Some(&cache.valid_len),
                rows_per_key_row: rows_per_obs,
            },
            KeySet {
                k: k_s,
                v: v_s,
                valid: None,
                rows_per_key_row: 1,
            },
        ];
        if self == AttentionKernel::Fused && fused_attention::applies(q, &sets) {
            return fused_attention::attention(q, &sets, scale);
        }
        attention_with_prefix_ops(q, k_s, v_s, kv, &cache.key_bias, rows_per_obs, scale)
    }
}

/// `attention_with_prefix` as candle ops (any device or dtype, with autograd). The cache's
/// prefix keys are read through a regrouping of the queries, never copied per row.
pub(crate) fn attention_with_prefix_ops(
    q: &Tensor,
    k_s: &Tensor,
    v_s: &Tensor,
    cache: &LayerKv,
    key_bias: &Tensor,
    rows_per_obs: usize,
    scale: f64,
) -> Result<Tensor> {
    let (r, hq, ts, hd) = q.dims4()?;
    let (bo, hkv, p, _) = cache.k.dims4()?;
    let n_rep = hq / hkv;
    let k = rows_per_obs;
    if bo * k != r {
        candle_core::bail!("suffix rows {r} != observations {bo} x rows per observation {k}");
    }
    let nq = n_rep * ts;
    let qg = q.reshape((r, hkv, nq, hd))?;
    // Queries of one observation's k rows side by side: [Bo, Hkv, k*nq, hd].
    let q_obs = if k == 1 {
        qg.clone()
    } else {
        qg.reshape((bo, k, hkv, nq, hd))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((bo, hkv, k * nq, hd))?
    };
    let lp = (q_obs.matmul(&cache.k.t()?)? * scale)?
        .to_dtype(DType::F32)?
        .broadcast_add(key_bias)?;
    let lp = if k == 1 {
        lp
    } else {
        lp.reshape((bo, hkv, k, nq, p))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((r, hkv, nq, p))?
    };
    let ls = (qg.matmul(&k_s.t()?)? * scale)?.to_dtype(DType::F32)?;
    let probs = super::cpu::kernels::softmax_last_dim(&Tensor::cat(&[lp, ls], D::Minus1)?)?
        .to_dtype(v_s.dtype())?;
    let pp = probs.narrow(D::Minus1, 0, p)?.contiguous()?;
    let ps = probs.narrow(D::Minus1, p, ts)?.contiguous()?;
    let pp_obs = if k == 1 {
        pp
    } else {
        pp.reshape((bo, k, hkv, nq, p))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((bo, hkv, k * nq, p))?
    };
    let op = pp_obs.matmul(&cache.v)?; // [Bo, Hkv, k*nq, hd]
    let op = if k == 1 {
        op
    } else {
        op.reshape((bo, hkv, k, nq, hd))?
            .transpose(1, 2)?
            .contiguous()?
            .reshape((r, hkv, nq, hd))?
    };
    let out = (op + ps.matmul(v_s)?)?;
    out.reshape((r, hq, ts, hd))?
        .transpose(1, 2)?
        .reshape((r, ts, hq * hd))
}
