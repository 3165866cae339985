//! Sizes of the pi0.5 architecture and the presets we ship.

use serde::{Deserialize, Serialize};

/// One Gemma stack (the VLM or the action expert).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct GemmaConfig {
    /// Hidden width of the residual stream.
    pub width: usize,
    /// Decoder layers.
    pub depth: usize,
    /// Inner width of the gated MLP.
    pub mlp_dim: usize,
    /// Query heads.
    pub num_heads: usize,
    /// Key/value heads (grouped-query attention; 1 in pi0.5).
    pub num_kv_heads: usize,
    /// Width of one attention head.
    pub head_dim: usize,
}

/// The SigLIP vision tower.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SiglipConfig {
    /// Width of the token stream.
    pub hidden_size: usize,
    /// Inner width of the MLP.
    pub intermediate_size: usize,
    /// Encoder layers.
    pub num_hidden_layers: usize,
    /// Attention heads (`hidden_size / heads` each).
    pub num_attention_heads: usize,
    /// Side of one square patch, pixels (14).
    pub patch_size: usize,
    /// Side of the square input image, pixels (224).
    pub image_size: usize,
    /// LayerNorm epsilon (1e-6).
    #[serde(default = "default_ln_eps")]
    pub layer_norm_eps: f64,
}

fn default_ln_eps() -> f64 {
    1e-6
}
fn default_rms_eps() -> f64 {
    1e-6
}
fn default_rope_theta() -> f64 {
    10_000.0
}
fn default_min_period() -> f64 {
    4e-3
}
fn default_max_period() -> f64 {
    4.0
}

/// The whole two-expert model.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct Pi05Config {
    /// The PaliGemma language model (Gemma 2B in pi0.5).
    pub vlm: GemmaConfig,
    /// The action expert (Gemma 300M in pi0.5).
    pub expert: GemmaConfig,
    /// The SigLIP vision tower (So400m/14 in pi0.5).
    pub vision: SiglipConfig,
    /// Token vocabulary of the tokenizer and the embedding table.
    pub vocab_size: usize,
    /// Padded action width (32 for pi0.5).
    pub action_dim: usize,
    /// Action chunk length H.
    pub action_horizon: usize,
    /// Shortest period of the sinusoidal flow-time embedding.
    #[serde(default = "default_min_period")]
    pub min_period: f64,
    /// Longest period of the sinusoidal flow-time embedding.
    #[serde(default = "default_max_period")]
    pub max_period: f64,
    /// RMSNorm epsilon of both Gemma stacks.
    #[serde(default = "default_rms_eps")]
    pub rms_norm_eps: f64,
    /// RoPE base frequency.
    #[serde(default = "default_rope_theta")]
    pub rope_theta: f64,
}

impl SiglipConfig {
    /// Image tokens per camera (VALID patches, stride = patch).
    pub fn num_patches(&self) -> usize {
        let side = self.image_size / self.patch_size;
        side * side
    }
    /// Width of one attention head.
    pub fn head_dim(&self) -> usize {
        self.hidden_size / self.num_attention_heads
    }
}

impl Pi05Config {
    /// The published pi0.5: SigLIP So400m/14 at 224 px, Gemma 2B VLM, Gemma 300M action expert.
    pub fn pi05(action_horizon: usize) -> Self {
        Self {
            vlm: GemmaConfig {
                width: 2048,
                depth: 18,
                mlp_dim: 16_384,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            },
            expert: GemmaConfig {
                width: 1024,
                depth: 18,
                mlp_dim: 4096,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 256,
            },
            vision: SiglipConfig {
                hidden_size: 1152,
                intermediate_size: 4304,
                num_hidden_layers: 27,
                num_attention_heads: 16,
                patch_size: 14,
                image_size: 224,
                layer_norm_eps: 1e-6,
            },
            vocab_size: 257_152,
            action_dim: 32,
            action_horizon,
            min_period: 4e-3,
            max_period: 4.0,
            rms_norm_eps: 1e-6,
            rope_theta: 10_000.0,
        }
    }

