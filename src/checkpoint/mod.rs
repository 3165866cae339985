//! Checkpoint folders as they arrive: config.json in each format we know, format detection, the
//! tensor table over memory-mapped safetensors (weight sets, LoRA, tied embeddings), model sizes
//! read off the tensors, and `compose` (two heads over one backbone from two folders).
//! Everything that reads model files lives here; `model/` only takes a `VarBuilder`.

pub mod compose;
pub mod config;
pub mod formats;
pub mod head_meta;
pub mod shapes;
pub mod tensors;

pub use config::{
    CheckpointConfig, CimleHeadConfig, FlowHeadConfig, HeadsConfig, ModelSpec, PromptStyle,
    RobotLayout,
};
pub use formats::{detect, DetectOptions, Detected, ExpertRole, Format, Missing, TOKENIZER_FIX};
pub use tensors::{Checkpoint, CheckpointError, LoraScale, Naming, TensorTable, WeightSet};
