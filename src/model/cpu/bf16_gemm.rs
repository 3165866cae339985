//! bf16 x bf16 -> f32 matrix products for dense layers: `y = x W^T` with `W` held in bf16.
//!
//! candle 0.11 has no bf16 matmul on the CPU (it widens both sides to f32 and narrows the result
//! back), so the bf16 path has its own kernel. A weight is packed once at load ([`Bf16Weight`]);
//! each call rounds the f32 activations to bf16 (round to nearest even, as `half` does), multiplies
//! and returns f32, accumulated in f32. The backend is chosen once per process
//! ([`Bf16Backend::detect`]):
//! - [`Bf16Backend::Amx`]: Intel AMX tiles (`tdpbf16ps`, see [`super::amx`]); the weight lives in
//!   the VNNI pair layout, half the bytes of f32.
//! - [`Bf16Backend::WidenF32`]: anywhere else. The bf16-rounded weight is widened to f32 once at
//!   load (no RAM saved) and the bf16-rounded activations go through candle's f32 matmul, so the
//!   numbers are those of the AMX path up to f32 summation order.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, DType, Layout, Result, Shape, Tensor};
use rayon::prelude::*;

#[cfg(target_arch = "x86_64")]
use super::amx;

/// How bf16 products run on this machine.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Bf16Backend {
    /// AMX tiles, weights packed in bf16.
    Amx,
    /// bf16-rounded weights and activations through the f32 matmul.
    WidenF32,
}

impl Bf16Backend {
    /// The fastest backend this process may use (AMX where the CPU and OS allow it). The AMX
    /// permission request happens here, once per process, before any kernel runs.
    pub fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        if amx::available() {
            return Bf16Backend::Amx;
        }
        Bf16Backend::WidenF32
    }

    /// For start-up logs.
    pub fn describe(self) -> &'static str {
        match self {
            Bf16Backend::Amx => "AMX bf16 tiles (weights packed in bf16)",
            Bf16Backend::WidenF32 => {
                "no AMX: dense weights rounded to bf16 and widened back to f32 at load (their RAM \
                 is not saved), f32 matmul (no speed-up)"
            }
        }
    }
}

/// f32 -> bf16 bits, round to nearest even; NaN stays a (quiet) NaN. Equal to
/// `half::bf16::from_f32(x).to_bits()` for every input (tested), written without branches on
/// the common path so the conversion loop vectorises.
#[inline(always)]
pub fn f32_to_bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let rounded = (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16;
    if b & 0x7fff_ffff > 0x7f80_0000 {
        ((b >> 16) as u16) | 0x0040
    } else {
        rounded
    }
}

/// K is padded to whole A tiles (32 bf16), N to the 2x2 kernel's 32 columns; padding is zero.
#[cfg(target_arch = "x86_64")]
const K_ALIGN: usize = amx::K_CHUNK;
#[cfg(target_arch = "x86_64")]
const N_ALIGN: usize = 2 * amx::TILE;

fn round_up(x: usize, to: usize) -> usize {
    x.div_ceil(to) * to
}

/// A dense layer's weight `[n, k]` held for `x W^T` in bf16.
#[derive(Clone, Debug)]
pub struct Bf16Weight {
    n: usize,
    k: usize,
    inner: Arc<Inner>,
}

#[derive(Debug)]
enum Inner {
    /// VNNI pair layout: `[n_pad / 16][k_pad / 2][16][2]` bf16 bits.
    #[cfg(target_arch = "x86_64")]
    Amx {
        k_pad: usize,
        n_pad: usize,
        data: Vec<u16>,
    },
    /// `[n, k]` f32 holding bf16-rounded values.
    Widened(Tensor),
}

impl Bf16Weight {
    /// Pack `w` (`[n, k]`, any float dtype, CPU) for the process's backend.
    pub fn pack(w: &Tensor) -> Result<Self> {
        Self::pack_for(w, Bf16Backend::detect())
    }

