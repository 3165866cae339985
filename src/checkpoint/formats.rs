//! Which kind of checkpoint folder arrived, told from its `config.json` and files as they are
//! shipped, and its translation into our own description ([`CheckpointConfig`]). Nothing here
//! asks the user to edit a file: what cannot be known from the folder is a flag, and the report
//! says which.
//!
//! Formats (facts from the public code):
//! - openpi's `examples/convert_jax_model_to_pytorch.py`: `{action_dim, action_horizon,
//!   paligemma_variant, action_expert_variant, precision}`, tensors without prefix, norm stats
//!   copied to `assets/<asset_id>/norm_stats.json`.
//! - The IMLE-VLA authors' copy of that converter: `{type: pi05, paligemma_variant,
//!   action_expert_variant, dtype, preserve_jax_precision, chunk_size, n_action_steps,
//!   max_action_dim, max_state_dim, normalization_mapping}`, per-tensor dtypes kept (mixed
//!   bf16/f32), tied `embed_tokens` dropped; `use_imle` is not carried over.
//! - LeRobot's `PI05Config` (`type: pi05`, `input_features`, `output_features`, `chunk_size`,
//!   `max_state_dim`, ...) with `model.`-prefixed tensors and `policy_preprocessor.json`.
//! - The authors' LeRobot fork: the same plus `use_imle`, `imle_k`, `use_ema`, `use_lora`,
//!   `lora_r`, `lora_alpha`; `model.*` and `model_ema.*` in `model.safetensors` and the EMA alone
//!   in `model_ema.safetensors`.
//! - Ours: `model` sizes spelled out, heads, robot.

use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use serde_json::Value;

use super::config::{
    CheckpointConfig, CimleHeadConfig, FlowHeadConfig, HeadsConfig, ModelSpec, PromptStyle,
    RobotLayout,
};
use super::shapes::infer_sizes;
use super::tensors::{LoraScale, Naming, TensorTable, WeightSet};
use crate::model::CimleOutput;
use crate::preprocess::norm_stats;

/// The kinds of checkpoint folder we recognise.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Format {
    /// Our own config.json (init-demo, the trainer, compose).
    Native,
    /// openpi's JAX-to-PyTorch converter output.
    OpenpiConverted,
    /// The IMLE-VLA authors' copy of openpi's converter (their JAX checkpoints after conversion).
    ImleVlaConverted,
    /// A LeRobot pi0.5 folder (hub `pi05_base`, `pi05_droid`, `pi05_libero`, fine-tunes).
    LeRobot,
    /// A checkpoint saved by the IMLE-VLA authors' LeRobot fork.
    ImleVlaLeRobot,
}

impl Format {
    /// The short name reported in metadata (`imle-vla`, `lerobot`, ...).
    pub fn as_str(self) -> &'static str {
        match self {
            Format::Native => "imle-vla",
            Format::OpenpiConverted => "openpi-pytorch",
            Format::ImleVlaConverted => "imle-vla-authors-jax-converted",
            Format::LeRobot => "lerobot",
            Format::ImleVlaLeRobot => "imle-vla-authors-lerobot",
        }
    }

    /// A human description for `imle-vla inspect` and error messages.
    pub fn describe(self) -> &'static str {
        match self {
            Format::Native => "imle-vla's own config.json",
            Format::OpenpiConverted => {
                "openpi PyTorch conversion (examples/convert_jax_model_to_pytorch.py)"
            }
            Format::ImleVlaConverted => {
                "IMLE-VLA authors' JAX checkpoint converted by their copy of openpi's converter"
            }
            Format::LeRobot => "LeRobot pi0.5 (PI05Config)",
            Format::ImleVlaLeRobot => "IMLE-VLA authors' LeRobot fork (PI05Config with use_imle)",
        }
    }
}

/// What the single action expert of a foreign checkpoint is.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ExpertRole {
    /// A flow-matching expert (pi0.5 as released): served as the `flow` head.
    Flow,
    /// A cIMLE-trained expert (IMLE-VLA): served as the `cimle` head, output read directly.
    Cimle,
}

