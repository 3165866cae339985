//! Wire request -> engine input. Every bad-input check of the serving layer lives here, so the
//! three transports cannot disagree; the engine's `prepare` adds the checks that need the model
//! (decoding, tokenised prompt length) and its errors map through `ServeError::from` once.

use std::collections::BTreeMap;
use std::time::{Duration, Instant};

use super::error::{echo, echo_list, ServeError};
use super::pb;
use crate::engine::{
    ImageData, InferParams, ModelMetadata, NoiseSource, Observation, MAX_ABS_NOISE,
};

/// Limits the server enforces on top of the model's own, reported in the metadata.
#[derive(Clone, Debug)]
pub struct Limits {
    /// Largest gRPC message accepted (and sent), bytes.
    pub max_message_bytes: usize,
    /// Largest prompt in bytes, checked before tokenising (the engine checks the token count).
    pub max_prompt_bytes: usize,
    /// Largest raw image side accepted, pixels.
    pub max_image_side: u32,
    /// Largest `deadline_ms` accepted.
    pub max_deadline_ms: u32,
    /// Longest time to receive an HTTP request body (`POST /v1/infer`).
    pub body_read_timeout: Duration,
    /// Pixels of encoded (JPEG/PNG) images being decoded at once, over all requests. Decoding
    /// inflates a small file into width x height x 3 bytes and more: this bounds that memory.
    pub max_decode_pixels: u64,
}

impl Default for Limits {
    fn default() -> Self {
        Self {
            // Three raw 224x224 views are ~450 KB; 16 MiB leaves room for full-resolution frames.
            max_message_bytes: 16 * 1024 * 1024,
            max_prompt_bytes: 2048,
            max_image_side: 4096,
            max_deadline_ms: 3_600_000,
            body_read_timeout: Duration::from_secs(30),
            // Two of the largest images accepted (4096 x 4096), about 100 MB of RGB at once.
            max_decode_pixels: 2 * 4096 * 4096,
        }
    }
}

/// A request that passed the server-side checks.
#[derive(Debug)]
pub struct Validated {
    pub obs: Observation,
    pub params: InferParams,
    /// The resolved head name (the default when the request left it empty).
    pub head: String,
    pub deadline: Option<Instant>,
}

/// Resolve the head name alone (used to label metrics even when the rest fails).
pub fn head_name(requested: &str, meta: &ModelMetadata) -> String {
    if requested.is_empty() {
        meta.default_head.clone()
    } else {
        requested.to_string()
    }
}

/// Check one wire request against the model's metadata and the server's limits.
/// `received` is when the server got the request (the deadline counts from there).
pub fn request(
    req: pb::InferRequest,
    meta: &ModelMetadata,
    limits: &Limits,
    received: Instant,
) -> Result<Validated, ServeError> {
    let head = head_name(&req.head, meta);
    let info = meta.heads.iter().find(|h| h.name == head).ok_or_else(|| {
        let names: Vec<&str> = meta.heads.iter().map(|h| h.name.as_str()).collect();
        ServeError::not_found(format!(
            "unknown head '{}'; available: {}",
            echo(&head),
            names.join(", ")
        ))
    })?;

    if let Some(steps) = req.flow_steps {
        if info.max_steps <= 1 {
            return Err(ServeError::invalid(format!(
                "flow_steps is only meaningful for a multi-step head; head '{}' runs one pass",
                echo(&head)
            )));
        }
        let max = info.max_steps.min(meta.max_flow_steps.max(1));
        if steps == 0 || steps > max {
            return Err(ServeError::invalid(format!(
                "flow_steps must be in 1..={max}, got {steps}"
            )));
        }
    }

    if req.deadline_ms > limits.max_deadline_ms {
        return Err(ServeError::invalid(format!(
            "deadline_ms must be at most {} (0 = none), got {}",
            limits.max_deadline_ms, req.deadline_ms
        )));
    }
    let deadline =
        (req.deadline_ms > 0).then(|| received + Duration::from_millis(req.deadline_ms as u64));

    let noise = match req.noise {
        None => NoiseSource::Random,
        Some(pb::infer_request::Noise::Seed(s)) => NoiseSource::Seed(s),
        Some(pb::infer_request::Noise::InitialNoise(chunk)) => {
            let want = meta.horizon * meta.model_action_dim;
            if chunk.values.len() != want {
                return Err(ServeError::invalid(format!(
                    "initial_noise must have {want} values ({} x {}), got {}",
                    meta.horizon,
                    meta.model_action_dim,
                    chunk.values.len()
                )));
            }
            if let Some(i) = chunk.values.iter().position(|v| !v.is_finite()) {
                return Err(ServeError::invalid(format!(
                    "initial_noise[{i}] is not finite"
                )));
            }
            if let Some(i) = chunk.values.iter().position(|v| v.abs() > MAX_ABS_NOISE) {
                return Err(ServeError::invalid(format!(
                    "initial_noise[{i}] is {}; initial noise is standard normal, bounded to \
                     |z| <= {MAX_ABS_NOISE}",
                    chunk.values[i]
                )));
            }
            NoiseSource::Explicit(chunk.values)
        }
    };

    check_state(&req.state, meta)?;
    check_prompt(&req.prompt, limits)?;
    let images = check_images(req.images, meta, limits)?;

    Ok(Validated {
        obs: Observation {
            images,
            state: req.state,
            prompt: req.prompt,
        },
        params: InferParams {
            head: Some(head.clone()),
            flow_steps: req.flow_steps,
            noise,
        },
        head,
        deadline,
    })
}

