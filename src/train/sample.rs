//! One training example in the model's input space, and the encoder that turns raw frames
//! (camera images, robot state, task text, action chunk) into it with exactly the engine's
//! preprocessing: resize-with-pad to [-1, 1], the pi0.5 prompt with the discretised state,
//! quantile-normalised actions padded to the model's action width.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::engine::{CheckpointConfig, PromptStyle};
use crate::model::Pi05Config;
use crate::preprocess::image::{self as img, RgbImage};
use crate::preprocess::norm_stats::{self, NormStats, QuantileEps};
use crate::preprocess::prompt::{self, PromptFormat};
use crate::preprocess::robot::MODEL_SLOTS;
use crate::preprocess::tokenizer::PromptTokenizer;

/// CHW [-1, 1] pixels per model camera slot; `None` for an absent camera.
pub type SlotImages = Vec<Option<Vec<f32>>>;

#[derive(Clone, Debug)]
pub struct Sample {
    /// CHW [-1, 1] pixels per model camera slot (`MODEL_SLOTS` order); `None` when absent.
    pub images: Vec<Option<Vec<f32>>>,
    pub tokens: Vec<u32>,
    /// Normalised actions, row-major `[H, action_dim]` (padding dims zero).
    pub actions: Vec<f32>,
}

/// A raw frame as a dataset stores it.
#[derive(Clone, Debug)]
pub struct RawFrame {
    /// Images by model slot name.
    pub images: BTreeMap<String, RgbImage>,
    pub state: Vec<f32>,
    pub prompt: String,
    /// `H` rows of robot actions (unnormalised).
    pub actions: Vec<Vec<f32>>,
}

/// The preprocessing of one checkpoint directory.
pub struct SampleEncoder {
    pub cfg: Pi05Config,
    tokenizer: PromptTokenizer,
    pub stats: NormStats,
    eps: QuantileEps,
    state_in_prompt: bool,
    state_pad_to: Option<usize>,
    format: PromptFormat,
}

impl SampleEncoder {
    pub fn from_checkpoint(dir: &Path) -> Result<Self> {
        let ck = CheckpointConfig::load(dir)?;
        let cfg = ck.model.resolve()?;
        let tok_path = dir.join(&ck.tokenizer);
        let tokenizer = PromptTokenizer::from_file(&tok_path, ck.max_token_len)
            .map_err(|e| anyhow::anyhow!("tokenizer {}: {e}", tok_path.display()))?;
        let ns = ck
            .norm_stats
            .as_ref()
            .with_context(|| format!("{} has no norm stats; training needs them", dir.display()))?;
        let (stats, src) = NormStats::load_file_with_source(&dir.join(ns))?;
        Ok(Self {
            cfg,
            tokenizer,
            stats,
            eps: src.quantile_eps(),
            state_in_prompt: ck.state_in_prompt,
            state_pad_to: ck.state_pad_to,
            format: match ck.prompt_style {
                PromptStyle::Openpi => PromptFormat::Openpi,
                PromptStyle::Lerobot => PromptFormat::LeRobot,
            },
        })
    }

    /// Images and prompt tokens of an observation (what the engine feeds the backbone).
    pub fn encode_observation(
        &self,
        images: &BTreeMap<String, RgbImage>,
        state: &[f32],
        task: &str,
    ) -> Result<(SlotImages, Vec<u32>)> {
        for k in images.keys() {
            if !MODEL_SLOTS.contains(&k.as_str()) {
                bail!(
                    "unknown camera slot `{k}` (slots: {})",
                    MODEL_SLOTS.join(", ")
                );
            }
        }
        let s = self.cfg.vision.image_size as u32;
        let pix = MODEL_SLOTS
            .iter()
            .map(|slot| {
                images
                    .get(*slot)
                    .map(|im| img::to_chw_unit(&img::resize_with_pad(im, s, s)))
            })
            .collect();
        let bins = match (&self.stats.state, self.state_in_prompt && !state.is_empty()) {
            (Some(st), true) => Some(
                prompt::pi05_state_bins(st, state, self.eps, self.state_pad_to)
                    .map_err(|e| anyhow::anyhow!("{e}"))?,
            ),
            (None, true) => bail!("the prompt carries the state but the stats have no state"),
            _ => None,
        };
        let segs = prompt::pi05_prompt_segments(task, bins.as_deref(), self.format);
        let tokens = self
            .tokenizer
            .encode_segments(&segs)
            .map_err(|e| anyhow::anyhow!("{e}"))?;
        Ok((pix, tokens))
    }

    /// Quantile-normalise an action chunk and pad it to `[H, action_dim]`.
    pub fn encode_actions(&self, actions: &[Vec<f32>]) -> Result<Vec<f32>> {
        let (h, d) = (self.cfg.action_horizon, self.cfg.action_dim);
        if actions.len() != h {
            bail!(
                "action chunk has {} rows, the model's horizon is {h}",
                actions.len()
            );
        }
        let mut out = vec![0f32; h * d];
        for (r, row) in actions.iter().enumerate() {
            if row.len() > d {
                bail!("action has {} dims, the model takes {d}", row.len());
            }
            let n = norm_stats::normalize_quantile_with(&self.stats.actions, row, self.eps)
                .map_err(|e| anyhow::anyhow!("action stats: {e}"))?;
            out[r * d..r * d + n.len()].copy_from_slice(&n);
        }
        Ok(out)
    }

    /// Map a normalised `[H, action_dim]` chunk back to robot units, in place.
    pub fn decode_actions(&self, flat: &mut [f32]) -> Result<()> {
        let (h, d) = (self.cfg.action_horizon, self.cfg.action_dim);
        norm_stats::unnormalize_actions_quantile_with(&self.stats.actions, flat, h, d, self.eps)
            .map_err(|e| anyhow::anyhow!("{e}"))
    }

    pub fn encode(&self, f: &RawFrame) -> Result<Sample> {
        let (images, tokens) = self.encode_observation(&f.images, &f.state, &f.prompt)?;
        Ok(Sample {
            images,
            tokens,
            actions: self.encode_actions(&f.actions)?,
        })
    }
}