    /// Pack for a given backend (tests run both; [`Bf16Backend::Amx`] falls back to
    /// [`Bf16Backend::WidenF32`] where AMX is unavailable).
    pub fn pack_for(w: &Tensor, backend: Bf16Backend) -> Result<Self> {
        let (n, k) = w.dims2()?;
        let w16 = w.to_dtype(DType::BF16)?;
        #[cfg(target_arch = "x86_64")]
        if backend == Bf16Backend::Amx && amx::available() {
            let bits: Vec<u16> = w16
                .flatten_all()?
                .to_vec1::<half::bf16>()?
                .into_iter()
                .map(|v| v.to_bits())
                .collect();
            let (k_pad, n_pad) = (round_up(k, K_ALIGN), round_up(n, N_ALIGN));
            let data = pack_vnni(&bits, n, k, n_pad, k_pad);
            return Ok(Self {
                n,
                k,
                inner: Arc::new(Inner::Amx { k_pad, n_pad, data }),
            });
        }
        let _ = backend;
        Ok(Self {
            n,
            k,
            inner: Arc::new(Inner::Widened(w16.to_dtype(DType::F32)?)),
        })
    }

    /// Which kernel runs this weight's products (AMX tiles or the widened-f32 fallback).
    pub fn backend(&self) -> Bf16Backend {
        match &*self.inner {
            #[cfg(target_arch = "x86_64")]
            Inner::Amx { .. } => Bf16Backend::Amx,
            Inner::Widened(_) => Bf16Backend::WidenF32,
        }
    }

    /// Output features.
    pub fn out_dim(&self) -> usize {
        self.n
    }

    /// Input features.
    pub fn in_dim(&self) -> usize {
        self.k
    }

    /// The weight as an f32 `[n, k]` tensor (its bf16 values, widened).
    pub fn to_f32(&self) -> Result<Tensor> {
        match &*self.inner {
            #[cfg(target_arch = "x86_64")]
            Inner::Amx { k_pad, data, .. } => {
                let mut w = vec![0f32; self.n * self.k];
                for nn in 0..self.n {
                    for kk in 0..self.k {
                        let bits = data[vnni_index(nn, kk, *k_pad)];
                        w[nn * self.k + kk] = half::bf16::from_bits(bits).to_f32();
                    }
                }
                Tensor::from_vec(w, (self.n, self.k), &candle_core::Device::Cpu)
            }
            Inner::Widened(t) => Ok(t.clone()),
        }
    }

    /// `x W^T` for `x` of `[m, k]` (f32, CPU): `[m, n]` f32.
    pub fn matmul_t(&self, x: &Tensor) -> Result<Tensor> {
        let (_, k) = x.dims2()?;
        if k != self.k {
            candle_core::bail!(
                "bf16 matmul: input has {k} features, weight expects {}",
                self.k
            );
        }
        let x = x.to_dtype(DType::F32)?;
        match &*self.inner {
            #[cfg(target_arch = "x86_64")]
            Inner::Amx { .. } => x.contiguous()?.apply_op1_no_bwd(&AmxMatmul(self)),
            Inner::Widened(w) => x
                .to_dtype(DType::BF16)?
                .to_dtype(DType::F32)?
                .matmul(&w.t()?),
        }
    }
}

/// Where element `(n, k)` of the weight lives in the VNNI pair layout.
#[inline(always)]
fn vnni_index(n: usize, k: usize, k_pad: usize) -> usize {
    (n / 16) * (k_pad * 16) + (k / 2) * 32 + (n % 16) * 2 + (k % 2)
}

/// `[n, k]` row-major bf16 bits into `[n_pad / 16][k_pad / 2][16][2]`, zeros in the padding.
fn pack_vnni(w: &[u16], n: usize, k: usize, n_pad: usize, k_pad: usize) -> Vec<u16> {
    let mut out = vec![0u16; n_pad * k_pad];
    for nn in 0..n {
        for kk in 0..k {
            out[vnni_index(nn, kk, k_pad)] = w[nn * k + kk];
        }
    }
    out
}

#[cfg(target_arch = "x86_64")]
struct AmxMatmul<'a>(&'a Bf16Weight);

