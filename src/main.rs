//! `imle-vla`: the server binary.

mod cli;

use std::path::PathBuf;
use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;
use clap::Parser;
use tracing_subscriber::EnvFilter;

use cli::{BenchServeArgs, Cli, Command, LogFormat, ServeArgs};
use imle_vla::engine::{Engine, EngineOptions};
use imle_vla::serve::loadgen::{self, LoadConfig};
use imle_vla::serve::{self, BatcherConfig, PolicyModel};

fn init_logs(format: LogFormat) {
    let filter = EnvFilter::try_from_default_env().unwrap_or_else(|_| EnvFilter::new("info"));
    let builder = tracing_subscriber::fmt()
        .with_env_filter(filter)
        .with_target(false);
    match format {
        LogFormat::Text => builder.init(),
        LogFormat::Json => builder.json().flatten_event(true).init(),
    }
}

/// The checkpoint to load: the given directory, or the built-in model.
fn checkpoint_dir(given: Option<PathBuf>) -> anyhow::Result<PathBuf> {
    match given {
        Some(dir) => Ok(dir),
        // Until the built-in model (engine::demo) is on main, a directory is required.
        None => anyhow::bail!(
            "--checkpoint DIR is required (the built-in model is not available in this build)"
        ),
    }
}

async fn load_engine(dir: PathBuf, cimle_weights: Option<PathBuf>) -> anyhow::Result<Arc<Engine>> {
    let t0 = std::time::Instant::now();
    let engine = tokio::task::spawn_blocking(move || {
        Engine::load(&dir, EngineOptions { cimle_weights })
            .with_context(|| format!("loading {}", dir.display()))
    })
    .await??;
    tracing::info!(model = %engine.metadata().model_id, seconds = t0.elapsed().as_secs_f64(), "checkpoint loaded");
    Ok(Arc::new(engine))
}

async fn serve_cmd(args: ServeArgs) -> anyhow::Result<()> {
    let resolved = args.resolve()?;
    let dir = checkpoint_dir(resolved.checkpoint)?;
    let engine = load_engine(dir, resolved.cimle_weights).await?;
    serve::run(resolved.config, engine).await
}

async fn bench_serve_cmd(args: BenchServeArgs) -> anyhow::Result<()> {
    if let Some(ms) = args.fake_batch_ms {
        let model = Arc::new(
            serve::testing::FakeModel::new()
                .with_cost(Duration::from_secs_f64(ms / 1e3), Duration::ZERO),
        );
        return bench_suite(model, &args).await;
    }
    let dir = checkpoint_dir(args.checkpoint.clone())?;
    let engine = load_engine(dir, None).await?;
    bench_suite(engine, &args).await
}

async fn bench_suite<M: PolicyModel>(model: Arc<M>, args: &BenchServeArgs) -> anyhow::Result<()> {
    let mut settings = vec![("batching on", args.max_batch_size)];
    if !args.no_compare {
        settings.push(("batching off", 1));
    }
    println!("model: {}", model.metadata().model_id);
    for head in &args.heads {
        for (label, max_batch_size) in &settings {
            let batcher = BatcherConfig {
                max_batch_size: *max_batch_size,
                max_queue_delay: Duration::from_micros(args.max_queue_delay_us),
                ..BatcherConfig::default()
            };
            let base = LoadConfig {
                robots: 1,
                duration: Duration::from_secs_f64(args.seconds),
                warmup_requests: 2,
                head: head.clone(),
                flow_steps: None,
            };
            let reports = loadgen::run_suite(model.clone(), batcher, &args.robots, base).await?;
            println!(
                "{}",
                loadgen::format_table(
                    &format!("head={head} {label} (max_batch_size={max_batch_size})"),
                    &reports
                )
            );
        }
    }
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let cli = Cli::parse();
    init_logs(cli.log_format);
    let runtime = tokio::runtime::Builder::new_multi_thread()
        .enable_all()
        .thread_name("imle-io")
        .build()?;
    runtime.block_on(async {
        match cli.command {
            Command::Serve(args) => serve_cmd(args).await,
            Command::BenchServe(args) => bench_serve_cmd(args).await,
        }
    })
}
