//! The one authority on whether a request suits the loaded model: its head, flow steps, cameras,
//! state and prompt. `Engine::prepare` runs it before any decoding; the serving layer checks
//! only wire limits (bytes, sides, deadline, noise) and maps a `ValidationError` to gRPC, HTTP
//! and websocket statuses in one place (`serve::error`). Stand-in models used in tests call
//! `check` too, so a transport test sees exactly the engine's rules.

use super::echo::{echo, echo_list};
use super::types::{InferParams, ModelMetadata, Observation};
use crate::preprocess::PreprocessError;

/// Why a request does not suit the model. Messages name the field and say what was expected;
/// client strings in them are bounded (`echo`).
#[derive(Clone, Debug, PartialEq, thiserror::Error)]
pub enum ValidationError {
    /// The request names a head the model does not have.
    #[error("unknown head `{name}`; available: {known}")]
    UnknownHead {
        /// The name asked for (bounded by `echo`).
        name: String,
        /// The model's heads, comma-separated.
        known: String,
    },
    /// The request asks for `cimle` but the model has no cIMLE head.
    #[error(
        "this model has no cIMLE head (heads: {known}): its checkpoint holds no trained one-step \
         generator. Ask for head `flow` with `flow_steps: 1` for a one-step flow sample, or add \
         a cIMLE head: serve with --cimle-weights FILE (a head from `imle-vla train`), or pair an \
         IMLE-VLA checkpoint with this one by `imle-vla compose`"
    )]
    NoCimleHead {
        /// The model's heads, comma-separated.
        known: String,
    },
    /// `flow_steps` given for a head that runs a single pass.
    #[error(
        "flow_steps {steps} given, but head `{head}` runs one pass: flow_steps is only \
         meaningful for a multi-step head"
    )]
    StepsOnOneStepHead {
        /// The head's name.
        head: String,
        /// The steps asked for.
        steps: u32,
    },
    /// `flow_steps` is 0 or above the head's maximum.
    #[error("flow_steps {steps} outside 1..={max} for head `{head}`")]
    FlowSteps {
        /// The head's name.
        head: String,
        /// The steps asked for.
        steps: u32,
        /// The head's largest step count.
        max: u32,
    },
    /// Images under camera names the model does not know.
    #[error("unknown camera{} {names}; this model has: {known}", plural(*.count))]
    UnknownCameras {
        /// The unknown names, quoted and bounded by `echo`.
        names: String,
        /// How many names are unknown.
        count: usize,
        /// The model's cameras, comma-separated.
        known: String,
    },
    /// Cameras the model requires are absent.
    #[error("{} required but missing", required(names))]
    MissingCameras {
        /// The required cameras not sent, in the model's order.
        names: Vec<String>,
    },
    /// The state vector has the wrong length for the robot.
    #[error("state has {got} values, expected {want} ({robot})")]
    StateLength {
        /// Values sent.
        got: usize,
        /// Values the model takes.
        want: usize,
        /// The model's robot preset.
        robot: String,
    },
    /// A state value is NaN or infinite.
    #[error("state value {index} is not finite (state[{index}] = {value})")]
    StateNotFinite {
        /// Position of the first such value.
        index: usize,
        /// The value.
        value: f32,
    },
    /// The prompt is empty or whitespace only.
    #[error("prompt is empty")]
    EmptyPrompt,
    /// The tokenised prompt is too long, or the tokenizer refused it.
    #[error(transparent)]
    Prompt(PreprocessError),
    /// An image that does not decode or has impossible sizes.
    #[error(transparent)]
    Image(PreprocessError),
    /// Explicit initial noise of the wrong length.
    #[error("initial noise has {got} values, expected {want} (horizon x model action dim)")]
    NoiseLength {
        /// Values sent.
        got: usize,
        /// Values needed: horizon x model action dim.
        want: usize,
    },
    /// An explicit noise value is NaN or infinite.
    #[error("initial noise value {index} is not finite ({value})")]
    NoiseNotFinite {
        /// Position of the first such value.
        index: usize,
        /// The value.
        value: f32,
    },
    /// An explicit noise value is too far out to be standard normal noise.
    #[error(
        "initial noise value {index} is {value}; standard normal noise is bounded to |z| <= {bound}"
    )]
    NoiseTooLarge {
        /// Position of the first such value.
        index: usize,
        /// The value.
        value: f32,
        /// The largest magnitude accepted.
        bound: f32,
    },
}

/// The coarse class of a `ValidationError`, for callers that do not serve (the mapping to wire
/// statuses is `serve::error`'s).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ValidationKind {
    /// The request names something the model does not have (a head).
    NotFound,
    /// The request is malformed for this model.
    Invalid,
}

impl ValidationError {
    /// Whether the request names something absent ([`ValidationKind::NotFound`]) or is
    /// malformed ([`ValidationKind::Invalid`]).
    pub fn kind(&self) -> ValidationKind {
        match self {
            Self::UnknownHead { .. } | Self::NoCimleHead { .. } => ValidationKind::NotFound,
            _ => ValidationKind::Invalid,
        }
    }
}

