//! Checkpoint tensor names and their expected shapes, and opening a safetensors checkpoint as a
//! `VarBuilder` after checking every tensor up front.
//!
//! openpi's converted PyTorch checkpoint and LeRobot's use the same names; LeRobot puts `model.`
//! in front of each. The token embedding is tied: a file may hold it as
//! `...language_model.embed_tokens.weight` or only as `...paligemma.lm_head.weight`.

use std::collections::{BTreeMap, HashSet};
use std::path::{Path, PathBuf};

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device};
use candle_nn::VarBuilder;

use super::config::Pi05Config;

pub mod names {
    pub const PALIGEMMA: &str = "paligemma_with_expert.paligemma.model";
    pub const EXPERT: &str = "paligemma_with_expert.gemma_expert.model";
    pub const EMBED: &str =
        "paligemma_with_expert.paligemma.model.language_model.embed_tokens.weight";
    pub const LM_HEAD: &str = "paligemma_with_expert.paligemma.lm_head.weight";
    pub const EXPERT_LM_HEAD: &str = "paligemma_with_expert.gemma_expert.lm_head.weight";
    pub const LEROBOT_PREFIX: &str = "model.";
}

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
    let vm = format!("{}.vision_tower.vision_model", names::PALIGEMMA);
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
    let pj = format!("{}.multi_modal_projector.linear", names::PALIGEMMA);
    add(format!("{pj}.weight"), &[cfg.vlm.width, vh], Part::Backbone);
    add(format!("{pj}.bias"), &[cfg.vlm.width], Part::Backbone);
    add(
        names::EMBED.to_string(),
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
        &format!("{}.language_model", names::PALIGEMMA),
        &cfg.vlm,
        false,
        Part::Backbone,
        &mut out,
    );
    gemma(names::EXPERT, &cfg.expert, true, Part::Head, &mut out);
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

/// Why a checkpoint was refused. Every message names the tensor and the file.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    #[error("cannot open checkpoint {path}: {source}")]
    Open {
        path: PathBuf,
        source: candle_core::Error,
    },
    #[error("checkpoint {path} does not match config.json:\n{problems}")]
    Mismatch { path: PathBuf, problems: String },
    #[error("checkpoint {path}: {message}")]
    Other { path: PathBuf, message: String },
}

/// A memory-mapped checkpoint whose tensors were all checked against the config.
pub struct Checkpoint {
    path: PathBuf,
    tensors: std::sync::Arc<MmapedSafetensors>,
    /// Key prefix in the file (`""` for openpi, `"model."` for LeRobot).
    prefix: String,
    /// The file's name of the token embedding (it may be stored as the tied lm_head).
    embed_key: Option<String>,
    /// Tensors in the file that pi0.5 does not use (unused lm_heads and similar).
    pub ignored: Vec<String>,
}

