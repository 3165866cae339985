//! `imle-vla compose`: one folder serving both heads over one backbone, from a flow checkpoint
//! (the base) and an IMLE checkpoint whose expert becomes the cIMLE head. Only sound when the two
//! share the backbone bit for bit (the LeRobot fork with LoRA off freezes all of PaliGemma); the
//! authors' JAX recipe trains SigLIP, so such a checkpoint is refused here and must be served as
//! a model of its own.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{bail, Context, Result};
use sha2::{Digest, Sha256};

use super::config::{CheckpointConfig, CimleHeadConfig, HeadsConfig, ModelSpec};
use super::formats::{detect, DetectOptions, ExpertRole};
use super::tensors::TensorTable;
use crate::model::names::{expected_tensors, Part};
use crate::model::CimleOutput;

/// What `compose` checked and wrote.
#[derive(Debug)]
pub struct Composed {
    /// The folder written.
    pub out: PathBuf,
    /// Backbone tensors compared (all equal).
    pub backbone_tensors: usize,
    /// sha256 over the backbone (names, dtypes, shapes and bytes, in name order).
    pub backbone_digest: String,
}

/// The stored bytes of every tensor of `part`, by canonical name.
type RawTensors = BTreeMap<String, (safetensors::Dtype, Vec<usize>, Vec<u8>)>;

fn raw_part(t: &TensorTable, cfg: &crate::model::Pi05Config, part: Part) -> Result<RawTensors> {
    let mut out = BTreeMap::new();
    for (name, _, p) in expected_tensors(cfg) {
        if p != part {
            continue;
        }
        let raw = t
            .raw(&name)
            .with_context(|| format!("{}: missing tensor {name}", t.path().display()))?;
        out.insert(name, raw);
    }
    Ok(out)
}

fn digest(tensors: &RawTensors) -> String {
    let mut h = Sha256::new();
    for (name, (dt, shape, bytes)) in tensors {
        h.update(name.as_bytes());
        h.update(format!("{dt:?}{shape:?}").as_bytes());
        h.update(bytes);
    }
    h.finalize().iter().map(|b| format!("{b:02x}")).collect()
}

fn write(path: &Path, tensors: &RawTensors) -> Result<()> {
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = tensors
        .iter()
        .map(|(n, (dt, shape, bytes))| {
            safetensors::tensor::TensorView::new(*dt, shape.clone(), bytes)
                .map(|v| (n.clone(), v))
                .with_context(|| format!("tensor {n}"))
        })
        .collect::<Result<_>>()?;
    safetensors::serialize_to_file(views, None, path)
        .with_context(|| format!("cannot write {}", path.display()))
}