#[cfg(target_arch = "x86_64")]
impl CustomOp1 for AmxMatmul<'_> {
    fn name(&self) -> &'static str {
        "imle-bf16-amx-matmul"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(data) = s else {
            candle_core::bail!("bf16 matmul: f32 input expected");
        };
        let Some((lo, hi)) = l.contiguous_offsets() else {
            candle_core::bail!("bf16 matmul: input must be contiguous");
        };
        let w = self.0;
        let x = &data[lo..hi];
        let m = l.dims()[0];
        let Inner::Amx { k_pad, n_pad, data } = &*w.inner else {
            candle_core::bail!("bf16 matmul: weight is not packed for AMX");
        };
        let y = amx_gemm(x, m, w.k, w.n, data, *k_pad, *n_pad);
        Ok((CpuStorage::F32(y), Shape::from((m, w.n))))
    }
}

/// Rows of A per cache block: the block's bf16 copy stays within ~1 MiB of the 2 MiB L2 while
/// every packed B panel of the task streams past it.
#[cfg(target_arch = "x86_64")]
fn rows_per_block(k_pad: usize) -> usize {
    let rows = (1usize << 20) / (2 * k_pad.max(1));
    (rows / 32).max(1) * 32
}

/// A raw output pointer shared by tasks that write disjoint column blocks.
#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: tasks write disjoint 32-column blocks of the buffer, which outlives the parallel loop.
#[cfg(target_arch = "x86_64")]
unsafe impl Send for OutPtr {}
// SAFETY: as above.
#[cfg(target_arch = "x86_64")]
unsafe impl Sync for OutPtr {}

