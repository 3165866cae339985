//! `imle-vla mini-task reproduce`: dataset, "pretrained pi0.5" (flow matching with the backbone
//! trained), four heads on the frozen backbone (flow, L2 = cIMLE m=1, cIMLE m=2, m=5), their
//! evaluation, `docs/mini-task.md` + `.png` + `.json`, and optionally the default model.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use candle_core::{DType, Device};
use serde::Serialize;

use super::eval::{self, ClosedLoop, SampleMetrics};
use super::{init_checkpoint, make_dataset, mini_config, plot, task, write_config};
use crate::checkpoint::Checkpoint;
use crate::model::names::Part;
use crate::model::{ActionHead, CimleHead, FlowHead};
use crate::train::run::{self, RunOptions, HEAD_FILE, MODEL_FILE};
use crate::train::trainer::{Objective, TrainConfig};

/// The settings of `imle-vla mini-task reproduce`.
#[derive(Clone, Debug)]
pub struct ReproOptions {
    /// Where `mini-task.md`, `.png` and `.json` are written.
    pub docs: PathBuf,
    /// Scratch folder for the dataset, checkpoints and trained heads.
    pub work: PathBuf,
    /// Demonstrations in the dataset.
    pub episodes: usize,
    /// Steps of the "pretraining" (flow matching with the backbone trained).
    pub backbone_steps: u64,
    /// Steps of each head on the frozen backbone.
    pub head_steps: u64,
    /// Samples per training step.
    pub batch_size: usize,
    /// Start observations for the mode metrics.
    pub observations: usize,
    /// Chunks sampled per start observation for the mode metrics.
    pub samples: usize,
    /// Simulator episodes per head.
    pub closed_loop_episodes: usize,
    /// Copy the trained model (backbone, flow head, cimle m=2 head) here.
    pub default_model: Option<PathBuf>,
    /// Draw training progress bars.
    pub progress: bool,
}

#[derive(Clone, Debug, Serialize)]
struct HeadResult {
    name: String,
    file: String,
    train_s: f64,
    final_loss: f32,
    metrics: SampleMetrics,
    closed_loop: ClosedLoop,
    hz: f64,
    /// Through the server: one robot over loopback gRPC.
    server_hz: f64,
}

/// Learning rate of every head on the frozen backbone (warm-up 50 steps, cosine to 5%).
pub const HEAD_LR: f64 = 1e-3;

/// Validity radius: 3 sigma of the demonstrations' spread (their amplitude's std).
pub const VALID_RADIUS: f32 = 3.0 * task::AMPLITUDE_STD;

fn copy(from: &Path, to: &Path) -> Result<()> {
    std::fs::copy(from, to)
        .with_context(|| format!("copy {} -> {}", from.display(), to.display()))?;
    Ok(())
}

