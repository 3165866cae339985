//! A safetensors file as a table of canonical tensor names (openpi's), whatever naming the file
//! uses: openpi's converter (no prefix), LeRobot (`model.`), the IMLE-VLA LeRobot fork (`model.`
//! and `model_ema.` in one file), PEFT LoRA factors (merged at load), and the tied token
//! embedding stored only as `lm_head`. Every tensor is checked against the model's config before
//! anything is built, and the used ones are scanned for non-finite values.

use std::collections::{BTreeMap, HashMap, HashSet};
use std::path::{Path, PathBuf};
use std::sync::Arc;

use candle_core::safetensors::MmapedSafetensors;
use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

use crate::model::names::{self, expected_tensors, Part};
use crate::model::{DenseDtype, Pi05Config};

/// Which copy of the weights to read from a file that holds both (the IMLE-VLA LeRobot fork
/// saves the trained model as `model.*` and its EMA as `model_ema.*`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum WeightSet {
    /// The trained weights (`model.*`).
    Main,
    /// Their exponential moving average (`model_ema.*`).
    Ema,
}

impl WeightSet {
    /// `main` or `ema`, as config files and metadata spell it.
    pub fn as_str(self) -> &'static str {
        match self {
            WeightSet::Main => "main",
            WeightSet::Ema => "ema",
        }
    }
}

impl std::str::FromStr for WeightSet {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "main" => Ok(WeightSet::Main),
            "ema" => Ok(WeightSet::Ema),
            other => Err(format!(
                "unknown weight set `{other}` (expected main or ema)"
            )),
        }
    }
}

/// How a file names its tensors.
#[derive(Clone, Debug, PartialEq, Eq)]
pub enum Naming {
    /// openpi's names as they are (openpi's and the authors' converters, our own files).
    Openpi,
    /// LeRobot's: every name behind `model.`.
    LeRobot,
    /// The IMLE-VLA LeRobot fork with EMA: `model.*` and `model_ema.*` side by side.
    LeRobotWithEma,
}

impl Naming {
    /// A human description for logs and error messages.
    pub fn describe(&self) -> &'static str {
        match self {
            Naming::Openpi => "openpi (no prefix)",
            Naming::LeRobot => "LeRobot (`model.` prefix)",
            Naming::LeRobotWithEma => {
                "IMLE-VLA LeRobot fork (`model.` and `model_ema.` in one file)"
            }
        }
    }
}

/// LoRA factors found in a file are merged as `W + (alpha / r) B A` (PEFT's scaling).
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LoraScale {
    /// The LoRA rank (rows of A, columns of B).
    pub r: usize,
    /// PEFT's `lora_alpha`; the update is scaled by `alpha / r`.
    pub alpha: f64,
}

