//! Normalisation statistics in openpi's and LeRobot's formats, and the quantile transforms the
//! pi0.5 policies use on the state (in) and the actions (out).
//!
//! Formats:
//! - openpi: `norm_stats.json` = `{"norm_stats": {"state": {mean, std, q01, q99}, "actions": {...}}}`,
//!   written by `openpi.shared.normalize.save` into `assets/<asset_id>/` of a checkpoint
//!   (`asset_id` is often a repo id with a `/`, so it may be two folders deep).
//! - LeRobot: `policy_preprocessor.json` lists the pipeline steps; the `normalizer_processor`
//!   step names its `state_file`, a safetensors file of flat keys `<feature>.<stat>`
//!   (`observation.state.q01`, `action.q99`, ...; `NormalizerProcessorStep.state_dict`).
//!
//! Transforms (openpi `transforms.py`): normalise `(x - q01) / (q99 - q01 + 1e-6) * 2 - 1` with the
//! stats cut to the length of `x`, unnormalise `(x + 1) / 2 * (q99 - q01 + 1e-6) + q01` on the
//! first `len(q01)` dims, the rest passed through. Neither clips: a state beyond its quantiles
//! leaves `[-1, 1]` (and [`super::prompt::discretize_state`] then gives -1 or 255).
//! LeRobot's normaliser uses `q99 - q01` as is and substitutes its `eps` (1e-8) only where the two
//! are equal; [`QuantileEps`] selects either rule.

use std::path::{Path, PathBuf};

use serde_json::{json, Map, Value};

use super::error::PreprocessError;

/// One feature's statistics. openpi always has mean and std and may lack the quantiles.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Stats {
    /// Per-dimension mean (openpi's files require it; the quantile transforms do not use it).
    pub mean: Option<Vec<f32>>,
    /// Per-dimension standard deviation (required and unused likewise).
    pub std: Option<Vec<f32>>,
    /// Per-dimension 1st percentile, the value normalised to -1.
    pub q01: Option<Vec<f32>>,
    /// Per-dimension 99th percentile, the value normalised to +1; as long as `q01`.
    pub q99: Option<Vec<f32>>,
}

/// The statistics a pi0.5 policy needs. `state: None` means the state is not normalised.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct NormStats {
    /// Statistics of the proprioceptive state (`observation.state`), if it is normalised.
    pub state: Option<Stats>,
    /// Statistics of the actions, used to unnormalise the model's output.
    pub actions: Stats,
}

/// Where loaded stats came from.
#[derive(Clone, Debug, PartialEq)]
pub enum StatsSource {
    /// An openpi `norm_stats.json`.
    Openpi {
        /// The JSON file read.
        path: PathBuf,
    },
    /// LeRobot's normaliser state, found through `policy_preprocessor.json`.
    LeRobot {
        /// The safetensors file the stats were read from.
        path: PathBuf,
        /// The normaliser's `eps`, used where `q99 == q01` (LeRobot's default 1e-8).
        eps: f32,
    },
}

impl StatsSource {
    /// The quantile rule of the implementation that wrote the stats.
    pub fn quantile_eps(&self) -> QuantileEps {
        match self {
            StatsSource::Openpi { .. } => QuantileEps::Openpi,
            StatsSource::LeRobot { eps, .. } => QuantileEps::LeRobot(*eps),
        }
    }
}

/// How the quantile range is kept away from zero.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum QuantileEps {
    /// openpi: `q99 - q01 + 1e-6` everywhere.
    Openpi,
    /// LeRobot: `q99 - q01`, replaced by `eps` where it is exactly 0.
    LeRobot(f32),
}

impl QuantileEps {
    fn range(self, q01: f32, q99: f32) -> f64 {
        let d = q99 as f64 - q01 as f64;
        match self {
            QuantileEps::Openpi => d + 1e-6,
            QuantileEps::LeRobot(eps) if d == 0.0 => eps as f64,
            QuantileEps::LeRobot(_) => d,
        }
    }
}

fn err(msg: impl Into<String>) -> PreprocessError {
    PreprocessError::new(msg)
}

fn quantiles<'a>(stats: &'a Stats, what: &str) -> Result<(&'a [f32], &'a [f32]), PreprocessError> {
    match (&stats.q01, &stats.q99) {
        (Some(q01), Some(q99)) if q01.len() == q99.len() => Ok((q01, q99)),
        (Some(q01), Some(q99)) => Err(err(format!(
            "{what} stats: q01 has {} values but q99 has {}",
            q01.len(),
            q99.len()
        ))),
        _ => Err(err(format!(
            "{what} stats lack q01/q99, which quantile normalisation (pi0.5) needs"
        ))),
    }
}

