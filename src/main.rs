use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Parser)]
#[command(
    name = "imle-vla",
    version,
    about = "Policy server for pi0.5 VLAs with cIMLE and flow action heads"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Write the built-in demo checkpoint to DIR.
    InitDemo { dir: std::path::PathBuf },
    /// Benchmark backbone, flow-10 and cIMLE on one model (a preset name or a checkpoint dir).
    Bench {
        #[arg(long, default_value = "small-droid")]
        config: String,
        #[arg(long, value_delimiter = ',', default_value = "1,8")]
        batch: Vec<usize>,
        #[arg(long, default_value_t = 10)]
        iters: usize,
        #[arg(long, default_value_t = 2)]
        warmup: usize,
        #[arg(long, default_value_t = 2)]
        cameras: usize,
        #[arg(long, default_value_t = 40)]
        tokens: usize,
    },
    /// Train an action head (cIMLE or flow) on a LeRobot v3 dataset.
    Train(imle_vla::train::cli::TrainArgs),
    /// The miniature experiment: dataset, training of every head, evaluation.
    MiniTask(imle_vla::train::cli::MiniTaskArgs),
}

fn main() -> Result<()> {
    match Cli::parse().command {
        Command::Train(a) => imle_vla::train::cli::train(a),
        Command::MiniTask(a) => imle_vla::train::cli::mini_task(a),
        Command::InitDemo { dir } => imle_vla::engine::demo::write_demo_checkpoint(&dir),
        Command::Bench {
            config,
            batch,
            iters,
            warmup,
            cameras,
            tokens,
        } => imle_vla::bench::run(
            &config,
            &imle_vla::bench::BenchOptions {
                batches: batch,
                iters,
                warmup,
                cameras,
                tokens,
            },
        ),
    }
}
