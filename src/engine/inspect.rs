//! `imle-vla inspect DIR`: what a checkpoint folder holds and how it would be served, told
//! without building the model: format, tensor naming, dtypes, main or EMA weights, heads and
//! their output modes, robot preset, sizes, the compute dtype, tokenizer, norm stats, prompt
//! layout, and for anything missing what it is and how to fix it. `serve` logs the summary part at start-up.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::Result;

use super::{robot_preset, Engine, EngineOptions, Precision};
use crate::checkpoint::{Checkpoint, Detected, PromptStyle, TensorTable};
use crate::preprocess::norm_stats::NormStats;
use crate::preprocess::robot::RobotPreset;
use crate::preprocess::tokenizer::PromptTokenizer;

/// The lines `serve` logs at start-up: format, weights, heads, robot, sizes, layout.
pub fn summary_lines(d: &Detected) -> Vec<String> {
    let c = &d.config;
    let mut out = vec![format!(
        "format: {} [{}]",
        d.format.describe(),
        d.format.as_str()
    )];
    out.push(format!(
        "weights: {}{} ({})",
        c.weights,
        match c.weight_set {
            Some(s) => format!(", `{}` set", s.as_str()),
            None => String::new(),
        },
        d.naming
    ));
    let mut heads = Vec::new();
    if let Some(h) = &c.heads.cimle {
        heads.push(format!(
            "cimle (output {}, expert from {})",
            h.output.as_str(),
            h.weights.as_deref().unwrap_or("the main weights")
        ));
    }
    if let Some(h) = &c.heads.flow {
        heads.push(format!(
            "flow ({} steps by default, at most {}, expert from {})",
            h.default_steps,
            h.max_steps,
            h.weights.as_deref().unwrap_or("the main weights")
        ));
    }
    out.push(format!("heads: {}", heads.join("; ")));
    if let Some((role, why)) = &d.expert_role {
        out.push(format!("main expert's role: {role:?} ({why})"));
    }
    match c.model.resolve() {
        Ok(m) => out.push(format!(
            "sizes: horizon {}, action width {}, VLM {}x{}, expert {}x{}, vision {}x{} at {} px, \
             vocabulary {} ({})",
            m.action_horizon,
            m.action_dim,
            m.vlm.width,
            m.vlm.depth,
            m.expert.width,
            m.expert.depth,
            m.vision.hidden_size,
            m.vision.num_hidden_layers,
            m.vision.image_size,
            m.vocab_size,
            d.sizes
        )),
        Err(e) => out.push(format!("sizes: invalid ({e})")),
    }
    match robot(c) {
        Ok((p, why)) => out.push(format!(
            "robot: {} ({why}); state {} values, {} actions",
            p.name,
            p.state_dim(),
            if p.action_dim == 0 {
                "all".to_string()
            } else {
                p.action_dim.to_string()
            }
        )),
        Err(e) => out.push(format!("robot: {e}")),
    }
    out.push(format!(
        "prompt: {} layout, state {}{}, at most {} tokens",
        match c.prompt_style {
            PromptStyle::Openpi => "openpi",
            PromptStyle::LeRobot => "LeRobot",
        },
        if c.state_in_prompt {
            "in the prompt"
        } else {
            "not in the prompt"
        },
        match c.state_pad_to {
            Some(n) if c.state_in_prompt => format!(" (zero-padded to {n} values)"),
            _ => String::new(),
        },
        c.max_token_len
    ));
    out.push(format!("tokenizer: {}", c.tokenizer));
    out.push(format!(
        "norm stats: {}",
        c.norm_stats.as_deref().unwrap_or("none")
    ));
    for n in &d.notes {
        out.push(format!("note: {n}"));
    }
    for m in &d.missing {
        out.push(format!("missing: {} -> {}", m.what, m.fix));
    }
    out
}

