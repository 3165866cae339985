//! Plain data crossing the engine boundary: what transports hand in and what they get back.
//! Nothing here knows about tensors or wire formats.

use std::collections::BTreeMap;
use std::fmt;

pub use crate::preprocess::image::ImageData;

/// One robot observation, keyed by the model's camera slot names (`base_0_rgb`, ...).
#[derive(Clone, Debug, Default)]
pub struct Observation {
    pub images: BTreeMap<String, ImageData>,
    /// Unnormalised robot state (may be empty for models that take no state).
    pub state: Vec<f32>,
    pub prompt: String,
}

/// Where the initial noise of the action chunk comes from.
#[derive(Clone, Debug, Default)]
pub enum NoiseSource {
    /// Fresh noise from the engine's RNG.
    #[default]
    Random,
    /// Noise from a seeded RNG: the same seed gives the same actions, alone or in any batch.
    Seed(u64),
    /// Explicit noise, `model_horizon x model_action_dim` row-major.
    Explicit(Vec<f32>),
}

/// Per-request choices.
#[derive(Clone, Debug, Default)]
pub struct InferParams {
    /// Head name; `None` means the engine's default head.
    pub head: Option<String>,
    /// Euler steps for the flow head; `None` means the head's default.
    pub flow_steps: Option<u32>,
    pub noise: NoiseSource,
}

/// The result for one request.
#[derive(Clone, Debug)]
pub struct InferResult {
    /// Unnormalised, trimmed actions, row-major `[horizon, action_dim]`.
    pub actions: Vec<f32>,
    pub horizon: usize,
    pub action_dim: usize,
    pub head: String,
    /// Requests that shared this backbone pass.
    pub batch_size: usize,
    /// Wall time of the shared backbone pass and of this request's head pass, seconds.
    pub backbone_s: f64,
    pub head_s: f64,
}

/// Error classes, mapped by transports onto gRPC / HTTP codes.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ErrorCode {
    InvalidArgument,
    NotFound,
    Internal,
}

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct EngineError {
    pub code: ErrorCode,
    pub message: String,
}

impl EngineError {
    pub fn invalid(message: impl Into<String>) -> Self {
        Self {
            code: ErrorCode::InvalidArgument,
            message: message.into(),
        }
    }
    pub fn not_found(message: impl Into<String>) -> Self {
        Self {
            code: ErrorCode::NotFound,
            message: message.into(),
        }
    }
    pub fn internal(message: impl Into<String>) -> Self {
        Self {
            code: ErrorCode::Internal,
            message: message.into(),
        }
    }
}

impl fmt::Display for EngineError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{:?}: {}", self.code, self.message)
    }
}

impl std::error::Error for EngineError {}

/// A head as the metadata describes it.
#[derive(Clone, Debug, Default)]
pub struct HeadInfo {
    pub name: String,
    pub default_steps: u32,
    pub max_steps: u32,
    /// How the action is read: `direct` or `residual` (cimle), `euler` (flow).
    pub output: String,
}

/// What the loaded model expects.
#[derive(Clone, Debug, Default)]
pub struct ModelMetadata {
    pub model_id: String,
    pub heads: Vec<HeadInfo>,
    pub default_head: String,
    /// Action width after trimming to the robot, and the chunk length.
    pub action_dim: usize,
    pub horizon: usize,
    /// The model's padded action width (the shape of explicit noise is `horizon x model_action_dim`).
    pub model_action_dim: usize,
    /// Camera slot names in order, and the ones that must be present.
    pub cameras: Vec<String>,
    pub required_cameras: Vec<String>,
    pub image_height: usize,
    pub image_width: usize,
    /// Expected state length (0: no state).
    pub state_dim: usize,
    pub max_prompt_tokens: usize,
    pub max_flow_steps: u32,
    /// Robot preset of the checkpoint ("droid", "libero", "generic", "point2d", "lerobot").
    pub robot: String,
    /// The checkpoint format detected (`checkpoint::Format::as_str`).
    pub checkpoint_format: String,
    /// Which weights are served: `main`, `ema` or `single` (a file with one set).
    pub weights: String,
    /// The compute dtype, `f32` or `bf16` (`--dtype`, or the machine's default).
    pub dtype: String,
}