/// Why a checkpoint was refused. Every message names the file and, where it is one tensor, the
/// tensor.
#[derive(Debug, thiserror::Error)]
pub enum CheckpointError {
    /// The file could not be mapped, or a tensor in it could not be read.
    #[error("cannot open checkpoint {path}: {source}")]
    Open {
        /// The safetensors file.
        path: PathBuf,
        /// What candle reported.
        source: candle_core::Error,
    },
    /// The file does not exist.
    #[error("cannot open checkpoint {path}: no such file")]
    Missing {
        /// The path looked for.
        path: PathBuf,
    },
    /// Tensors missing, of the wrong shape or dtype, or not part of the configured model.
    #[error("checkpoint {path} does not match the model it should hold:\n{problems}")]
    Mismatch {
        /// The safetensors file.
        path: PathBuf,
        /// One indented line per problem.
        problems: String,
    },
    /// A used tensor holds NaN or infinite values.
    #[error("checkpoint {path}: tensor {tensor} holds non-finite values ({count} of {total}); the file is damaged or the training diverged, so it is refused rather than served")]
    NonFinite {
        /// The safetensors file.
        path: PathBuf,
        /// The tensor's canonical name.
        tensor: String,
        /// Non-finite elements in it.
        count: usize,
        /// All its elements.
        total: usize,
    },
    /// Any other reason a file is refused (no such weight set, LoRA parts it cannot merge, ...).
    #[error("checkpoint {path}: {message}")]
    Other {
        /// The safetensors file.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

#[derive(Clone)]
enum Source {
    /// A tensor of the file, by its stored key.
    Stored(String),
    /// A tensor computed at load (a LoRA merge), f32 on the CPU.
    Merged(Tensor),
}

/// One weight set of a file under canonical names.
pub struct TensorTable {
    path: PathBuf,
    file: Arc<MmapedSafetensors>,
    naming: Naming,
    set: Option<WeightSet>,
    sets: Vec<WeightSet>,
    entries: BTreeMap<String, Source>,
    /// Names of merged LoRA modules (for the report).
    pub lora_merged: Vec<String>,
}

/// What a file holds before choosing a weight set: its naming and the sets present.
pub fn file_naming(keys: &[String]) -> (Naming, Vec<WeightSet>) {
    let main = keys.iter().any(|k| k.starts_with("model."));
    let ema = keys.iter().any(|k| k.starts_with("model_ema."));
    let all_prefixed = !keys.is_empty()
        && keys
            .iter()
            .all(|k| k.starts_with("model.") || k.starts_with("model_ema."));
    match (all_prefixed, main, ema) {
        (true, true, true) => (
            Naming::LeRobotWithEma,
            vec![WeightSet::Main, WeightSet::Ema],
        ),
        (true, true, false) => (Naming::LeRobot, vec![WeightSet::Main]),
        (true, false, true) => (Naming::LeRobotWithEma, vec![WeightSet::Ema]),
        _ => (Naming::Openpi, vec![]),
    }
}

fn mmap(path: &Path) -> Result<MmapedSafetensors, CheckpointError> {
    if !path.is_file() {
        return Err(CheckpointError::Missing {
            path: path.to_path_buf(),
        });
    }
    // SAFETY: the file is mapped read-only; the server never writes checkpoints while serving,
    // and a user replacing the file under a running server is outside what we can guard.
    unsafe { MmapedSafetensors::new(path) }.map_err(|source| CheckpointError::Open {
        path: path.to_path_buf(),
        source,
    })
}

/// Stored names inside the PEFT wrapper lose `base_model.model.`; the LoRA parts are recognised
/// by PEFT's suffixes.
enum LoraPart {
    Base(String),
    A(String),
    B(String),
}

fn lora_part(name: &str) -> Option<LoraPart> {
    for (marker, ctor) in [
        (".lora_A.", LoraPart::A as fn(String) -> LoraPart),
        (".lora_B.", LoraPart::B as fn(String) -> LoraPart),
    ] {
        if let Some(i) = name.find(marker) {
            let rest = &name[i + marker.len()..];
            // `M.lora_A.<adapter>.weight` (PEFT) or `M.lora_A.weight` (merged adapters saved plain).
            if rest == "weight"
                || (rest.ends_with(".weight") && !rest[..rest.len() - 7].contains('.'))
            {
                return Some(ctor(name[..i].to_string()));
            }
        }
    }
    name.strip_suffix(".base_layer.weight")
        .map(|m| LoraPart::Base(format!("{m}.weight")))
}

impl TensorTable {
    /// Open `path` and take weight set `set` (`None`: the file's only set, or `model.*` when it
    /// has both). LoRA factors are merged with `lora` or refused when it is `None`.
    pub fn open(
        path: &Path,
        set: Option<WeightSet>,
        lora: Option<LoraScale>,
    ) -> Result<Self, CheckpointError> {
        let file = mmap(path)?;
        let err = |message: String| CheckpointError::Other {
            path: path.to_path_buf(),
            message,
        };
        let keys: Vec<String> = file.tensors().into_iter().map(|(k, _)| k).collect();
        let (naming, sets) = file_naming(&keys);
        let set = match (set, sets.is_empty()) {
            (None, true) => None,
            (None, false) => sets.first().copied(),
            (Some(s), false) if sets.contains(&s) => Some(s),
            (Some(WeightSet::Main), true) => None,
            (Some(s), _) => {
                return Err(err(format!(
                    "has no {} weights (it holds: {})",
                    s.as_str(),
                    if sets.is_empty() {
                        "one unprefixed set".to_string()
                    } else {
                        sets.iter()
                            .map(|s| s.as_str())
                            .collect::<Vec<_>>()
                            .join(", ")
                    }
                )))
            }
        };
        let prefix = match set {
            None => "",
            Some(WeightSet::Main) => "model.",
            Some(WeightSet::Ema) => "model_ema.",
        };
        let mut entries = BTreeMap::new();
        let mut bases: HashMap<String, String> = HashMap::new();
        let mut a_of: HashMap<String, String> = HashMap::new();
        let mut b_of: HashMap<String, String> = HashMap::new();
        for key in &keys {
            let Some(rest) = key.strip_prefix(prefix) else {
                continue;
            };
            let canonical = rest.replace("base_model.model.", "");
            match lora_part(&canonical) {
                Some(LoraPart::Base(m)) => {
                    bases.insert(m, key.clone());
                }
                Some(LoraPart::A(m)) => {
                    a_of.insert(m, key.clone());
                }
                Some(LoraPart::B(m)) => {
                    b_of.insert(m, key.clone());
                }
                None if canonical.contains("lora_") => {
                    return Err(err(format!(
                    "tensor {key} looks like a LoRA/DoRA part this server cannot merge (it knows \
                         PEFT's `base_layer`, `lora_A.<adapter>`, `lora_B.<adapter>`); merge the \
                         adapters into the weights first (PEFT `merge_and_unload`)"
                )))
                }
                None => {
                    let canonical = canonical
                        .strip_suffix(".base_layer.bias")
                        .map(|m| format!("{m}.bias"))
                        .unwrap_or(canonical);
                    entries.insert(canonical, Source::Stored(key.clone()));
                }
            }
        }
        let mut lora_merged = Vec::new();
        if !a_of.is_empty() || !b_of.is_empty() || !bases.is_empty() {
            let Some(scale) = lora else {
                return Err(err(format!(
                    "holds LoRA factors ({} modules, e.g. {}) but its config gives no lora_r / \
                     lora_alpha to merge them with; add `use_lora`, `lora_r` and `lora_alpha` to \
                     config.json as the LeRobot fork writes them",
                    a_of.len().max(bases.len()),
                    a_of.values()
                        .chain(bases.values())
                        .next()
                        .cloned()
                        .unwrap_or_default()
                )));
            };
            let mut modules: Vec<&String> = bases.keys().collect();
            modules.sort();
            for m in modules {
                let weight_name = m.clone();
                let module = weight_name.trim_end_matches(".weight").to_string();
                let (Some(a), Some(b)) = (a_of.remove(&module), b_of.remove(&module)) else {
                    return Err(err(format!(
                        "LoRA module {module}: a base weight without both lora_A and lora_B factors"
                    )));
                };
                let merged = merge_lora(&file, &bases[m], &a, &b, scale)
                    .map_err(|e| err(format!("merging LoRA module {module}: {e}")))?;
                entries.insert(weight_name, Source::Merged(merged));
                lora_merged.push(module);
            }
            if let Some(left) = a_of.keys().chain(b_of.keys()).next() {
                return Err(err(format!(
                    "LoRA factors for {left} without a `base_layer` weight: not a layout this server knows"
                )));
            }
        }
        // The tied token embedding: files saved by `safetensors.torch.save_model` keep only one
        // name of a tied pair, and pi0.5's is the lm_head.
        if !entries.contains_key(names::EMBED) {
            if let Some(src) = entries.get(names::LM_HEAD).cloned() {
                entries.insert(names::EMBED.to_string(), src);
            }
        }
        Ok(Self {
            path: path.to_path_buf(),
            file: Arc::new(file),
            naming,
            set,
            sets,
            entries,
            lora_merged,
        })
    }

    /// The safetensors file.
    pub fn path(&self) -> &Path {
        &self.path
    }
    /// How the file names its tensors.
    pub fn naming(&self) -> &Naming {
        &self.naming
    }
    /// The weight set read (`None`: the file has only one, unprefixed).
    pub fn weight_set(&self) -> Option<WeightSet> {
        self.set
    }
    /// The weight sets the file holds (empty: one unprefixed set).
    pub fn sets_in_file(&self) -> &[WeightSet] {
        &self.sets
    }
    /// Every canonical tensor name the table resolves, sorted.
    pub fn names(&self) -> impl Iterator<Item = &String> {
        self.entries.keys()
    }
    /// Whether the table has a tensor of this canonical name.
    pub fn contains(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }

    /// Shape and stored dtype of a tensor by canonical name.
    pub fn info(&self, name: &str) -> Option<(Vec<usize>, safetensors::Dtype)> {
        match self.entries.get(name)? {
            Source::Stored(k) => {
                let v = self.file.get(k).ok()?;
                Some((v.shape().to_vec(), v.dtype()))
            }
            Source::Merged(t) => Some((t.dims().to_vec(), safetensors::Dtype::F32)),
        }
    }

    /// The stored bytes and dtype of a tensor (merged tensors as f32 little-endian).
    pub fn raw(&self, name: &str) -> Option<(safetensors::Dtype, Vec<usize>, Vec<u8>)> {
        match self.entries.get(name)? {
            Source::Stored(k) => {
                let v = self.file.get(k).ok()?;
                Some((v.dtype(), v.shape().to_vec(), v.data().to_vec()))
            }
            Source::Merged(t) => {
                let data: Vec<f32> = t.flatten_all().ok()?.to_vec1().ok()?;
                let bytes = data.iter().flat_map(|x| x.to_le_bytes()).collect();
                Some((safetensors::Dtype::F32, t.dims().to_vec(), bytes))
            }
        }
    }

    /// How many tensors of each stored dtype (over the canonical names).
    pub fn dtype_counts(&self) -> BTreeMap<String, usize> {
        let mut out = BTreeMap::new();
        for name in self.entries.keys() {
            if name == names::EMBED && !self.is_stored_as(name, name) {
                continue; // an alias of lm_head, counted once
            }
            if let Some((_, dt)) = self.info(name) {
                *out.entry(format!("{dt:?}").to_lowercase()).or_default() += 1;
            }
        }
        out
    }

    fn is_stored_as(&self, name: &str, stored_suffix: &str) -> bool {
        matches!(self.entries.get(name), Some(Source::Stored(k)) if k.ends_with(stored_suffix))
    }

    /// Check the table holds exactly the tensors of `part` of `cfg` (all with `None`), with the
    /// right shapes and float dtypes; returns the names it holds but the model does not use
    /// (unused lm_heads, the other part).
    pub fn check(
        &self,
        cfg: &Pi05Config,
        part: Option<Part>,
    ) -> Result<Vec<String>, CheckpointError> {
        let all = expected_tensors(cfg);
        let expected: Vec<_> = all
            .iter()
            .filter(|(_, _, p)| part.is_none_or(|want| want == *p))
            .collect();
        let mut problems = Vec::new();
        for (name, shape, _) in &expected {
            match self.info(name) {
                None => problems.push(format!(
                    "  missing tensor {name} (expected shape {shape:?})"
                )),
                Some((s, dt)) => {
                    if &s != shape {
                        problems.push(format!(
                            "  tensor {name}: expected shape {shape:?}, found {s:?}"
                        ));
                    }
                    if !matches!(
                        dt,
                        safetensors::Dtype::F32
                            | safetensors::Dtype::BF16
                            | safetensors::Dtype::F16
                    ) {
                        problems.push(format!("  tensor {name}: unsupported dtype {dt:?}"));
                    }
                }
            }
        }
        let wanted: HashSet<&str> = expected.iter().map(|(n, _, _)| n.as_str()).collect();
        let known: HashSet<&str> = all.iter().map(|(n, _, _)| n.as_str()).collect();
        let mut ignored = Vec::new();
        for name in self.entries.keys() {
            if wanted.contains(name.as_str()) {
                continue;
            }
            let known_unused = name == names::LM_HEAD || name == names::EXPERT_LM_HEAD;
            if known_unused || (part.is_some() && known.contains(name.as_str())) {
                ignored.push(name.clone());
            } else {
                // A tensor we do not know usually means the config describes another model (more
                // layers than it says, say); refuse rather than serve a different network.
                problems.push(format!(
                    "  unexpected tensor {name}: not part of pi0.5 as the config describes it"
                ));
            }
        }
        if !problems.is_empty() {
            return Err(CheckpointError::Mismatch {
                path: self.path.clone(),
                problems: problems.join("\n"),
            });
        }
        Ok(ignored)
    }

    /// Refuse a file whose used tensors hold NaN or infinity (a damaged file or a diverged run
    /// would otherwise load, warm up and serve non-finite actions). Reads the stored bits.
    pub fn scan_finite(&self, cfg: &Pi05Config, part: Option<Part>) -> Result<(), CheckpointError> {
        for (name, _, p) in expected_tensors(cfg) {
            if part.is_some_and(|want| want != p) {
                continue;
            }
            let bad = match self.entries.get(&name) {
                None => continue,
                Some(Source::Stored(k)) => {
                    let v = self.file.get(k).map_err(|source| CheckpointError::Open {
                        path: self.path.clone(),
                        source,
                    })?;
                    count_non_finite(v.dtype(), v.data())
                }
                Some(Source::Merged(t)) => {
                    let v: Vec<f32> =
                        t.flatten_all()
                            .and_then(|t| t.to_vec1())
                            .map_err(|source| CheckpointError::Open {
                                path: self.path.clone(),
                                source,
                            })?;
                    let n = v.len();
                    (v.iter().filter(|x| !x.is_finite()).count(), n)
                }
            };
            if bad.0 > 0 {
                return Err(CheckpointError::NonFinite {
                    path: self.path.clone(),
                    tensor: name,
                    count: bad.0,
                    total: bad.1,
                });
            }
        }
        Ok(())
    }

    /// A `VarBuilder` over this table in `dtype` on `device`, names as in openpi's checkpoint.
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        let backend = TableBackend {
            file: self.file.clone(),
            entries: Arc::new(self.entries.clone()),
        };
        VarBuilder::from_backend(Box::new(backend), dtype, device.clone())
    }
}

/// (non-finite count, element count) of little-endian float bytes.
fn count_non_finite(dtype: safetensors::Dtype, data: &[u8]) -> (usize, usize) {
    match dtype {
        safetensors::Dtype::F32 => {
            let n = data.len() / 4;
            let bad = data
                .chunks_exact(4)
                .filter(|c| {
                    u32::from_le_bytes([c[0], c[1], c[2], c[3]]) & 0x7f80_0000 == 0x7f80_0000
                })
                .count();
            (bad, n)
        }
        safetensors::Dtype::BF16 | safetensors::Dtype::F16 => {
            let mask = if dtype == safetensors::Dtype::BF16 {
                0x7f80
            } else {
                0x7c00
            };
            let n = data.len() / 2;
            let bad = data
                .chunks_exact(2)
                .filter(|c| u16::from_le_bytes([c[0], c[1]]) & mask == mask)
                .count();
            (bad, n)
        }
        _ => (0, 0),
    }
}

fn merge_lora(
    file: &MmapedSafetensors,
    base: &str,
    a: &str,
    b: &str,
    scale: LoraScale,
) -> candle_core::Result<Tensor> {
    let dev = Device::Cpu;
    let w = file.load(base, &dev)?.to_dtype(DType::F32)?;
    let a = file.load(a, &dev)?.to_dtype(DType::F32)?;
    let b = file.load(b, &dev)?.to_dtype(DType::F32)?;
    let (r, r2) = (a.dim(0)?, b.dim(1)?);
    if r != r2 || r != scale.r {
        candle_core::bail!(
            "factor rank {r} (B has {r2}) does not match the config's lora_r {}",
            scale.r
        );
    }
    let delta = (b.matmul(&a)? * (scale.alpha / scale.r as f64))?;
    if delta.dims() != w.dims() {
        candle_core::bail!(
            "B A has shape {:?}, the weight {:?}",
            delta.dims(),
            w.dims()
        );
    }
    w + delta
}

struct TableBackend {
    file: Arc<MmapedSafetensors>,
    entries: Arc<BTreeMap<String, Source>>,
}

impl candle_nn::var_builder::SimpleBackend for TableBackend {
    fn get(
        &self,
        s: candle_core::Shape,
        name: &str,
        _: candle_nn::Init,
        dtype: DType,
        dev: &Device,
    ) -> candle_core::Result<Tensor> {
        let t = self.get_unchecked(name, dtype, dev)?;
        if t.shape() != &s {
            candle_core::bail!(
                "tensor {name}: shape {:?}, expected {:?}",
                t.dims(),
                s.dims()
            );
        }
        Ok(t)
    }