/// openpi's quantile normalisation and its inverse under one range rule (`QuantileEps`): the one
/// home of the formulas the prompt's state, the trainer's action targets and the served actions
/// all go through.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Normalizer {
    /// The range rule: openpi's `+ 1e-6` or LeRobot's eps where the range is zero.
    pub eps: QuantileEps,
}

/// openpi's rule, the one for openpi-written stats.
impl Default for Normalizer {
    fn default() -> Self {
        Self::new(QuantileEps::Openpi)
    }
}

impl Normalizer {
    /// A normaliser under range rule `eps`.
    pub fn new(eps: QuantileEps) -> Self {
        Self { eps }
    }

    /// Normalise a vector (stats cut to `x.len()`) to [-1, 1] over [q01, q99].
    pub fn normalize(&self, stats: &Stats, x: &[f32]) -> Result<Vec<f32>, PreprocessError> {
        Ok(self
            .normalize_f64(stats, x)?
            .into_iter()
            .map(|v| v as f32)
            .collect())
    }

    /// The normalised values in f64, as NumPy computes them from float64 stats; discretising
    /// these directly avoids an f32 rounding step right at a bin edge.
    pub fn normalize_f64(&self, stats: &Stats, x: &[f32]) -> Result<Vec<f64>, PreprocessError> {
        let (q01, q99) = quantiles(stats, "state")?;
        if x.len() > q01.len() {
            return Err(err(format!(
                "state has {} values but the normalisation stats cover only {}",
                x.len(),
                q01.len()
            )));
        }
        Ok(x.iter()
            .enumerate()
            .map(|(i, &v)| (v as f64 - q01[i] as f64) / self.eps.range(q01[i], q99[i]) * 2.0 - 1.0)
            .collect())
    }

    /// Unnormalise, in place, a row-major `[horizon, width]` action chunk: the first `len(q01)`
    /// dims of each row are mapped back, the padding dims beyond are left as they are.
    pub fn unnormalize_actions(
        &self,
        stats: &Stats,
        actions: &mut [f32],
        horizon: usize,
        width: usize,
    ) -> Result<(), PreprocessError> {
        let (q01, q99) = quantiles(stats, "action")?;
        if actions.len() != horizon * width {
            return Err(err(format!(
                "action chunk has {} values, expected {horizon} x {width} = {}",
                actions.len(),
                horizon * width
            )));
        }
        if q01.len() > width {
            return Err(err(format!(
                "action stats have {} dims but the model's actions are only {width} wide",
                q01.len()
            )));
        }
        if width == 0 {
            return Ok(());
        }
        for row in actions.chunks_exact_mut(width) {
            for (i, v) in row.iter_mut().take(q01.len()).enumerate() {
                *v = ((*v as f64 + 1.0) / 2.0 * self.eps.range(q01[i], q99[i]) + q01[i] as f64)
                    as f32;
            }
        }
        Ok(())
    }
}

/// The first `robot_dim` values of each of the `horizon` rows of a `[horizon, width]` chunk, as
/// openpi's `DroidOutputs` / `LiberoOutputs` (`actions[..., :dim]`). Never panics: a `robot_dim`
/// over `width` keeps whole rows, and only complete rows present in `actions` are read.
pub fn trim_actions(actions: &[f32], horizon: usize, width: usize, robot_dim: usize) -> Vec<f32> {
    if width == 0 {
        return Vec::new();
    }
    let keep = robot_dim.min(width);
    actions
        .chunks_exact(width)
        .take(horizon)
        .flat_map(|row| row[..keep].iter().copied())
        .collect()
}

impl NormStats {
    /// Find stats in a checkpoint directory (see [`find_stats_file`]) and read them.
    /// `Ok(None)` when there are none; an error when a file exists but is unusable.
    pub fn load_dir(dir: &Path) -> Result<Option<NormStats>, PreprocessError> {
        Ok(Self::load_dir_with_source(dir)?.map(|(s, _)| s))
    }

    /// [`NormStats::load_dir`], also saying which file was used (and so which eps rule applies).
    pub fn load_dir_with_source(
        dir: &Path,
    ) -> Result<Option<(NormStats, StatsSource)>, PreprocessError> {
        find_stats_file(dir)?
            .map(|p| Self::load_file_with_source(&p))
            .transpose()
    }

