//! The one API the server, the benchmark and the trainer call: observations in, actions out.
//!
//! `Engine::prepare` validates and preprocesses one request (decode, resize, tokenise, normalise,
//! draw noise) and may run on any thread. `Engine::infer_batch` runs one backbone pass over all
//! prepared requests and each head over its rows; it blocks, so it belongs on model threads.

pub mod builtin;
mod config;
pub mod demo;
mod noise;
mod types;

pub use config::{
    CheckpointConfig, CimleHeadConfig, FlowHeadConfig, HeadsConfig, ModelSpec, PromptStyle,
};
pub use noise::MAX_ABS_NOISE;
pub use types::*;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{bail, Context, Result};
use candle_core::{DType, Device, Tensor};

use crate::model::weights::{Checkpoint, Part};
use crate::model::{ActionHead, CimleHead, FlowHead, Pi05Backbone, Pi05Config, PrefixInputs};
use crate::preprocess::image as img;
use crate::preprocess::norm_stats::{self, NormStats, QuantileEps};
use crate::preprocess::prompt::{self, PromptFormat};
use crate::preprocess::robot::{RobotPreset, MODEL_SLOTS};
use crate::preprocess::tokenizer::PromptTokenizer;

/// The built-in default model: the trained miniature (`imle-vla mini-task reproduce
/// --default-model assets/default-model`), shipped in the source tree.
pub fn default_model_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("assets/default-model")
}

/// Options of `Engine::load` that are not part of the checkpoint.
#[derive(Clone, Debug, Default)]
pub struct EngineOptions {
    /// A cimle head file that replaces the one config.json names.
    pub cimle_weights: Option<PathBuf>,
    /// A robot preset that replaces the one config.json names.
    pub robot: Option<String>,
    /// A tokenizer.json to use instead of the checkpoint's.
    pub tokenizer: Option<PathBuf>,
    /// Run on the CPU even in a CUDA build.
    pub force_cpu: bool,
    /// Most valid prefix positions per backbone pass (`Pi05Backbone::prefix_grouped`); a batch
    /// with more runs its prefix in several passes. `None` or 0: one pass for the whole batch.
    pub prefix_group_tokens: Option<usize>,
}

/// Valid prefix positions per pass that `imle-vla bench` compares one pass against. Passes of
/// about one DROID-sized observation (552 positions) were faster on 2 cores while attention
/// materialised its logits (batch-8 backbone 1056 ms grouped against 1194 ms in one pass); with
/// the fused CPU attention one pass is as fast or faster (871 against 923 ms; MKL 473 against
/// 645 ms: docs/bench-results-fused.txt), so the engine now runs one pass unless told otherwise.
pub const COMPARED_PREFIX_GROUP_TOKENS: usize = 1024;

/// A prepared request: validated, preprocessed, ready for the model. Opaque to transports.
pub struct PreparedRequest {
    head: usize,
    steps: Option<u32>,
    /// CHW [-1, 1] pixels per camera slot; `None` for an absent camera.
    images: Vec<Option<Vec<f32>>>,
    tokens: Vec<u32>,
    noise: Vec<f32>,
}

impl PreparedRequest {
    pub fn head_index(&self) -> usize {
        self.head
    }
}

/// The loaded policy: backbone, heads, preprocessing.
pub struct Engine {
    cfg: Pi05Config,
    backbone: Pi05Backbone,
    heads: Vec<Box<dyn ActionHead>>,
    default_head: usize,
    tokenizer: PromptTokenizer,
    stats: Option<NormStats>,
    quantile_eps: QuantileEps,
    robot: RobotPreset,
    state_in_prompt: bool,
    state_pad_to: Option<usize>,
    prompt_format: PromptFormat,
    metadata: ModelMetadata,
    device: Device,
    prefix_group_tokens: usize,
}

fn device_and_dtype(force_cpu: bool) -> Result<(Device, DType)> {
    if !force_cpu && cfg!(feature = "cuda") {
        // bf16 weights and activations on the GPU; norms and softmax still accumulate in f32.
        let dev = Device::new_cuda(0).context("CUDA build, but no usable GPU (use --cpu)")?;
        return Ok((dev, DType::BF16));
    }
    Ok((Device::Cpu, DType::F32))
}

