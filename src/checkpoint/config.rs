//! Our own `config.json`: which model sizes, which files, which heads, which robot. It is what
//! `init-demo`, the trainer and `compose` write, and what every other format is translated into
//! (`super::formats`), so the engine reads one description whatever arrived.

use std::path::Path;

use anyhow::{Context, Result};
use serde::{Deserialize, Serialize};

use super::tensors::{LoraScale, WeightSet};
use crate::model::{CimleOutput, Pi05Config};

/// Model sizes: a preset name (`pi05_droid`, ...) or every size spelled out.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ModelSpec {
    /// A preset name: `pi05`, `pi05_droid`, `pi05_libero`, `small-droid` or `tiny`.
    Preset(String),
    /// Every size given in the JSON object.
    Explicit(Box<Pi05Config>),
}

impl ModelSpec {
    /// The sizes, checked; errors on an unknown preset or inconsistent sizes.
    pub fn resolve(&self) -> Result<Pi05Config> {
        let cfg = match self {
            ModelSpec::Preset(name) => Pi05Config::preset(name).with_context(|| {
                format!("unknown model preset `{name}` (known: pi05, pi05_droid, pi05_libero, small-droid, tiny)")
            })?,
            ModelSpec::Explicit(c) => (**c).clone(),
        };
        cfg.validate().map_err(anyhow::Error::msg)?;
        Ok(cfg)
    }
}

/// The flow-matching head's settings.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowHeadConfig {
    /// Euler steps when a request names none (default 10).
    #[serde(default = "default_flow_steps")]
    pub default_steps: u32,
    /// Most Euler steps a request may ask for (default 50).
    #[serde(default = "default_max_flow_steps")]
    pub max_steps: u32,
    /// A separate head file (same tensor names as the expert); default: the main weights.
    #[serde(default)]
    pub weights: Option<String>,
}

/// The cIMLE head's settings.
#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CimleHeadConfig {
    /// A separate head file; default: the main weights' expert (an IMLE-trained checkpoint).
    #[serde(default)]
    pub weights: Option<String>,
    /// How the expert's output is read: `direct` (the authors' definition, the default) or
    /// `residual` (`z - v(z, 1)`, for heads trained that way).
    #[serde(default)]
    pub output: CimleOutput,
}

impl Default for FlowHeadConfig {
    fn default() -> Self {
        Self {
            default_steps: default_flow_steps(),
            max_steps: default_max_flow_steps(),
            weights: None,
        }
    }
}

/// Which heads a checkpoint serves.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadsConfig {
    /// The flow head; `None`: not served.
    #[serde(default)]
    pub flow: Option<FlowHeadConfig>,
    /// The cIMLE head; `None`: not served.
    #[serde(default)]
    pub cimle: Option<CimleHeadConfig>,
}

/// Without a `heads` entry a checkpoint offers the flow head only: a cIMLE head is served only
/// when one was trained and named (its own file, or the main expert of an IMLE checkpoint).
impl Default for HeadsConfig {
    fn default() -> Self {
        Self {
            flow: Some(FlowHeadConfig::default()),
            cimle: None,
        }
    }
}

/// The prompt layout (defined with the rest of the prompt rules in `preprocess::prompt`).
pub use crate::preprocess::prompt::PromptFormat as PromptStyle;

/// A checkpoint folder's `config.json`; file names are relative to the folder.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointConfig {
    /// The id reported in metadata and metrics (default `pi05`).
    #[serde(default = "default_model_id")]
    pub model_id: String,
    /// The model's sizes.
    pub model: ModelSpec,
    /// The main weights file (default `model.safetensors`).
    #[serde(default = "default_weights")]
    pub weights: String,
    /// The heads served (default: the flow head only).
    #[serde(default)]
    pub heads: HeadsConfig,
    /// Head used when a request names none (default: `cimle` if present, else `flow`).
    #[serde(default)]
    pub default_head: Option<String>,
    /// The tokenizer file: `tokenizer.json` (the default) or a SentencePiece `.model`.
    #[serde(default = "default_tokenizer")]
    pub tokenizer: String,
    /// The prompt's token budget, BOS included (default 200).
    #[serde(default = "default_max_token_len")]
    pub max_token_len: usize,
    /// Robot preset: camera keys, state layout, action dims (`droid`, `libero`, `generic`).
    #[serde(default = "default_robot")]
    pub robot: String,
    /// pi0.5 writes the discretised state into the prompt (false for `pi05_libero`-style models).
    #[serde(default = "default_true")]
    pub state_in_prompt: bool,
    /// Zero-pad the normalised state to this length before discretising (LeRobot's first pi0.5).
    #[serde(default)]
    pub state_pad_to: Option<usize>,
    /// Whose prompt text to follow where openpi and LeRobot differ (default `openpi`).
    #[serde(default)]
    pub prompt_style: PromptStyle,
    /// Which copy to read from a main weights file holding both `model.*` and `model_ema.*`.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub weight_set: Option<WeightSet>,
    /// LoRA factors in the weights are merged with this scaling at load.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub lora: Option<LoraScale>,
    /// The norm stats file, relative to the folder (found at load when absent).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub norm_stats: Option<String>,
    /// Camera keys, state and action sizes when `robot` is `auto` (LeRobot's features).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub robot_layout: Option<RobotLayout>,
}

/// A robot described by a LeRobot config's features: camera keys in slot order, the state and
/// action sizes.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RobotLayout {
    /// `(client key, model slot)`.
    pub cameras: Vec<(String, String)>,
    /// The client key of the state vector (`observation.state`).
    pub state_key: String,
    /// Length of the state vector.
    pub state_dim: usize,
    /// The robot's action dims (the model's chunk is trimmed to these).
    pub action_dim: usize,
}

fn default_model_id() -> String {
    "pi05".into()
}
fn default_weights() -> String {
    "model.safetensors".into()
}
fn default_tokenizer() -> String {
    "tokenizer.json".into()
}
fn default_max_token_len() -> usize {
    200
}
fn default_robot() -> String {
    "droid".into()
}
fn default_true() -> bool {
    true
}
fn default_flow_steps() -> u32 {
    10
}
fn default_max_flow_steps() -> u32 {
    50
}

impl CheckpointConfig {
    /// Read our own `config.json` from `dir` (other formats: `super::detect`).
    pub fn load_native(dir: &Path) -> Result<Self> {
        let path = dir.join("config.json");
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "cannot read {} (every checkpoint needs one)",
                path.display()
            )
        })?;
        Self::from_json(&text)
            .with_context(|| format!("{} does not describe a model", path.display()))
    }

    /// Parse a `config.json` text; unknown fields are an error.
    pub fn from_json(text: &str) -> Result<Self> {
        Ok(serde_json::from_str(text)?)
    }

    /// Any supported checkpoint folder, translated into this description.
    pub fn load(dir: &Path) -> Result<Self> {
        Ok(super::detect(dir, &super::DetectOptions::default())?.config)
    }

    /// Write `dir/config.json` (pretty-printed).
    pub fn save(&self, dir: &Path) -> Result<()> {
        let path = dir.join("config.json");
        std::fs::write(&path, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))
    }
}