/// Compose `base` (its backbone and flow expert) with the expert of `imle` as the cIMLE head,
/// written to `out` in our own format.
pub fn compose(base: &Path, imle: &Path, out: &Path) -> Result<Composed> {
    let b = detect(base, &DetectOptions::default())
        .with_context(|| format!("reading the base checkpoint {}", base.display()))?;
    let i = detect(
        imle,
        &DetectOptions {
            expert_role: Some(ExpertRole::Cimle),
            ..Default::default()
        },
    )
    .with_context(|| format!("reading the IMLE checkpoint {}", imle.display()))?;
    let (bcfg, icfg) = (b.config.model.resolve()?, i.config.model.resolve()?);
    if bcfg != icfg {
        bail!(
            "the two checkpoints have different model sizes ({} vs {}): not one backbone",
            serde_json::to_string(&bcfg)?,
            serde_json::to_string(&icfg)?
        );
    }
    if b.config
        .heads
        .flow
        .as_ref()
        .is_none_or(|f| f.weights.is_some())
    {
        bail!(
            "{} does not serve its own expert as a flow head (it is {}); compose takes a flow \
             checkpoint as the base",
            base.display(),
            b.format.describe()
        );
    }
    let same_prompt = b.config.prompt_style == i.config.prompt_style
        && b.config.state_in_prompt == i.config.state_in_prompt
        && b.config.state_pad_to == i.config.state_pad_to;
    if !same_prompt {
        bail!(
            "the checkpoints lay the prompt out differently ({:?}, state {}, pad {:?} vs {:?}, \
             state {}, pad {:?}): the cIMLE head was trained on other inputs than the base serves",
            b.config.prompt_style,
            b.config.state_in_prompt,
            b.config.state_pad_to,
            i.config.prompt_style,
            i.config.state_in_prompt,
            i.config.state_pad_to
        );
    }
    let bt = TensorTable::open(
        &base.join(&b.config.weights),
        b.config.weight_set,
        b.config.lora,
    )?;
    let it = TensorTable::open(
        &imle.join(&i.config.weights),
        i.config.weight_set,
        i.config.lora,
    )?;
    bt.check(&bcfg, None)?;
    it.check(&icfg, None)?;
    let base_backbone = raw_part(&bt, &bcfg, Part::Backbone)?;
    let imle_backbone = raw_part(&it, &icfg, Part::Backbone)?;
    let differing: Vec<&String> = base_backbone
        .iter()
        .filter(|(n, v)| imle_backbone.get(*n) != Some(v))
        .map(|(n, _)| n)
        .collect();
    if !differing.is_empty() {
        let shown: Vec<&str> = differing.iter().take(5).map(|s| s.as_str()).collect();
        bail!(
            "the backbones differ in {} of {} tensors (e.g. {}): the IMLE checkpoint was trained \
             with a different backbone (the authors' JAX recipe trains SigLIP and its projector), \
             so its expert only works over its own backbone. Serve the two as separate models \
             (one `imle-vla serve` per folder) instead of composing them",
            differing.len(),
            base_backbone.len(),
            shown.join(", ")
        );
    }
    let backbone_digest = digest(&base_backbone);
    let backbone_tensors = base_backbone.len();

    std::fs::create_dir_all(out).with_context(|| format!("cannot create {}", out.display()))?;
    let mut main = base_backbone;
    main.extend(raw_part(&bt, &bcfg, Part::Head)?);
    write(&out.join("model.safetensors"), &main)?;
    write(
        &out.join("cimle.safetensors"),
        &raw_part(&it, &icfg, Part::Head)?,
    )?;

    // Tokenizer and norm stats come with the base (the cIMLE head was trained on the same
    // normalised actions: the backbone check does not see that, so the report names both).
    let mut config = CheckpointConfig {
        model_id: format!("{}+{}", b.config.model_id, i.config.model_id),
        model: ModelSpec::Explicit(Box::new(bcfg)),
        weights: "model.safetensors".into(),
        heads: HeadsConfig {
            flow: b.config.heads.flow.clone(),
            cimle: Some(CimleHeadConfig {
                weights: Some("cimle.safetensors".into()),
                output: CimleOutput::Direct,
            }),
        },
        default_head: Some("cimle".into()),
        weight_set: None,
        lora: None,
        norm_stats: None,
        ..b.config.clone()
    };
    if base.join(&b.config.tokenizer).is_file() {
        std::fs::copy(
            base.join(&b.config.tokenizer),
            out.join(&b.config.tokenizer),
        )?;
    }
    if let Some(ns) = &b.config.norm_stats {
        let src = base.join(ns);
        if ns.ends_with("policy_preprocessor.json") {
            // LeRobot: the json and the normalizer files it names.
            for entry in std::fs::read_dir(base)?.flatten() {
                let name = entry.file_name().to_string_lossy().to_string();
                if name.starts_with("policy_preprocessor")
                    || name.starts_with("policy_postprocessor")
                {
                    std::fs::copy(entry.path(), out.join(&name))?;
                }
            }
            config.norm_stats = Some("policy_preprocessor.json".into());
        } else {
            std::fs::copy(&src, out.join("norm_stats.json"))?;
            config.norm_stats = Some("norm_stats.json".into());
        }
    }
    config.save(out)?;
    Ok(Composed {
        out: out.to_path_buf(),
        backbone_tensors,
        backbone_digest,
    })
}
