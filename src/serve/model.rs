//! What the server needs from a policy. The server is generic over it so the batching and the
//! transports can be tested with a deterministic model, and so tests can wrap the real engine
//! (e.g. to hold warm-up) without the server knowing.

use crate::engine::{
    Engine, EngineError, InferParams, InferResult, ModelMetadata, Observation, PreparedRequest,
    ValidationError,
};

/// What the server needs of a model: metadata, per-request preparation off the model thread, and
/// batched inference on it. The engine implements it; tests use a stand-in (`testing`).
pub trait PolicyModel: Send + Sync + 'static {
    /// A validated, preprocessed request, ready for `infer_batch`.
    type Prepared: Send + 'static;

    /// What the model serves (heads, cameras, shapes), for validation and the metadata call.
    fn metadata(&self) -> &ModelMetadata;

    /// Validate and preprocess one request (CPU only; runs on a blocking pool thread). The
    /// model-level checks are `engine::validation::check`'s, whatever the model.
    fn prepare(
        &self,
        obs: &Observation,
        params: &InferParams,
    ) -> Result<Self::Prepared, ValidationError>;

    /// Run one batch; one result per request, in order. Blocking: called on model threads only.
    fn infer_batch(&self, reqs: Vec<Self::Prepared>) -> Vec<Result<InferResult, EngineError>>;

    /// Pay one-time costs before the server reports ready.
    fn warmup(&self) -> anyhow::Result<()>;
}

impl PolicyModel for Engine {
    type Prepared = PreparedRequest;

    fn metadata(&self) -> &ModelMetadata {
        Engine::metadata(self)
    }
    fn prepare(
        &self,
        obs: &Observation,
        params: &InferParams,
    ) -> Result<PreparedRequest, ValidationError> {
        Engine::prepare(self, obs, params)
    }
    fn infer_batch(&self, reqs: Vec<PreparedRequest>) -> Vec<Result<InferResult, EngineError>> {
        Engine::infer_batch(self, reqs)
    }
    fn warmup(&self) -> anyhow::Result<()> {
        Engine::warmup(self)
    }
}