    fn get_unchecked(&self, name: &str, dtype: DType, dev: &Device) -> candle_core::Result<Tensor> {
        match self.entries.get(name) {
            Some(Source::Stored(k)) => self.file.load(k, dev)?.to_dtype(dtype),
            Some(Source::Merged(t)) => t.to_device(dev)?.to_dtype(dtype),
            None => candle_core::bail!("cannot find tensor {name}"),
        }
    }

    fn contains_tensor(&self, name: &str) -> bool {
        self.entries.contains_key(name)
    }
}

/// A table checked against a config: what the engine, the trainer and the tests build from.
pub struct Checkpoint {
    table: TensorTable,
    /// Tensors in the file that pi0.5 does not use (unused lm_heads and similar).
    pub ignored: Vec<String>,
}

impl Checkpoint {
    /// Open `path` (its only weight set, or `model.*`) and check it holds exactly the tensors of
    /// `part` (all with `None`).
    pub fn open(
        path: &Path,
        cfg: &Pi05Config,
        part: Option<Part>,
    ) -> Result<Self, CheckpointError> {
        Self::from_table(TensorTable::open(path, None, None)?, cfg, part)
    }

    /// Check an opened table against `cfg` and scan the used tensors for non-finite values.
    pub fn from_table(
        table: TensorTable,
        cfg: &Pi05Config,
        part: Option<Part>,
    ) -> Result<Self, CheckpointError> {
        let ignored = table.check(cfg, part)?;
        table.scan_finite(cfg, part)?;
        Ok(Self { table, ignored })
    }