impl std::str::FromStr for ExpertRole {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "flow" => Ok(ExpertRole::Flow),
            "cimle" => Ok(ExpertRole::Cimle),
            other => Err(format!(
                "unknown expert role `{other}` (expected flow or cimle)"
            )),
        }
    }
}

/// What the folder cannot tell and the user can.
#[derive(Clone, Debug, Default)]
pub struct DetectOptions {
    /// The role of the main expert, for formats that do not record it.
    pub expert_role: Option<ExpertRole>,
    /// Main or EMA weights where a checkpoint holds both.
    pub weight_set: Option<WeightSet>,
    /// Whether the prompt carries the discretised state (openpi's `discrete_state_input`).
    pub state_in_prompt: Option<bool>,
}

/// Something the folder lacks, and how to fix it.
#[derive(Clone, Debug, PartialEq)]
pub struct Missing {
    /// What is absent (e.g. `normalisation stats`).
    pub what: String,
    /// What happens without it and how to supply it.
    pub fix: String,
}

/// A recognised folder: the translated config and what was found on the way.
#[derive(Clone, Debug)]
pub struct Detected {
    /// The checkpoint folder.
    pub dir: PathBuf,
    /// The format recognised.
    pub format: Format,
    /// The folder described as our own `config.json` would describe it.
    pub config: CheckpointConfig,
    /// How the model sizes were decided.
    pub sizes: String,
    /// One line per fact worth telling (chosen weights, inferred robot, ...).
    pub notes: Vec<String>,
    /// Things a user should supply (a tokenizer, norm stats, a flag).
    pub missing: Vec<Missing>,
    /// How the main weights file names its tensors ([`Naming::describe`]), or why it could not
    /// be read.
    pub naming: String,
    /// The expert's role and where it came from ("use_imle: true", "--expert-role", "default").
    pub expert_role: Option<(ExpertRole, String)>,
}

/// Recognise the folder `dir` and translate it.
pub fn detect(dir: &Path, opts: &DetectOptions) -> Result<Detected> {
    let path = dir.join("config.json");
    if !dir.is_dir() {
        bail!(
            "{} is not a directory (point at a checkpoint folder)",
            dir.display()
        );
    }
    let text = std::fs::read_to_string(&path).with_context(|| {
        format!(
            "cannot read {}: a checkpoint folder needs its config.json (openpi's converter, \
             LeRobot's save_pretrained and `imle-vla init-demo` write one; a JAX step directory \
             must first go through openpi's examples/convert_jax_model_to_pytorch.py)",
            path.display()
        )
    })?;
    let value: Value = serde_json::from_str(&text)
        .with_context(|| format!("{} is not valid JSON", path.display()))?;
    let obj = value
        .as_object()
        .with_context(|| format!("{} is not a JSON object", path.display()))?;
    let format = if let Some(t) = obj.get("type") {
        if t.as_str() != Some("pi05") {
            bail!(
                "{}: `type` is {t}; only pi0.5 (`\"type\": \"pi05\"`) checkpoints are served",
                path.display()
            );
        }
        if obj.contains_key("preserve_jax_precision")
            || !(obj.contains_key("input_features") || obj.contains_key("output_features"))
        {
            Format::ImleVlaConverted
        } else if obj.contains_key("use_imle") {
            Format::ImleVlaLeRobot
        } else {
            Format::LeRobot
        }
    } else if obj.contains_key("action_horizon") && obj.contains_key("paligemma_variant") {
        Format::OpenpiConverted
    } else {
        Format::Native
    };
    let mut d = match format {
        Format::Native => native(dir, &text, opts),
        _ => foreign(dir, format, &value, &text, opts),
    }
    .with_context(|| format!("reading {} ({})", path.display(), format.describe()))?;
    if d.config.norm_stats.is_none() {
        d.config.norm_stats = find_norm_stats(dir)?;
    }
    if d.config.norm_stats.is_none() {
        d.missing.push(Missing {
            what: "normalisation stats".into(),
            fix:
                "actions are returned in the model's normalised space and the state cannot go into \
                  the prompt; copy openpi's assets/<asset_id>/norm_stats.json (or LeRobot's \
                  policy_preprocessor.json with its normalizer .safetensors) into the folder"
                    .into(),
        });
    }
    if !dir.join(&d.config.tokenizer).is_file() {
        d.missing.push(Missing {
            what: format!("tokenizer ({} not found)", d.config.tokenizer),
            fix: TOKENIZER_FIX.into(),
        });
    }
    Ok(d)
}

