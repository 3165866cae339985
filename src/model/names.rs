//! pi0.5's tensor names and their expected shapes (facts of the architecture, no I/O).
//!
//! openpi's converted PyTorch checkpoint and LeRobot's use the same names; LeRobot puts `model.`
//! in front of each. The token embedding is tied: a file may hold it as
//! `...language_model.embed_tokens.weight` or only as `...paligemma.lm_head.weight`. Reading
//! files is `crate::checkpoint`'s job.

use super::config::Pi05Config;

/// Prefix of the PaliGemma VLM's tensors (vision tower, projector, language model).
pub const PALIGEMMA: &str = "paligemma_with_expert.paligemma.model";
/// Prefix of the action expert's Gemma tensors.
pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";
/// The token embedding (tied with `LM_HEAD`; either may be the one stored).
pub const EMBED: &str = "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
/// The VLM's output projection, which holds the tied token embedding in some files.
pub const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
/// The expert's unused output projection (present in some files, never read).
pub const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";
/// What LeRobot puts in front of every name.
pub const LEROBOT_PREFIX: &str = "model.";

/// Which part of the model a tensor belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Part {
    /// SigLIP, projector, embedding, VLM: the frozen backbone.
    Backbone,
    /// Action expert, action projections, time MLP: what a head file holds.
    Head,
}

/// Every tensor pi0.5 needs for `cfg`, with its shape, in a stable order.
pub fn expected_tensors(cfg: &Pi05Config) -> Vec<(String, Vec<usize>, Part)> {
    let mut out = Vec::new();
    let mut add = |n: String, s: &[usize], p: Part| out.push((n, s.to_vec(), p));
    let v = &cfg.vision;
    let vm = format!("{}.vision_tower.vision_model", PALIGEMMA);
    let (vh, vp) = (v.hidden_size, v.patch_size);
    add(
        format!("{vm}.embeddings.patch_embedding.weight"),
        &[vh, 3, vp, vp],
        Part::Backbone,
    );
    add(
        format!("{vm}.embeddings.patch_embedding.bias"),
        &[vh],
        Part::Backbone,
    );
    add(
        format!("{vm}.embeddings.position_embedding.weight"),
        &[v.num_patches(), vh],
        Part::Backbone,
    );
    for i in 0..v.num_hidden_layers {
        let l = format!("{vm}.encoder.layers.{i}");
        for n in ["layer_norm1", "layer_norm2"] {
            add(format!("{l}.{n}.weight"), &[vh], Part::Backbone);
            add(format!("{l}.{n}.bias"), &[vh], Part::Backbone);
        }
        for n in ["q_proj", "k_proj", "v_proj", "out_proj"] {
            add(
                format!("{l}.self_attn.{n}.weight"),
                &[vh, vh],
                Part::Backbone,
            );
            add(format!("{l}.self_attn.{n}.bias"), &[vh], Part::Backbone);
        }
        add(
            format!("{l}.mlp.fc1.weight"),
            &[v.intermediate_size, vh],
            Part::Backbone,
        );
        add(
            format!("{l}.mlp.fc1.bias"),
            &[v.intermediate_size],
            Part::Backbone,
        );
        add(
            format!("{l}.mlp.fc2.weight"),
            &[vh, v.intermediate_size],
            Part::Backbone,
        );
        add(format!("{l}.mlp.fc2.bias"), &[vh], Part::Backbone);
    }
    add(format!("{vm}.post_layernorm.weight"), &[vh], Part::Backbone);
    add(format!("{vm}.post_layernorm.bias"), &[vh], Part::Backbone);
    let pj = format!("{}.multi_modal_projector.linear", PALIGEMMA);
    add(format!("{pj}.weight"), &[cfg.vlm.width, vh], Part::Backbone);
    add(format!("{pj}.bias"), &[cfg.vlm.width], Part::Backbone);
    add(
        EMBED.to_string(),
        &[cfg.vocab_size, cfg.vlm.width],
        Part::Backbone,
    );

    let gemma =
        |root: &str, g: &super::config::GemmaConfig, ada: bool, part: Part, out: &mut Vec<_>| {
            let (w, hd) = (g.width, g.head_dim);
            for i in 0..g.depth {
                let l = format!("{root}.layers.{i}");
                let a = format!("{l}.self_attn");
                out.push((
                    format!("{a}.q_proj.weight"),
                    vec![g.num_heads * hd, w],
                    part,
                ));
                out.push((
                    format!("{a}.k_proj.weight"),
                    vec![g.num_kv_heads * hd, w],
                    part,
                ));
                out.push((
                    format!("{a}.v_proj.weight"),
                    vec![g.num_kv_heads * hd, w],
                    part,
                ));
                out.push((
                    format!("{a}.o_proj.weight"),
                    vec![w, g.num_heads * hd],
                    part,
                ));
                out.push((
                    format!("{l}.mlp.gate_proj.weight"),
                    vec![g.mlp_dim, w],
                    part,
                ));
                out.push((format!("{l}.mlp.up_proj.weight"), vec![g.mlp_dim, w], part));
                out.push((
                    format!("{l}.mlp.down_proj.weight"),
                    vec![w, g.mlp_dim],
                    part,
                ));
                for n in ["input_layernorm", "post_attention_layernorm"] {
                    if ada {
                        out.push((format!("{l}.{n}.dense.weight"), vec![3 * w, w], part));
                        out.push((format!("{l}.{n}.dense.bias"), vec![3 * w], part));
                    } else {
                        out.push((format!("{l}.{n}.weight"), vec![w], part));
                    }
                }
            }
            if ada {
                out.push((format!("{root}.norm.dense.weight"), vec![3 * w, w], part));
                out.push((format!("{root}.norm.dense.bias"), vec![3 * w], part));
            } else {
                out.push((format!("{root}.norm.weight"), vec![w], part));
            }
        };
    gemma(
        &format!("{}.language_model", PALIGEMMA),
        &cfg.vlm,
        false,
        Part::Backbone,
        &mut out,
    );
    gemma(EXPERT, &cfg.expert, true, Part::Head, &mut out);
    let (we, d) = (cfg.expert.width, cfg.action_dim);
    for (n, s) in [
        ("action_in_proj.weight", vec![we, d]),
        ("action_in_proj.bias", vec![we]),
        ("action_out_proj.weight", vec![d, we]),
        ("action_out_proj.bias", vec![d]),
        ("time_mlp_in.weight", vec![we, we]),
        ("time_mlp_in.bias", vec![we]),
        ("time_mlp_out.weight", vec![we, we]),
        ("time_mlp_out.bias", vec![we]),
    ] {
        out.push((n.to_string(), s, Part::Head));
    }
    out
}