    /// The safetensors file.
    pub fn path(&self) -> &Path {
        self.table.path()
    }

    /// The checked table.
    pub fn table(&self) -> &TensorTable {
        &self.table
    }

    /// True for LeRobot's naming (keys behind `model.` / `model_ema.`).
    pub fn is_lerobot(&self) -> bool {
        self.table.naming != Naming::Openpi
    }

    /// A `VarBuilder` over the table in `dtype` on `device` (see [`TensorTable::var_builder`]).
    pub fn var_builder(&self, dtype: DType, device: &Device) -> VarBuilder<'static> {
        self.table.var_builder(dtype, device)
    }

    /// The frozen backbone (SigLIP, projector, embedding, VLM) from this file, every product in
    /// `dtype`.
    pub fn backbone(
        &self,
        cfg: &Pi05Config,
        dtype: DType,
        device: &Device,
    ) -> candle_core::Result<crate::model::Pi05Backbone> {
        self.backbone_as(cfg, dtype, DenseDtype::F32, device)
    }

    /// As [`Checkpoint::backbone`], the dense layers running as `dense` says.
    pub fn backbone_as(
        &self,
        cfg: &Pi05Config,
        dtype: DType,
        dense: DenseDtype,
        device: &Device,
    ) -> candle_core::Result<crate::model::Pi05Backbone> {
        crate::model::Pi05Backbone::new_as(cfg, dense, self.var_builder(dtype, device))
    }