    /// Read the stats file `path`: LeRobot's `policy_preprocessor*.json`, else openpi's
    /// `norm_stats.json` layout.
    pub fn load_file_with_source(path: &Path) -> Result<(NormStats, StatsSource), PreprocessError> {
        let is_lerobot = path
            .file_name()
            .and_then(|n| n.to_str())
            .is_some_and(|n| n.starts_with("policy_preprocessor") && n.ends_with(".json"));
        if is_lerobot {
            let (stats, path, eps) = Self::load_lerobot(path)?;
            Ok((stats, StatsSource::LeRobot { path, eps }))
        } else {
            let stats = Self::load_openpi(path)?;
            Ok((
                stats,
                StatsSource::Openpi {
                    path: path.to_path_buf(),
                },
            ))
        }
    }

    /// Read an openpi `norm_stats.json`.
    pub fn load_openpi(path: &Path) -> Result<NormStats, PreprocessError> {
        let where_ = path.display();
        let text =
            std::fs::read_to_string(path).map_err(|e| err(format!("cannot read {where_}: {e}")))?;
        let root: Value = serde_json::from_str(&text)
            .map_err(|e| err(format!("{where_} is not valid JSON: {e}")))?;
        let table = root
            .get("norm_stats")
            .and_then(Value::as_object)
            .ok_or_else(|| err(format!("{where_}: no `norm_stats` object at the top level")))?;
        let read = |key: &str| -> Result<Option<Stats>, PreprocessError> {
            match table.get(key) {
                None | Some(Value::Null) => Ok(None),
                Some(v) => stats_from_json(v, &format!("{where_}: `norm_stats.{key}`")).map(Some),
            }
        };
        let actions = read("actions")?
            .ok_or_else(|| err(format!("{where_}: `norm_stats` has no `actions` entry")))?;
        Ok(NormStats {
            state: read("state")?,
            actions,
        })
    }

    /// Read LeRobot stats through `policy_preprocessor.json`; returns the stats, the safetensors
    /// path and the normaliser's eps.
    pub fn load_lerobot(config: &Path) -> Result<(NormStats, PathBuf, f32), PreprocessError> {
        let where_ = config.display();
        let text = std::fs::read_to_string(config)
            .map_err(|e| err(format!("cannot read {where_}: {e}")))?;
        let root: Value = serde_json::from_str(&text)
            .map_err(|e| err(format!("{where_} is not valid JSON: {e}")))?;
        let steps = root
            .get("steps")
            .and_then(Value::as_array)
            .ok_or_else(|| err(format!("{where_}: no `steps` list")))?;
        let is_normalizer = |s: &Value| {
            let reg = s.get("registry_name").and_then(Value::as_str);
            let class = s.get("class").and_then(Value::as_str);
            reg == Some("normalizer_processor")
                || class.is_some_and(|c| c.ends_with(".NormalizerProcessorStep"))
        };
        let step = steps
            .iter()
            .find(|s| is_normalizer(s))
            .ok_or_else(|| err(format!("{where_}: no `normalizer_processor` step")))?;
        let file = step
            .get("state_file")
            .and_then(Value::as_str)
            .ok_or_else(|| {
                err(format!(
                    "{where_}: the normalizer step names no `state_file`"
                ))
            })?;
        // The name comes from a file we did not write: keep it inside the checkpoint directory.
        if file.is_empty() || file.contains(['/', '\\']) || file == ".." || file == "." {
            return Err(err(format!(
                "{where_}: state_file `{file}` is not a plain file name"
            )));
        }
        let cfg = step.get("config").cloned().unwrap_or(Value::Null);
        let eps = cfg.get("eps").and_then(Value::as_f64).unwrap_or(1e-8) as f32;
        let mode = |ft: &str| {
            cfg.get("norm_map")
                .and_then(|m| m.get(ft))
                .and_then(Value::as_str)
                .map(str::to_owned)
        };
        let state_mode = mode("STATE");
        let action_mode = mode("ACTION");
        for (ft, m) in [("STATE", &state_mode), ("ACTION", &action_mode)] {
            match m.as_deref() {
                None | Some("QUANTILES") => {}
                Some("IDENTITY") if ft == "STATE" => {}
                Some(other) => {
                    return Err(err(format!(
                    "{where_}: {ft} normalisation is {other}; only QUANTILES is supported (pi0.5)"
                )))
                }
            }
        }
        let path = config.parent().unwrap_or(Path::new(".")).join(file);
        let bytes = std::fs::read(&path).map_err(|e| {
            err(format!(
                "cannot read normalizer stats {}: {e}",
                path.display()
            ))
        })?;
        let st = safetensors::SafeTensors::deserialize(&bytes)
            .map_err(|e| err(format!("{} is not a safetensors file: {e}", path.display())))?;
        let feature = |prefix: &str| -> Result<Option<Stats>, PreprocessError> {
            let get = |stat: &str| tensor_f32(&st, &format!("{prefix}.{stat}"), &path);
            let s = Stats {
                mean: get("mean")?,
                std: get("std")?,
                q01: get("q01")?,
                q99: get("q99")?,
            };
            if s == Stats::default() {
                return Ok(None);
            }
            check_stats(&s, &format!("{}: `{prefix}`", path.display()))?;
            Ok(Some(s))
        };
        let actions = feature("action")?
            .ok_or_else(|| err(format!("{}: no `action.*` statistics", path.display())))?;
        let state = if state_mode.as_deref() == Some("IDENTITY") {
            None
        } else {
            feature("observation.state")?
        };
        Ok((NormStats { state, actions }, path, eps))
    }