impl Engine {
    /// Load a checkpoint directory: config.json, the weights, tokenizer.json, norm stats.
    pub fn load(dir: &Path, opts: EngineOptions) -> Result<Engine> {
        let ck = CheckpointConfig::load(dir)?;
        let cfg = ck.model.resolve()?;
        let (device, dtype) = device_and_dtype(opts.force_cpu)?;
        let weights = dir.join(&ck.weights);
        let main = Checkpoint::open(&weights, &cfg, None)?;
        for name in &main.ignored {
            tracing::debug!(tensor = %name, "unused tensor in checkpoint");
        }
        let backbone = main.backbone(&cfg, dtype, &device)?;

        // Each head's expert comes from its own file when one is named, else from the main file.
        let expert_from = |file: Option<&str>, override_path: Option<&Path>| -> Result<_> {
            let path = match (override_path, file) {
                (Some(p), _) => p.to_path_buf(),
                (None, Some(f)) => dir.join(f),
                (None, None) => return Ok(main.expert(&cfg, dtype, &device)?),
            };
            let head_ck = Checkpoint::open(&path, &cfg, Some(Part::Head))?;
            Ok(head_ck.expert(&cfg, dtype, &device)?)
        };
        let mut heads: Vec<Box<dyn ActionHead>> = Vec::new();
        if let Some(c) = &ck.heads.cimle {
            let expert = expert_from(c.weights.as_deref(), opts.cimle_weights.as_deref())
                .context("loading the cimle head")?;
            heads.push(Box::new(CimleHead::new("cimle", expert, c.output)?));
        }
        if let Some(f) = &ck.heads.flow {
            let expert =
                expert_from(f.weights.as_deref(), None).context("loading the flow head")?;
            heads.push(Box::new(FlowHead::new(
                "flow",
                expert,
                f.default_steps,
                f.max_steps,
            )?));
        }
        if heads.is_empty() {
            bail!("config.json enables no head");
        }
        let default_name = ck
            .default_head
            .clone()
            .unwrap_or_else(|| heads[0].name().to_string());
        let default_head = heads
            .iter()
            .position(|h| h.name() == default_name)
            .with_context(|| format!("default_head `{default_name}` is not an enabled head"))?;

        let tok_path = opts
            .tokenizer
            .clone()
            .unwrap_or_else(|| dir.join(&ck.tokenizer));
        if !tok_path.is_file() {
            bail!(
                "no tokenizer at {}: put PaliGemma's tokenizer.json beside the weights (LeRobot and \
                 openpi checkpoints do not ship it) or pass --tokenizer",
                tok_path.display()
            );
        }
        let tokenizer = PromptTokenizer::from_file(&tok_path, ck.max_token_len)
            .map_err(|e| anyhow::anyhow!("tokenizer {}: {e}", tok_path.display()))?;
        if tokenizer.vocab_size() > cfg.vocab_size {
            bail!(
                "tokenizer {} has {} tokens but the model's vocabulary is {}",
                tok_path.display(),
                tokenizer.vocab_size(),
                cfg.vocab_size
            );
        }
        let (stats, quantile_eps) = match NormStats::load_dir_with_source(dir)
            .map_err(|e| anyhow::anyhow!("norm stats in {}: {e}", dir.display()))?
        {
            Some((s, src)) => (Some(s), src.quantile_eps()),
            None => (None, QuantileEps::Openpi),
        };
        let robot_name = opts.robot.clone().unwrap_or_else(|| ck.robot.clone());
        let mut robot = RobotPreset::by_name(&robot_name).map_err(|e| anyhow::anyhow!("{e}"))?;
        if robot.action_dim == 0 || robot.action_dim > cfg.action_dim {
            robot.action_dim = cfg.action_dim;
        }
        if ck.state_in_prompt && robot.state_dim() > 0 {
            match stats.as_ref().and_then(|s| s.state.as_ref()) {
                Some(s) if s.q01.as_ref().map_or(0, |q| q.len()) >= robot.state_dim() => {}
                _ => bail!(
                    "the prompt carries the normalised state, but {} has no state q01/q99 stats for {} values",
                    dir.display(),
                    robot.state_dim()
                ),
            }
        }
        if stats.is_none() {
            tracing::warn!(dir = %dir.display(), "no norm stats: actions are returned in the model's normalised space");
        }

        let metadata = ModelMetadata {
            model_id: ck.model_id.clone(),
            heads: heads
                .iter()
                .map(|h| HeadInfo {
                    name: h.name().into(),
                    default_steps: h.default_steps(),
                    max_steps: h.max_steps(),
                })
                .collect(),
            default_head: heads[default_head].name().to_string(),
            action_dim: robot.action_dim,
            horizon: cfg.action_horizon,
            model_action_dim: cfg.action_dim,
            cameras: MODEL_SLOTS.iter().map(|s| s.to_string()).collect(),
            required_cameras: robot.cameras.iter().map(|(_, s)| s.clone()).collect(),
            image_height: cfg.vision.image_size,
            image_width: cfg.vision.image_size,
            state_dim: robot.state_dim(),
            max_prompt_tokens: ck.max_token_len,
            max_flow_steps: heads.iter().map(|h| h.max_steps()).max().unwrap_or(1),
            robot: robot.name.clone(),
        };
        Ok(Engine {
            cfg,
            backbone,
            heads,
            default_head,
            tokenizer,
            stats,
            quantile_eps,
            robot,
            state_in_prompt: ck.state_in_prompt,
            state_pad_to: ck.state_pad_to,
            prompt_format: match ck.prompt_style {
                PromptStyle::Openpi => PromptFormat::Openpi,
                PromptStyle::Lerobot => PromptFormat::LeRobot,
            },
            metadata,
            prefix_group_tokens: match opts.prefix_group_tokens {
                Some(0) | None => usize::MAX,
                Some(n) => n,
            },
            device,
        })
    }