impl Checkpoint {
    /// Open `path` and check it holds exactly the tensors of `part` (or all, with `None`).
    pub fn open(
        path: &Path,
        cfg: &Pi05Config,
        part: Option<Part>,
    ) -> Result<Self, CheckpointError> {
        // SAFETY: the file is mapped read-only; the server never writes checkpoints while serving.
        let tensors =
            unsafe { MmapedSafetensors::new(path) }.map_err(|source| CheckpointError::Open {
                path: path.to_path_buf(),
                source,
            })?;
        let found: BTreeMap<String, (Vec<usize>, safetensors::Dtype)> = tensors
            .tensors()
            .into_iter()
            .map(|(n, v)| (n, (v.shape().to_vec(), v.dtype())))
            .collect();
        let prefix =
            if !found.is_empty() && found.keys().all(|k| k.starts_with(names::LEROBOT_PREFIX)) {
                names::LEROBOT_PREFIX.to_string()
            } else {
                String::new()
            };
        let strip = |k: &str| k.strip_prefix(prefix.as_str()).unwrap_or(k).to_string();
        let found: BTreeMap<String, (Vec<usize>, safetensors::Dtype)> =
            found.into_iter().map(|(k, v)| (strip(&k), v)).collect();

        let expected: Vec<_> = expected_tensors(cfg)
            .into_iter()
            .filter(|(_, _, p)| part.is_none_or(|want| want == *p))
            .collect();
        let mut problems = Vec::new();
        let mut embed_key = None;
        for (name, shape, _) in &expected {
            let mut key = name.clone();
            if name == names::EMBED
                && !found.contains_key(name)
                && found.contains_key(names::LM_HEAD)
            {
                key = names::LM_HEAD.to_string();
            }
            match found.get(&key) {
                None => problems.push(format!(
                    "  missing tensor {prefix}{name} (expected shape {shape:?})"
                )),
                Some((s, dt)) => {
                    if s != shape {
                        problems.push(format!(
                            "  tensor {prefix}{key}: expected shape {shape:?}, found {s:?}"
                        ));
                    }
                    if !matches!(
                        dt,
                        safetensors::Dtype::F32
                            | safetensors::Dtype::BF16
                            | safetensors::Dtype::F16
                    ) {
                        problems.push(format!("  tensor {prefix}{key}: unsupported dtype {dt:?}"));
                    }
                }
            }
            if name == names::EMBED {
                embed_key = Some(key);
            }
        }
        let wanted: HashSet<&str> = expected.iter().map(|(n, _, _)| n.as_str()).collect();
        let mut ignored = Vec::new();
        for name in found.keys() {
            if wanted.contains(name.as_str()) || embed_key.as_deref() == Some(name.as_str()) {
                continue;
            }
            let known_unused = name == names::LM_HEAD || name == names::EXPERT_LM_HEAD;
            let other_part =
                part.is_some() && expected_tensors(cfg).iter().any(|(n, _, _)| n == name);
            if known_unused || other_part {
                ignored.push(format!("{prefix}{name}"));
            } else {
                // A tensor we do not know usually means config.json describes another model
                // (e.g. more layers than it says); refuse rather than serve a different network.
                problems.push(format!("  unexpected tensor {prefix}{name}: not part of pi0.5 as config.json describes it"));
            }
        }
        if !problems.is_empty() {
            return Err(CheckpointError::Mismatch {
                path: path.to_path_buf(),
                problems: problems.join("\n"),
            });
        }
        Ok(Self {
            path: path.to_path_buf(),
            tensors: std::sync::Arc::new(tensors),
            prefix,
            embed_key,
            ignored,
        })
    }

    pub fn path(&self) -> &Path {
        &self.path
    }

    /// True for LeRobot's naming (every key behind `model.`).
    pub fn is_lerobot(&self) -> bool {
        !self.prefix.is_empty()
    }

    /// A `VarBuilder` over the file in `dtype` on `device`, names as in openpi's checkpoint.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        let prefix = self.prefix.clone();
        let embed_key = self.embed_key.clone();
        let tensors = SharedSafetensors(self.tensors.clone());
        VarBuilder::from_backend(Box::new(tensors), dtype, device.clone()).rename_f(
            move |name: &str| {
                if name == names::EMBED {
                    if let Some(k) = &embed_key {
                        return format!("{prefix}{k}");
                    }
                }
                format!("{prefix}{name}")
            },
        )
    }
}

/// `MmapedSafetensors` behind an `Arc`, as a `VarBuilder` backend.
struct SharedSafetensors(std::sync::Arc<MmapedSafetensors>);

impl candle_nn::var_builder::SimpleBackend for SharedSafetensors {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        h: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<candle_core::Tensor> {
        candle_nn::var_builder::SimpleBackend::get(self.0.as_ref(), s, name, h, dtype, dev)
    }

    fn get_unchecked(
        &self,
        name: &str,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<candle_core::Tensor> {
        candle_nn::var_builder::SimpleBackend::get_unchecked(self.0.as_ref(), name, dtype, dev)
    }

    fn contains_tensor(&self, name: &str) -> bool {
        candle_nn::var_builder::SimpleBackend::contains_tensor(self.0.as_ref(), name)
    }
}

impl Checkpoint {
    /// The frozen backbone (SigLIP, projector, embedding, VLM) from this file.
    pub fn backbone(
        &self,
        cfg: &Pi05Config,
        dtype: DType,
        device: &Device,
    ) -> candle_core::Result<super::pi05::Pi05Backbone> {
        super::pi05::Pi05Backbone::new(cfg, self.var_builder(dtype, device))
    }

    /// An action expert (with its projections and time MLP) from this file.
    pub fn expert(
        &self,
        cfg: &Pi05Config,
        dtype: DType,
        device: &Device,
    ) -> candle_core::Result<super::pi05::ActionExpert> {
        super::pi05::ActionExpert::new(cfg, self.var_builder(dtype, device))
    }
}