fn robot(c: &crate::checkpoint::CheckpointConfig) -> Result<(RobotPreset, String)> {
    if c.robot == "auto" {
        if let Some(l) = &c.robot_layout {
            let cams: Vec<String> = l.cameras.iter().map(|(k, _)| k.clone()).collect();
            return Ok(RobotPreset::from_features(
                &cams,
                &l.state_key,
                l.state_dim,
                l.action_dim,
            )?);
        }
    }
    let p = robot_preset(c)?;
    Ok((p, format!("preset `{}` named by the checkpoint", c.robot)))
}

/// The full report for `imle-vla inspect`: the summary, then what loading would find in each
/// file (dtypes, tensor check, tokenizer, norm stats).
pub fn report(dir: &Path, opts: &EngineOptions) -> Result<String> {
    let d = Engine::detect(dir, opts)?;
    let mut s = String::new();
    writeln!(s, "checkpoint {}", dir.display())?;
    for line in summary_lines(&d) {
        writeln!(s, "  {line}")?;
    }
    // The dtype serving would compute in here, with the same flags (`--dtype`, `--cpu`).
    match Precision::choose(opts.force_cpu, opts.dtype) {
        Ok(p) => writeln!(s, "  dtype: {}", p.describe())?,
        Err(e) => writeln!(s, "  dtype: cannot tell ({e:#})")?,
    }
    let c = &d.config;
    match c.model.resolve() {
        Ok(cfg) => match TensorTable::open(&dir.join(&c.weights), c.weight_set, c.lora) {
            Ok(table) => {
                let dtypes: Vec<String> = table
                    .dtype_counts()
                    .iter()
                    .map(|(k, n)| format!("{n} {k}"))
                    .collect();
                writeln!(
                    s,
                    "  tensors: {} stored as {}",
                    table.names().count(),
                    dtypes.join(", ")
                )?;
                if !table.sets_in_file().is_empty() {
                    let sets: Vec<&str> = table.sets_in_file().iter().map(|s| s.as_str()).collect();
                    writeln!(s, "  weight sets in the file: {}", sets.join(", "))?;
                }
                match Checkpoint::from_table(table, &cfg, None) {
                    Ok(ck) => writeln!(
                        s,
                        "  check: every tensor pi0.5 needs is present, shaped and finite{}",
                        if ck.ignored.is_empty() {
                            String::new()
                        } else {
                            format!(" (unused: {})", ck.ignored.join(", "))
                        }
                    )?,
                    Err(e) => writeln!(s, "  check FAILED: {e}")?,
                }
            }
            Err(e) => writeln!(s, "  weights: cannot open: {e}")?,
        },
        Err(e) => writeln!(s, "  sizes: {e}")?,
    }
    let tok = dir.join(&c.tokenizer);
    if tok.is_file() {
        match PromptTokenizer::from_file(&tok, c.max_token_len) {
            Ok(t) => writeln!(
                s,
                "  tokenizer: {} ({} tokens)",
                tok.display(),
                t.vocab_size()
            )?,
            Err(e) => writeln!(s, "  tokenizer: {} unreadable: {e}", tok.display())?,
        }
    }
    if let Some(ns) = &c.norm_stats {
        match NormStats::load_file_with_source(&dir.join(ns)) {
            Ok((st, _)) => writeln!(
                s,
                "  norm stats: {} (state {} values, actions {} values)",
                ns,
                st.state
                    .as_ref()
                    .and_then(|x| x.q01.as_ref())
                    .map_or(0, |q| q.len()),
                st.actions.q01.as_ref().map_or(0, |q| q.len())
            )?,
            Err(e) => writeln!(s, "  norm stats: {ns} unreadable: {e}")?,
        }
    }
    let ready = d.missing.iter().all(|m| !m.what.starts_with("tokenizer"));
    writeln!(
        s,
        "  {}",
        if ready {
            "ready to serve: imle-vla serve --checkpoint DIR (with the flags above, if any)"
        } else {
            "not servable yet: see `missing` above"
        }
    )?;
    Ok(s)
}