    pub fn metadata(&self) -> &ModelMetadata {
        &self.metadata
    }

    pub fn config(&self) -> &Pi05Config {
        &self.cfg
    }

    pub fn robot(&self) -> &RobotPreset {
        &self.robot
    }

    pub fn backbone(&self) -> &Pi05Backbone {
        &self.backbone
    }

    /// Index of a head by name (`None`: the default head).
    pub fn head_index(&self, name: Option<&str>) -> Result<usize, EngineError> {
        match name {
            None | Some("") => Ok(self.default_head),
            Some(n) => self
                .heads
                .iter()
                .position(|h| h.name() == n)
                .ok_or_else(|| {
                    let known: Vec<&str> = self.heads.iter().map(|h| h.name()).collect();
                    EngineError::not_found(format!(
                        "unknown head `{n}`; this model has: {}",
                        known.join(", ")
                    ))
                }),
        }
    }

    /// Validate and preprocess one request. Every bad-input error is an `EngineError` here.
    pub fn prepare(
        &self,
        obs: &Observation,
        params: &InferParams,
    ) -> Result<PreparedRequest, EngineError> {
        let head = self.head_index(params.head.as_deref())?;
        let h = &self.heads[head];
        if let Some(s) = params.flow_steps {
            if s == 0 || s > h.max_steps() {
                return Err(EngineError::invalid(format!(
                    "flow_steps {s} outside 1..={} for head `{}`",
                    h.max_steps(),
                    h.name()
                )));
            }
        }
        for name in obs.images.keys() {
            if !MODEL_SLOTS.contains(&name.as_str()) {
                return Err(EngineError::invalid(format!(
                    "unknown camera `{name}`; cameras are: {}",
                    MODEL_SLOTS.join(", ")
                )));
            }
        }
        for required in &self.metadata.required_cameras {
            if !obs.images.contains_key(required) {
                return Err(EngineError::invalid(format!(
                    "camera `{required}` is required but missing"
                )));
            }
        }
        let size = self.cfg.vision.image_size as u32;
        let mut images = Vec::with_capacity(MODEL_SLOTS.len());
        for slot in MODEL_SLOTS {
            images.push(match obs.images.get(slot) {
                None => None,
                Some(data) => {
                    let rgb =
                        img::decode(data, slot).map_err(|e| EngineError::invalid(e.to_string()))?;
                    Some(img::to_chw_unit(&img::resize_with_pad(&rgb, size, size)))
                }
            });
        }

        let want = self.metadata.state_dim;
        if obs.state.len() != want {
            return Err(EngineError::invalid(format!(
                "state has {} values, expected {want} ({})",
                obs.state.len(),
                self.robot.name
            )));
        }
        if let Some(i) = obs.state.iter().position(|x| !x.is_finite()) {
            return Err(EngineError::invalid(format!(
                "state value {i} is not finite ({})",
                obs.state[i]
            )));
        }
        let bins = if self.state_in_prompt && want > 0 {
            let stats = self
                .stats
                .as_ref()
                .and_then(|s| s.state.as_ref())
                .ok_or_else(|| {
                    EngineError::internal("state stats missing (checked at load)".to_string())
                })?;
            Some(
                prompt::pi05_state_bins(stats, &obs.state, self.quantile_eps, self.state_pad_to)
                    .map_err(|e| EngineError::invalid(e.to_string()))?,
            )
        } else {
            None
        };
        if obs.prompt.trim().is_empty() {
            return Err(EngineError::invalid("prompt is empty"));
        }
        let segments =
            prompt::pi05_prompt_segments(&obs.prompt, bins.as_deref(), self.prompt_format);
        let tokens = self
            .tokenizer
            .encode_segments(&segments)
            .map_err(|e| EngineError::invalid(e.to_string()))?;
        let noise = noise::draw(&params.noise, self.cfg.action_horizon * self.cfg.action_dim)?;
        Ok(PreparedRequest {
            head,
            steps: params.flow_steps,
            images,
            tokens,
            noise,
        })
    }

