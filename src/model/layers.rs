//! Small building blocks shared by SigLIP, the VLM and the action expert.
//!
//! Everything here is plain candle ops, so the same code runs inference and (with `Var`s behind
//! the weights) training with autograd.

use candle_core::{DType, Module, Result, Tensor, D};
use candle_nn::VarBuilder;

use super::cpu::bf16_gemm::Bf16Weight;
use super::dtype::DenseDtype;

/// A dense layer `y = x W^T + b` that folds all leading dimensions into one matrix product.
///
/// candle-nn's `Linear` broadcasts the weight over the batch, which turns one large product into
/// B small ones; a single `[B*T, in] x [in, out]` product is markedly faster on CPU. Its weight
/// is held as the [`DenseDtype`] it was built with asks: a tensor of the model's dtype, or packed
/// in bf16 for [`Bf16Weight::matmul_t`] (f32 in and out, the bias added in f32).
#[derive(Clone, Debug)]
pub struct Linear {
    weight: Weight,
    bias: Option<Tensor>,
}

#[derive(Clone, Debug)]
enum Weight {
    Tensor(Tensor),
    Bf16(Bf16Weight),
}

impl Linear {
    /// A layer whose product runs in the dtype of `vb` (what training and the f32 path use).
    pub fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        Self::new_as(in_dim, out_dim, bias, DenseDtype::F32, vb)
    }

    /// A layer whose product runs as `dense` says ([`DenseDtype::Bf16`] needs the CPU and
    /// weights that are not training variables).
    pub fn new_as(
        in_dim: usize,
        out_dim: usize,
        bias: bool,
        dense: DenseDtype,
        vb: VarBuilder,
    ) -> Result<Self> {
        let weight = vb.get((out_dim, in_dim), "weight")?;
        let bias = if bias {
            Some(vb.get(out_dim, "bias")?)
        } else {
            None
        };
        Self::from_parts_as(weight, bias, dense)
    }

    /// A layer over an `[out, in]` weight already at hand, product in the weight's dtype.
    pub fn from_parts(weight: Tensor, bias: Option<Tensor>) -> Self {
        Self {
            weight: Weight::Tensor(weight),
            bias,
        }
    }

    /// As [`Linear::from_parts`], the product running as `dense` says.
    pub fn from_parts_as(weight: Tensor, bias: Option<Tensor>, dense: DenseDtype) -> Result<Self> {
        let weight = match dense {
            DenseDtype::F32 => Weight::Tensor(weight),
            DenseDtype::Bf16 => {
                if !weight.device().is_cpu() {
                    candle_core::bail!(
                        "bf16 dense layers run on the CPU only (on a GPU the whole model takes \
                         the tensor dtype instead)"
                    );
                }
                if weight.is_variable() {
                    candle_core::bail!(
                        "bf16 dense layers have no backward pass: build trainable layers in f32"
                    );
                }
                Weight::Bf16(Bf16Weight::pack(&weight)?)
            }
        };
        let bias = match (&weight, bias) {
            (Weight::Bf16(_), Some(b)) => Some(b.to_dtype(DType::F32)?),
            (_, b) => b,
        };
        Ok(Self { weight, bias })
    }

    /// The `[out, in]` weight as the product sees it (bf16 values widened to f32 when packed).
    pub fn weight(&self) -> Result<Tensor> {
        match &self.weight {
            Weight::Tensor(w) => Ok(w.clone()),
            Weight::Bf16(w) => w.to_f32(),
        }
    }

    /// How this layer's product runs.
    pub fn dense_dtype(&self) -> DenseDtype {
        match &self.weight {
            Weight::Tensor(_) => DenseDtype::F32,
            Weight::Bf16(_) => DenseDtype::Bf16,
        }
    }

    /// Output features.
    pub fn out_dim(&self) -> usize {
        match &self.weight {
            Weight::Tensor(w) => w.dim(0).unwrap_or(0),
            Weight::Bf16(w) => w.out_dim(),
        }
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let dims = x.dims().to_vec();
        let Some(&in_dim) = dims.last() else {
            candle_core::bail!("linear layer needs an input with at least one dimension");
        };
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let x2 = x.reshape((rows, in_dim))?;
        let mut y = match &self.weight {
            Weight::Tensor(w) => x2.matmul(&w.t()?)?,
            Weight::Bf16(w) => w.matmul_t(&x2)?,
        };
        if let Some(b) = &self.bias {
            y = y.broadcast_add(b)?;
        }
        let mut out_dims = dims;
        *out_dims.last_mut().unwrap() = self.out_dim();
        y.reshape(out_dims)
    }
}

pub use super::cpu::kernels::rms_normalize;

/// Gemma's RMSNorm with its learned weight: `normalize(x) * (1 + w)`.
#[derive(Clone, Debug)]
pub struct RmsNorm {
    /// `1 + w`, precomputed at load: the same f32 sum the reference forms on every call.
    scale: Tensor,
    /// The weight itself when it is a training variable: its value changes after load, so
    /// `1 + w` is then formed on every call instead.
    var: Option<Tensor>,
    eps: f64,
}

impl RmsNorm {
    /// Gemma's RMSNorm over `dim` features, its `weight` read from `vb` (applied as `1 + w`).
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        let w = vb.get(dim, "weight")?;
        let scale = (w.to_dtype(DType::F32)? + 1.0)?.to_dtype(w.dtype())?;
        let var = w.is_variable().then(|| w.clone());
        Ok(Self { scale, var, eps })
    }
}

impl Module for RmsNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let n = rms_normalize(x, self.eps)?;
        match &self.var {
            Some(w) => n.broadcast_mul(&(w + 1.0)?),
            None => n.broadcast_mul(&self.scale),
        }
    }
}