fn check_state(state: &[f32], meta: &ModelMetadata) -> Result<(), ServeError> {
    if state.len() != meta.state_dim {
        return Err(ServeError::invalid(format!(
            "state must have {} values, got {}",
            meta.state_dim,
            state.len()
        )));
    }
    if let Some(i) = state.iter().position(|v| !v.is_finite()) {
        return Err(ServeError::invalid(format!(
            "state[{i}] is {} (must be finite)",
            state[i]
        )));
    }
    Ok(())
}

fn check_prompt(prompt: &str, limits: &Limits) -> Result<(), ServeError> {
    if prompt.trim().is_empty() {
        return Err(ServeError::invalid("prompt is empty"));
    }
    if prompt.len() > limits.max_prompt_bytes {
        return Err(ServeError::invalid(format!(
            "prompt is {} bytes; the limit is {}",
            prompt.len(),
            limits.max_prompt_bytes
        )));
    }
    Ok(())
}

fn check_images(
    images: std::collections::HashMap<String, pb::Image>,
    meta: &ModelMetadata,
    limits: &Limits,
) -> Result<BTreeMap<String, ImageData>, ServeError> {
    // Report unknown names before missing ones: a misspelt camera shows up as both.
    let mut unknown: Vec<&str> = images
        .keys()
        .filter(|k| !meta.cameras.contains(k))
        .map(String::as_str)
        .collect();
    if !unknown.is_empty() {
        unknown.sort();
        return Err(ServeError::invalid(format!(
            "unknown camera(s) {}; this model has: {}",
            echo_list(unknown.into_iter()),
            meta.cameras.join(", ")
        )));
    }
    let missing: Vec<&str> = meta
        .required_cameras
        .iter()
        .filter(|c| !images.contains_key(*c))
        .map(String::as_str)
        .collect();
    if !missing.is_empty() {
        return Err(ServeError::invalid(format!(
            "missing required camera(s): {}",
            missing.join(", ")
        )));
    }
    let mut out = BTreeMap::new();
    for (name, image) in images {
        let data = match image.data {
            None => {
                return Err(ServeError::invalid(format!(
                    "image '{}' has no data",
                    echo(&name)
                )))
            }
            Some(pb::image::Data::Raw(raw)) => {
                check_raw(&name, raw.height, raw.width, raw.data.len(), limits)?;
                ImageData::Raw {
                    height: raw.height,
                    width: raw.width,
                    data: raw.data,
                }
            }
            Some(pb::image::Data::Encoded(bytes)) => {
                check_encoded(&name, &bytes)?;
                ImageData::Encoded(bytes)
            }
        };
        out.insert(name, data);
    }
    Ok(out)
}

/// Raw HWC uint8 RGB: sizes non-zero, bounded, and the byte count exact.
pub fn check_raw(
    name: &str,
    height: u32,
    width: u32,
    len: usize,
    limits: &Limits,
) -> Result<(), ServeError> {
    let name = echo(name);
    if height == 0 || width == 0 {
        return Err(ServeError::invalid(format!(
            "image '{name}' is zero-sized ({height}x{width})"
        )));
    }
    if height > limits.max_image_side || width > limits.max_image_side {
        return Err(ServeError::invalid(format!(
            "image '{name}' is {height}x{width}; the largest side accepted is {}",
            limits.max_image_side
        )));
    }
    let want = height as usize * width as usize * 3;
    if len != want {
        return Err(ServeError::invalid(format!(
            "image '{name}' has {len} bytes; {height}x{width}x3 uint8 needs {want}"
        )));
    }
    Ok(())
}