    /// Write `{"norm_stats": {"state": ..., "actions": ...}}` as openpi's `normalize.save` does
    /// (`path` is the file, e.g. `<dir>/norm_stats.json`; parent folders are created). openpi
    /// requires mean and std, so both must be present.
    pub fn save_openpi(&self, path: &Path) -> Result<(), PreprocessError> {
        let mut table = Map::new();
        if let Some(state) = &self.state {
            table.insert("state".into(), stats_to_json(state, "state")?);
        }
        table.insert("actions".into(), stats_to_json(&self.actions, "actions")?);
        let text = serde_json::to_string_pretty(&json!({ "norm_stats": table }))
            .map_err(|e| err(format!("cannot serialise norm stats: {e}")))?;
        if let Some(parent) = path.parent() {
            std::fs::create_dir_all(parent)
                .map_err(|e| err(format!("cannot create {}: {e}", parent.display())))?;
        }
        std::fs::write(path, text).map_err(|e| err(format!("cannot write {}: {e}", path.display())))
    }
}

/// openpi's assets folder of a checkpoint: `dir/assets`, else the numerically largest
/// `dir/<step>/assets` (openpi's run directory holds one folder per saved step).
pub fn openpi_assets_root(dir: &Path) -> Option<PathBuf> {
    let direct = dir.join("assets");
    if direct.is_dir() {
        return Some(direct);
    }
    let mut steps: Vec<(u64, PathBuf)> = std::fs::read_dir(dir)
        .ok()?
        .flatten()
        .filter_map(|e| {
            let n: u64 = e.file_name().to_str()?.parse().ok()?;
            let a = e.path().join("assets");
            a.is_dir().then_some((n, a))
        })
        .collect();
    steps.sort();
    steps.pop().map(|(_, p)| p)
}

/// Every `norm_stats.json` under an assets root (`<asset_id>/norm_stats.json`, ids may nest as
/// `physical-intelligence/libero`), sorted.
pub fn openpi_stats_files(root: &Path) -> Vec<PathBuf> {
    fn walk(dir: &Path, depth: usize, out: &mut Vec<PathBuf>) {
        let Ok(entries) = std::fs::read_dir(dir) else {
            return;
        };
        for entry in entries.flatten() {
            let p = entry.path();
            if p.is_dir() {
                if depth > 0 {
                    walk(&p, depth - 1, out);
                }
            } else if p.file_name().is_some_and(|n| n == "norm_stats.json") {
                out.push(p);
            }
        }
    }
    let mut out = Vec::new();
    walk(root, 4, &mut out);
    out.sort();
    out
}

/// The stats file of a checkpoint folder: `norm_stats.json`, else exactly one openpi
/// `assets/<asset_id>/norm_stats.json` (also under the newest `<step>/`), else LeRobot's
/// `policy_preprocessor.json`. Several openpi stats are refused (which robot's is meant?).
pub fn find_stats_file(dir: &Path) -> Result<Option<PathBuf>, PreprocessError> {
    let direct = dir.join("norm_stats.json");
    if direct.is_file() {
        return Ok(Some(direct));
    }
    if let Some(root) = openpi_assets_root(dir) {
        let found = openpi_stats_files(&root);
        if found.len() > 1 {
            let list: Vec<String> = found.iter().map(|p| p.display().to_string()).collect();
            return Err(err(format!(
                "several openpi norm stats found, cannot choose: {}; keep the one of this robot \
                 or copy it to {}",
                list.join(", "),
                direct.display()
            )));
        }
        if let Some(p) = found.into_iter().next() {
            return Ok(Some(p));
        }
    }
    let pre = dir.join("policy_preprocessor.json");
    Ok(pre.is_file().then_some(pre))
}

fn vec_from_json(v: &Value, what: &str) -> Result<Option<Vec<f32>>, PreprocessError> {
    match v {
        Value::Null => Ok(None),
        Value::Array(items) => items
            .iter()
            .enumerate()
            .map(|(i, x)| {
                x.as_f64()
                    .map(|f| f as f32)
                    .ok_or_else(|| err(format!("{what}[{i}] is {x}, expected a number")))
            })
            .collect::<Result<Vec<_>, _>>()
            .map(Some),
        other => Err(err(format!(
            "{what} is {other}, expected a list of numbers"
        ))),
    }
}

