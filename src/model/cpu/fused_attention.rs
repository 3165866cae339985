//! Softmax attention in one pass over the keys, for inference on the CPU in f32.
//!
//! The candle path (`attention::attention_with_prefix`) builds the logits, the bias, the joined
//! softmax input, the probabilities and two narrowed copies of them as separate tensors: on small
//! models (the `tiny` configuration's expert: 8 heads of 16 over ~100 keys) that allocation and
//! the per-op dispatch cost several times the arithmetic, and they grow with every row of a batch.
//! Here each query's logits live in one reused buffer, masked keys are skipped rather than scored
//! (their weight is exactly 0 either way), and the output is written in place, `[R, T, Hq*hd]`.
//!
//! Every query is computed by one thread, over its own keys, in a fixed order, so a row's result
//! does not depend on what else is in the batch or how the work is split. Inference only: nothing
//! here records a backward pass, so `applies` refuses tensors that track gradients.

use candle_core::{CpuStorage, DType, Layout, Result, Storage, Tensor};
use rayon::prelude::*;

use super::kernels::{exp_approx, lane_max, lane_sum};

/// Multiply-adds handed to one rayon task: enough to amortise waking a thread (~10 us).
const TASK_MACS: usize = 256 * 1024;

/// One set of keys and values the queries attend to, `[Bk, Hkv, S, hd]` each. Query row `r` reads
/// key row `r / rows_per_key_row`, and of it only the first `valid[r / rows_per_key_row]` keys
/// (all `S` when `valid` is `None`).
pub struct KeySet<'a> {
    /// Keys, `[Bk, Hkv, S, hd]`.
    pub k: &'a Tensor,
    /// Values, `[Bk, Hkv, S, hd]`.
    pub v: &'a Tensor,
    /// Valid keys per key row (a prefix of each row); `None`: all `S`.
    pub valid: Option<&'a [usize]>,
    /// Query rows that share one key row.
    pub rows_per_key_row: usize,
}

/// Whether `attention` takes these inputs (CPU, f32, small heads, no gradient tracking).
pub fn applies(q: &Tensor, sets: &[KeySet]) -> bool {
    let f32_cpu = |t: &Tensor| t.device().is_cpu() && t.dtype() == DType::F32 && !t.track_op();
    f32_cpu(q)
        && q.dims().len() == 4
        && HEAD_DIMS.contains(&q.dims()[3])
        && sets.iter().all(|s| f32_cpu(s.k) && f32_cpu(s.v))
}

fn cpu_f32<'a>(s: &'a Storage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    match (s, l.contiguous_offsets()) {
        (Storage::Cpu(CpuStorage::F32(d)), Some((a, b))) => Ok(&d[a..b]),
        _ => candle_core::bail!("fused attention: {what} must be a contiguous f32 CPU tensor"),
    }
}

/// A key set ready for the kernel: keys transposed to `[Bk, Hkv, hd, S]` (so one query's logits
/// over all keys are a sum of `hd` vectorised rows), values as they are.
struct Keys<'a> {
    kt: Vec<f32>,
    v: &'a [f32],
    /// Keys per row of `v`, and per transposed row of `kt` (rounded up to `KEY_BLOCK`).
    s: usize,
    st: usize,
    valid: Vec<usize>,
    per: usize,
}

struct Ctx<'a> {
    q: &'a [f32],
    sets: Vec<Keys<'a>>,
    t: usize,
    hq: usize,
    hkv: usize,
    hd: usize,
    n_rep: usize,
    keys_max: usize,
    scale: f32,
}