/// The per-call modulation of an adaptive RMSNorm: `y = normalize(x) * (1 + scale) + shift`,
/// with `gate` used by the residual that follows. Shapes broadcast against `[rows, T, width]`.
#[derive(Clone, Debug)]
pub struct Modulation {
    /// `1 + scale`, multiplied into the normalised input.
    pub one_plus_scale: Tensor,
    /// Added after the scale.
    pub shift: Tensor,
    /// Multiplies the sub-layer's output in the residual that follows.
    pub gate: Tensor,
}

impl Modulation {
    /// `normalize(x) * (1 + scale) + shift`.
    pub fn apply(&self, x: &Tensor, eps: f64) -> Result<Tensor> {
        rms_normalize(x, eps)?
            .broadcast_mul(&self.one_plus_scale)?
            .broadcast_add(&self.shift)
    }

    /// Gated residual `x + y * gate`.
    pub fn residual(&self, x: &Tensor, y: &Tensor) -> Result<Tensor> {
        x + y.broadcast_mul(&self.gate)?
    }
}

/// The adaptive RMSNorm of the pi0.5 action expert: a dense layer from the time condition to
/// `(scale, shift, gate)`. It has no weight of its own.
#[derive(Clone, Debug)]
pub struct AdaRmsNorm {
    dense: Linear,
    width: usize,
}

impl AdaRmsNorm {
    /// adaRMS over `width` features conditioned on a `cond_dim` time embedding (`vb.pp("dense")`).
    pub fn new(width: usize, cond_dim: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            dense: Linear::new(cond_dim, 3 * width, true, vb.pp("dense"))?,
            width,
        })
    }

    /// `cond` is `[rows, cond_dim]`; the result broadcasts as `[rows, 1, width]`.
    pub fn modulation(&self, cond: &Tensor) -> Result<Modulation> {
        let m = self.dense.forward(cond)?.unsqueeze(1)?;
        let w = self.width;
        Ok(Modulation {
            one_plus_scale: (m.narrow(D::Minus1, 0, w)? + 1.0)?,
            shift: m.narrow(D::Minus1, w, w)?,
            gate: m.narrow(D::Minus1, 2 * w, w)?,
        })
    }
}

/// Gemma's gated MLP: `down(gelu_tanh(gate(x)) * up(x))`.
#[derive(Clone, Debug)]
pub struct GatedMlp {
    gate: Linear,
    up: Linear,
    down: Linear,
}

impl GatedMlp {
    /// The three products run as `dense` says.
    pub fn new(width: usize, hidden: usize, dense: DenseDtype, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            gate: Linear::new_as(width, hidden, false, dense, vb.pp("gate_proj"))?,
            up: Linear::new_as(width, hidden, false, dense, vb.pp("up_proj"))?,
            down: Linear::new_as(hidden, width, false, dense, vb.pp("down_proj"))?,
        })
    }
}

impl Module for GatedMlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // `gelu_pytorch_tanh(gate) * up` in one pass.
        let h = super::cpu::kernels::gelu_mul(&self.gate.forward(x)?, &self.up.forward(x)?)?;
        self.down.forward(&h)
    }
}

/// `silu`, named as the papers name it.
pub fn swish(x: &Tensor) -> Result<Tensor> {
    candle_nn::ops::silu(x)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::test_support::max_abs;
    use candle_core::{Device, Var};

    fn bf16_round(t: &Tensor) -> Tensor {
        t.to_dtype(DType::BF16)
            .unwrap()
            .to_dtype(DType::F32)
            .unwrap()
    }

    /// A bf16 layer computes what an f32 layer computes on bf16-rounded input and weight (bias in
    /// f32), up to f32 summation order, and keeps the leading dimensions.
    #[test]
    fn bf16_layer_is_the_f32_product_of_the_rounded_operands() {
        let dev = Device::Cpu;
        let x = Tensor::randn(0f32, 1.0, (2, 5, 37), &dev).unwrap();
        let w = Tensor::randn(0f32, 1.0, (19, 37), &dev).unwrap();
        let b = Tensor::randn(0f32, 1.0, 19, &dev).unwrap();
        let bf = Linear::from_parts_as(w.clone(), Some(b.clone()), DenseDtype::Bf16).unwrap();
        assert_eq!(bf.dense_dtype(), DenseDtype::Bf16);
        assert_eq!(bf.out_dim(), 19);
        let want = Linear::from_parts(bf16_round(&w), Some(b))
            .forward(&bf16_round(&x))
            .unwrap();
        let got = bf.forward(&x).unwrap();
        assert_eq!(got.dims(), &[2, 5, 19]);
        let d = max_abs(&got, &want);
        // 37 products of bf16 values summed in f32: a few ulps of values of order 10.
        assert!(d < 1e-4, "{d}");
        // And it is not the unrounded product: the rounding happens.
        let no_bias = Linear::from_parts_as(w.clone(), None, DenseDtype::Bf16).unwrap();
        let exact = Linear::from_parts(w, None).forward(&x).unwrap();
        let off = max_abs(&no_bias.forward(&x).unwrap(), &exact);
        assert!(off > 1e-3, "{off}");
        // The packed weight reads back as bf16 values.
        let back = bf.weight().unwrap();
        let rounded = bf16_round(&back);
        assert_eq!(
            back.to_vec2::<f32>().unwrap(),
            rounded.to_vec2::<f32>().unwrap()
        );
    }

    #[test]
    fn bf16_layer_refuses_trainable_weights() {
        let v = Var::randn(0f32, 1.0, (3, 4), &Device::Cpu).unwrap();
        let err = Linear::from_parts_as(v.as_tensor().clone(), None, DenseDtype::Bf16)
            .unwrap_err()
            .to_string();
        assert!(err.contains("no backward pass"), "{err}");
    }
}
