//! The dtype of the dense layers' matrix products, chosen when a model is built and passed down
//! to every layer that takes it (no process-wide switch).

use std::fmt;

use serde::{Deserialize, Serialize};

use super::cpu::bf16_gemm::Bf16Backend;

/// How the big dense layers (SigLIP's and both Gemma stacks' projections and MLPs, and the
/// multimodal projector) hold their weights and run their products.
///
/// In [`DenseDtype::Bf16`] those weights are rounded to bf16 at load, each product rounds its
/// f32 input to bf16 and accumulates in f32 ([`super::cpu::bf16_gemm`]), and everything between
/// the products stays f32: norms and their adaRMS modulations, softmax and attention, the patch
/// and position embeddings, the time MLP, the action projections and so the head's output, as
/// LeRobot's bf16 mode keeps them in f32. The token embedding table is held in bf16 and its rows
/// widened to f32 when looked up.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum DenseDtype {
    /// Every product in the model's tensor dtype (f32 on the CPU).
    #[default]
    F32,
    /// bf16 weights and product inputs, f32 accumulation and output (CPU only).
    Bf16,
}

impl DenseDtype {
    /// The CPU default: bf16 where the CPU has AMX tiles (where bf16 is faster and halves the
    /// weights' memory), else f32 (the fallback kernel would only add rounding).
    pub fn cpu_default() -> Self {
        match Bf16Backend::detect() {
            Bf16Backend::Amx => DenseDtype::Bf16,
            Bf16Backend::WidenF32 => DenseDtype::F32,
        }
    }

    /// `f32` or `bf16`, as the flag spells it.
    pub fn as_str(self) -> &'static str {
        match self {
            DenseDtype::F32 => "f32",
            DenseDtype::Bf16 => "bf16",
        }
    }
}

impl fmt::Display for DenseDtype {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.as_str())
    }
}

impl std::str::FromStr for DenseDtype {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, String> {
        match s.trim().to_ascii_lowercase().as_str() {
            "f32" | "float32" => Ok(DenseDtype::F32),
            "bf16" | "bfloat16" => Ok(DenseDtype::Bf16),
            other => Err(format!("unknown dtype `{other}` (expected f32 or bf16)")),
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_and_prints_both_spellings() {
        for (s, d) in [
            ("f32", DenseDtype::F32),
            ("float32", DenseDtype::F32),
            ("BF16", DenseDtype::Bf16),
            ("bfloat16", DenseDtype::Bf16),
        ] {
            assert_eq!(s.parse::<DenseDtype>().unwrap(), d);
        }
        assert_eq!(DenseDtype::Bf16.to_string(), "bf16");
        assert!("f16"
            .parse::<DenseDtype>()
            .unwrap_err()
            .contains("f32 or bf16"));
    }
}