/// Run the whole experiment: dataset, pretraining, the four heads, their evaluation, and the
/// report in `o.docs` (and the default model when asked).
pub fn reproduce(o: &ReproOptions) -> Result<()> {
    let t_all = Instant::now();
    let cfg = mini_config();
    let ds = o.work.join("dataset");
    let base = o.work.join("base");
    let model = o.work.join("model");
    std::fs::create_dir_all(&model)?;
    std::fs::create_dir_all(&o.docs)?;
    eprintln!(
        "[1/5] dataset: {} demonstrations -> {}",
        o.episodes,
        ds.display()
    );
    if ds.exists() {
        std::fs::remove_dir_all(&ds)?;
    }
    make_dataset(&ds, o.episodes, 0)?;
    init_checkpoint(&base, &ds, 1)?;
    let (_, samples) = run::load_samples(&base, &ds, &[])?;
    eprintln!("      {} training frames", samples.len());

    eprintln!(
        "[2/5] backbone: flow matching with the backbone trained ({} steps)",
        o.backbone_steps
    );
    let pre = o.work.join("pretrain");
    let t0 = Instant::now();
    let tc = TrainConfig {
        objective: Objective::Flow,
        train_backbone: true,
        steps: o.backbone_steps,
        batch_size: o.batch_size,
        lr: 1e-3,
        warmup: 100,
        final_lr_frac: 0.05,
        seed: 11,
        ..Default::default()
    };
    let s = run::run(
        &cfg,
        tc,
        &samples,
        &RunOptions {
            out: pre.clone(),
            backbone_file: base.join(MODEL_FILE),
            head_init: base.join(MODEL_FILE),
            save_every: 0,
            log_every: 10,
            resume: false,
            progress: o.progress,
            device: candle_core::Device::Cpu,
        },
    )?;
    let pretrain_s = t0.elapsed().as_secs_f64();
    eprintln!(
        "      loss {:.4} -> {:.4}, {:.1} steps/s",
        s.first_loss, s.last_loss, s.steps_per_s
    );
    for f in ["tokenizer.json", "norm_stats.json"] {
        copy(&base.join(f), &model.join(f))?;
    }
    copy(&pre.join(MODEL_FILE), &model.join(MODEL_FILE))?;

    eprintln!(
        "[3/5] heads on the frozen backbone ({} steps each)",
        o.head_steps
    );
    let heads: [(&str, Objective, usize); 4] = [
        ("flow", Objective::Flow, 1),
        ("l2", Objective::Cimle, 1),
        ("cimle_m2", Objective::Cimle, 2),
        ("cimle_m5", Objective::Cimle, 5),
    ];
    let mut trained = Vec::new();
    for (i, (name, obj, m)) in heads.iter().enumerate() {
        let t0 = Instant::now();
        let tc = TrainConfig {
            objective: *obj,
            m: *m,
            steps: o.head_steps,
            batch_size: o.batch_size,
            lr: HEAD_LR,
            warmup: 50,
            final_lr_frac: 0.05,
            seed: 100 + i as u64,
            output: super::CIMLE_OUTPUT,
            ..Default::default()
        };
        let out = o.work.join("heads").join(name);
        let s = run::run(
            &cfg,
            tc,
            &samples,
            &RunOptions {
                out: out.clone(),
                backbone_file: model.join(MODEL_FILE),
                head_init: model.join(MODEL_FILE),
                save_every: 0,
                log_every: 10,
                resume: false,
                progress: o.progress,
                device: candle_core::Device::Cpu,
            },
        )?;
        let file = format!("{name}.safetensors");
        copy(&out.join(HEAD_FILE), &model.join(&file))?;
        eprintln!(
            "      {name}: loss {:.4} -> {:.4}, {:.1} steps/s",
            s.first_loss, s.last_loss, s.steps_per_s
        );
        trained.push((
            name.to_string(),
            file,
            t0.elapsed().as_secs_f64(),
            s.last_loss,
        ));
    }
    write_config(
        &model,
        Some("flow.safetensors"),
        Some("cimle_m2.safetensors"),
    )?;

    eprintln!("[4/5] evaluation");
    let enc = crate::train::sample::SampleEncoder::from_checkpoint(&model)?;
    let mut rng = <rand::rngs::StdRng as rand::SeedableRng>::seed_from_u64(7);
    let starts: Vec<[f32; 2]> = (0..o.observations)
        .map(|_| task::random_start(&mut rng))
        .collect();
    let plot_start = [0.5, 0.1];
    let mut results = Vec::new();
    let mut panels = Vec::new();
    for (name, file, train_s, loss) in &trained {
        let head_path = model.join(file);
        let is_flow = name == "flow";
        // One engine per head, shared by the samples, the closed loop and the server.
        let engine = std::sync::Arc::new(eval::engine_with(
            &model,
            (!is_flow).then_some(head_path.as_path()),
        )?);
        let expert = Checkpoint::open(&head_path, &cfg, Some(Part::Head))?.expert(
            &cfg,
            DType::F32,
            &Device::Cpu,
        )?;
        let head: Box<dyn ActionHead> = if is_flow {
            Box::new(FlowHead::new("flow", expert, 10, 50)?)
        } else {
            // Read as the head file says it was trained (the miniature's mode).
            let output = run::head_output(&head_path)?.unwrap_or(super::CIMLE_OUTPUT);
            Box::new(CimleHead::new("cimle", expert, output)?)
        };
        let mut all = Vec::new();
        for (k, st) in starts.iter().enumerate() {
            for c in eval::sample_chunks(
                engine.backbone(),
                head.as_ref(),
                &enc,
                *st,
                o.samples,
                1000 + k as u64,
            )? {
                all.push((c, *st));
            }
        }
        let metrics = eval::mode_metrics(&all, VALID_RADIUS);
        let engine_head = if is_flow { "flow" } else { "cimle" };
        let cl = eval::closed_loop(&engine, engine_head, o.closed_loop_episodes, 8, 48, 99)?;
        let hz = eval::frequency(&engine, engine_head, 40)?;
        let server_hz = eval::server_frequency(engine.clone(), engine_head, 4.0)?;
        eprintln!(
            "      {name}: valid {:.3}, left {:.3} right {:.3}, success {:.3}, {:.0} Hz (server {:.0} Hz)",
            metrics.valid_fraction, metrics.left, metrics.right, cl.success, hz, server_hz
        );
        let plot_chunks =
            eval::sample_chunks(engine.backbone(), head.as_ref(), &enc, plot_start, 100, 5)?;
        panels.push((
            plot_chunks,
            cl.paths.iter().take(30).cloned().collect::<Vec<_>>(),
        ));
        results.push(HeadResult {
            name: name.clone(),
            file: file.clone(),
            train_s: *train_s,
            final_loss: *loss,
            metrics,
            closed_loop: cl,
            hz,
            server_hz,
        });
    }

    eprintln!("[5/5] writing {}", o.docs.display());
    plot::trajectories(&o.docs.join("mini-task.png"), &panels, plot_start)?;
    let json = serde_json::json!({
        "options": {
            "episodes": o.episodes, "backbone_steps": o.backbone_steps, "head_steps": o.head_steps,
            "batch_size": o.batch_size, "observations": o.observations, "samples": o.samples,
            "closed_loop_episodes": o.closed_loop_episodes, "valid_radius": VALID_RADIUS,
        },
        "pretrain_s": pretrain_s,
        "heads": results,
        "total_s": t_all.elapsed().as_secs_f64(),
    });
    std::fs::write(
        o.docs.join("mini-task.json"),
        serde_json::to_string_pretty(&json)? + "\n",
    )?;
    std::fs::write(
        o.docs.join("mini-task.md"),
        report(o, &results, pretrain_s, t_all.elapsed().as_secs_f64()),
    )?;

    if let Some(dst) = &o.default_model {
        std::fs::create_dir_all(dst)?;
        for f in [
            "config.json",
            "model.safetensors",
            "flow.safetensors",
            "cimle_m2.safetensors",
            "tokenizer.json",
            "norm_stats.json",
        ] {
            copy(&model.join(f), &dst.join(f))?;
        }
        eprintln!("      default model -> {}", dst.display());
    }
    Ok(())
}

