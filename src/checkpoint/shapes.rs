//! Model sizes read off the tensors, for formats whose config.json does not spell them out
//! (openpi's converters and LeRobot name only the Gemma variants, and fine-tunes or test models
//! may not match the names). Widths, depths, MLP sizes, the vocabulary, the action width, the
//! patch and image sizes all follow from shapes; attention head counts do not, so they come from
//! the declared variant when its widths match; otherwise Gemma's from one KV head per layer (every
//! pi0.5 variant has one) and SigLIP's from a known size preset with the same vision shapes.

use crate::model::config::{GemmaConfig, Pi05Config, SiglipConfig};
use crate::model::names;

use super::tensors::TensorTable;

/// How the sizes were decided, for the report.
#[derive(Clone, Debug, PartialEq)]
pub struct InferredSizes {
    /// The sizes decided.
    pub cfg: Pi05Config,
    /// e.g. "gemma_2b + gemma_300m (as config.json declares)" or "the `tiny` preset's".
    pub source: String,
    /// Set when config.json declares variants the tensors do not have.
    pub variant_mismatch: Option<String>,
}

fn dims(t: &TensorTable, name: &str) -> Result<Vec<usize>, String> {
    t.info(name)
        .map(|(s, _)| s)
        .ok_or_else(|| format!("missing tensor {name}"))
}

fn count_layers(t: &TensorTable, root: &str) -> usize {
    let mut n = 0;
    while t.contains(&format!("{root}.layers.{n}.self_attn.q_proj.weight")) {
        n += 1;
    }
    n
}

/// A Gemma stack's shape-derived sizes; heads assume one KV head (every pi0.5 variant has one),
/// checked against k_proj.
fn gemma_from(t: &TensorTable, root: &str) -> Result<GemmaConfig, String> {
    let depth = count_layers(t, root);
    if depth == 0 {
        return Err(format!("no layers under {root}"));
    }
    let l = format!("{root}.layers.0");
    let q = dims(t, &format!("{l}.self_attn.q_proj.weight"))?;
    let k = dims(t, &format!("{l}.self_attn.k_proj.weight"))?;
    let gate = dims(t, &format!("{l}.mlp.gate_proj.weight"))?;
    let (width, head_dim) = (q[1], k[0]);
    if head_dim == 0 || q[0] % head_dim != 0 {
        return Err(format!(
            "{root}: q_proj {q:?} is not a multiple of k_proj {k:?}"
        ));
    }
    Ok(GemmaConfig {
        width,
        depth,
        mlp_dim: gate[0],
        num_heads: q[0] / head_dim,
        num_kv_heads: 1,
        head_dim,
    })
}

/// openpi's `gemma.get_config` for the variants pi0.5 uses (LoRA variants have the same sizes).
pub fn gemma_variant(name: &str) -> Option<GemmaConfig> {
    let base = name.strip_suffix("_lora").unwrap_or(name);
    match base {
        "gemma_2b" => Some(Pi05Config::pi05(50).vlm),
        "gemma_300m" => Some(Pi05Config::pi05(50).expert),
        _ => None,
    }
}

/// Same stack, up to how the query width is split into heads (which shapes cannot tell).
fn same_shapes(a: &GemmaConfig, b: &GemmaConfig) -> bool {
    a.width == b.width
        && a.depth == b.depth
        && a.mlp_dim == b.mlp_dim
        && a.num_heads * a.head_dim == b.num_heads * b.head_dim
        && a.num_kv_heads * a.head_dim == b.num_kv_heads * b.head_dim
}