/// `softmax(q k^T * scale) v` over the concatenation of the key sets, for `q` `[R, Hq, T, hd]`
/// (query heads `g*n_rep .. (g+1)*n_rep` share KV head `g`). Returns `[R, T, Hq*hd]`.
pub fn attention(q: &Tensor, sets: &[KeySet], scale: f64) -> Result<Tensor> {
    let (r, hq, t, hd) = q.dims4()?;
    let q = q.contiguous()?;
    let (q_storage, q_layout) = q.storage_and_layout();
    let q_data = cpu_f32(&q_storage, q_layout, "queries")?;
    let mut hkv = 0;
    let contiguous = sets
        .iter()
        .map(|s| Ok((s.k.contiguous()?, s.v.contiguous()?)))
        .collect::<Result<Vec<_>>>()?;
    let guards: Vec<_> = contiguous
        .iter()
        .map(|(k, v)| (k.storage_and_layout(), v.storage_and_layout()))
        .collect();
    let mut prepared = Vec::with_capacity(sets.len());
    for (set, ((ks, kl), (vs, vl))) in sets.iter().zip(&guards) {
        let (bk, h, s, d) = set.k.dims4()?;
        if set.v.dims4()? != (bk, h, s, d) || d != hd || hq % h != 0 {
            candle_core::bail!(
                "fused attention: keys {:?}, values {:?} do not fit queries {:?}",
                set.k.dims(),
                set.v.dims(),
                q.dims()
            );
        }
        if hkv != 0 && h != hkv {
            candle_core::bail!("fused attention: key sets disagree on the number of KV heads");
        }
        hkv = h;
        if set.rows_per_key_row == 0 || bk * set.rows_per_key_row != r {
            candle_core::bail!(
                "fused attention: {r} query rows for {bk} key rows x {}",
                set.rows_per_key_row
            );
        }
        let valid = match set.valid {
            Some(v) if v.len() == bk && v.iter().all(|&n| n <= s) => v.to_vec(),
            Some(v) => candle_core::bail!("fused attention: valid lengths {v:?} for {bk} x {s}"),
            None => vec![s; bk],
        };
        let k = cpu_f32(ks, kl, "keys")?;
        // Transposed rows padded to whole key blocks (the padding scores 0 and is never read).
        let st = s.div_ceil(KEY_BLOCK) * KEY_BLOCK;
        let mut kt = vec![0f32; bk * h * hd * st];
        // `max(1)`: a set without keys has nothing to transpose (and chunks of 0 would panic).
        let (src_rows, dst_rows) = ((s * hd).max(1), (st * hd).max(1));
        for (bh, (src, dst)) in k.chunks(src_rows).zip(kt.chunks_mut(dst_rows)).enumerate() {
            for j in 0..valid[bh / h] {
                for (dd, &x) in src[j * hd..(j + 1) * hd].iter().enumerate() {
                    dst[dd * st + j] = x;
                }
            }
        }
        prepared.push(Keys {
            kt,
            v: cpu_f32(vs, vl, "values")?,
            s,
            st,
            valid,
            per: set.rows_per_key_row,
        });
    }
    if hkv == 0 {
        candle_core::bail!("fused attention: no keys");
    }
    let keys_max = prepared
        .iter()
        .map(|k| k.valid.iter().copied().max().unwrap_or(0))
        .sum::<usize>();
    let ctx = Ctx {
        q: q_data,
        sets: prepared,
        t,
        hq,
        hkv,
        hd,
        n_rep: hq / hkv,
        keys_max,
        scale: scale as f32,
    };
    let width = hq * hd;
    let mut out = vec![0f32; r * t * width];
    // Rows of the output `[R*T, Hq*hd]` per task, from the work one row costs (QK and PV).
    let row_macs = (2 * hq * keys_max * hd).max(1);
    let rows_per_task = (TASK_MACS / row_macs).max(1);
    if out.len() <= rows_per_task * width {
        attend_rows(&ctx, 0, &mut out);
    } else {
        out.par_chunks_mut(rows_per_task * width)
            .enumerate()
            .for_each(|(i, chunk)| attend_rows(&ctx, i * rows_per_task, chunk));
    }
    drop(guards);
    Tensor::from_vec(out, (r, t, width), q.device())
}

/// Keys scored together: one 8-lane register of logits.
const KEY_BLOCK: usize = 8;

/// Query heads of one KV group computed together. They read the same keys and values, so each
/// load feeds this many independent multiply-add chains (one chain alone would wait on its own
/// adds' latency). A group with fewer heads pads with zero queries whose results are dropped.
const QB: usize = 4;