    /// One backbone pass over all requests, then each head over its rows. Results are in request
    /// order. A request's result does not depend on which other requests share the batch.
    pub fn infer_batch(&self, reqs: Vec<PreparedRequest>) -> Vec<Result<InferResult, EngineError>> {
        let n = reqs.len();
        match self.run_batch(reqs) {
            Ok(results) => results,
            Err(e) => {
                tracing::error!(error = %e, "model failure");
                (0..n)
                    .map(|_| Err(EngineError::internal(format!("model failure: {e}"))))
                    .collect()
            }
        }
    }

    /// Runs the batch; an `Err` is a failure of the whole batch, an `Err` row a failure of that
    /// request alone (non-finite actions).
    fn run_batch(
        &self,
        reqs: Vec<PreparedRequest>,
    ) -> Result<Vec<Result<InferResult, EngineError>>> {
        let n = reqs.len();
        if n == 0 {
            return Ok(Vec::new());
        }
        // Rows ordered by (head, steps) so each head pass reads a contiguous view of the cache.
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by_key(|&i| (reqs[i].head, reqs[i].steps));
        let s = self.cfg.vision.image_size;
        let mut pixels = Vec::new();
        let mut per_obs = Vec::with_capacity(n);
        let mut tokens = Vec::with_capacity(n);
        for &i in &order {
            let r = &reqs[i];
            let present: Vec<&Vec<f32>> = r.images.iter().flatten().collect();
            per_obs.push(present.len());
            for p in present {
                pixels.extend_from_slice(p);
            }
            tokens.push(r.tokens.clone());
        }
        let n_img: usize = per_obs.iter().sum();
        let images = if n_img > 0 {
            Some(Tensor::from_vec(pixels, (n_img, 3, s, s), &self.device)?)
        } else {
            None
        };
        let t0 = Instant::now();
        let cache = self.backbone.prefix_grouped(
            &PrefixInputs {
                images: images.as_ref(),
                images_per_obs: &per_obs,
                tokens: &tokens,
            },
            self.prefix_group_tokens,
        )?;
        let backbone_s = t0.elapsed().as_secs_f64();

        let (hz, d) = (self.cfg.action_horizon, self.cfg.action_dim);
        let mut out: Vec<Option<Result<InferResult, EngineError>>> = (0..n).map(|_| None).collect();
        let mut start = 0;
        while start < n {
            let key = (reqs[order[start]].head, reqs[order[start]].steps);
            let len = order[start..]
                .iter()
                .take_while(|&&i| (reqs[i].head, reqs[i].steps) == key)
                .count();
            let rows = &order[start..start + len];
            let head = &self.heads[key.0];
            let t1 = Instant::now();
            let view = cache.narrow(start, len)?;
            let ctx = head.expert().suffix_context(&view, 1)?;
            let mut z = Vec::with_capacity(len * hz * d);
            for &i in rows {
                z.extend_from_slice(&reqs[i].noise);
            }
            let z = Tensor::from_vec(z, (len, hz, d), &self.device)?;
            let actions = head
                .sample(&ctx, &z, key.1)?
                .to_dtype(DType::F32)?
                .to_vec3::<f32>()?;
            let head_s = t1.elapsed().as_secs_f64();
            for (row, &i) in actions.into_iter().zip(rows) {
                let mut flat: Vec<f32> = row.into_iter().flatten().collect();
                if let Some(stats) = &self.stats {
                    norm_stats::unnormalize_actions_quantile_with(
                        &stats.actions,
                        &mut flat,
                        hz,
                        d,
                        self.quantile_eps,
                    )
                    .map_err(|e| anyhow::anyhow!("{e}"))?;
                }
                let actions = norm_stats::trim_actions(&flat, hz, d, self.robot.action_dim);
                // A robot must never receive NaN or infinity as a command. Rows are independent
                // (padding is masked), so one bad row fails alone and the others are served.
                out[i] = Some(match actions.iter().position(|v| !v.is_finite()) {
                    Some(k) => {
                        tracing::error!(
                            head = head.name(),
                            value = actions[k],
                            index = k,
                            "the model produced a non-finite action; answering INTERNAL"
                        );
                        Err(EngineError::internal(format!(
                            "the model produced a non-finite action ({} at index {k} of the \
                             chunk, head `{}`); nothing was returned",
                            actions[k],
                            head.name()
                        )))
                    }
                    None => Ok(InferResult {
                        actions,
                        horizon: hz,
                        action_dim: self.robot.action_dim,
                        head: head.name().to_string(),
                        batch_size: n,
                        backbone_s,
                        head_s,
                    }),
                });
            }
            start += len;
        }
        // Every row belongs to exactly one (head, steps) group; a gap would be an engine bug,
        // reported as an error rather than a panic on the model thread.
        out.into_iter()
            .map(|r| r.ok_or_else(|| anyhow::anyhow!("a batch row was left without a result")))
            .collect()
    }