/// Sizes of the model in `t`, with `horizon` from the config (shapes cannot tell it) and the
/// declared Gemma variants if the config names them.
pub fn infer_sizes(
    t: &TensorTable,
    horizon: usize,
    declared: Option<(&str, &str)>,
) -> Result<InferredSizes, String> {
    let mut vlm = gemma_from(t, &format!("{}.language_model", names::PALIGEMMA))?;
    let mut expert = gemma_from(t, names::EXPERT)?;
    let embed = dims(t, names::EMBED).map_err(|_| {
        format!(
            "missing the token embedding ({} or {})",
            names::EMBED,
            names::LM_HEAD
        )
    })?;
    let vm = format!("{}.vision_tower.vision_model", names::PALIGEMMA);
    let patch = dims(t, &format!("{vm}.embeddings.patch_embedding.weight"))?;
    let pos = dims(t, &format!("{vm}.embeddings.position_embedding.weight"))?;
    let fc1 = dims(t, &format!("{vm}.encoder.layers.0.mlp.fc1.weight"))?;
    let mut vision_layers = 0;
    while t.contains(&format!(
        "{vm}.encoder.layers.{vision_layers}.mlp.fc1.weight"
    )) {
        vision_layers += 1;
    }
    let side = (pos[0] as f64).sqrt().round() as usize;
    if side * side != pos[0] {
        return Err(format!(
            "vision position embedding {pos:?} is not a square grid"
        ));
    }
    let action_in = dims(t, "action_in_proj.weight")?;
    let mut vision = SiglipConfig {
        hidden_size: patch[0],
        intermediate_size: fc1[0],
        num_hidden_layers: vision_layers,
        num_attention_heads: 0,
        patch_size: patch[2],
        image_size: side * patch[2],
        layer_norm_eps: 1e-6,
    };

    let full = Pi05Config::pi05(horizon);
    let mut variant_mismatch = None;
    let mut source = String::new();
    if let Some((v_name, e_name)) = declared {
        match (gemma_variant(v_name), gemma_variant(e_name)) {
            (Some(v), Some(e)) if same_shapes(&v, &vlm) && same_shapes(&e, &expert) => {
                vlm = v;
                expert = e;
                source = format!("{v_name} + {e_name}, as config.json declares");
            }
            _ => {
                variant_mismatch = Some(format!(
                    "config.json declares {v_name} + {e_name}, but the tensors hold a VLM of width \
                     {} x {} layers and an expert of width {} x {} layers; the tensors' sizes are used",
                    vlm.width, vlm.depth, expert.width, expert.depth
                ))
            }
        }
    }
    if vision.hidden_size == full.vision.hidden_size
        && vision.intermediate_size == full.vision.intermediate_size
    {
        vision.num_attention_heads = full.vision.num_attention_heads;
    }
    // The vision tower's head count is the one size shapes cannot tell: take it from a preset
    // with the same vision shapes.
    let presets = ["pi05", "small-droid", "tiny"];
    for p in presets {
        let c = Pi05Config::preset(p).expect("known preset");
        let vision_match = c.vision.hidden_size == vision.hidden_size
            && c.vision.intermediate_size == vision.intermediate_size
            && c.vision.num_hidden_layers == vision.num_hidden_layers;
        if vision.num_attention_heads == 0 && vision_match {
            vision.num_attention_heads = c.vision.num_attention_heads;
            if source.is_empty() {
                source = format!("read off the tensors; attention heads as the `{p}` preset's");
            }
        }
    }
    if vision.num_attention_heads == 0 {
        return Err(format!(
            "cannot tell the vision tower's attention heads from its tensors (width {}, {} layers); \
             write the sizes into config.json as `model` (see `imle-vla inspect` of a demo folder)",
            vision.hidden_size, vision.num_hidden_layers
        ));
    }
    if source.is_empty() {
        source = "read off the tensors (one KV head per layer)".into();
    }
    let cfg = Pi05Config {
        vlm,
        expert,
        vision,
        vocab_size: embed[0],
        action_dim: action_in[1],
        action_horizon: horizon,
        ..full
    };
    cfg.validate()?;
    Ok(InferredSizes {
        cfg,
        source,
        variant_mismatch,
    })
}
