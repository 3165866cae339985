//! The one preprocessing pipeline between a raw observation and the model's inputs, and between
//! the model's normalised action chunk and robot units. The engine (serving) and the trainer both
//! build one from a checkpoint and call it, so a head is served through exactly the preprocessing
//! it was trained with: resize-with-pad to `[-1, 1]` CHW per camera slot, the pi0.5 prompt with
//! the discretised state, tokenisation, and quantile (un)normalisation of actions.

use super::error::PreprocessError;
use super::image::{resize_with_pad, to_chw_unit, RgbImage};
use super::norm_stats::{NormStats, Normalizer, QuantileEps};
use super::prompt::{self, PromptFormat};
use super::robot::MODEL_SLOTS;
use super::tokenizer::PromptTokenizer;

/// CHW `[-1, 1]` pixels per model camera slot (`MODEL_SLOTS` order); `None` for an absent camera.
pub type SlotImages = Vec<Option<Vec<f32>>>;

/// How the prompt is laid out (a checkpoint's choice).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct PromptLayout {
    /// pi0.5 writes the discretised state into the prompt.
    pub state_in_prompt: bool,
    /// Zero-pad the normalised state to this length before discretising (LeRobot).
    pub state_pad_to: Option<usize>,
    /// Whose prompt text to follow where openpi and LeRobot differ (prompts without state).
    pub format: PromptFormat,
}

/// The sizes the model takes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct ModelShape {
    /// Square input side of the vision tower.
    pub image_size: u32,
    /// Action chunk length H (rows per chunk).
    pub horizon: usize,
    /// Padded action width D (values per row; robot actions fill the first dims).
    pub action_dim: usize,
}

/// Preprocessing of one checkpoint.
pub struct Preprocessor {
    shape: ModelShape,
    layout: PromptLayout,
    tokenizer: PromptTokenizer,
    stats: Option<NormStats>,
    eps: QuantileEps,
}

impl Preprocessor {
    /// Preprocessing with these sizes, prompt layout and tokenizer. Without `stats`, a prompt
    /// that carries the state and [`Self::encode_actions`] are errors, and decoded actions stay
    /// in the model's normalised space. `eps` is the range rule of whoever wrote the stats.
    pub fn new(
        shape: ModelShape,
        layout: PromptLayout,
        tokenizer: PromptTokenizer,
        stats: Option<NormStats>,
        eps: QuantileEps,
    ) -> Self {
        Self {
            shape,
            layout,
            tokenizer,
            stats,
            eps,
        }
    }

    /// The model's input and output sizes.
    pub fn shape(&self) -> ModelShape {
        self.shape
    }
    /// The checkpoint's prompt layout.
    pub fn layout(&self) -> PromptLayout {
        self.layout
    }
    /// The prompt tokenizer.
    pub fn tokenizer(&self) -> &PromptTokenizer {
        &self.tokenizer
    }
    /// The normalisation statistics; `None` when the checkpoint has none.
    pub fn stats(&self) -> Option<&NormStats> {
        self.stats.as_ref()
    }
    /// The quantile range rule applied with [`Self::stats`].
    pub fn quantile_eps(&self) -> QuantileEps {
        self.eps
    }

    /// Each model slot's view, resized with padding to the model's side and scaled to `[-1, 1]`.
    pub fn images<'a, F>(&self, view: F) -> SlotImages
    where
        F: Fn(&str) -> Option<&'a RgbImage>,
    {
        let s = self.shape.image_size;
        MODEL_SLOTS
            .iter()
            .map(|slot| view(slot).map(|im| to_chw_unit(&resize_with_pad(im, s, s))))
            .collect()
    }

    /// The prompt's token ids: the task and, when the layout carries it, the discretised state.
    pub fn tokens(&self, state: &[f32], task: &str) -> Result<Vec<u32>, PreprocessError> {
        let bins = if self.layout.state_in_prompt && !state.is_empty() {
            let st = self
                .stats
                .as_ref()
                .and_then(|s| s.state.as_ref())
                .ok_or_else(|| {
                    PreprocessError::new(
                        "the prompt carries the normalised state, but the norm stats have no state",
                    )
                })?;
            Some(prompt::pi05_state_bins(
                st,
                state,
                self.eps,
                self.layout.state_pad_to,
            )?)
        } else {
            None
        };
        let segments = prompt::pi05_prompt_segments(task, bins.as_deref(), self.layout.format);
        self.tokenizer.encode_segments(&segments)
    }

    /// Quantile-normalise an action chunk (`H` rows of robot actions) and pad it to `[H, D]`.
    pub fn encode_actions(&self, rows: &[Vec<f32>]) -> Result<Vec<f32>, PreprocessError> {
        let (h, d) = (self.shape.horizon, self.shape.action_dim);
        if rows.len() != h {
            return Err(PreprocessError::new(format!(
                "action chunk has {} rows, the model's horizon is {h}",
                rows.len()
            )));
        }
        let stats = self
            .stats
            .as_ref()
            .ok_or_else(|| PreprocessError::new("no norm stats: actions cannot be normalised"))?;
        let mut out = vec![0f32; h * d];
        for (r, row) in rows.iter().enumerate() {
            if row.len() > d {
                return Err(PreprocessError::new(format!(
                    "action has {} dims, the model takes {d}",
                    row.len()
                )));
            }
            let n = Normalizer::new(self.eps).normalize(&stats.actions, row)?;
            out[r * d..r * d + n.len()].copy_from_slice(&n);
        }
        Ok(out)
    }

    /// Map a normalised `[H, D]` chunk back to robot units in place (unchanged without stats:
    /// actions then stay in the model's normalised space).
    pub fn decode_actions(&self, flat: &mut [f32]) -> Result<(), PreprocessError> {
        let Some(stats) = &self.stats else {
            return Ok(());
        };
        let (h, d) = (self.shape.horizon, self.shape.action_dim);
        Normalizer::new(self.eps).unnormalize_actions(&stats.actions, flat, h, d)
    }
}
