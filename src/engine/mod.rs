//! The one API the server, the benchmark and the trainer call: observations in, actions out.
//!
//! `Engine::prepare` validates and preprocesses one request (decode, resize, tokenise, normalise)
//! and may run on any thread. `Engine::infer_batch` runs one backbone pass over all prepared
//! requests and each head over its rows; it is meant for dedicated model threads.

mod types;

pub use types::*;

use std::path::Path;

/// A prepared request: validated, preprocessed, ready for the model. Opaque to transports.
pub struct PreparedRequest {
    pub(crate) _private: (),
}

/// Options of `Engine::load`.
#[derive(Clone, Debug, Default)]
pub struct EngineOptions {
    /// Optional separate safetensors file for the cimle head (same tensor names as the expert).
    pub cimle_weights: Option<std::path::PathBuf>,
}

/// The loaded policy: backbone, heads, preprocessing.
pub struct Engine {
    _private: (),
}

impl Engine {
    /// Load a checkpoint directory (config.json, model.safetensors, tokenizer.json, norm stats).
    pub fn load(_dir: &Path, _opts: EngineOptions) -> anyhow::Result<Engine> {
        todo!("engine load: being written")
    }

    pub fn metadata(&self) -> &ModelMetadata {
        todo!()
    }

    /// Validate and preprocess one request. Every bad-input error is an `EngineError` here.
    pub fn prepare(
        &self,
        _obs: &Observation,
        _params: &InferParams,
    ) -> Result<PreparedRequest, EngineError> {
        todo!()
    }

    /// One backbone pass over all requests, then each head over its rows. Results are in request
    /// order. Results do not depend on which other requests share the batch.
    pub fn infer_batch(&self, _reqs: Vec<PreparedRequest>) -> Vec<Result<InferResult, EngineError>> {
        todo!()
    }

    /// Run one dummy batch so the first real request does not pay one-time costs.
    pub fn warmup(&self) -> anyhow::Result<()> {
        todo!()
    }
}