fn plural(n: usize) -> &'static str {
    if n == 1 {
        ""
    } else {
        "s"
    }
}

fn required(names: &[String]) -> String {
    let quoted: Vec<String> = names.iter().map(|n| format!("`{n}`")).collect();
    match quoted.len() {
        1 => format!("camera {} is", quoted[0]),
        _ => format!("cameras {} are", quoted.join(", ")),
    }
}

/// Resolve the head (index into `meta.heads`) and check flow steps, cameras, state and prompt
/// against the model. Cheap: nothing is decoded or tokenised here.
pub fn check(
    meta: &ModelMetadata,
    obs: &Observation,
    params: &InferParams,
) -> Result<usize, ValidationError> {
    let head = resolve_head(meta, params.head.as_deref())?;
    check_steps(meta, head, params.flow_steps)?;
    check_cameras(meta, obs)?;
    check_state(meta, &obs.state)?;
    if obs.prompt.trim().is_empty() {
        return Err(ValidationError::EmptyPrompt);
    }
    Ok(head)
}

/// Index of a head by name (`None` or empty: the default head).
pub fn resolve_head(meta: &ModelMetadata, name: Option<&str>) -> Result<usize, ValidationError> {
    let name = match name {
        None | Some("") => meta.default_head.as_str(),
        Some(n) => n,
    };
    meta.heads
        .iter()
        .position(|h| h.name == name)
        .ok_or_else(|| {
            let known = meta
                .heads
                .iter()
                .map(|h| h.name.as_str())
                .collect::<Vec<_>>()
                .join(", ");
            match name {
                "cimle" => ValidationError::NoCimleHead { known },
                _ => ValidationError::UnknownHead {
                    name: echo(name),
                    known,
                },
            }
        })
}

fn check_steps(
    meta: &ModelMetadata,
    head: usize,
    steps: Option<u32>,
) -> Result<(), ValidationError> {
    let (h, Some(steps)) = (&meta.heads[head], steps) else {
        return Ok(());
    };
    if h.max_steps <= 1 {
        return Err(ValidationError::StepsOnOneStepHead {
            head: h.name.clone(),
            steps,
        });
    }
    if steps == 0 || steps > h.max_steps {
        return Err(ValidationError::FlowSteps {
            head: h.name.clone(),
            steps,
            max: h.max_steps,
        });
    }
    Ok(())
}

fn check_cameras(meta: &ModelMetadata, obs: &Observation) -> Result<(), ValidationError> {
    // Unknown names before missing ones: a misspelt camera shows up as both.
    let unknown: Vec<&str> = obs
        .images
        .keys()
        .filter(|k| !meta.cameras.contains(k))
        .map(String::as_str)
        .collect();
    if !unknown.is_empty() {
        let names = match unknown.as_slice() {
            [one] => format!("`{}`", echo(one)),
            _ => echo_list(unknown.iter().copied()),
        };
        return Err(ValidationError::UnknownCameras {
            names,
            count: unknown.len(),
            known: meta.cameras.join(", "),
        });
    }
    let missing: Vec<String> = meta
        .required_cameras
        .iter()
        .filter(|c| !obs.images.contains_key(*c))
        .cloned()
        .collect();
    if !missing.is_empty() {
        return Err(ValidationError::MissingCameras { names: missing });
    }
    Ok(())
}