/// How to supply the tokenizer: the formats accepted and where they come from.
pub const TOKENIZER_FIX: &str = "pass --tokenizer PATH or copy it into the folder: PaliGemma's \
    SentencePiece `paligemma_tokenizer.model` (what openpi uses; openpi downloads it from \
    gs://big_vision/paligemma_tokenizer.model to ~/.cache/openpi/big_vision/) or the Hugging Face \
    `tokenizer.json` of google/paligemma-3b-pt-224 (what LeRobot uses; gated on the hub)";

fn native(dir: &Path, text: &str, opts: &DetectOptions) -> Result<Detected> {
    let mut config = CheckpointConfig::from_json(text)?;
    let mut notes = Vec::new();
    if let Some(s) = opts.weight_set {
        config.weight_set = Some(s);
    }
    if let Some(s) = opts.state_in_prompt {
        config.state_in_prompt = s;
        notes.push(format!("state in prompt: {s} (--state-in-prompt)"));
    }
    let expert_role = match opts.expert_role {
        None => None,
        Some(role) => {
            apply_role(&mut config.heads, role);
            Some((role, "--expert-role".to_string()))
        }
    };
    let sizes = match &config.model {
        ModelSpec::Preset(p) => format!("preset `{p}`"),
        ModelSpec::Explicit(_) => "spelled out in config.json".into(),
    };
    let naming = TensorTable::open(&dir.join(&config.weights), config.weight_set, config.lora)
        .map(|t| t.naming().describe().to_string())
        .unwrap_or_else(|e| format!("unreadable ({e})"));
    Ok(Detected {
        dir: dir.to_path_buf(),
        format: Format::Native,
        config,
        sizes,
        notes,
        missing: Vec::new(),
        naming,
        expert_role,
    })
}

/// The main expert as the only head of the given role.
fn apply_role(heads: &mut HeadsConfig, role: ExpertRole) {
    match role {
        ExpertRole::Flow => {
            if heads.flow.is_none() {
                heads.flow = Some(FlowHeadConfig::default());
            }
            heads.cimle = heads.cimle.take().filter(|c| c.weights.is_some());
        }
        ExpertRole::Cimle => {
            heads.cimle = Some(CimleHeadConfig {
                weights: None,
                output: CimleOutput::Direct,
            });
            // A cIMLE-trained expert is not a flow expert: a flow head remains only from a file
            // of its own.
            heads.flow = heads.flow.take().filter(|f| f.weights.is_some());
        }
    }
}

fn get_str<'a>(v: &'a Value, k: &str) -> Option<&'a str> {
    v.get(k).and_then(Value::as_str)
}
fn get_usize(v: &Value, k: &str) -> Option<usize> {
    v.get(k).and_then(Value::as_u64).map(|x| x as usize)
}
fn get_bool(v: &Value, k: &str) -> Option<bool> {
    v.get(k).and_then(Value::as_bool)
}

