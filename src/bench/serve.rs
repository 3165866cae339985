//! `imle-vla bench-serve`: robots over loopback gRPC against a served model, batching on and
//! off in alternating rounds, with the engine alone measured in every round so what the server
//! adds is judged under the same machine load.
//!
//! Per robot count it prints, beside the load table: the served throughput over the engine's
//! own at the largest batch that run can form (`min(robots, max batch size)`, the same model
//! object, timed right before or right after the served run, the order alternating); the share
//! of the run's wall time the model threads spent inside `infer_batch`; and where the process's
//! CPU went (`cpu_split`: the simulated robots, the server's transport and preprocessing, the
//! model thread and its compute pool).

use std::sync::Arc;
use std::time::Duration;

use anyhow::Context;

use super::cpu_split::{self, CpuSplit, ThreadCpu, LOADGEN_THREAD};
use super::loadgen::{self, EngineBatch, LoadConfig, LoadReport, Probe};
use super::stats::median;
use crate::serve::{BatcherConfig, PolicyModel, ServeConfig, ServerHandle};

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

/// One served run: a head, a batching setting, a robot count, a round.
#[derive(Clone, Debug)]
pub struct ServedRun {
    /// The head every request named.
    pub head: String,
    /// `batching on` or `batching off`.
    pub setting: &'static str,
    /// The server's batch size limit in this setting.
    pub max_batch_size: usize,
    /// Round number (from 0).
    pub round: usize,
    /// Whether the engine was timed before the served run (else right after it).
    pub engine_first: bool,
    /// What the robots measured.
    pub load: LoadReport,
    /// The engine alone, same model object, at `min(robots, max_batch_size)`.
    pub engine: EngineBatch,
    /// Served requests per second over the engine's own at that batch size.
    pub served_over_engine: f64,
    /// Wall time inside `infer_batch` over the measured window's wall time.
    pub model_busy_fraction: f64,
    /// The process's CPU over the measured window, by part, in cores.
    pub cpu: CpuSplit,
}

/// Everything the suite measured, in the order it ran.
#[derive(Clone, Debug, Default)]
pub struct SuiteReport {
    /// One entry per served run.
    pub runs: Vec<ServedRun>,
}

/// What the probe reads at the start and end of a measured window.
#[derive(Clone, Copy, Debug)]
struct Snapshot {
    busy: Duration,
    model_cpu: Duration,
    threads: ThreadCpu,
}

/// The simulated robots' own runtime, its threads named [`LOADGEN_THREAD`], so their CPU time
/// is told from the server's (which runs on the caller's runtime).
struct LoadRuntime(Option<tokio::runtime::Runtime>);

impl LoadRuntime {
    fn new() -> anyhow::Result<Self> {
        let rt = tokio::runtime::Builder::new_multi_thread()
            .enable_all()
            .thread_name(LOADGEN_THREAD)
            .build()
            .context("starting the load generator's runtime")?;
        Ok(Self(Some(rt)))
    }

    fn handle(&self) -> &tokio::runtime::Handle {
        self.0.as_ref().expect("present until dropped").handle()
    }
}

impl Drop for LoadRuntime {
    fn drop(&mut self) {
        // Dropped inside the caller's async context, where a blocking shutdown would panic.
        if let Some(rt) = self.0.take() {
            rt.shutdown_background();
        }
    }
}

/// Drives `server` from the robots' runtime; returns the load report, the model's busy fraction
/// and the CPU split over the measured window.
async fn served_run<M: PolicyModel>(
    server: &ServerHandle<M>,
    robots: &LoadRuntime,
    cfg: LoadConfig,
) -> anyhow::Result<(LoadReport, f64, CpuSplit)> {
    let state = server.state().clone();
    let probe: Probe<Snapshot> = Arc::new(move || Snapshot {
        busy: state.batcher.busy_time(),
        model_cpu: state.batcher.model_thread_cpu_time(),
        threads: cpu_split::sample(),
    });
    let (load, samples) = robots
        .handle()
        .spawn(loadgen::drive_probed(server.grpc_addr, cfg, probe))
        .await
        .context("load generator task")??;
    let (a, b) = samples.context("no robot got past its warm-up")?;
    let wall = load.elapsed;
    let busy = b.busy.saturating_sub(a.busy).as_secs_f64() / wall.as_secs_f64();
    let model_cpu = b.model_cpu.saturating_sub(a.model_cpu);
    let cpu = CpuSplit::between(&a.threads, &b.threads, model_cpu, wall);
    Ok((load, busy, cpu))
}