fn stats_from_json(v: &Value, what: &str) -> Result<Stats, PreprocessError> {
    let obj = v
        .as_object()
        .ok_or_else(|| err(format!("{what} is not an object")))?;
    let field = |k: &str| match obj.get(k) {
        None => Ok(None),
        Some(x) => vec_from_json(x, &format!("{what}.{k}")),
    };
    let s = Stats {
        mean: field("mean")?,
        std: field("std")?,
        q01: field("q01")?,
        q99: field("q99")?,
    };
    check_stats(&s, what)?;
    Ok(s)
}

fn check_stats(s: &Stats, what: &str) -> Result<(), PreprocessError> {
    for (name, v) in [
        ("mean", &s.mean),
        ("std", &s.std),
        ("q01", &s.q01),
        ("q99", &s.q99),
    ] {
        if let Some(v) = v {
            if let Some(i) = v.iter().position(|x| !x.is_finite()) {
                return Err(err(format!(
                    "{what}.{name}[{i}] is {}, expected a finite number",
                    v[i]
                )));
            }
        }
    }
    for (a, b, an, bn) in [
        (&s.mean, &s.std, "mean", "std"),
        (&s.q01, &s.q99, "q01", "q99"),
    ] {
        match (a, b) {
            (Some(a), Some(b)) if a.len() != b.len() => {
                return Err(err(format!(
                    "{what}: {an} has {} values but {bn} has {}",
                    a.len(),
                    b.len()
                )))
            }
            (Some(_), None) | (None, Some(_)) => {
                return Err(err(format!(
                    "{what}: {an} and {bn} must both be present or both absent"
                )))
            }
            _ => {}
        }
    }
    Ok(())
}

fn stats_to_json(s: &Stats, what: &str) -> Result<Value, PreprocessError> {
    check_stats(s, what)?;
    let (Some(mean), Some(std)) = (&s.mean, &s.std) else {
        return Err(err(format!(
            "{what} stats need mean and std to be saved in openpi's format"
        )));
    };
    Ok(json!({ "mean": mean, "std": std, "q01": s.q01, "q99": s.q99 }))
}

fn tensor_f32(
    st: &safetensors::SafeTensors<'_>,
    key: &str,
    file: &Path,
) -> Result<Option<Vec<f32>>, PreprocessError> {
    use safetensors::Dtype;
    let view = match st.tensor(key) {
        Ok(v) => v,
        Err(safetensors::SafeTensorError::TensorNotFound(_)) => return Ok(None),
        Err(e) => return Err(err(format!("{}: tensor `{key}`: {e}", file.display()))),
    };
    let shape = view.shape();
    let n: usize = shape.iter().product();
    // Stats are per-dimension vectors; a leading batch of 1 is tolerated.
    if shape.iter().filter(|&&d| d != 1).count() > 1 {
        return Err(err(format!(
            "{}: tensor `{key}` has shape {shape:?}, expected a vector",
            file.display()
        )));
    }
    let data = view.data();
    let values: Vec<f32> = match view.dtype() {
        Dtype::F32 => data
            .chunks_exact(4)
            .map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]]))
            .collect(),
        Dtype::F64 => data
            .chunks_exact(8)
            .map(|b| f64::from_le_bytes(b.try_into().unwrap_or([0; 8])) as f32)
            .collect(),
        Dtype::BF16 => data
            .chunks_exact(2)
            .map(|b| half::bf16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        Dtype::F16 => data
            .chunks_exact(2)
            .map(|b| half::f16::from_le_bytes([b[0], b[1]]).to_f32())
            .collect(),
        other => {
            return Err(err(format!(
                "{}: tensor `{key}` has dtype {other:?}, expected a float type",
                file.display()
            )))
        }
    };
    if values.len() != n {
        return Err(err(format!(
            "{}: tensor `{key}` data is truncated",
            file.display()
        )));
    }
    Ok(Some(values))
}

#[cfg(test)]
mod tests {
    use super::*;
    use safetensors::tensor::TensorView;
    use safetensors::Dtype;

    fn stats(q01: &[f32], q99: &[f32]) -> Stats {
        Stats {
            mean: Some(vec![0.0; q01.len()]),
            std: Some(vec![1.0; q01.len()]),
            q01: Some(q01.to_vec()),
            q99: Some(q99.to_vec()),
        }
    }