/// What the excursion column means and what the cIMLE objective predicts for it (the derivation
/// is checked by `eval::tests::the_m2_objective_prefers_filling_between_two_modes`).
const EXCURSION_NOTE: &str = "
Excursion |a|/A: each sample's sideways amplitude (least-squares fit of its chunk to the \
demonstrations' `sin(pi u)` bulge), averaged in absolute value and divided by the demonstrated \
amplitude A = 0.28: 1 = on a mode, 0 = the L2 mean through the obstacle.

Why the m = 2 head can miss the validity target while covering both modes. Each start \
observation has two equally likely modes, -A and +A. Per observation the cIMLE objective is \
E_target E_z min_j ||G(z_j) - target||^2. With m = 2 and samples exactly on the modes, half the \
time both candidates land on the wrong side, so the loss is A^2, the same as the collapsed mean; \
samples spread evenly over [-A, A] score 2/3 A^2, and a symmetric pair of values +-c is best at \
c = A (1 - 2^(1-m)) = A/2. So the objective itself, minimised exactly, prefers filling the space \
between the modes (expected |a|/A = 0.5, valid fraction about 2 x 0.06 / (2 x 0.28) = 0.21 \
under the 0.06 radius) to sitting on them. With m = 5 samples on the modes beat the even \
spread (A^2/8 against 4/21 A^2) and the best symmetric pair is at 0.94 A. In closed loop the two modes stop \
being equal once the first executed steps move the robot off the centre line.
";

