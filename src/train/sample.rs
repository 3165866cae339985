//! One training example in the model's input space, and the encoder that turns raw frames
//! (camera images, robot state, task text, action chunk) into it with exactly the engine's
//! preprocessing: resize-with-pad to [-1, 1], the pi0.5 prompt with the discretised state,
//! quantile-normalised actions padded to the model's action width.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{bail, Context, Result};

use crate::engine::CheckpointConfig;
use crate::model::Pi05Config;
use crate::preprocess::image::RgbImage;
use crate::preprocess::norm_stats::NormStats;
use crate::preprocess::pipeline::Preprocessor;
pub use crate::preprocess::pipeline::SlotImages;
use crate::preprocess::robot::MODEL_SLOTS;
use crate::preprocess::tokenizer::PromptTokenizer;

/// One training example, preprocessed as serving would preprocess the same observation.
#[derive(Clone, Debug)]
pub struct Sample {
    /// CHW [-1, 1] pixels per model camera slot (`MODEL_SLOTS` order); `None` when absent.
    pub images: Vec<Option<Vec<f32>>>,
    /// The prompt's token ids, BOS first, unpadded.
    pub tokens: Vec<u32>,
    /// Normalised actions, row-major `[H, action_dim]` (padding dims zero).
    pub actions: Vec<f32>,
}

/// A raw frame as a dataset stores it.
#[derive(Clone, Debug)]
pub struct RawFrame {
    /// Images by model slot name.
    pub images: BTreeMap<String, RgbImage>,
    /// The robot state, unnormalised.
    pub state: Vec<f32>,
    /// The task text.
    pub prompt: String,
    /// `H` rows of robot actions (unnormalised).
    pub actions: Vec<Vec<f32>>,
}

/// The preprocessing of one checkpoint directory: the engine's own [`Preprocessor`], built the
/// same way (`engine::preprocessor`), so training sees exactly the inputs serving does.
pub struct SampleEncoder {
    /// The checkpoint's resolved model configuration.
    pub cfg: Pi05Config,
    pre: Preprocessor,
}

impl SampleEncoder {
    /// The encoder of the checkpoint in `dir` (its config, tokenizer and norm stats). Errors
    /// when the config names no norm stats: training targets must be normalised.
    pub fn from_checkpoint(dir: &Path) -> Result<Self> {
        let ck = CheckpointConfig::load(dir)?;
        let cfg = ck.model.resolve()?;
        let tok_path = dir.join(&ck.tokenizer);
        let tokenizer = PromptTokenizer::from_file(&tok_path, ck.max_token_len)
            .with_context(|| format!("tokenizer {}", tok_path.display()))?;
        let ns = ck
            .norm_stats
            .as_ref()
            .with_context(|| format!("{} has no norm stats; training needs them", dir.display()))?;
        let (stats, src) = NormStats::load_file_with_source(&dir.join(ns))?;
        let pre =
            crate::engine::preprocessor(&ck, &cfg, tokenizer, Some(stats), src.quantile_eps());
        Ok(Self { cfg, pre })
    }

    /// The shared preprocessing.
    pub fn preprocessor(&self) -> &Preprocessor {
        &self.pre
    }

    /// The norm stats (always present for training).
    pub fn stats(&self) -> &NormStats {
        self.pre.stats().expect("checked in from_checkpoint")
    }

    /// Camera images (by model slot) and prompt tokens, as the engine prepares them.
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
        let pix = self.pre.images(|slot| images.get(slot));
        let tokens = self.pre.tokens(state, task)?;
        Ok((pix, tokens))
    }

    /// Quantile-normalise an action chunk and pad it to `[H, action_dim]`.
    pub fn encode_actions(&self, actions: &[Vec<f32>]) -> Result<Vec<f32>> {
        Ok(self.pre.encode_actions(actions)?)
    }

    /// Map a normalised `[H, action_dim]` chunk back to robot units, in place.
    pub fn decode_actions(&self, flat: &mut [f32]) -> Result<()> {
        Ok(self.pre.decode_actions(flat)?)
    }

    /// The sample of one raw frame: its images, prompt tokens and normalised action chunk.
    pub fn encode(&self, f: &RawFrame) -> Result<Sample> {
        let (images, tokens) = self.encode_observation(&f.images, &f.state, &f.prompt)?;
        Ok(Sample {
            images,
            tokens,
            actions: self.encode_actions(&f.actions)?,
        })
    }
}