/// The engine alone at batch `n`, off the async runtime.
async fn time_engine<M: PolicyModel>(
    model: &Arc<M>,
    head: &str,
    n: usize,
    min_time: Duration,
) -> anyhow::Result<EngineBatch> {
    let (m, h) = (model.clone(), head.to_string());
    tokio::task::spawn_blocking(move || loadgen::engine_batch(&*m, &h, n, min_time)).await?
}

/// One run's line: the ratio to the engine, the busy fraction, the CPU split.
pub fn format_run(r: &ServedRun) -> String {
    let c = &r.cpu;
    format!(
        "head={} {} robots={} round={} served_over_engine={:.2} served_hz={:.1} engine_batch={} \
         engine_hz={:.1} engine_batch_ms={:.2} engine_timed={} model_busy_fraction={:.2} \
         cpu_cores total={:.2} loadgen={:.2} server={:.2} model={:.2} (model_thread={:.2} \
         compute_pool={:.2})",
        r.head,
        r.setting,
        r.load.robots,
        r.round,
        r.served_over_engine,
        r.load.hz,
        r.engine.batch,
        r.engine.hz,
        r.engine.median_ms,
        if r.engine_first { "before" } else { "after" },
        r.model_busy_fraction,
        c.total,
        c.loadgen,
        c.server,
        c.model(),
        c.model_thread,
        c.compute_pool,
    )
}