/// Encoded bytes must at least look like JPEG or PNG; the engine decodes and reports the rest.
fn check_encoded(name: &str, bytes: &[u8]) -> Result<(), ServeError> {
    let name = echo(name);
    const JPEG: &[u8] = &[0xFF, 0xD8, 0xFF];
    const PNG: &[u8] = &[0x89, b'P', b'N', b'G', 0x0D, 0x0A, 0x1A, 0x0A];
    if bytes.is_empty() {
        return Err(ServeError::invalid(format!("image '{name}' is empty")));
    }
    if !bytes.starts_with(JPEG) && !bytes.starts_with(PNG) {
        return Err(ServeError::invalid(format!(
            "image '{name}' is neither JPEG nor PNG"
        )));
    }
    if let Some(why) = crate::preprocess::image::incomplete(bytes) {
        return Err(ServeError::invalid(format!(
            "image '{name}': {why} (truncated file?)"
        )));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::testing::{good_request, test_metadata};
    use tonic::Code;

    fn check(req: pb::InferRequest) -> Result<Validated, ServeError> {
        request(req, &test_metadata(), &Limits::default(), Instant::now())
    }

    fn err(req: pb::InferRequest) -> (Code, String) {
        let e = check(req).unwrap_err();
        (e.code, e.message)
    }

    #[test]
    fn good_request_passes_and_resolves_defaults() {
        let v = check(good_request()).unwrap();
        assert_eq!(v.head, "cimle");
        assert_eq!(v.params.head.as_deref(), Some("cimle"));
        assert!(v.deadline.is_none());
        assert_eq!(v.obs.images.len(), 2);
        let mut r = good_request();
        r.head = "flow".into();
        r.flow_steps = Some(10);
        r.deadline_ms = 50;
        r.noise = Some(pb::infer_request::Noise::Seed(7));
        let v = check(r).unwrap();
        assert_eq!(v.params.flow_steps, Some(10));
        assert!(matches!(v.params.noise, NoiseSource::Seed(7)));
        assert!(v.deadline.is_some());
    }

    #[test]
    fn each_bad_input_has_its_code_and_says_what_is_wrong() {
        let meta = test_metadata();
        type Edit = fn(&mut pb::InferRequest);
        let cases: Vec<(&str, Edit, Code, &str)> = vec![
            (
                "unknown head",
                |r| r.head = "diffusion".into(),
                Code::NotFound,
                "unknown head",
            ),
            (
                "flow steps 0",
                |r| {
                    r.head = "flow".into();
                    r.flow_steps = Some(0)
                },
                Code::InvalidArgument,
                "flow_steps",
            ),
            (
                "flow steps too many",
                |r| {
                    r.head = "flow".into();
                    r.flow_steps = Some(11)
                },
                Code::InvalidArgument,
                "1..=10",
            ),
            (
                "flow steps on cimle",
                |r| r.flow_steps = Some(3),
                Code::InvalidArgument,
                "one pass",
            ),
            (
                "deadline too long",
                |r| r.deadline_ms = 4_000_000,
                Code::InvalidArgument,
                "deadline_ms",
            ),
            (
                "noise length",
                |r| {
                    r.noise = Some(pb::infer_request::Noise::InitialNoise(pb::NoiseChunk {
                        values: vec![0.0; 3],
                    }))
                },
                Code::InvalidArgument,
                "initial_noise must have",
            ),
            (
                "noise nan",
                |r| {
                    r.noise = Some(pb::infer_request::Noise::InitialNoise(pb::NoiseChunk {
                        values: vec![f32::NAN; 4 * 8],
                    }))
                },
                Code::InvalidArgument,
                "not finite",
            ),
            (
                "noise huge",
                |r| {
                    let mut v = vec![0.5; 4 * 8];
                    v[3] = 3e38;
                    r.noise = Some(pb::infer_request::Noise::InitialNoise(pb::NoiseChunk {
                        values: v,
                    }))
                },
                Code::InvalidArgument,
                "initial_noise[3] is 3",
            ),
            (
                "noise just over the bound",
                |r| {
                    r.noise = Some(pb::infer_request::Noise::InitialNoise(pb::NoiseChunk {
                        values: vec![-10.5; 4 * 8],
                    }))
                },
                Code::InvalidArgument,
                "|z| <= 10",
            ),
            (
                "state nan",
                |r| r.state[1] = f32::NAN,
                Code::InvalidArgument,
                "state[1]",
            ),
            (
                "state inf",
                |r| r.state[0] = f32::INFINITY,
                Code::InvalidArgument,
                "state[0]",
            ),
            (
                "state short",
                |r| {
                    r.state.pop();
                },
                Code::InvalidArgument,
                "state must have 8",
            ),
            (
                "prompt empty",
                |r| r.prompt = "  ".into(),
                Code::InvalidArgument,
                "prompt is empty",
            ),
            (
                "prompt huge",
                |r| r.prompt = "x".repeat(5000),
                Code::InvalidArgument,
                "limit",
            ),
            (
                "unknown camera",
                |r| {
                    let i = r.images.remove("base_0_rgb").unwrap();
                    r.images.insert("front".into(), i);
                },
                Code::InvalidArgument,
                "unknown camera(s) front",
            ),
            (
                "missing camera",
                |r| {
                    r.images.remove("base_0_rgb");
                },
                Code::InvalidArgument,
                "missing required camera(s): base_0_rgb",
            ),
            (
                "zero-sized",
                |r| {
                    r.images
                        .insert("base_0_rgb".into(), raw(0, 4, vec![]))
                        .map(|_| ())
                        .unwrap_or(())
                },
                Code::InvalidArgument,
                "zero-sized",
            ),
            (
                "byte length",
                |r| {
                    r.images
                        .insert("base_0_rgb".into(), raw(4, 4, vec![0; 47]))
                        .map(|_| ())
                        .unwrap_or(())
                },
                Code::InvalidArgument,
                "needs 48",
            ),
            (
                "huge side",
                |r| {
                    r.images
                        .insert("base_0_rgb".into(), raw(5000, 1, vec![0; 15000]))
                        .map(|_| ())
                        .unwrap_or(())
                },
                Code::InvalidArgument,
                "largest side",
            ),
            (
                "no data",
                |r| {
                    r.images
                        .insert("base_0_rgb".into(), pb::Image { data: None })
                        .map(|_| ())
                        .unwrap_or(())
                },
                Code::InvalidArgument,
                "no data",
            ),
            (
                "garbage encoded",
                |r| {
                    r.images
                        .insert("base_0_rgb".into(), enc(b"garbage!".to_vec()))
                        .map(|_| ())
                        .unwrap_or(())
                },
                Code::InvalidArgument,
                "neither JPEG nor PNG",
            ),
            (
                "empty encoded",
                |r| {
                    r.images
                        .insert("base_0_rgb".into(), enc(vec![]))
                        .map(|_| ())
                        .unwrap_or(())
                },
                Code::InvalidArgument,
                "is empty",
            ),
        ];
        assert_eq!(meta.state_dim, 8);
        for (what, edit, code, text) in cases {
            let mut r = good_request();
            edit(&mut r);
            let (c, m) = err(r);
            assert_eq!(c, code, "{what}: {m}");
            assert!(m.contains(text), "{what}: message '{m}' lacks '{text}'");
        }
    }

    #[test]
    fn client_strings_come_back_bounded() {
        let mut r = good_request();
        r.head = "h".repeat(100_000);
        let (c, m) = err(r);
        assert_eq!(c, Code::NotFound);
        assert!(m.len() < 300 && m.contains("(100000 bytes)"), "{m}");
        assert!(m.contains("available: cimle, flow"), "{m}");

        let mut r = good_request();
        let img = r.images["base_0_rgb"].clone();
        r.images.insert("c".repeat(20_000), img.clone());
        let (c, m) = err(r);
        assert_eq!(c, Code::InvalidArgument);
        assert!(m.len() < 300 && m.contains("(20000 bytes)"), "{m}");

        let mut r = good_request();
        for i in 0..3000 {
            r.images.insert(format!("cam{i:04}"), img.clone());
        }
        let (c, m) = err(r);
        assert_eq!(c, Code::InvalidArgument);
        assert!(m.contains("(3000 in all)") && m.len() < 400, "{m}");
        assert!(m.contains("this model has: base_0_rgb"), "{m}");

        let mut r = good_request();
        r.head = "x\ny".into();
        let (_, m) = err(r);
        assert!(m.contains("x\\ny") && !m.contains('\n'), "{m}");
    }

    fn raw(h: u32, w: u32, data: Vec<u8>) -> pb::Image {
        pb::Image {
            data: Some(pb::image::Data::Raw(pb::RawImage {
                height: h,
                width: w,
                data,
            })),
        }
    }
    fn enc(b: Vec<u8>) -> pb::Image {
        pb::Image {
            data: Some(pb::image::Data::Encoded(b)),
        }
    }
}
