//! Which device and dtype a model is built in: `--dtype f32|bf16`, or the default for what the
//! machine supports. Chosen once at load and passed to the model's constructors.

use anyhow::{Context, Result};
use candle_core::{DType, Device};

use crate::model::cpu::bf16_gemm::Bf16Backend;
use crate::model::DenseDtype;

/// How a model computes.
#[derive(Clone, Debug)]
pub struct Precision {
    /// Where the model runs.
    pub device: Device,
    /// The dtype of the activations and of every tensor outside the dense layers' weights.
    pub dtype: DType,
    /// How the dense layers' products run.
    pub dense: DenseDtype,
    /// What was asked for (`--dtype`), or `None` for the default.
    pub requested: Option<DenseDtype>,
}

impl Precision {
    /// The device (CUDA in a CUDA build unless `force_cpu`) and the dtype `requested`, or the
    /// default: on the CPU bf16 where it has AMX tiles and f32 elsewhere
    /// ([`DenseDtype::cpu_default`]); on CUDA bf16 throughout, as before `--dtype` existed.
    pub fn choose(force_cpu: bool, requested: Option<DenseDtype>) -> Result<Self> {
        if !force_cpu && cfg!(feature = "cuda") {
            let device =
                Device::new_cuda(0).context("CUDA build, but no usable GPU (use --cpu)")?;
            // On the GPU every tensor takes the dtype (norms and softmax still accumulate in
            // f32 inside candle's kernels); the CPU's bf16 dense kernel is not used there.
            let dtype = match requested.unwrap_or(DenseDtype::Bf16) {
                DenseDtype::Bf16 => DType::BF16,
                DenseDtype::F32 => DType::F32,
            };
            return Ok(Self {
                device,
                dtype,
                dense: DenseDtype::F32,
                requested,
            });
        }
        Ok(Self::cpu(requested))
    }

    /// The CPU with the dtype `requested`, or the CPU default.
    pub fn cpu(requested: Option<DenseDtype>) -> Self {
        Self {
            device: Device::Cpu,
            dtype: DType::F32,
            dense: requested.unwrap_or_else(DenseDtype::cpu_default),
            requested,
        }
    }

    /// `f32` or `bf16`: the name `--dtype` gives this precision.
    pub fn name(&self) -> DenseDtype {
        if self.dense == DenseDtype::Bf16 || self.dtype == DType::BF16 {
            DenseDtype::Bf16
        } else {
            DenseDtype::F32
        }
    }

    /// One line for the start-up log and `inspect`: the dtype, how its products run, and why
    /// it was chosen.
    pub fn describe(&self) -> String {
        let how = match (self.device.is_cpu(), self.dense) {
            (false, _) => format!("{} on the GPU throughout", self.dtype.as_str()),
            (true, DenseDtype::F32) => "f32 throughout".to_string(),
            (true, DenseDtype::Bf16) => format!(
                "bf16 dense layers, f32 norms, softmax, attention and action projections; {}",
                Bf16Backend::detect().describe()
            ),
        };
        let why = match (self.requested, self.device.is_cpu()) {
            (Some(_), _) => "as --dtype asks".to_string(),
            (None, false) => "the CUDA default".to_string(),
            (None, true) => match Bf16Backend::detect() {
                Bf16Backend::Amx => "the default on this CPU: it has AMX bf16 tiles".to_string(),
                Bf16Backend::WidenF32 => {
                    "the default on this CPU: it has no AMX bf16 tiles (--dtype bf16 runs, \
                     without a speed-up)"
                        .to_string()
                }
            },
        };
        format!("{} ({how}; {why})", self.name())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn cpu_choice_keeps_f32_activations_and_names_the_request() {
        let p = Precision::cpu(Some(DenseDtype::Bf16));
        assert_eq!(
            (p.dtype, p.dense, p.name()),
            (DType::F32, DenseDtype::Bf16, DenseDtype::Bf16)
        );
        assert!(p.describe().starts_with("bf16 ("), "{}", p.describe());
        assert!(p.describe().contains("as --dtype asks"), "{}", p.describe());
        let p = Precision::cpu(Some(DenseDtype::F32));
        assert_eq!(p.name(), DenseDtype::F32);
        assert!(
            p.describe().starts_with("f32 (f32 throughout"),
            "{}",
            p.describe()
        );
        let p = Precision::cpu(None);
        assert_eq!(p.dense, DenseDtype::cpu_default());
        assert!(
            p.describe().contains("the default on this CPU"),
            "{}",
            p.describe()
        );
    }
}