#[cfg(target_arch = "x86_64")]
fn amx_gemm(
    x: &[f32],
    m: usize,
    k: usize,
    n: usize,
    b: &[u16],
    k_pad: usize,
    n_pad: usize,
) -> Vec<f32> {
    if m == 0 || n == 0 {
        return vec![0f32; m * n];
    }
    let m_pad = round_up(m, amx::TILE);
    // A in bf16, rows padded to k_pad, whole 16-row tiles (padding rows and columns are zero).
    let mut a = vec![0u16; m_pad * k_pad];
    a.par_chunks_mut(k_pad.max(1))
        .zip(x.par_chunks(k.max(1)))
        .with_min_len(64)
        .for_each(|(dst, src)| {
            for (d, &v) in dst.iter_mut().zip(src) {
                *d = f32_to_bf16_bits(v);
            }
        });
    let mut c = vec![0f32; m_pad * n_pad];
    let kchunks = k_pad / amx::K_CHUNK;
    let lda = k_pad * 2;
    let ldc = n_pad * 4;
    let nblocks = n_pad / N_ALIGN;
    let tasks = (rayon::current_num_threads() * 4).clamp(1, nblocks);
    let per_task = nblocks.div_ceil(tasks);
    let mc = rows_per_block(k_pad);
    let out = OutPtr(c.as_mut_ptr());
    let (a, b) = (&a[..], b);
    (0..nblocks.div_ceil(per_task))
        .into_par_iter()
        .for_each(|t| {
            // Binds the whole `Send` wrapper inside the closure: a closure (edition 2021) would
            // otherwise capture only its raw-pointer field, which is not `Send`.
            #[allow(clippy::redundant_locals)]
            let out = out;
            let Some(tiles) = amx::Tiles::configure() else {
                return; // unreachable: the weight was packed for AMX only where it is available
            };
            let nbs = t * per_task..((t + 1) * per_task).min(nblocks);
            for m0 in (0..m_pad).step_by(mc) {
                let m1 = (m0 + mc).min(m_pad);
                for nb in nbs.clone() {
                    let b0 = &b[nb * 2 * k_pad * 16..];
                    let b1 = &b[(nb * 2 + 1) * k_pad * 16..];
                    let mut r = m0;
                    while r < m1 {
                        let a_ptr = a[r * k_pad..].as_ptr();
                        // SAFETY: `c` has m_pad x n_pad f32; row r + 32 <= m_pad (or r + 16 for the
                        // tail) and columns nb*32..nb*32+32 <= n_pad, written only by this task.
                        let c_ptr = unsafe { out.0.add(r * n_pad + nb * N_ALIGN) };
                        if m1 - r >= 32 {
                            // SAFETY: A has rows r..r+32 of k_pad bf16; b0/b1 hold kchunks tiles
                            // each (k_pad / 2 pair rows of one 16-column block); C as above.
                            unsafe {
                                tiles.kernel_2x2(
                                    a_ptr,
                                    lda,
                                    b0.as_ptr(),
                                    b1.as_ptr(),
                                    kchunks,
                                    c_ptr,
                                    ldc,
                                )
                            };
                            r += 32;
                        } else {
                            // SAFETY: as above with rows r..r+16 (m_pad is a multiple of 16).
                            unsafe {
                                tiles.kernel_1x2(
                                    a_ptr,
                                    lda,
                                    b0.as_ptr(),
                                    b1.as_ptr(),
                                    kchunks,
                                    c_ptr,
                                    ldc,
                                )
                            };
                            r += 16;
                        }
                    }
                }
            }
            drop(tiles);
        });
    if m_pad == m && n_pad == n {
        c.truncate(m * n);
        return c;
    }
    let mut y = Vec::with_capacity(m * n);
    for row in c.chunks(n_pad).take(m) {
        y.extend_from_slice(&row[..n]);
    }
    y
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// Deterministic values in [-2, 2) (a small LCG: no RNG crate state to seed).
    fn values(n: usize, seed: u64) -> Vec<f32> {
        let mut s = seed
            .wrapping_mul(6364136223846793005)
            .wrapping_add(1442695040888963407);
        (0..n)
            .map(|_| {
                s = s
                    .wrapping_mul(6364136223846793005)
                    .wrapping_add(1442695040888963407);
                ((s >> 40) as f32 / (1u64 << 24) as f32) * 4.0 - 2.0
            })
            .collect()
    }

    fn bf16_round(v: &[f32]) -> Vec<f64> {
        v.iter()
            .map(|&x| half::bf16::from_f32(x).to_f64())
            .collect()
    }

    /// Checks `x W^T` against an f64 reference on the bf16-rounded inputs. Every product of two
    /// bf16 values is exact in f32 (8 + 8 significant bits), so the only error is the f32
    /// accumulation of k terms: whatever the order, at most `(k - 1) u sum |x_i w_i|` to first
    /// order with u = 2^-24 (Higham, recursive summation). The bound used, `k u sum |x_i w_i|`,
    /// covers that; a wrong layout or a missed tile gives errors of order `|x_i w_i|` itself.
    fn check(m: usize, k: usize, n: usize, backend: Bf16Backend) {
        let xs = values(m * k, (m * 31 + k * 7 + n) as u64);
        let ws = values(n * k, (n * 13 + k) as u64 + 99);
        let dev = Device::Cpu;
        let x = Tensor::from_vec(xs.clone(), (m, k), &dev).unwrap();
        let w = Tensor::from_vec(ws.clone(), (n, k), &dev).unwrap();
        let pw = Bf16Weight::pack_for(&w, backend).unwrap();
        if backend == Bf16Backend::Amx && Bf16Backend::detect() == Bf16Backend::Amx {
            assert_eq!(
                pw.backend(),
                Bf16Backend::Amx,
                "AMX present, so the AMX kernel runs"
            );
        }
        let y = pw.matmul_t(&x).unwrap();
        assert_eq!(y.dims(), &[m, n]);
        let y = y.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let (xr, wr) = (bf16_round(&xs), bf16_round(&ws));
        let u = f64::powi(2.0, -24);
        let mut worst = 0f64;
        for i in 0..m {
            for j in 0..n {
                let (mut exact, mut mag) = (0f64, 0f64);
                for p in 0..k {
                    let t = xr[i * k + p] * wr[j * k + p];
                    exact += t;
                    mag += t.abs();
                }
                let bound = k as f64 * u * mag + 1e-30;
                let d = (y[i * n + j] as f64 - exact).abs();
                worst = worst.max(d / bound);
                assert!(
                    d <= bound,
                    "{backend:?} {m}x{k}x{n} at ({i}, {j}): {} vs {exact} (bound {bound})",
                    y[i * n + j]
                );
            }
        }
        eprintln!("{backend:?} {m}x{k}x{n}: worst error / bound = {worst:.3}");
    }

    const SHAPES: &[(usize, usize, usize)] = &[
        (1, 1, 1),
        (1, 33, 17),
        (1, 64, 32),
        (3, 7, 5),
        (15, 128, 512),
        (17, 31, 45),
        (33, 65, 50),
        (48, 96, 64),
        (50, 1, 3),
        (64, 64, 64),
        (100, 200, 70),
        // K large enough for several row blocks of A (rows_per_block(8224) = 32).
        (100, 8200, 40),
    ];

    #[test]
    fn amx_matches_reference_on_odd_shapes() {
        if Bf16Backend::detect() != Bf16Backend::Amx {
            eprintln!("no AMX on this machine: the AMX kernel is not exercised here");
        }
        for &(m, k, n) in SHAPES {
            check(m, k, n, Bf16Backend::Amx);
        }
    }

    #[test]
    fn widened_fallback_matches_reference_on_odd_shapes() {
        for &(m, k, n) in SHAPES {
            check(m, k, n, Bf16Backend::WidenF32);
        }
    }

    #[test]
    fn empty_shapes() {
        let dev = Device::Cpu;
        for backend in [Bf16Backend::Amx, Bf16Backend::WidenF32] {
            let w = Tensor::zeros((5, 0), DType::F32, &dev).unwrap();
            let pw = Bf16Weight::pack_for(&w, backend).unwrap();
            let y = pw
                .matmul_t(&Tensor::zeros((3, 0), DType::F32, &dev).unwrap())
                .unwrap();
            assert_eq!(y.dims(), &[3, 5]);
            assert!(y
                .flatten_all()
                .unwrap()
                .to_vec1::<f32>()
                .unwrap()
                .iter()
                .all(|&v| v == 0.0));
            let w = Tensor::ones((5, 4), DType::F32, &dev).unwrap();
            let pw = Bf16Weight::pack_for(&w, backend).unwrap();
            let y = pw
                .matmul_t(&Tensor::zeros((0, 4), DType::F32, &dev).unwrap())
                .unwrap();
            assert_eq!(y.dims(), &[0, 5]);
            assert!(pw
                .matmul_t(&Tensor::zeros((2, 3), DType::F32, &dev).unwrap())
                .is_err());
        }
    }

    #[test]
    fn packed_weight_reads_back_its_bf16_values() {
        let dev = Device::Cpu;
        let ws = values(37 * 19, 5);
        let w = Tensor::from_vec(ws.clone(), (37, 19), &dev).unwrap();
        for backend in [Bf16Backend::Amx, Bf16Backend::WidenF32] {
            let back = Bf16Weight::pack_for(&w, backend).unwrap().to_f32().unwrap();
            let back = back.flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let want: Vec<f32> = bf16_round(&ws).into_iter().map(|v| v as f32).collect();
            assert_eq!(back, want, "{backend:?}");
        }
    }

    #[test]
    fn conversion_equals_half_round_to_nearest_even() {
        let specials = [
            0.0f32,
            -0.0,
            1.0,
            f32::MAX,
            f32::MIN,
            f32::MIN_POSITIVE,
            1e-40,
            f32::INFINITY,
            f32::NEG_INFINITY,
            f32::NAN,
            f32::from_bits(0x7f80_0001), // signalling NaN
            f32::from_bits(0x3f80_8000), // exactly halfway, even below: stays
            f32::from_bits(0x3f81_8000), // exactly halfway, odd below: rounds up
            f32::from_bits(0x7f7f_ffff),
        ];
        let mut s = 12345u64;
        let random = (0..200_000).map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            f32::from_bits((s >> 32) as u32)
        });
        for x in specials.into_iter().chain(random) {
            let ours = f32_to_bf16_bits(x);
            let theirs = half::bf16::from_f32(x).to_bits();
            if x.is_nan() {
                assert!(half::bf16::from_bits(ours).is_nan(), "{:#x}", x.to_bits());
            } else {
                assert_eq!(ours, theirs, "{:#x}", x.to_bits());
            }
        }
    }
}