    #[test]
    fn normalize_maps_quantiles_to_unit_range_without_clipping() {
        let s = stats(&[0.0, -2.0, 5.0], &[10.0, 2.0, 5.0]);
        let n = Normalizer::default()
            .normalize(&s, &[0.0, 2.0, 5.0])
            .unwrap();
        assert!((n[0] + 1.0).abs() < 1e-6);
        assert!((n[1] - 1.0).abs() < 1e-6);
        assert!((n[2] + 1.0).abs() < 1e-6); // q01 == q99: (x - q01) / 1e-6 = 0 -> -1
                                            // Beyond q99: openpi does not clip.
        let far = Normalizer::default().normalize(&s, &[20.0]).unwrap();
        assert!((far[0] - 3.0).abs() < 1e-5, "{far:?}");
        // Shorter input uses the first stats only (openpi slices stats to x).
        assert_eq!(
            Normalizer::default().normalize(&s, &[5.0]).unwrap().len(),
            1
        );
    }

    #[test]
    fn normalize_errors() {
        let s = stats(&[0.0], &[1.0]);
        let e = Normalizer::default()
            .normalize(&s, &[1.0, 2.0])
            .unwrap_err()
            .to_string();
        assert!(e.contains('2') && e.contains('1'), "{e}");
        let no_q = Stats {
            mean: Some(vec![0.0]),
            std: Some(vec![1.0]),
            q01: None,
            q99: None,
        };
        assert!(Normalizer::default()
            .normalize(&no_q, &[1.0])
            .unwrap_err()
            .to_string()
            .contains("q01"));
        let bad = Stats {
            q01: Some(vec![0.0, 1.0]),
            q99: Some(vec![1.0]),
            ..Default::default()
        };
        assert!(Normalizer::default().normalize(&bad, &[1.0]).is_err());
    }

    #[test]
    fn unnormalize_inverts_normalize_on_stat_dims_and_keeps_padding() {
        let q01 = [-1.5f32, 0.2, 3.0];
        let q99 = [2.5f32, 0.9, 7.0];
        let s = stats(&q01, &q99);
        let (horizon, width) = (2, 5);
        let raw = [[-1.0f32, 0.5, 6.0], [2.0, 0.25, 3.5]];
        let mut chunk = Vec::new();
        for row in &raw {
            chunk.extend(Normalizer::default().normalize(&s, row).unwrap());
            chunk.extend([0.7, -0.3]); // padded model dims
        }
        Normalizer::default()
            .unnormalize_actions(&s, &mut chunk, horizon, width)
            .unwrap();
        for (r, row) in raw.iter().enumerate() {
            for (i, v) in row.iter().enumerate() {
                assert!((chunk[r * width + i] - v).abs() < 1e-5, "{chunk:?}");
            }
            assert_eq!(&chunk[r * width + 3..r * width + 5], &[0.7, -0.3]);
        }
        let trimmed = trim_actions(&chunk, horizon, width, 3);
        assert_eq!(trimmed.len(), 6);
        assert!((trimmed[3] - 2.0).abs() < 1e-5);
    }

    #[test]
    fn unnormalize_errors_and_lerobot_rule() {
        let s = stats(&[0.0, 0.0], &[1.0, 1.0]);
        let mut short = vec![0.0; 3];
        let e = Normalizer::default()
            .unnormalize_actions(&s, &mut short, 2, 2)
            .unwrap_err()
            .to_string();
        assert!(e.contains("3 values") && e.contains('4'), "{e}");
        let mut narrow = vec![0.0; 2];
        assert!(Normalizer::default()
            .unnormalize_actions(&s, &mut narrow, 2, 1)
            .is_err());
        // LeRobot: no +1e-6, so x = 1 maps exactly to q99.
        let mut one = vec![1.0f32, 1.0];
        Normalizer::new(QuantileEps::LeRobot(1e-8))
            .unnormalize_actions(&s, &mut one, 1, 2)
            .unwrap();
        assert_eq!(one, vec![1.0, 1.0]);
        let mut one = vec![1.0f32, 1.0];
        Normalizer::default()
            .unnormalize_actions(&s, &mut one, 1, 2)
            .unwrap();
        assert!(one[0] > 1.0 && one[0] < 1.0 + 2e-6);
    }

    #[test]
    fn trim_never_panics() {
        let a: Vec<f32> = (0..6).map(|x| x as f32).collect();
        assert_eq!(trim_actions(&a, 2, 3, 2), vec![0.0, 1.0, 3.0, 4.0]);
        assert_eq!(trim_actions(&a, 2, 3, 9), a);
        assert_eq!(trim_actions(&a, 5, 3, 1), vec![0.0, 3.0]);
        assert!(trim_actions(&a, 2, 0, 1).is_empty());
    }