fn foreign(
    dir: &Path,
    format: Format,
    v: &Value,
    text: &str,
    opts: &DetectOptions,
) -> Result<Detected> {
    let mut notes = Vec::new();
    let mut missing = Vec::new();
    let lerobot_family = matches!(format, Format::LeRobot | Format::ImleVlaLeRobot);

    // Horizon: openpi's `action_horizon`, LeRobot's and the authors' converter's `chunk_size`.
    let horizon = match format {
        Format::OpenpiConverted => get_usize(v, "action_horizon"),
        _ => get_usize(v, "chunk_size"),
    }
    .with_context(|| {
        format!(
            "no {} in config.json",
            if format == Format::OpenpiConverted {
                "`action_horizon`"
            } else {
                "`chunk_size`"
            }
        )
    })?;
    if let Some(n) = get_usize(v, "n_action_steps") {
        notes.push(format!(
            "n_action_steps {n} (how many actions the reference executes per chunk; the robot \
             client decides that here)"
        ));
    }

    // Weights: main or EMA.
    let use_ema = get_bool(v, "use_ema").unwrap_or(false);
    let main_file = dir.join("model.safetensors");
    if !main_file.is_file() {
        bail!(
            "no model.safetensors in {} (the converter and LeRobot's save_pretrained write it)",
            dir.display()
        );
    }
    let ema_file = dir.join("model_ema.safetensors");
    let want_ema = match opts.weight_set {
        Some(s) => s == WeightSet::Ema,
        None => use_ema,
    };
    let lora = if get_bool(v, "use_lora").unwrap_or(false) {
        let r = get_usize(v, "lora_r").context("use_lora is set but lora_r is missing")?;
        let alpha = v
            .get("lora_alpha")
            .and_then(Value::as_f64)
            .context("use_lora is set but lora_alpha is missing")?;
        notes.push(format!(
            "LoRA: factors merged at load as W + (lora_alpha / lora_r) B A = W + {} B A",
            alpha / r as f64
        ));
        Some(LoraScale { r, alpha })
    } else {
        None
    };
    let main_table = TensorTable::open(&main_file, None, lora)?;
    let main_has_ema = main_table.sets_in_file().contains(&WeightSet::Ema);
    let (weights, weight_set) = if want_ema {
        let why = if opts.weight_set.is_some() {
            "--weights ema"
        } else {
            "use_ema: true in config.json, as the fork serves"
        };
        if ema_file.is_file() {
            notes.push(format!("weights: EMA, from model_ema.safetensors ({why})"));
            ("model_ema.safetensors".to_string(), None)
        } else if main_has_ema {
            notes.push(format!(
                "weights: EMA, the `model_ema.*` tensors of model.safetensors ({why})"
            ));
            ("model.safetensors".to_string(), Some(WeightSet::Ema))
        } else {
            bail!(
                "EMA weights were asked for ({why}) but the folder has neither model_ema.safetensors \
                 nor `model_ema.*` tensors; pass --weights main to serve the trained weights"
            );
        }
    } else {
        if use_ema || ema_file.is_file() || main_has_ema {
            notes.push(
                "weights: main (`model.*`); EMA weights are present (--weights ema serves them)"
                    .into(),
            );
        }
        (
            "model.safetensors".to_string(),
            if main_has_ema {
                Some(WeightSet::Main)
            } else {
                None
            },
        )
    };
    let table = if weights == "model.safetensors" && weight_set == main_table.weight_set() {
        main_table
    } else {
        TensorTable::open(&dir.join(&weights), weight_set, lora)?
    };
    let naming = table.naming().describe().to_string();
    // The fork's separate EMA file is unprefixed by design; the EMA note above already says
    // which file serves, so a naming note there would only mislead.
    if matches!(table.naming(), Naming::Openpi)
        && lerobot_family
        && format != Format::ImleVlaConverted
        && weights != "model_ema.safetensors"
    {
        notes.push("tensor names without LeRobot's `model.` prefix".into());
    }
    if !table.lora_merged.is_empty() {
        notes.push(format!(
            "LoRA merged into {} weights",
            table.lora_merged.len()
        ));
    }

    let declared = match (
        get_str(v, "paligemma_variant"),
        get_str(v, "action_expert_variant"),
    ) {
        (Some(a), Some(b)) => Some((a, b)),
        _ => None,
    };
    let sizes = infer_sizes(&table, horizon, declared).map_err(anyhow::Error::msg)?;
    if let Some(m) = &sizes.variant_mismatch {
        notes.push(m.clone());
    }
    if let Some(max_action) = get_usize(v, "max_action_dim").or(get_usize(v, "action_dim")) {
        if max_action != sizes.cfg.action_dim {
            bail!(
                "config.json gives an action width of {max_action}, but action_in_proj takes {}",
                sizes.cfg.action_dim
            );
        }
    }

    // Heads: which role the single expert plays.
    let (role, role_source) = match (format, opts.expert_role) {
        (_, Some(r)) => (r, "--expert-role".to_string()),
        (Format::ImleVlaLeRobot, None) => {
            if get_bool(v, "use_imle").unwrap_or(false) {
                (
                    ExpertRole::Cimle,
                    format!(
                        "use_imle: true (imle_k {})",
                        get_usize(v, "imle_k").unwrap_or(0)
                    ),
                )
            } else {
                (ExpertRole::Flow, "use_imle: false".into())
            }
        }
        (Format::ImleVlaConverted, None) => {
            missing.push(Missing {
                what: "the expert's role".into(),
                fix: "the converter drops `use_imle`: serving the expert as a flow head; if this \
                      checkpoint was trained by IMLE-VLA (a `use_imle=True` config), pass \
                      --expert-role cimle"
                    .into(),
            });
            (
                ExpertRole::Flow,
                "default (not recorded by the converter)".into(),
            )
        }
        (_, None) => (ExpertRole::Flow, "pi0.5 as released (flow matching)".into()),
    };
    let steps = get_usize(v, "num_inference_steps").unwrap_or(10) as u32;
    let mut heads = HeadsConfig {
        flow: Some(FlowHeadConfig {
            default_steps: steps.max(1),
            ..Default::default()
        }),
        cimle: None,
    };
    apply_role(&mut heads, role);
    if role == ExpertRole::Cimle {
        notes.push(
            "heads: cimle only (the expert was trained by cIMLE, so it is not served as a flow \
             head; `imle-vla compose` pairs it with a flow checkpoint's expert)"
                .into(),
        );
    }

    // Robot, state and prompt layout.
    let (robot, robot_layout, state_pad_to, prompt_style, state_in_prompt) = if lerobot_family {
        let layout = lerobot_features(text)?;
        let pad = get_usize(v, "max_state_dim");
        if let Some(p) = pad {
            if p < layout.state_dim {
                bail!(
                    "max_state_dim {p} is smaller than the state's {} values",
                    layout.state_dim
                );
            }
        }
        (
            "auto".to_string(),
            Some(layout),
            pad,
            PromptStyle::LeRobot,
            // LeRobot's pi0.5 processor always writes the state into the prompt.
            opts.state_in_prompt.unwrap_or(true),
        )
    } else {
        let asset = find_asset_ids(dir);
        let robot = match asset.first().map(String::as_str) {
            Some(id) if id.contains("droid") => "droid",
            Some(id) if id.contains("libero") => "libero",
            _ => "generic",
        };
        notes.push(match asset.first() {
            Some(id) => format!("robot preset `{robot}` from asset id `{id}`"),
            None => {
                format!("robot preset `{robot}` (no assets/<asset_id>/ to tell; --robot names one)")
            }
        });
        // openpi's stock pi05_libero sets discrete_state_input=False; every other pi0.5 config
        // (and the IMLE-VLA authors' LIBERO config) keeps the state in the prompt.
        let stock_libero = format == Format::OpenpiConverted && robot == "libero" && horizon == 10;
        let state = match opts.state_in_prompt {
            Some(s) => s,
            None => !stock_libero,
        };
        if stock_libero && opts.state_in_prompt.is_none() {
            notes.push(
                "state not in the prompt: openpi's stock pi05_libero (horizon 10) sets \
                 discrete_state_input=False; pass --state-in-prompt true for a model trained with it"
                    .into(),
            );
        }
        (robot.to_string(), None, None, PromptStyle::Openpi, state)
    };
    let tokenizer = find_tokenizer(dir);
    let max_token_len = get_usize(v, "tokenizer_max_length").unwrap_or(200);
    let model_id = dir
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_else(|| "pi05".into());
    let config = CheckpointConfig {
        model_id,
        model: ModelSpec::Explicit(Box::new(sizes.cfg.clone())),
        weights,
        heads,
        default_head: None,
        tokenizer,
        max_token_len,
        robot,
        state_in_prompt,
        state_pad_to,
        prompt_style,
        weight_set,
        lora,
        robot_layout,
        norm_stats: None,
    };
    Ok(Detected {
        dir: dir.to_path_buf(),
        format,
        config,
        sizes: sizes.source,
        notes,
        missing,
        naming,
        expert_role: Some((role, role_source)),
    })
}

