//! Fused CPU kernels for the element-wise work around the matrix products: softmax, RMS
//! normalisation and `gelu_tanh(gate) * up`.
//!
//! candle's generic element-wise ops evaluate `exp`/`tanh` one value at a time through libm and
//! allocate one tensor per step; on 2 cores that cost as much as the MLP's matrix products. These
//! kernels do each job in one pass over contiguous rows, spread over rayon's threads, with a
//! polynomial `exp` (Cephes' expf, max relative error ~1.2e-7) that the compiler vectorises
//! (AVX2 + FMA when the CPU has them, checked at run time). Each op has a backward pass written
//! with ordinary candle ops, so training through them works. Other devices and dtypes take the
//! plain candle path.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, DType, Layout, Result, Shape, Tensor, D};
use rayon::prelude::*;

/// Rows handed to one rayon task (keeps tasks large enough to amortise scheduling).
const MIN_PAR_ELEMS: usize = 16 * 1024;

// The coefficients are Cephes' as published; f32 rounds the last digits.
#[allow(clippy::excessive_precision)]
#[inline(always)]
pub(super) fn exp_approx(x: f32) -> f32 {
    // Cephes expf: 2^n * p(r) with r = x - n ln2 split in two parts for accuracy.
    const LOG2E: f32 = std::f32::consts::LOG2_E;
    const C1: f32 = 0.693_359_4;
    const C2: f32 = -2.121_944_4e-4;
    let xc = x.clamp(-87.336_54, 88.376_26);
    let n = (xc * LOG2E + 0.5).floor();
    let r = xc - n * C1 - n * C2;
    let p = ((((1.987_569_1e-4 * r + 1.398_199_9e-3) * r + 8.333_452e-3) * r + 4.166_579_6e-2) * r
        + 1.666_666_5e-1)
        * r
        + 5.000_000_1e-1;
    let y = p * r * r + r + 1.0;
    // SAFETY: `n` is integral and within [-127, 128] after the clamp, so the conversion is
    // exact; the unchecked form keeps the loop vectorisable (a saturating cast does not).
    let ni: i32 = unsafe { n.to_int_unchecked() };
    let scale = f32::from_bits(((ni + 127) << 23) as u32);
    // Below the f32 range the reference's exp is exactly 0 (masked logits land here).
    if x < -87.336_54 {
        0.0
    } else {
        y * scale
    }
}

#[inline(always)]
fn gelu_tanh(g: f32) -> f32 {
    const C: f32 = 0.797_884_6; // sqrt(2 / pi)
    let y = C * (g + 0.044_715 * g * g * g);
    // tanh(y) = sign(y) (1 - e) / (1 + e), e = exp(-2|y|): no overflow for any y.
    let e = exp_approx(-2.0 * y.abs());
    let t = (1.0 - e) / (1.0 + e);
    let t = if y < 0.0 { -t } else { t };
    0.5 * g * (1.0 + t)
}

/// Compile `$body` twice: with AVX2+FMA enabled (used when the CPU has them) and plain.
macro_rules! multiversion {
    ($name:ident, ($($arg:ident : $ty:ty),*), $body:block) => {
        fn $name($($arg: $ty),*) {
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                unsafe fn fast($($arg: $ty),*) $body
                if is_x86_feature_detected!("avx2") && is_x86_feature_detected!("fma") {
                    // SAFETY: the CPU supports the features `fast` was compiled for.
                    return unsafe { fast($($arg),*) };
                }
            }
            fn plain($($arg: $ty),*) $body
            plain($($arg),*)
        }
    };
}

/// Lanes of the manual reductions: f32 sums may not be reordered by the compiler, so eight
/// independent accumulators are what lets the loops vectorise.
const LANES: usize = 8;

#[inline(always)]
pub(super) fn lane_max(v: &[f32]) -> f32 {
    let mut acc = [f32::NEG_INFINITY; LANES];
    let chunks = v.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..LANES {
            acc[i] = acc[i].max(c[i]);
        }
    }
    let mut m = acc.iter().copied().fold(f32::NEG_INFINITY, f32::max);
    for &x in rest {
        m = m.max(x);
    }
    m
}