    #[test]
    fn openpi_save_load_round_trip_under_assets() {
        let dir = tempfile::tempdir().unwrap();
        let ns = NormStats {
            state: Some(stats(&[0.1, -0.25], &[0.9, 3.0])),
            actions: Stats {
                q01: None,
                q99: None,
                ..stats(&[1.0], &[2.0])
            },
        };
        let path = dir
            .path()
            .join("assets/physical-intelligence/libero/norm_stats.json");
        ns.save_openpi(&path).unwrap();
        let text = std::fs::read_to_string(&path).unwrap();
        let v: Value = serde_json::from_str(&text).unwrap();
        assert!(v["norm_stats"]["actions"]["q01"].is_null());
        assert_eq!(v["norm_stats"]["state"]["q99"][1], json!(3.0));
        let (back, src) = NormStats::load_dir_with_source(dir.path())
            .unwrap()
            .unwrap();
        assert_eq!(back, ns);
        assert_eq!(src, StatsSource::Openpi { path: path.clone() });
        // A second candidate makes the choice ambiguous.
        ns.save_openpi(&dir.path().join("assets/other/norm_stats.json"))
            .unwrap();
        let e = NormStats::load_dir(dir.path()).unwrap_err().to_string();
        assert!(e.contains("several"), "{e}");
        // One directly in the directory wins.
        ns.save_openpi(&dir.path().join("norm_stats.json")).unwrap();
        assert_eq!(NormStats::load_dir(dir.path()).unwrap().unwrap(), ns);
    }