/// The head dimensions with a kernel (each unrolled at compile time, so a query and its output
/// accumulator stay in registers). Larger heads (pi0.5's own are 256) keep the candle path, where
/// gemm's blocked products win; the choice depends only on the model's shape, never on the batch,
/// so batching cannot move a request from one path to the other.
const HEAD_DIMS: [usize; 4] = [8, 16, 32, 64];

/// `a * b + c`, fused where the CPU has FMA (one rounding), else two operations.
trait MulAdd {
    fn mul_add(a: f32, b: f32, c: f32) -> f32;
}

struct Fused;
impl MulAdd for Fused {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a.mul_add(b, c)
    }
}

struct Separate;
impl MulAdd for Separate {
    #[inline(always)]
    fn mul_add(a: f32, b: f32, c: f32) -> f32 {
        a * b + c
    }
}

fn attend_rows(ctx: &Ctx<'_>, first: usize, out: &mut [f32]) {
    match ctx.hd {
        8 => attend_rows_hd::<8>(ctx, first, out),
        16 => attend_rows_hd::<16>(ctx, first, out),
        32 => attend_rows_hd::<32>(ctx, first, out),
        64 => attend_rows_hd::<64>(ctx, first, out),
        _ => unreachable!("`applies` admits only HEAD_DIMS"),
    }
}

fn attend_rows_hd<const HD: usize>(ctx: &Ctx<'_>, first: usize, out: &mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    {
        if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
            // SAFETY: the CPU supports the features the function was compiled for.
            return unsafe { attend_rows_avx2::<HD>(ctx, first, out) };
        }
    }
    #[cfg(target_arch = "aarch64")]
    {
        // NEON (with fused multiply-add) is part of the aarch64 baseline.
        return attend_rows_body::<HD, Fused>(ctx, first, out);
    }
    #[allow(unreachable_code)]
    attend_rows_body::<HD, Separate>(ctx, first, out)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn attend_rows_avx2<const HD: usize>(ctx: &Ctx<'_>, first: usize, out: &mut [f32]) {
    attend_rows_body::<HD, Fused>(ctx, first, out)
}