#[inline(always)]
pub(super) fn lane_sum(v: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = v.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..LANES {
            acc[i] += c[i];
        }
    }
    acc.iter().sum::<f32>() + rest.iter().sum::<f32>()
}

#[inline(always)]
fn lane_sum_sq(v: &[f32]) -> f32 {
    let mut acc = [0f32; LANES];
    let chunks = v.chunks_exact(LANES);
    let rest = chunks.remainder();
    for c in chunks {
        for i in 0..LANES {
            acc[i] += c[i] * c[i];
        }
    }
    acc.iter().sum::<f32>() + rest.iter().map(|x| x * x).sum::<f32>()
}

multiversion!(softmax_row, (src: &[f32], dst: &mut [f32]), {
    let max = lane_max(src);
    for (d, &v) in dst.iter_mut().zip(src) {
        *d = exp_approx(v - max);
    }
    let inv = 1.0 / lane_sum(dst);
    for d in dst.iter_mut() {
        *d *= inv;
    }
});

multiversion!(rms_row, (src: &[f32], dst: &mut [f32], eps: f32), {
    let inv = 1.0 / (lane_sum_sq(src) / src.len() as f32 + eps).sqrt();
    for (d, &v) in dst.iter_mut().zip(src) {
        *d = v * inv;
    }
});

multiversion!(gelu_mul_chunk, (g: &[f32], u: &[f32], dst: &mut [f32]), {
    for ((d, &a), &b) in dst.iter_mut().zip(g).zip(u) {
        *d = gelu_tanh(a) * b;
    }
});

multiversion!(gelu_chunk, (g: &[f32], dst: &mut [f32]), {
    for (d, &a) in dst.iter_mut().zip(g) {
        *d = gelu_tanh(a);
    }
});

fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout, what: &str) -> Result<&'a [f32]> {
    let data = match s {
        CpuStorage::F32(d) => d,
        _ => candle_core::bail!("{what}: f32 only"),
    };
    match l.contiguous_offsets() {
        Some((a, b)) => Ok(&data[a..b]),
        None => candle_core::bail!("{what}: input must be contiguous"),
    }
}

/// Apply `f` to rows of `width`, in parallel when there is enough work.
fn map_rows(src: &[f32], width: usize, f: impl Fn(&[f32], &mut [f32]) + Sync) -> Vec<f32> {
    let mut out = vec![0f32; src.len()];
    if width == 0 {
        return out;
    }
    let rows_per_task = (MIN_PAR_ELEMS / width).max(1);
    out.par_chunks_mut(rows_per_task * width)
        .zip(src.par_chunks(rows_per_task * width))
        .for_each(|(o, s)| {
            for (orow, srow) in o.chunks_mut(width).zip(s.chunks(width)) {
                f(srow, orow);
            }
        });
    out
}

fn fast_path(x: &Tensor) -> bool {
    x.device().is_cpu() && x.dtype() == DType::F32
}

struct Softmax;

impl CustomOp1 for Softmax {
    fn name(&self) -> &'static str {
        "imle-softmax-last-dim"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = contiguous_f32(s, l, "softmax")?;
        let width = *l.dims().last().unwrap_or(&1);
        Ok((
            CpuStorage::F32(map_rows(src, width, softmax_row)),
            l.shape().clone(),
        ))
    }
    fn bwd(&self, _x: &Tensor, s: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        // d softmax: s * (g - sum(g * s))
        let dot = (g * s)?.sum_keepdim(D::Minus1)?;
        Ok(Some(s.mul(&g.broadcast_sub(&dot)?)?))
    }
}

/// Softmax over the last dimension.
pub fn softmax_last_dim(x: &Tensor) -> Result<Tensor> {
    if fast_path(x) {
        x.contiguous()?.apply_op1(Softmax)
    } else {
        candle_nn::ops::softmax(x, D::Minus1)
    }
}

struct RmsNormalize {
    eps: f32,
}