fn report(o: &ReproOptions, r: &[HeadResult], pretrain_s: f64, total_s: f64) -> String {
    let mut s = String::new();
    s.push_str(
        "# Miniature of the paper's ablation (point robot, obstacle passed left or right)\n\n",
    );
    s.push_str(
        "Generated by `imle-vla mini-task reproduce --out docs/` (do not edit by hand).\n\n",
    );
    s.push_str(&format!(
        "Task: {} demonstrations, 50/50 left/right around an obstacle, chunk H = 16 absolute \
         waypoints, 32x32 camera image + state in the prompt. Model: pi0.5 architecture \
         (SigLIP 1 layer, VLM and expert 2 layers, width 64). Backbone: flow matching with the \
         backbone trained for {} steps ({:.0} s). Each head: {} steps on the frozen backbone, \
         batch {}, lr {HEAD_LR} with warm-up and cosine decay, cIMLE heads initialised from the pretrained flow head. Mode metrics over {} \
         start observations x {} samples; valid = max waypoint deviation from a demonstrated \
         mode < {:.2} (3 sigma of the demonstrations' spread). Closed loop: {} episodes through \
         the engine, 8 of 16 actions executed per query. Frequency: requests/s at batch 1 on this \
         machine's CPU, through the engine alone and through the server (one robot on a gRPC \
         stream over loopback, one 224x224 view resized by the server). Total run {:.0} s.\n\n",
        o.episodes,
        o.backbone_steps,
        pretrain_s,
        o.head_steps,
        o.batch_size,
        o.observations,
        o.samples,
        VALID_RADIUS,
        o.closed_loop_episodes,
        total_s
    ));
    s.push_str("| head | valid fraction | left / right (all samples) | modes covered | balance (TV) | excursion \\|a\\|/A | closed-loop success | collisions | engine Hz | server Hz | train s | final loss |\n");
    s.push_str("|---|---|---|---|---|---|---|---|---|---|---|---|\n");
    for h in r {
        s.push_str(&format!(
            "| {} | {:.3} | {:.3} / {:.3} | {} | {:.3} | {:.2} | {:.3} | {:.3} | {:.0} | {:.0} | {:.0} | {:.4} |\n",
            h.name,
            h.metrics.valid_fraction,
            h.metrics.left,
            h.metrics.right,
            h.metrics.modes_covered,
            h.metrics.balance_tv,
            h.metrics.excursion_ratio,
            h.closed_loop.success,
            h.closed_loop.collision,
            h.hz,
            h.server_hz,
            h.train_s,
            h.final_loss
        ));
    }
    s.push_str(EXCURSION_NOTE);
    s.push_str("\n![sampled trajectories](mini-task.png)\n\n");
    s.push_str(&format!(
        "Panels left to right: {}. Blue: 100 sampled chunks from the start (0.5, 0.1); grey: \
         30 closed-loop episodes; red: obstacle; green: goal.\n",
        r.iter()
            .map(|h| h.name.as_str())
            .collect::<Vec<_>>()
            .join(", ")
    ));
    s
}