    /// `small-droid` of `shared/reference/bench-configs.md` (benchmarks only).
    pub fn small_droid() -> Self {
        Self {
            vlm: GemmaConfig {
                width: 256,
                depth: 4,
                mlp_dim: 1024,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 32,
            },
            expert: GemmaConfig {
                width: 128,
                depth: 4,
                mlp_dim: 512,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 32,
            },
            vision: SiglipConfig {
                hidden_size: 128,
                intermediate_size: 512,
                num_hidden_layers: 4,
                num_attention_heads: 4,
                patch_size: 14,
                image_size: 224,
                layer_norm_eps: 1e-6,
            },
            vocab_size: 1024,
            action_dim: 32,
            action_horizon: 15,
            min_period: 4e-3,
            max_period: 4.0,
            rms_norm_eps: 1e-6,
            rope_theta: 10_000.0,
        }
    }

    /// The configuration of the `pi05-tiny` golden fixture.
    pub fn tiny() -> Self {
        Self {
            vlm: GemmaConfig {
                width: 64,
                depth: 2,
                mlp_dim: 128,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 16,
            },
            expert: GemmaConfig {
                width: 32,
                depth: 2,
                mlp_dim: 64,
                num_heads: 8,
                num_kv_heads: 1,
                head_dim: 16,
            },
            vision: SiglipConfig {
                hidden_size: 32,
                intermediate_size: 64,
                num_hidden_layers: 2,
                num_attention_heads: 2,
                patch_size: 14,
                image_size: 28,
                layer_norm_eps: 1e-6,
            },
            vocab_size: 1024,
            action_dim: 32,
            action_horizon: 50,
            min_period: 4e-3,
            max_period: 4.0,
            rms_norm_eps: 1e-6,
            rope_theta: 10_000.0,
        }
    }

    /// A preset by name (`pi05`, `pi05_droid`, `pi05_libero`, `small-droid`, `tiny`).
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "pi05" | "pi05_base" => Some(Self::pi05(50)),
            "pi05_droid" => Some(Self::pi05(15)),
            "pi05_libero" => Some(Self::pi05(10)),
            "small-droid" | "small_droid" => Some(Self::small_droid()),
            "tiny" => Some(Self::tiny()),
            _ => None,
        }
    }

    /// Joint attention needs both experts to agree on depth and attention geometry.
    pub fn validate(&self) -> Result<(), String> {
        let (a, b) = (&self.vlm, &self.expert);
        if a.depth != b.depth
            || a.num_heads != b.num_heads
            || a.num_kv_heads != b.num_kv_heads
            || a.head_dim != b.head_dim
        {
            return Err(format!(
                "VLM and action expert must share depth, heads, kv heads and head_dim for joint \
                 attention (VLM {}/{}/{}/{}, expert {}/{}/{}/{})",
                a.depth,
                a.num_heads,
                a.num_kv_heads,
                a.head_dim,
                b.depth,
                b.num_heads,
                b.num_kv_heads,
                b.head_dim
            ));
        }
        for (name, g) in [("vlm", a), ("expert", b)] {
            if g.num_kv_heads == 0 || g.num_heads % g.num_kv_heads != 0 {
                return Err(format!(
                    "{name}: num_heads must be a multiple of num_kv_heads"
                ));
            }
            if g.head_dim % 2 != 0 {
                return Err(format!("{name}: head_dim must be even (half-split RoPE)"));
            }
        }
        let v = &self.vision;
        if v.patch_size == 0 || !v.image_size.is_multiple_of(v.patch_size) {
            return Err("vision: image_size must be a multiple of patch_size".into());
        }
        if v.num_attention_heads == 0 || !v.hidden_size.is_multiple_of(v.num_attention_heads) {
            return Err("vision: hidden_size must be a multiple of num_attention_heads".into());
        }
        if !self.expert.width.is_multiple_of(2) {
            return Err("expert width must be even (sin/cos time embedding)".into());
        }
        if self.action_dim == 0 || self.action_horizon == 0 {
            return Err("action_dim and action_horizon must be positive".into());
        }
        Ok(())
    }
}