impl CustomOp1 for RmsNormalize {
    fn name(&self) -> &'static str {
        "imle-rms-normalize"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let src = contiguous_f32(s, l, "rms_normalize")?;
        let width = *l.dims().last().unwrap_or(&1);
        let eps = self.eps;
        Ok((
            CpuStorage::F32(map_rows(src, width, |a, b| rms_row(a, b, eps))),
            l.shape().clone(),
        ))
    }
    fn bwd(&self, x: &Tensor, y: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        // y = x r, r = (mean(x^2) + eps)^-1/2:  dx = r (g - y mean(g y))
        let ms = (x.sqr()?.mean_keepdim(D::Minus1)? + self.eps as f64)?;
        let r = ms.sqrt()?.recip()?;
        let m = (g * y)?.mean_keepdim(D::Minus1)?;
        Ok(Some(
            g.broadcast_sub(&y.broadcast_mul(&m)?)?.broadcast_mul(&r)?,
        ))
    }
}

/// `x * rsqrt(mean(x^2) + eps)` over the last dim, statistics in f32.
pub fn rms_normalize(x: &Tensor, eps: f64) -> Result<Tensor> {
    if fast_path(x) {
        return x.contiguous()?.apply_op1(RmsNormalize { eps: eps as f32 });
    }
    let dtype = x.dtype();
    let xf = x.to_dtype(DType::F32)?;
    let var = xf.sqr()?.mean_keepdim(D::Minus1)?;
    xf.broadcast_mul(&(var + eps)?.sqrt()?.recip()?)?
        .to_dtype(dtype)
}

struct GeluMul;

impl CustomOp2 for GeluMul {
    fn name(&self) -> &'static str {
        "imle-gelu-tanh-mul"
    }
    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(s1, l1, "gelu_mul")?;
        let u = contiguous_f32(s2, l2, "gelu_mul")?;
        if l1.shape() != l2.shape() {
            candle_core::bail!(
                "gelu_mul: shapes {:?} and {:?} differ",
                l1.shape(),
                l2.shape()
            );
        }
        let mut out = vec![0f32; g.len()];
        out.par_chunks_mut(MIN_PAR_ELEMS)
            .zip(g.par_chunks(MIN_PAR_ELEMS).zip(u.par_chunks(MIN_PAR_ELEMS)))
            .for_each(|(o, (a, b))| gelu_mul_chunk(a, b, o));
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
    fn bwd(
        &self,
        g: &Tensor,
        u: &Tensor,
        _res: &Tensor,
        grad: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        Ok((
            Some((grad * u)?.mul(&gelu_tanh_grad(g)?)?),
            Some((grad * g.gelu()?)?),
        ))
    }
}

struct Gelu;

impl CustomOp1 for Gelu {
    fn name(&self) -> &'static str {
        "imle-gelu-tanh"
    }
    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let g = contiguous_f32(s, l, "gelu")?;
        let mut out = vec![0f32; g.len()];
        out.par_chunks_mut(MIN_PAR_ELEMS)
            .zip(g.par_chunks(MIN_PAR_ELEMS))
            .for_each(|(o, a)| gelu_chunk(a, o));
        Ok((CpuStorage::F32(out), l.shape().clone()))
    }
    fn bwd(&self, g: &Tensor, _res: &Tensor, grad: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some((grad * gelu_tanh_grad(g)?)?))
    }
}

/// `d gelu_tanh / dg` with ordinary ops:
/// `0.5 (1 + t) + 0.5 g (1 - t^2) c (1 + 3 a g^2)`, `t = tanh(c (g + a g^3))`.
fn gelu_tanh_grad(g: &Tensor) -> Result<Tensor> {
    let (c, a) = (0.797_884_560_802_865_4f64, 0.044_715f64);
    let g2 = g.sqr()?;
    let t = ((g * ((&g2 * a)? + 1.0)?)? * c)?.tanh()?;
    let dt = ((t.sqr()?.neg()? + 1.0)? * ((&g2 * (3.0 * a))? + 1.0)?)?;
    ((&t + 1.0)? * 0.5)? + ((g * dt)? * (0.5 * c))?
}

