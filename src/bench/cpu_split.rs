//! Where `bench-serve`'s CPU goes. The server, its model and the simulated robots share one
//! process, so the split is by thread: the load generator runs on its own runtime, whose threads
//! are named [`LOADGEN_THREAD`]; the engine's compute pool (rayon, which candle's matrix products
//! and our kernels use) is named [`COMPUTE_THREAD`] by the binary ([`name_compute_threads`]);
//! the model threads count their own CPU time (`Batcher::model_thread_cpu_time`). Whatever the
//! process used beyond those three is the server's: its async runtime (transport, decoding,
//! validation, preprocessing) and any thread that exited during the window.
//!
//! Per-thread figures come from `/proc/self/task/*/stat` (Linux; clock ticks, usually 10 ms), the
//! process total from `getrusage`; elsewhere the split is NaN.

use std::time::Duration;

/// Name prefix of the load generator's runtime threads.
pub const LOADGEN_THREAD: &str = "imle-loadgen";
/// Name prefix of the compute pool's threads (set by [`name_compute_threads`]).
pub const COMPUTE_THREAD: &str = "imle-compute";

/// Names the global rayon pool's threads `imle-compute-N` (as many as rayon would start anyway),
/// so their CPU time can be told from the server's. Must run before anything uses rayon; an error
/// means the pool already existed under its default names.
pub fn name_compute_threads() -> Result<(), rayon::ThreadPoolBuildError> {
    rayon::ThreadPoolBuilder::new()
        .thread_name(|i| format!("{COMPUTE_THREAD}-{i}"))
        .build_global()
}

/// CPU seconds used so far, by group of threads.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct ThreadCpu {
    /// The whole process (user + system, every thread, exited ones included).
    pub process_s: f64,
    /// Live threads named `imle-loadgen*`.
    pub loadgen_s: f64,
    /// Live threads named `imle-compute*`.
    pub compute_s: f64,
}

/// CPU time of this process so far (user + system, all threads), seconds; NaN where the
/// platform gives none.
#[cfg(unix)]
pub fn process_cpu_s() -> f64 {
    // SAFETY: getrusage only writes the struct it is given.
    let mut u: libc::rusage = unsafe { std::mem::zeroed() };
    if unsafe { libc::getrusage(libc::RUSAGE_SELF, &mut u) } != 0 {
        return f64::NAN;
    }
    let tv = |t: libc::timeval| t.tv_sec as f64 + t.tv_usec as f64 * 1e-6;
    tv(u.ru_utime) + tv(u.ru_stime)
}

/// CPU time of this process so far; NaN here (no `getrusage`).
#[cfg(not(unix))]
pub fn process_cpu_s() -> f64 {
    f64::NAN
}

/// Reads the process total and the two named groups now. The groups are NaN off Linux.
pub fn sample() -> ThreadCpu {
    let (loadgen_s, compute_s) = named_groups().unwrap_or((f64::NAN, f64::NAN));
    ThreadCpu {
        process_s: process_cpu_s(),
        loadgen_s,
        compute_s,
    }
}

fn named_groups() -> Option<(f64, f64)> {
    let v = threads_cpu_s(&[LOADGEN_THREAD, COMPUTE_THREAD])?;
    Some((v[0], v[1]))
}

/// CPU seconds of the live threads whose names start with each prefix (a thread counts for the
/// first prefix it matches).
#[cfg(target_os = "linux")]
fn threads_cpu_s(prefixes: &[&str]) -> Option<Vec<f64>> {
    // SAFETY: sysconf only reads a configuration value.
    let ticks = unsafe { libc::sysconf(libc::_SC_CLK_TCK) };
    if ticks <= 0 {
        return None;
    }
    let mut sums = vec![0u64; prefixes.len()];
    for task in std::fs::read_dir("/proc/self/task").ok()?.flatten() {
        let path = task.path();
        // A thread can exit between the listing and the reads: it is skipped.
        let Ok(name) = std::fs::read_to_string(path.join("comm")) else {
            continue;
        };
        let Some(group) = prefixes.iter().position(|p| name.starts_with(p)) else {
            continue;
        };
        let stat = std::fs::read_to_string(path.join("stat")).ok();
        if let Some(st) = stat.as_deref().and_then(crate::serve::process::parse_stat) {
            sums[group] += st.cpu_ticks;
        }
    }
    Some(sums.into_iter().map(|n| n as f64 / ticks as f64).collect())
}