/// A JSON object's entries in file order (serde_json's own map sorts them, and LeRobot feeds
/// cameras to the model in the order of `input_features`).
#[derive(Default)]
struct Ordered(Vec<(String, Feature)>);

#[derive(serde::Deserialize)]
struct Feature {
    #[serde(rename = "type")]
    kind: String,
    #[serde(default)]
    shape: Vec<usize>,
}

impl<'de> serde::Deserialize<'de> for Ordered {
    fn deserialize<D: serde::Deserializer<'de>>(d: D) -> Result<Self, D::Error> {
        struct V;
        impl<'de> serde::de::Visitor<'de> for V {
            type Value = Ordered;
            fn expecting(&self, f: &mut std::fmt::Formatter) -> std::fmt::Result {
                f.write_str("an object of features")
            }
            fn visit_map<A: serde::de::MapAccess<'de>>(
                self,
                mut m: A,
            ) -> Result<Ordered, A::Error> {
                let mut out = Vec::new();
                while let Some((k, v)) = m.next_entry::<String, Feature>()? {
                    out.push((k, v));
                }
                Ok(Ordered(out))
            }
        }
        d.deserialize_map(V)
    }
}

#[derive(serde::Deserialize)]
struct Features {
    #[serde(default)]
    input_features: Ordered,
    #[serde(default)]
    output_features: Ordered,
}

