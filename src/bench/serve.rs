//! `imle-vla bench-serve`: robots over loopback gRPC against a served model, batching on and
//! off in alternating rounds, with the engine alone measured in every round so what the server
//! adds is judged under the same machine load.

use std::sync::Arc;
use std::time::Duration;

use super::loadgen::{self, LoadConfig};
use super::stats::median;
use crate::serve::{BatcherConfig, PolicyModel};

/// What `bench-serve` runs (its flags, less the model choice).
#[derive(Clone, Debug)]
pub struct SuiteOptions {
    /// Heads to run, one suite each (`cimle`, `flow`).
    pub heads: Vec<String>,
    /// Robot counts to run.
    pub robots: Vec<usize>,
    /// Measured seconds per robot count.
    pub seconds: f64,
    /// Batch size with batching on (the comparison runs with 1).
    pub max_batch_size: usize,
    /// How long a forming batch waits for more requests.
    pub max_queue_delay: Duration,
    /// Also run with batching off.
    pub compare: bool,
    /// Rounds of the on/off comparison (the order alternates each round).
    pub rounds: usize,
}

/// Runs the suite: per head and round, the engine alone, then servers with batching on (and
/// off), printing each table and the summary lines.
pub async fn suite<M: PolicyModel>(model: Arc<M>, args: &SuiteOptions) -> anyhow::Result<()> {
    let mut settings = vec![("batching on", args.max_batch_size)];
    if args.compare {
        settings.push(("batching off", 1));
    }
    println!("model: {}", model.metadata().model_id);
    for head in &args.heads {
        // Hz and p50 per (setting, robot count), one entry per round. Rounds alternate the order
        // of the settings, so slow drift of a shared machine's load does not favour either.
        let mut hz: Vec<Vec<Vec<f64>>> = vec![vec![Vec::new(); args.robots.len()]; settings.len()];
        let mut p50: Vec<Vec<Vec<f64>>> = hz.clone();
        // Model time per request (the batch's time over its size), for the model-bound ratio.
        let mut model_per_req: Vec<Vec<Vec<f64>>> = hz.clone();
        // The engine alone, measured again in every round, right before that round's servers:
        // what the server adds is judged against the engine under the same machine load.
        let mut alone = Vec::new();
        for round in 0..args.rounds.max(1) {
            let m = model.clone();
            let h = head.clone();
            let a = tokio::task::spawn_blocking(move || loadgen::engine_alone_p50_ms(&*m, &h, 30))
                .await??;
            println!(
                "head={head} round={round} engine alone (prepare + batch of 1, two 224x224 views): p50 {a:.2} ms"
            );
            alone.push(a);
            let mut order: Vec<usize> = (0..settings.len()).collect();
            if round % 2 == 1 {
                order.reverse();
            }
            for si in order {
                let (label, max_batch_size) = settings[si];
                let batcher = BatcherConfig {
                    max_batch_size,
                    max_queue_delay: args.max_queue_delay,
                    ..BatcherConfig::default()
                };
                let base = LoadConfig {
                    robots: 1,
                    duration: Duration::from_secs_f64(args.seconds),
                    warmup_requests: 2,
                    head: head.clone(),
                    flow_steps: None,
                };
                let reports =
                    loadgen::run_suite(model.clone(), batcher, &args.robots, base).await?;
                for (k, r) in reports.iter().enumerate() {
                    hz[si][k].push(r.hz);
                    p50[si][k].push(r.p50_ms);
                    model_per_req[si][k].push(r.model_ms / r.mean_batch.max(1.0));
                }
                let title = format!("head={head} {label} (max_batch_size={max_batch_size})");
                println!("{}", loadgen::format_table(&title, &reports));
            }
        }
        if let Some(k) = args.robots.iter().position(|&n| n == 1) {
            for (si, (label, _)) in settings.iter().enumerate() {
                let each: Vec<f64> = p50[si][k].iter().zip(&alone).map(|(p, a)| p - a).collect();
                println!(
                    "head={head} robots=1 {label} server_overhead_p50_ms rounds={} median={:.2} each={}",
                    each.len(),
                    median(&each),
                    listed(&each)
                );
            }
        }
        if settings.len() == 2 {
            for (k, n) in args.robots.iter().enumerate() {
                let ratios: Vec<f64> = hz[0][k].iter().zip(&hz[1][k]).map(|(a, b)| a / b).collect();
                println!(
                    "head={head} robots={n} batching_on_over_off_hz rounds={} median={:.2} each={}",
                    ratios.len(),
                    median(&ratios),
                    listed(&ratios)
                );
                // What the ratio would be if only model time counted: the model thread's time per
                // request without batching over that with it. Where the model thread is busy
                // all the time without batching, the Hz ratio cannot exceed this.
                let bound: Vec<f64> = model_per_req[1][k]
                    .iter()
                    .zip(&model_per_req[0][k])
                    .map(|(off, on)| off / on)
                    .collect();
                println!(
                    "head={head} robots={n} model_time_ratio_off_over_on rounds={} median={:.2} each={}",
                    bound.len(),
                    median(&bound),
                    listed(&bound)
                );
            }
        }
    }
    Ok(())
}

fn listed(values: &[f64]) -> String {
    let v: Vec<String> = values.iter().map(|x| format!("{x:.2}")).collect();
    v.join(",")
}