    /// A valid observation for this model (grey images on the required cameras, zero state).
    pub fn example_observation(&self) -> Observation {
        let s = self.cfg.vision.image_size as u32;
        let mut obs = Observation {
            prompt: "pick up the cube".into(),
            ..Default::default()
        };
        for cam in &self.metadata.required_cameras {
            obs.images.insert(
                cam.clone(),
                ImageData::Raw {
                    height: s,
                    width: s,
                    data: vec![128; (s * s * 3) as usize],
                },
            );
        }
        obs.state = match self
            .stats
            .as_ref()
            .and_then(|st| st.state.as_ref())
            .and_then(|st| st.mean.clone())
        {
            Some(mean) if mean.len() >= self.metadata.state_dim => {
                mean[..self.metadata.state_dim].to_vec()
            }
            _ => vec![0.0; self.metadata.state_dim],
        };
        obs
    }

    /// Run one request per head so the first real request does not pay one-time costs. Fails when
    /// any head's actions are not finite (checked per row by `infer_batch`), so a server never
    /// reports ready on a model that would answer with NaN.
    pub fn warmup(&self) -> Result<()> {
        let obs = self.example_observation();
        let mut reqs = Vec::new();
        for h in &self.heads {
            let params = InferParams {
                head: Some(h.name().to_string()),
                noise: NoiseSource::Seed(0),
                ..Default::default()
            };
            reqs.push(
                self.prepare(&obs, &params)
                    .map_err(|e| anyhow::anyhow!("warm-up request: {e}"))?,
            );
        }
        for (r, h) in self.infer_batch(reqs).into_iter().zip(&self.heads) {
            r.map_err(|e| anyhow::anyhow!("warm-up of head `{}`: {}", h.name(), e.message))?;
        }
        Ok(())
    }
}