/// The robot a LeRobot config describes: cameras in feeding order, the state and action sizes.
fn lerobot_features(text: &str) -> Result<RobotLayout> {
    let f: Features = serde_json::from_str(text)
        .context("`input_features` / `output_features` are not LeRobot feature tables")?;
    let cameras: Vec<(String, String)> = f
        .input_features
        .0
        .iter()
        .filter(|(_, f)| f.kind == "VISUAL")
        .map(|(k, _)| (k.clone(), String::new()))
        .collect();
    let (state_key, state_dim) = match f.input_features.0.iter().find(|(_, f)| f.kind == "STATE") {
        Some((k, f)) => (k.clone(), f.shape.iter().product()),
        None => ("observation.state".to_string(), 0),
    };
    let action_dim = f
        .output_features
        .0
        .iter()
        .find(|(_, f)| f.kind == "ACTION")
        .map(|(_, f)| f.shape.iter().product())
        .context("output_features has no ACTION feature")?;
    if cameras.is_empty() {
        bail!("input_features has no VISUAL feature (a camera)");
    }
    Ok(RobotLayout {
        cameras,
        state_key,
        state_dim,
        action_dim,
    })
}

/// openpi asset ids under `assets/` (or the newest `<step>/assets/`): the directories holding a
/// `norm_stats.json`, relative to `assets/` (`droid`, `physical-intelligence/libero`).
fn find_asset_ids(dir: &Path) -> Vec<String> {
    let Some(root) = norm_stats::openpi_assets_root(dir) else {
        return Vec::new();
    };
    norm_stats::openpi_stats_files(&root)
        .iter()
        .filter_map(|p| {
            p.parent()?
                .strip_prefix(&root)
                .ok()
                .map(|r| r.to_string_lossy().replace('\\', "/"))
        })
        .collect()
}

/// The norm stats file, relative to `dir` (the one rule: `norm_stats::find_stats_file`).
fn find_norm_stats(dir: &Path) -> Result<Option<String>> {
    Ok(norm_stats::find_stats_file(dir)?.map(|p| {
        p.strip_prefix(dir)
            .map(|r| r.to_string_lossy().to_string())
            .unwrap_or_else(|_| p.display().to_string())
    }))
}

/// The tokenizer file in `dir`: `tokenizer.json`, else PaliGemma's SentencePiece model.
fn find_tokenizer(dir: &Path) -> String {
    for name in [
        "tokenizer.json",
        "paligemma_tokenizer.model",
        "tokenizer.model",
    ] {
        if dir.join(name).is_file() {
            return name.to_string();
        }
    }
    "paligemma_tokenizer.model".to_string()
}