/// `gelu_pytorch_tanh(x)` (SigLIP's MLP activation).
pub fn gelu(x: &Tensor) -> Result<Tensor> {
    if fast_path(x) {
        x.contiguous()?.apply_op1(Gelu)
    } else {
        x.gelu()
    }
}

/// `gelu_tanh(gate) * up`, the inside of Gemma's MLP.
pub fn gelu_mul(gate: &Tensor, up: &Tensor) -> Result<Tensor> {
    if fast_path(gate) && fast_path(up) {
        gate.contiguous()?.apply_op2(&up.contiguous()?, GeluMul)
    } else {
        gate.gelu()? * up
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_support::max_abs;
    use candle_core::{Device, Var};

    #[test]
    fn exp_matches_libm() {
        let mut worst = 0f32;
        let mut x = -87.0f32;
        while x < 88.0 {
            let rel = ((exp_approx(x) - x.exp()) / x.exp()).abs();
            worst = worst.max(rel);
            x += 0.0137;
        }
        assert!(worst < 3e-7, "relative error {worst}");
        assert_eq!(exp_approx(-2.3e38), 0.0);
        assert_eq!(exp_approx(f32::NEG_INFINITY), 0.0);
    }

    #[test]
    fn kernels_match_candle_ops_forward_and_backward() {
        let dev = Device::Cpu;
        let x = Var::from_tensor(&(Tensor::randn(0f32, 3.0, (7, 33), &dev).unwrap())).unwrap();
        let u = Var::from_tensor(&Tensor::randn(0f32, 1.0, (7, 33), &dev).unwrap()).unwrap();
        let w = Tensor::randn(0f32, 1.0, (7, 33), &dev).unwrap();
        type Case<'a> = (&'a str, Box<dyn Fn() -> (Tensor, Tensor) + 'a>);
        let cases: Vec<Case> = vec![
            (
                "softmax",
                Box::new(|| {
                    (
                        softmax_last_dim(&x).unwrap(),
                        candle_nn::ops::softmax(&x, D::Minus1).unwrap(),
                    )
                }),
            ),
            (
                "rms",
                Box::new(|| {
                    let var = x.sqr().unwrap().mean_keepdim(D::Minus1).unwrap();
                    let slow = x
                        .broadcast_mul(&(var + 1e-6).unwrap().sqrt().unwrap().recip().unwrap())
                        .unwrap();
                    (rms_normalize(&x, 1e-6).unwrap(), slow)
                }),
            ),
            (
                "gelu_mul",
                Box::new(|| {
                    (
                        gelu_mul(&x, &u).unwrap(),
                        (x.gelu().unwrap() * u.as_tensor()).unwrap(),
                    )
                }),
            ),
        ];
        for (name, f) in cases {
            let (fast, slow) = f();
            let d = max_abs(&fast, &slow);
            assert!(d < 2e-6, "{name} forward differs by {d}");
            let gf = (fast * &w).unwrap().sum_all().unwrap().backward().unwrap();
            let gs = (slow * &w).unwrap().sum_all().unwrap().backward().unwrap();
            for v in [&x, &u] {
                match (gf.get(v.as_tensor()), gs.get(v.as_tensor())) {
                    (Some(a), Some(b)) => {
                        let d = max_abs(a, b);
                        assert!(d < 1e-4, "{name} gradient differs by {d}");
                    }
                    (None, None) => {}
                    _ => panic!("{name}: gradient present on one side only"),
                }
            }
        }
    }

    #[test]
    fn gelu_matches_candle_forward_and_backward() {
        let x =
            Var::from_tensor(&Tensor::randn(0f32, 3.0, (5, 40), &Device::Cpu).unwrap()).unwrap();
        let d = max_abs(&gelu(&x).unwrap(), &x.gelu().unwrap());
        assert!(d < 2e-6, "gelu differs by {d}");
        let ga = gelu(&x).unwrap().sum_all().unwrap().backward().unwrap();
        let gb = x.gelu().unwrap().sum_all().unwrap().backward().unwrap();
        let d = max_abs(
            ga.get(x.as_tensor()).unwrap(),
            gb.get(x.as_tensor()).unwrap(),
        );
        assert!(d < 1e-4, "gelu gradient differs by {d}");
    }
}
