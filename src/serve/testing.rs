//! A deterministic stand-in model and request builders, for the server's own tests and for
//! integration tests that exercise transports without real weights. Not used in production paths.

use std::collections::HashMap;
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::{Condvar, Mutex};
use std::time::Duration;

use super::model::PolicyModel;
use super::pb;
use crate::engine::{
    validation, EngineError, HeadInfo, ImageData, InferParams, InferResult, ModelMetadata,
    NoiseSource, Observation, ValidationError,
};
use crate::preprocess::PreprocessError;

/// Metadata of the stand-in: two heads, three camera slots (two required), 8-d state, 4 x 8 chunk
/// trimmed to 7 actions.
pub fn test_metadata() -> ModelMetadata {
    ModelMetadata {
        model_id: "fake-model".into(),
        heads: vec![
            HeadInfo {
                name: "cimle".into(),
                default_steps: 1,
                max_steps: 1,
                output: "direct".into(),
            },
            HeadInfo {
                name: "flow".into(),
                default_steps: 10,
                max_steps: 10,
                output: "euler".into(),
            },
        ],
        default_head: "cimle".into(),
        action_dim: 7,
        horizon: 4,
        model_action_dim: 8,
        cameras: vec![
            "base_0_rgb".into(),
            "left_wrist_0_rgb".into(),
            "right_wrist_0_rgb".into(),
        ],
        required_cameras: vec!["base_0_rgb".into(), "left_wrist_0_rgb".into()],
        image_height: 16,
        image_width: 16,
        state_dim: 8,
        max_prompt_tokens: 48,
        max_flow_steps: 10,
        robot: "droid".into(),
        device: "cpu".into(),
        dtype: "f32".into(),
        ..Default::default()
    }
}

/// A valid request for `test_metadata()`: two raw 16x16 views, 8-d state, a prompt.
pub fn good_request() -> pb::InferRequest {
    let raw = |v: u8| pb::Image {
        data: Some(pb::image::Data::Raw(pb::RawImage {
            height: 16,
            width: 16,
            data: vec![v; 16 * 16 * 3],
        })),
    };
    let mut images = HashMap::new();
    images.insert("base_0_rgb".to_string(), raw(10));
    images.insert("left_wrist_0_rgb".to_string(), raw(20));
    pb::InferRequest {
        request_id: "r".into(),
        images,
        state: vec![0.5; 8],
        prompt: "pick up the cup".into(),
        ..Default::default()
    }
}

/// What the stand-in's `prepare` produced.
#[derive(Debug)]
pub struct FakePrepared {
    base: f32,
    head: String,
    steps: u32,
}

/// A deterministic model: actions depend only on the request (seed or explicit noise, state,
/// steps), never on the batch, like the real engine promises. It can simulate compute time and
/// hold its warm-up until released.
pub struct FakeModel {
    meta: ModelMetadata,
    /// Simulated time per batch plus per row.
    pub batch_cost: Duration,
    /// Simulated time per row of a batch.
    pub row_cost: Duration,
    batches: Mutex<Vec<usize>>,
    warm_gate: Mutex<bool>,
    warm_cv: Condvar,
    fresh: AtomicU64,
}

impl FakeModel {
    /// A stand-in with the test metadata, no simulated cost, warm-up not held.
    pub fn new() -> Self {
        Self {
            meta: test_metadata(),
            batch_cost: Duration::ZERO,
            row_cost: Duration::ZERO,
            batches: Mutex::new(vec![]),
            warm_gate: Mutex::new(false),
            warm_cv: Condvar::new(),
            fresh: AtomicU64::new(1),
        }
    }

    /// Compute time per batch and per row.
    pub fn with_cost(mut self, batch: Duration, row: Duration) -> Self {
        self.batch_cost = batch;
        self.row_cost = row;
        self
    }

    /// `warmup()` blocks until `release_warmup()`.
    pub fn with_held_warmup(self) -> Self {
        *self.warm_gate.lock().unwrap() = true;
        self
    }

    /// Lets a held `warmup()` finish.
    pub fn release_warmup(&self) {
        *self.warm_gate.lock().unwrap() = false;
        self.warm_cv.notify_all();
    }

    /// Sizes of the batches run so far.
    pub fn batch_sizes(&self) -> Vec<usize> {
        self.batches.lock().unwrap().clone()
    }

    /// The actions the stand-in returns for a request with this seed, state and steps.
    pub fn expected_actions(
        seed: u64,
        state0: f32,
        steps: u32,
        horizon: usize,
        dim: usize,
    ) -> Vec<f32> {
        let base = (seed % 1000) as f32 + state0 + steps as f32 * 0.01;
        (0..horizon * dim)
            .map(|i| base + i as f32 * 0.001)
            .collect()
    }
}

impl Default for FakeModel {
    fn default() -> Self {
        Self::new()
    }
}

impl PolicyModel for FakeModel {
    type Prepared = FakePrepared;

    fn metadata(&self) -> &ModelMetadata {
        &self.meta
    }

    fn prepare(
        &self,
        obs: &Observation,
        params: &InferParams,
    ) -> Result<FakePrepared, ValidationError> {
        // The engine's own model-level rules, so transport tests see exactly its answers.
        let head = validation::check(&self.meta, obs, params)?;
        for (name, img) in &obs.images {
            if let ImageData::Encoded(bytes) = img {
                image::load_from_memory(bytes).map_err(|e| {
                    ValidationError::Image(PreprocessError::new(format!(
                        "camera `{name}`: image could not be decoded: {e}"
                    )))
                })?;
            }
        }
        let head = self.meta.heads[head].name.clone();
        let steps = if head == "flow" {
            params.flow_steps.unwrap_or(10)
        } else {
            1
        };
        let seed = match &params.noise {
            NoiseSource::Seed(s) => *s,
            NoiseSource::Explicit(v) => v.iter().map(|x| x.to_bits() as u64).sum(),
            NoiseSource::Random => self.fresh.fetch_add(1, Ordering::Relaxed),
        };
        let base = FakeModel::expected_actions(
            seed,
            obs.state.first().copied().unwrap_or(0.0),
            steps,
            1,
            1,
        )[0];
        Ok(FakePrepared { base, head, steps })
    }

    fn infer_batch(&self, reqs: Vec<FakePrepared>) -> Vec<Result<InferResult, EngineError>> {
        let n = reqs.len();
        std::thread::sleep(self.batch_cost + self.row_cost * n as u32);
        self.batches.lock().unwrap().push(n);
        let (h, d) = (self.meta.horizon, self.meta.action_dim);
        reqs.into_iter()
            .map(|p| {
                let _ = p.steps;
                Ok(InferResult {
                    actions: (0..h * d).map(|i| p.base + i as f32 * 0.001).collect(),
                    horizon: h,
                    action_dim: d,
                    head: p.head,
                    batch_size: n,
                    backbone_s: self.batch_cost.as_secs_f64(),
                    head_s: self.row_cost.as_secs_f64(),
                })
            })
            .collect()
    }

    fn warmup(&self) -> anyhow::Result<()> {
        let mut held = self.warm_gate.lock().unwrap();
        while *held {
            held = self.warm_cv.wait(held).unwrap();
        }
        Ok(())
    }
}