    #[test]
    fn openpi_reads_reference_layout_and_rejects_bad_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("norm_stats.json");
        // Shaped like openpi's serialize_json output (pydantic, indent 2).
        std::fs::write(
            &p,
            r#"{"norm_stats": {"state": {"mean": [1.0, 2.0], "std": [0.5, 0.5], "q01": [0.0, 1.0], "q99": [2.0, 3.0]},
                 "actions": {"mean": [0.0], "std": [1.0], "q01": [-1.0], "q99": [1.0]}}}"#,
        )
        .unwrap();
        let ns = NormStats::load_dir(dir.path()).unwrap().unwrap();
        assert_eq!(ns.state.as_ref().unwrap().q01, Some(vec![0.0, 1.0]));
        assert_eq!(ns.actions.q99, Some(vec![1.0]));

        std::fs::write(
            &p,
            r#"{"norm_stats": {"state": {"mean": [1.0], "std": [1.0]}}}"#,
        )
        .unwrap();
        assert!(NormStats::load_dir(dir.path())
            .unwrap_err()
            .to_string()
            .contains("actions"));
        std::fs::write(
            &p,
            r#"{"norm_stats": {"actions": {"mean": [1.0], "std": [1.0, 2.0]}}}"#,
        )
        .unwrap();
        let e = NormStats::load_dir(dir.path()).unwrap_err().to_string();
        assert!(e.contains("mean has 1") && e.contains("std has 2"), "{e}");
        std::fs::write(
            &p,
            r#"{"norm_stats": {"actions": {"mean": ["x"], "std": [1.0]}}}"#,
        )
        .unwrap();
        assert!(NormStats::load_dir(dir.path())
            .unwrap_err()
            .to_string()
            .contains("mean[0]"));
        std::fs::write(&p, "{").unwrap();
        assert!(NormStats::load_dir(dir.path())
            .unwrap_err()
            .to_string()
            .contains("JSON"));
        let empty = tempfile::tempdir().unwrap();
        assert_eq!(NormStats::load_dir(empty.path()).unwrap(), None);
    }

    fn write_lerobot(dir: &Path, state_file: &str, norm_map: Value, tensors: &[(&str, Vec<f32>)]) {
        let pre = json!({
            "name": "policy_preprocessor",
            "steps": [
                {"registry_name": "rename_observations_processor", "config": {"rename_map": {}}},
                {"registry_name": "to_batch_processor", "config": {}},
                {"registry_name": "normalizer_processor",
                 "config": {"eps": 1e-8, "features": {}, "norm_map": norm_map},
                 "state_file": state_file},
            ]
        });
        std::fs::write(dir.join("policy_preprocessor.json"), pre.to_string()).unwrap();
        let bytes: Vec<(String, Vec<u8>, usize)> = tensors
            .iter()
            .map(|(k, v)| {
                (
                    k.to_string(),
                    v.iter().flat_map(|x| x.to_le_bytes()).collect(),
                    v.len(),
                )
            })
            .collect();
        let views: Vec<(String, TensorView<'_>)> = bytes
            .iter()
            .map(|(k, b, n)| (k.clone(), TensorView::new(Dtype::F32, vec![*n], b).unwrap()))
            .collect();
        let data = safetensors::serialize(views, None).unwrap();
        std::fs::write(dir.join(state_file), data).unwrap();
    }

    #[test]
    fn lerobot_stats_via_named_state_file() {
        let dir = tempfile::tempdir().unwrap();
        // Not step 0 and not the usual index: the name must be taken from the JSON.
        let file = "policy_preprocessor_step_2_normalizer_processor.safetensors";
        let quant = json!({"VISUAL": "IDENTITY", "STATE": "QUANTILES", "ACTION": "QUANTILES"});
        write_lerobot(
            dir.path(),
            file,
            quant.clone(),
            &[
                ("observation.state.mean", vec![0.0, 1.0]),
                ("observation.state.std", vec![1.0, 1.0]),
                ("observation.state.q01", vec![-1.0, 0.0]),
                ("observation.state.q99", vec![1.0, 2.0]),
                ("observation.state.min", vec![-3.0, -3.0]),
                ("action.mean", vec![0.5]),
                ("action.std", vec![2.0]),
                ("action.q01", vec![-4.0]),
                ("action.q99", vec![4.0]),
                ("observation.images.base_0_rgb.mean", vec![0.4, 0.4, 0.4]),
            ],
        );
        let (ns, src) = NormStats::load_dir_with_source(dir.path())
            .unwrap()
            .unwrap();
        assert_eq!(
            src,
            StatsSource::LeRobot {
                path: dir.path().join(file),
                eps: 1e-8
            }
        );
        assert_eq!(src.quantile_eps(), QuantileEps::LeRobot(1e-8));
        let st = ns.state.unwrap();
        assert_eq!(st.q01, Some(vec![-1.0, 0.0]));
        assert_eq!(st.q99, Some(vec![1.0, 2.0]));
        assert_eq!(ns.actions.q01, Some(vec![-4.0]));
        assert_eq!(ns.actions.mean, Some(vec![0.5]));

        // A renamed step file is followed too.
        let other = tempfile::tempdir().unwrap();
        write_lerobot(
            other.path(),
            "stats_custom.safetensors",
            quant.clone(),
            &[("action.q01", vec![0.0]), ("action.q99", vec![1.0])],
        );
        let ns = NormStats::load_dir(other.path()).unwrap().unwrap();
        assert_eq!(ns.state, None);
        assert_eq!(ns.actions.q99, Some(vec![1.0]));
    }

    #[test]
    fn lerobot_errors_are_precise() {
        let dir = tempfile::tempdir().unwrap();
        let quant = json!({"STATE": "QUANTILES", "ACTION": "QUANTILES"});
        write_lerobot(
            dir.path(),
            "n.safetensors",
            quant.clone(),
            &[("action.q01", vec![0.0, 1.0]), ("action.q99", vec![1.0])],
        );
        let e = NormStats::load_dir(dir.path()).unwrap_err().to_string();
        assert!(e.contains("q01 has 2") && e.contains("q99 has 1"), "{e}");

        let half_state = [
            ("observation.state.q01", vec![0.0]),
            ("action.q01", vec![0.0]),
            ("action.q99", vec![1.0]),
        ];
        write_lerobot(dir.path(), "n.safetensors", quant.clone(), &half_state);
        let e = NormStats::load_dir(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("observation.state") && e.contains("both be present"),
            "{e}"
        );

        write_lerobot(
            dir.path(),
            "n.safetensors",
            quant.clone(),
            &[("observation.state.q01", vec![0.0])],
        );
        let e = NormStats::load_dir(dir.path()).unwrap_err().to_string();
        assert!(e.contains("no `action.*`"), "{e}");

        write_lerobot(
            dir.path(),
            "n.safetensors",
            json!({"ACTION": "MEAN_STD"}),
            &[("action.mean", vec![0.0])],
        );
        let e = NormStats::load_dir(dir.path()).unwrap_err().to_string();
        assert!(e.contains("MEAN_STD"), "{e}");

        write_lerobot(dir.path(), "../escape.safetensors", quant.clone(), &[]);
        assert!(NormStats::load_dir(dir.path())
            .unwrap_err()
            .to_string()
            .contains("plain file name"));

        write_lerobot(
            dir.path(),
            "n.safetensors",
            quant,
            &[("action.q01", vec![0.0]), ("action.q99", vec![1.0])],
        );
        std::fs::write(dir.path().join("n.safetensors"), b"garbage").unwrap();
        assert!(NormStats::load_dir(dir.path())
            .unwrap_err()
            .to_string()
            .contains("safetensors"));
        std::fs::remove_file(dir.path().join("n.safetensors")).unwrap();
        assert!(NormStats::load_dir(dir.path())
            .unwrap_err()
            .to_string()
            .contains("n.safetensors"));
    }
}
