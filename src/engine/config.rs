//! `config.json` beside the weights: which model sizes, which files, which heads, which robot.
//!
//! Our own format (written by `init-demo` and the trainer) is read as is. A LeRobot pi0.5
//! `config.json` (`"type": "pi05"`) is recognised and translated, so a LeRobot model directory
//! can be served directly.

use std::path::Path;

use anyhow::{bail, Context, Result};
use serde::{Deserialize, Serialize};

use crate::model::{CimleOutput, Pi05Config};

/// Model sizes: a preset name (`pi05_droid`, ...) or every size spelled out.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ModelSpec {
    Preset(String),
    Explicit(Box<Pi05Config>),
}

impl ModelSpec {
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

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlowHeadConfig {
    #[serde(default = "default_flow_steps")]
    pub default_steps: u32,
    #[serde(default = "default_max_flow_steps")]
    pub max_steps: u32,
    /// A separate head file (same tensor names as the expert); default: the main weights.
    #[serde(default)]
    pub weights: Option<String>,
}

#[derive(Clone, Debug, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CimleHeadConfig {
    #[serde(default)]
    pub weights: Option<String>,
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

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct HeadsConfig {
    #[serde(default)]
    pub flow: Option<FlowHeadConfig>,
    #[serde(default)]
    pub cimle: Option<CimleHeadConfig>,
}

impl Default for HeadsConfig {
    fn default() -> Self {
        Self {
            flow: Some(FlowHeadConfig::default()),
            cimle: Some(CimleHeadConfig::default()),
        }
    }
}

/// Which layout the prompt follows where openpi and LeRobot differ.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum PromptStyle {
    #[default]
    Openpi,
    Lerobot,
}

#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CheckpointConfig {
    #[serde(default = "default_model_id")]
    pub model_id: String,
    pub model: ModelSpec,
    #[serde(default = "default_weights")]
    pub weights: String,
    #[serde(default)]
    pub heads: HeadsConfig,
    /// Head used when a request names none (default: `cimle` if present, else `flow`).
    #[serde(default)]
    pub default_head: Option<String>,
    #[serde(default = "default_tokenizer")]
    pub tokenizer: String,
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
    #[serde(default)]
    pub prompt_style: PromptStyle,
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
    pub fn load(dir: &Path) -> Result<Self> {
        let path = dir.join("config.json");
        let text = std::fs::read_to_string(&path).with_context(|| {
            format!(
                "cannot read {} (every checkpoint needs one)",
                path.display()
            )
        })?;
        let value: serde_json::Value = serde_json::from_str(&text)
            .with_context(|| format!("{} is not valid JSON", path.display()))?;
        if value.get("type").and_then(|t| t.as_str()) == Some("pi05") {
            return Self::from_lerobot(&value, dir)
                .with_context(|| format!("translating LeRobot {}", path.display()));
        }
        serde_json::from_value(value)
            .with_context(|| format!("{} does not describe a model", path.display()))
    }

    /// LeRobot's `PI05Config` as saved by `save_pretrained`.
    fn from_lerobot(v: &serde_json::Value, dir: &Path) -> Result<Self> {
        let get_str = |k: &str, d: &str| v.get(k).and_then(|x| x.as_str()).unwrap_or(d).to_string();
        let get_usize = |k: &str, d: usize| {
            v.get(k)
                .and_then(|x| x.as_u64())
                .map(|x| x as usize)
                .unwrap_or(d)
        };
        if get_str("paligemma_variant", "gemma_2b") != "gemma_2b"
            || get_str("action_expert_variant", "gemma_300m") != "gemma_300m"
        {
            bail!("only the gemma_2b / gemma_300m pi0.5 variants are supported");
        }
        let mut cfg = Pi05Config::pi05(get_usize("chunk_size", 50));
        cfg.action_dim = get_usize("max_action_dim", 32);
        let steps = get_usize("num_inference_steps", 10) as u32;
        let _ = dir;
        Ok(Self {
            model_id: "lerobot-pi05".into(),
            model: ModelSpec::Explicit(Box::new(cfg)),
            weights: default_weights(),
            heads: HeadsConfig {
                flow: Some(FlowHeadConfig {
                    default_steps: steps,
                    ..Default::default()
                }),
                cimle: Some(CimleHeadConfig::default()),
            },
            default_head: None,
            tokenizer: default_tokenizer(),
            max_token_len: get_usize("tokenizer_max_length", 200),
            robot: "generic".into(),
            state_in_prompt: true,
            state_pad_to: None,
            prompt_style: PromptStyle::Lerobot,
        })
    }

    pub fn save(&self, dir: &Path) -> Result<()> {
        let path = dir.join("config.json");
        std::fs::write(&path, serde_json::to_string_pretty(self)? + "\n")
            .with_context(|| format!("cannot write {}", path.display()))
    }
}