/// Output rows `first ..` of `[R*T, Hq*HD]`: for each group of query heads, logits over every key
/// set into one buffer per head, one softmax per head, then the weighted sum of the values.
/// Every output value is summed in a fixed order (over `d` for a logit, over keys for an output).
#[inline(always)]
fn attend_rows_body<const HD: usize, M: MulAdd>(ctx: &Ctx<'_>, first: usize, out: &mut [f32]) {
    // Room for the last set's final key block to spill past its valid keys.
    let stride = ctx.keys_max + KEY_BLOCK;
    let mut logits = vec![0f32; QB * stride];
    for (i, orow) in out.chunks_mut(ctx.hq * HD).enumerate() {
        let flat = first + i;
        let (row, tt) = (flat / ctx.t, flat % ctx.t);
        for g in 0..ctx.hkv {
            let group_end = (g + 1) * ctx.n_rep;
            for h0 in (g * ctx.n_rep..group_end).step_by(QB) {
                let nq = (group_end - h0).min(QB);
                let mut qv = [[0f32; HD]; QB];
                for (qi, q) in qv.iter_mut().enumerate().take(nq) {
                    q.copy_from_slice(&ctx.q[((row * ctx.hq + h0 + qi) * ctx.t + tt) * HD..][..HD]);
                }
                let mut n = 0;
                for set in &ctx.sets {
                    let b = row / set.per;
                    let nv = set.valid[b];
                    let kt = &set.kt[(b * ctx.hkv + g) * HD * set.st..][..HD * set.st];
                    for j0 in (0..nv).step_by(KEY_BLOCK) {
                        let mut acc = [[0f32; KEY_BLOCK]; QB];
                        for d in 0..HD {
                            let k = &kt[d * set.st + j0..][..KEY_BLOCK];
                            for (a, q) in acc.iter_mut().zip(&qv) {
                                for (x, &kk) in a.iter_mut().zip(k) {
                                    *x = M::mul_add(q[d], kk, *x);
                                }
                            }
                        }
                        for (qi, a) in acc.iter().enumerate() {
                            let dst = &mut logits[qi * stride + n + j0..][..KEY_BLOCK];
                            for (x, &v) in dst.iter_mut().zip(a) {
                                *x = v * ctx.scale;
                            }
                        }
                    }
                    n += nv;
                }
                for qi in 0..nq {
                    let l = &mut logits[qi * stride..qi * stride + n];
                    if n == 0 {
                        continue;
                    }
                    let max = lane_max(l);
                    for x in l.iter_mut() {
                        *x = exp_approx(*x - max);
                    }
                    let inv = 1.0 / lane_sum(l);
                    for x in l.iter_mut() {
                        *x *= inv;
                    }
                }
                let mut acc = [[0f32; HD]; QB];
                let mut n = 0;
                for set in &ctx.sets {
                    let b = row / set.per;
                    let nv = set.valid[b];
                    let v = &set.v[(b * ctx.hkv + g) * set.s * HD..][..nv * HD];
                    for (j, vj) in v.chunks_exact(HD).enumerate() {
                        for (qi, a) in acc.iter_mut().enumerate() {
                            let p = logits[qi * stride + n + j];
                            for (x, &vv) in a.iter_mut().zip(vj) {
                                *x = M::mul_add(p, vv, *x);
                            }
                        }
                    }
                    n += nv;
                }
                for (qi, a) in acc.iter().enumerate().take(nq) {
                    // No keys at all (not reachable from the model) leaves zeros.
                    let o = &mut orow[(h0 + qi) * HD..][..HD];
                    if n == 0 {
                        o.fill(0.0);
                    } else {
                        o.copy_from_slice(a);
                    }
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::attention::{
        attention, attention_with_prefix_ops, AttentionKernel, Bias, LayerKv, PrefixCache,
        MASKED_LOGIT,
    };
    use crate::model::test_support::max_abs;
    use candle_core::{Device, IndexOp, Var};

    struct Case {
        q: Tensor,
        k_s: Tensor,
        v_s: Tensor,
        /// One layer.
        cache: PrefixCache,
    }

    /// Two observations with two suffix rows each; the prefix padded to 7 with garbage keys
    /// beyond each observation's valid length (masked by the bias, skipped by the kernel).
    fn case(hq: usize, hkv: usize, hd: usize) -> Case {
        case_with(hq, hkv, hd, vec![7, 3])
    }

    fn key_bias(valid: &[usize], p: usize) -> Tensor {
        let bias: Vec<f32> = valid
            .iter()
            .flat_map(|&n| (0..p).map(move |j| if j < n { 0.0 } else { MASKED_LOGIT }))
            .collect();
        Tensor::from_vec(bias, (valid.len(), 1, 1, p), &Device::Cpu).unwrap()
    }

    fn randn(shape: &[usize]) -> Tensor {
        Tensor::randn(0f32, 1.0, shape, &Device::Cpu).unwrap()
    }

    fn case_with(hq: usize, hkv: usize, hd: usize, valid: Vec<usize>) -> Case {
        let (bo, per, p, ts) = (2, 2, 7, 5);
        Case {
            q: randn(&[bo * per, hq, ts, hd]),
            k_s: randn(&[bo * per, hkv, ts, hd]),
            v_s: randn(&[bo * per, hkv, ts, hd]),
            cache: PrefixCache {
                layers: vec![LayerKv {
                    k: randn(&[bo, hkv, p, hd]),
                    v: randn(&[bo, hkv, p, hd]),
                }],
                key_bias: key_bias(&valid, p),
                valid_len: valid,
            },
        }
    }

    #[test]
    fn matches_the_candle_ops_path() {
        // The last case leaves observation 0 no valid prefix key (only its own suffix).
        for (hq, hkv, hd, valid) in [
            (8, 1, 16, vec![7, 3]),
            (4, 2, 32, vec![7, 3]),
            (2, 2, 8, vec![1, 6]),
            (2, 1, 64, vec![7, 3]),
            (8, 1, 16, vec![0, 5]),
        ] {
            let c = case_with(hq, hkv, hd, valid);
            let scale = (hd as f64).powf(-0.5);
            let fused = AttentionKernel::Fused
                .attention_with_prefix(&c.q, &c.k_s, &c.v_s, &c.cache, 0, 2, scale)
                .unwrap();
            let (kv, bias) = (&c.cache.layers[0], &c.cache.key_bias);
            let ops = attention_with_prefix_ops(&c.q, &c.k_s, &c.v_s, kv, bias, 2, scale).unwrap();
            // Same sums in another order (gemm blocks the dot products): f32 rounding only.
            let d = max_abs(&fused, &ops);
            assert!(d < 1e-5, "hq {hq} hkv {hkv} hd {hd}: differ by {d}");
        }
    }

    #[test]
    fn prefix_attention_matches_the_key_bias_path() {
        // Three rows of 9 positions, 9 / 4 / 1 of them valid; padded queries included.
        let valid = [9, 4, 1];
        let (q, k, v) = (
            randn(&[3, 8, 9, 16]),
            randn(&[3, 1, 9, 16]),
            randn(&[3, 1, 9, 16]),
        );
        let bias = key_bias(&valid, 9);
        let fused = AttentionKernel::Fused
            .prefix_attention(&q, &k, &v, &bias, &valid, 0.25)
            .unwrap();
        let ops = attention(&q, &k, &v, Bias::Keys(&bias), 0.25).unwrap();
        let d = max_abs(&fused, &ops);
        assert!(d < 1e-5, "differ by {d}");
    }

    #[test]
    fn a_row_gives_the_same_bits_alone_and_in_a_batch() {
        let c = case(8, 1, 16);
        let both = AttentionKernel::Fused
            .attention_with_prefix(&c.q, &c.k_s, &c.v_s, &c.cache, 0, 2, 0.25)
            .unwrap();
        // Observation 1 alone, its cache cut to its own valid keys.
        let n = c.cache.valid_len[1];
        let kv = &c.cache.layers[0];
        let alone_cache = PrefixCache {
            layers: vec![LayerKv {
                k: kv.k.i((1..2, .., ..n, ..)).unwrap(),
                v: kv.v.i((1..2, .., ..n, ..)).unwrap(),
            }],
            key_bias: c.cache.key_bias.i((1..2, .., .., ..n)).unwrap(),
            valid_len: vec![n],
        };
        let alone = AttentionKernel::Fused
            .attention_with_prefix(
                &c.q.i(2..4).unwrap(),
                &c.k_s.i(2..4).unwrap(),
                &c.v_s.i(2..4).unwrap(),
                &alone_cache,
                0,
                2,
                0.25,
            )
            .unwrap();
        let a: Vec<f32> = alone.flatten_all().unwrap().to_vec1().unwrap();
        let b: Vec<f32> = both
            .i(2..4)
            .unwrap()
            .flatten_all()
            .unwrap()
            .to_vec1()
            .unwrap();
        assert!(a == b, "a row's result depends on its batch");
    }

    #[test]
    fn gradients_and_large_heads_take_the_candle_path() {
        let c = case(2, 1, 16);
        fn set<'a>(k: &'a Tensor, v: &'a Tensor) -> KeySet<'a> {
            KeySet {
                k,
                v,
                valid: None,
                rows_per_key_row: 1,
            }
        }
        let q = c.q.clone();
        assert!(applies(&q, &[set(&c.k_s, &c.v_s)]));
        let tracked = Var::from_tensor(&q).unwrap();
        assert!(!applies(tracked.as_tensor(), &[set(&c.k_s, &c.v_s)]));
        let big = Tensor::zeros((1, 1, 2, 256), DType::F32, &Device::Cpu).unwrap();
        assert!(!applies(&big, &[set(&big, &big)]));
    }
}