    /// An action expert (with its projections and time MLP) from this file, every product in
    /// `dtype`.
    pub fn expert(
        &self,
        cfg: &Pi05Config,
        dtype: DType,
        device: &Device,
    ) -> candle_core::Result<crate::model::ActionExpert> {
        self.expert_as(cfg, dtype, DenseDtype::F32, device)
    }

    /// As [`Checkpoint::expert`], the Gemma layers' products running as `dense` says.
    pub fn expert_as(
        &self,
        cfg: &Pi05Config,
        dtype: DType,
        dense: DenseDtype,
        device: &Device,
    ) -> candle_core::Result<crate::model::ActionExpert> {
        crate::model::ActionExpert::new_as(cfg, dense, self.var_builder(dtype, device))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn non_finite_bits_are_counted_per_dtype() {
        let f32s: Vec<u8> = [1.0f32, f32::NAN, f32::INFINITY, -2.0, f32::NEG_INFINITY]
            .iter()
            .flat_map(|x| x.to_le_bytes())
            .collect();
        assert_eq!(count_non_finite(safetensors::Dtype::F32, &f32s), (3, 5));
        let bf: Vec<u8> = [1.0f32, f32::NAN, 3.0e38, f32::INFINITY]
            .iter()
            .flat_map(|x| half::bf16::from_f32(*x).to_le_bytes())
            .collect();
        // 3e38 rounds to a finite bf16 (its max is ~3.39e38).
        assert_eq!(count_non_finite(safetensors::Dtype::BF16, &bf), (2, 4));
        let f16: Vec<u8> = [1.0f32, 7e4, f32::NAN]
            .iter()
            .flat_map(|x| half::f16::from_f32(*x).to_le_bytes())
            .collect();
        // 7e4 overflows f16 to infinity.
        assert_eq!(count_non_finite(safetensors::Dtype::F16, &f16), (2, 3));
    }

    #[test]
    fn naming_is_told_by_the_prefixes() {
        let k = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<_>>();
        assert_eq!(file_naming(&k(&["a.b", "c"])).0, Naming::Openpi);
        assert_eq!(
            file_naming(&k(&["model.a", "model.b"])),
            (Naming::LeRobot, vec![WeightSet::Main])
        );
        assert_eq!(
            file_naming(&k(&["model.a", "model_ema.a"])),
            (
                Naming::LeRobotWithEma,
                vec![WeightSet::Main, WeightSet::Ema]
            )
        );
        // A stray unprefixed key means the file is not LeRobot-named.
        assert_eq!(file_naming(&k(&["model.a", "x"])).0, Naming::Openpi);
    }

    #[test]
    fn lora_parts_are_recognised() {
        assert!(matches!(
            lora_part("m.q_proj.lora_A.default.weight"),
            Some(LoraPart::A(m)) if m == "m.q_proj"
        ));
        assert!(matches!(
            lora_part("m.q_proj.lora_B.weight"),
            Some(LoraPart::B(m)) if m == "m.q_proj"
        ));
        assert!(matches!(
            lora_part("m.q_proj.base_layer.weight"),
            Some(LoraPart::Base(m)) if m == "m.q_proj.weight"
        ));
        assert!(lora_part("m.q_proj.weight").is_none());
    }
}