/// Runs the suite: per head and round, the engine alone, then servers with batching on (and
/// off), each robot count beside the engine at that count's batch size; prints each table,
/// each run's line and the summary lines, and returns every run.
pub async fn suite<M: PolicyModel>(
    model: Arc<M>,
    args: &SuiteOptions,
) -> anyhow::Result<SuiteReport> {
    let mut settings = vec![("batching on", args.max_batch_size.max(1))];
    if args.compare {
        settings.push(("batching off", 1));
    }
    println!("model: {}", model.metadata().model_id);
    let robots_rt = LoadRuntime::new()?;
    let window = Duration::from_secs_f64(args.seconds);
    let mut report = SuiteReport::default();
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
                let config = ServeConfig {
                    batcher: BatcherConfig {
                        max_batch_size,
                        max_queue_delay: args.max_queue_delay,
                        ..BatcherConfig::default()
                    },
                    ..ServeConfig::ephemeral()
                };
                let server = crate::serve::start(config, model.clone()).await?;
                server.wait_warm(Duration::from_secs(600)).await?;
                let first = report.runs.len();
                let mut reports = Vec::new();
                for (k, &robots) in args.robots.iter().enumerate() {
                    let cfg = LoadConfig {
                        robots,
                        duration: window,
                        warmup_requests: 2,
                        head: head.clone(),
                        flow_steps: None,
                    };
                    // The largest batch this run can form; the engine is timed right before or
                    // right after the served run, alternating, so both see the same load.
                    let n = robots.clamp(1, max_batch_size);
                    let engine_first = (round + k) % 2 == 1;
                    let (engine, (load, busy, cpu)) = if engine_first {
                        let e = time_engine(&model, head, n, window).await?;
                        (e, served_run(&server, &robots_rt, cfg).await?)
                    } else {
                        let s = served_run(&server, &robots_rt, cfg).await?;
                        (time_engine(&model, head, n, window).await?, s)
                    };
                    hz[si][k].push(load.hz);
                    p50[si][k].push(load.p50_ms);
                    model_per_req[si][k].push(load.model_ms / load.mean_batch.max(1.0));
                    reports.push(load.clone());
                    report.runs.push(ServedRun {
                        head: head.clone(),
                        setting: label,
                        max_batch_size,
                        round,
                        engine_first,
                        served_over_engine: load.hz / engine.hz,
                        load,
                        engine,
                        model_busy_fraction: busy,
                        cpu,
                    });
                }
                server.shutdown().await?;
                let title = format!("head={head} {label} (max_batch_size={max_batch_size})");
                println!("{}", loadgen::format_table(&title, &reports));
                for run in &report.runs[first..] {
                    println!("{}", format_run(run));
                }
            }
        }
        for (label, _) in &settings {
            for n in &args.robots {
                let runs: Vec<&ServedRun> = report
                    .runs
                    .iter()
                    .filter(|r| &r.head == head && r.setting == *label && r.load.robots == *n)
                    .collect();
                let ratio: Vec<f64> = runs.iter().map(|r| r.served_over_engine).collect();
                let busy: Vec<f64> = runs.iter().map(|r| r.model_busy_fraction).collect();
                println!(
                    "head={head} robots={n} {label} served_over_engine rounds={} median={:.2} each={}",
                    ratio.len(),
                    median(&ratio),
                    listed(&ratio)
                );
                println!(
                    "head={head} robots={n} {label} model_busy_fraction rounds={} median={:.2} each={}",
                    busy.len(),
                    median(&busy),
                    listed(&busy)
                );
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
    Ok(report)
}

fn listed(values: &[f64]) -> String {
    let v: Vec<String> = values.iter().map(|x| format!("{x:.2}")).collect();
    v.join(",")
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::serve::testing::FakeModel;

    #[tokio::test(flavor = "multi_thread", worker_threads = 2)]
    async fn the_report_carries_the_engine_ratio_the_busy_fraction_and_the_cpu_split() {
        let (batch, row) = (Duration::from_millis(20), Duration::from_millis(1));
        let model = Arc::new(FakeModel::new().with_cost(batch, row));
        let max_batch = 2;
        let opts = SuiteOptions {
            heads: vec!["cimle".into()],
            robots: vec![1, 3],
            seconds: 0.5,
            max_batch_size: max_batch,
            max_queue_delay: Duration::from_millis(2),
            compare: false,
            rounds: 1,
        };
        let r = suite(model, &opts).await.unwrap();
        assert_eq!(r.runs.len(), 2);
        for (run, robots) in r.runs.iter().zip([1usize, 3]) {
            assert_eq!((run.load.robots, run.load.errors), (robots, 0));
            assert!(run.load.requests > 0);
            let n = robots.min(max_batch);
            // The engine alone at the largest batch the run can form; the stand-in sleeps its
            // cost inside `infer_batch` (lower bounds only).
            assert_eq!(run.engine.batch, n);
            assert!(run.engine.batches >= 3);
            let cost_ms = (batch + row * n as u32).as_secs_f64() * 1e3;
            assert!(run.engine.median_ms >= cost_ms, "{:?}", run.engine);
            assert_eq!(run.served_over_engine, run.load.hz / run.engine.hz);
            assert!(run.served_over_engine > 0.0);
            // Every measured request was sent after the window opened and answered before it
            // closed, in a batch of at most `max_batch` that slept at least `batch + row`.
            let batches = run.load.requests as f64 / max_batch as f64;
            let busy_s = run.model_busy_fraction * run.load.elapsed.as_secs_f64();
            let floor = batches * (batch + row).as_secs_f64();
            assert!(
                busy_s >= floor * 0.999,
                "busy {busy_s} s < {floor} s: {run:?}"
            );
            if cfg!(target_os = "linux") {
                let c = run.cpu;
                assert!(c.total > 0.0, "{c:?}");
                assert!(c.loadgen >= 0.0, "{c:?}");
                assert!(c.model_thread >= 0.0 && c.compute_pool >= 0.0, "{c:?}");
                let parts = c.loadgen + c.model() + c.server;
                assert!((parts - c.total).abs() < 1e-9, "{c:?}");
            }
            assert!(format_run(run).contains("served_over_engine="));
        }
        // /proc counts CPU in 10 ms ticks, so one robot's half second can read as zero (it did
        // on a loaded CI machine): the robots' CPU is checked over the whole suite.
        if cfg!(target_os = "linux") {
            let robots_cpu: f64 = r.runs.iter().map(|r| r.cpu.loadgen).sum();
            assert!(robots_cpu > 0.0, "the robots' runtime used no CPU: {r:?}");
        }
        // Alternating: the second robot count had the engine timed first.
        assert_eq!(
            r.runs.iter().map(|r| r.engine_first).collect::<Vec<_>>(),
            vec![false, true]
        );
    }
}