#[cfg(not(target_os = "linux"))]
fn threads_cpu_s(_: &[&str]) -> Option<Vec<f64>> {
    None
}

/// A window's CPU, in cores (CPU seconds per wall second), by part.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct CpuSplit {
    /// The whole process.
    pub total: f64,
    /// The simulated robots (the load generator's runtime threads).
    pub loadgen: f64,
    /// The model threads themselves (their own CPU clocks).
    pub model_thread: f64,
    /// The compute pool the model hands its matrix products and kernels to.
    pub compute_pool: f64,
    /// The rest: the server's transport, validation and preprocessing (and threads that exited
    /// during the window). Can come out slightly negative from the per-thread figures' tick
    /// rounding.
    pub server: f64,
}

impl CpuSplit {
    /// From the samples at the window's start and end, the model threads' CPU time over the
    /// window and the window's length.
    pub fn between(
        start: &ThreadCpu,
        end: &ThreadCpu,
        model_thread: Duration,
        wall: Duration,
    ) -> Self {
        let w = wall.as_secs_f64();
        let total = (end.process_s - start.process_s) / w;
        let loadgen = (end.loadgen_s - start.loadgen_s) / w;
        let compute_pool = (end.compute_s - start.compute_s) / w;
        let model_thread = model_thread.as_secs_f64() / w;
        Self {
            total,
            loadgen,
            model_thread,
            compute_pool,
            server: total - loadgen - compute_pool - model_thread,
        }
    }

    /// The model's whole share: its threads plus the compute pool.
    pub fn model(&self) -> f64 {
        self.model_thread + self.compute_pool
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_split_adds_up_to_the_total() {
        let a = ThreadCpu {
            process_s: 10.0,
            loadgen_s: 1.0,
            compute_s: 4.0,
        };
        let b = ThreadCpu {
            process_s: 14.0,
            loadgen_s: 1.5,
            compute_s: 6.0,
        };
        let s = CpuSplit::between(&a, &b, Duration::from_millis(500), Duration::from_secs(2));
        assert_eq!(s.total, 2.0);
        assert_eq!(s.loadgen, 0.25);
        assert_eq!(s.compute_pool, 1.0);
        assert_eq!(s.model_thread, 0.25);
        assert_eq!(s.server, 0.5);
        assert_eq!(s.model(), 1.25);
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn a_named_thread_is_counted_in_its_group() {
        // A prefix no other test's threads have (they may start and stop meanwhile).
        const PREFIX: &str = "imle-cpu-test";
        let before = threads_cpu_s(&[PREFIX]).unwrap()[0];
        let process_before = process_cpu_s();
        let spin = std::thread::Builder::new()
            .name(format!("{PREFIX}-0"))
            .spawn(move || {
                // Spin until this thread has used 50 ms of CPU, then read while still alive.
                let t0 = crate::serve::busy::thread_cpu_time().unwrap();
                let mut x = 0u64;
                while crate::serve::busy::thread_cpu_time().unwrap() - t0
                    < Duration::from_millis(50)
                {
                    x = std::hint::black_box(x.wrapping_mul(31).wrapping_add(7));
                }
                threads_cpu_s(&[PREFIX]).unwrap()[0]
            })
            .unwrap();
        let during = spin.join().unwrap();
        // Ticks are coarse (usually 10 ms): 50 ms used shows as at least 30 ms.
        assert!(during - before >= 0.03, "{before} -> {during}");
        assert!(process_cpu_s() - process_before >= 0.05);
        let s = sample();
        assert!(
            s.process_s > 0.0 && s.loadgen_s >= 0.0 && s.compute_s >= 0.0,
            "{s:?}"
        );
    }
}