fn check_state(meta: &ModelMetadata, state: &[f32]) -> Result<(), ValidationError> {
    if state.len() != meta.state_dim {
        return Err(ValidationError::StateLength {
            got: state.len(),
            want: meta.state_dim,
            robot: meta.robot.clone(),
        });
    }
    if let Some(index) = state.iter().position(|v| !v.is_finite()) {
        return Err(ValidationError::StateNotFinite {
            index,
            value: state[index],
        });
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::engine::{HeadInfo, ImageData};

    /// Two heads (one-step cimle, 10-step flow), three slots of which two are required, 8-d state.
    fn meta() -> ModelMetadata {
        let head = |name: &str, max_steps| HeadInfo {
            name: name.into(),
            default_steps: max_steps,
            max_steps,
            output: String::new(),
        };
        ModelMetadata {
            heads: vec![head("cimle", 1), head("flow", 10)],
            default_head: "cimle".into(),
            cameras: vec![
                "base_0_rgb".into(),
                "left_wrist_0_rgb".into(),
                "right_wrist_0_rgb".into(),
            ],
            required_cameras: vec!["base_0_rgb".into(), "left_wrist_0_rgb".into()],
            state_dim: 8,
            robot: "droid".into(),
            ..Default::default()
        }
    }

    fn img() -> ImageData {
        ImageData::Raw {
            height: 1,
            width: 1,
            data: vec![0; 3],
        }
    }

    fn good() -> (Observation, InferParams) {
        let mut obs = Observation {
            state: vec![0.5; 8],
            prompt: "pick up the cup".into(),
            ..Default::default()
        };
        obs.images.insert("base_0_rgb".into(), img());
        obs.images.insert("left_wrist_0_rgb".into(), img());
        (obs, InferParams::default())
    }

    fn err(edit: impl FnOnce(&mut Observation, &mut InferParams)) -> ValidationError {
        let (mut o, mut p) = good();
        edit(&mut o, &mut p);
        check(&meta(), &o, &p).expect_err("accepted")
    }

    #[test]
    fn good_request_resolves_the_default_head() {
        let (o, mut p) = good();
        assert_eq!(check(&meta(), &o, &p), Ok(0));
        p.head = Some("flow".into());
        p.flow_steps = Some(10);
        assert_eq!(check(&meta(), &o, &p), Ok(1));
        p.head = Some(String::new());
        p.flow_steps = None;
        assert_eq!(
            check(&meta(), &o, &p),
            Ok(0),
            "an empty name is the default"
        );
    }

    #[test]
    fn each_bad_input_has_its_kind_and_says_what_is_wrong() {
        use ValidationKind::*;
        type Edit = fn(&mut Observation, &mut InferParams);
        let cases: Vec<(&str, Edit, ValidationKind, &str)> = vec![
            (
                "unknown head",
                |_, p| p.head = Some("diffusion".into()),
                NotFound,
                "unknown head `diffusion`; available: cimle, flow",
            ),
            (
                "flow steps 0",
                |_, p| {
                    p.head = Some("flow".into());
                    p.flow_steps = Some(0)
                },
                Invalid,
                "flow_steps 0 outside 1..=10",
            ),
            (
                "flow steps too many",
                |_, p| {
                    p.head = Some("flow".into());
                    p.flow_steps = Some(11)
                },
                Invalid,
                "1..=10",
            ),
            (
                "flow steps on cimle",
                |_, p| p.flow_steps = Some(3),
                Invalid,
                "one pass",
            ),
            (
                "flow steps 1 on cimle",
                |_, p| p.flow_steps = Some(1),
                Invalid,
                "one pass",
            ),
            (
                "state nan",
                |o, _| o.state[1] = f32::NAN,
                Invalid,
                "state[1]",
            ),
            (
                "state inf",
                |o, _| o.state[0] = f32::INFINITY,
                Invalid,
                "state value 0 is not finite",
            ),
            (
                "state short",
                |o, _| {
                    o.state.pop();
                },
                Invalid,
                "state has 7 values, expected 8 (droid)",
            ),
            (
                "prompt empty",
                |o, _| o.prompt = "  ".into(),
                Invalid,
                "prompt is empty",
            ),
            (
                "unknown camera",
                |o, _| {
                    let i = o.images.remove("base_0_rgb").unwrap();
                    o.images.insert("front".into(), i);
                },
                Invalid,
                "unknown camera `front`; this model has: base_0_rgb",
            ),
            (
                "missing camera",
                |o, _| drop(o.images.remove("base_0_rgb")),
                Invalid,
                "camera `base_0_rgb` is required but missing",
            ),
            (
                "missing cameras",
                |o, _| o.images.clear(),
                Invalid,
                "cameras `base_0_rgb`, `left_wrist_0_rgb` are required",
            ),
        ];
        for (what, edit, kind, text) in cases {
            let e = err(edit);
            let m = e.to_string();
            assert_eq!(e.kind(), kind, "{what}: {m}");
            assert!(m.contains(text), "{what}: message '{m}' lacks '{text}'");
        }
    }

    #[test]
    fn client_strings_come_back_bounded() {
        let m = err(|_, p| p.head = Some("h".repeat(100_000))).to_string();
        assert!(m.len() < 300 && m.contains("(100000 bytes)"), "{m}");
        assert!(m.contains("available: cimle, flow"), "{m}");

        let m = err(|o, _| drop(o.images.insert("c".repeat(20_000), img()))).to_string();
        assert!(m.len() < 300 && m.contains("(20000 bytes)"), "{m}");

        let m = err(|o, _| {
            for i in 0..3000 {
                o.images.insert(format!("cam{i:04}"), img());
            }
        })
        .to_string();
        assert!(m.contains("(3000 in all)") && m.len() < 400, "{m}");
        assert!(m.contains("this model has: base_0_rgb"), "{m}");

        let m = err(|_, p| p.head = Some("x\ny".into())).to_string();
        assert!(m.contains("x\\ny") && !m.contains('\n'), "{m}");
    }

    #[test]
    fn a_missing_cimle_head_says_how_to_add_one() {
        let mut m = meta();
        m.heads.remove(0);
        m.default_head = "flow".into();
        let (o, mut p) = good();
        p.head = Some("cimle".into());
        let e = check(&m, &o, &p).unwrap_err();
        assert_eq!(e.kind(), ValidationKind::NotFound);
        let s = e.to_string();
        assert!(
            s.contains("flow_steps: 1") && s.contains("--cimle-weights"),
            "{s}"
        );
    }
}
