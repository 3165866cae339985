//! The model threads' own clock: wall time spent inside `infer_batch`, and the threads' CPU time.
//!
//! Busy time over wall time says how much of a run the model was working: a server that keeps
//! its model busy cannot serve faster without a faster model. Both counters are plain atomics
//! added to once per batch, so the model thread pays two atomic adds and one `clock_gettime`
//! per batch.

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

/// Nanosecond counters of the model threads (all of them together).
#[derive(Debug, Default)]
pub struct ModelClock {
    busy_ns: AtomicU64,
    cpu_ns: AtomicU64,
}

fn nanos(d: Duration) -> u64 {
    // u64 nanoseconds last 584 years.
    u64::try_from(d.as_nanos()).unwrap_or(u64::MAX)
}

impl ModelClock {
    /// Zero on both counters.
    pub fn new() -> Self {
        Self::default()
    }

    /// A batch spent `d` inside `infer_batch`.
    pub fn add_busy(&self, d: Duration) {
        self.busy_ns.fetch_add(nanos(d), Ordering::Relaxed);
    }

    /// A model thread used `d` more CPU time.
    pub fn add_cpu(&self, d: Duration) {
        self.cpu_ns.fetch_add(nanos(d), Ordering::Relaxed);
    }

    /// Wall time spent inside `infer_batch` so far, every model thread summed.
    pub fn busy_time(&self) -> Duration {
        Duration::from_nanos(self.busy_ns.load(Ordering::Relaxed))
    }

    /// CPU time the model threads themselves used so far (not the compute pool they hand
    /// matrix products to), counted after each batch.
    pub fn cpu_time(&self) -> Duration {
        Duration::from_nanos(self.cpu_ns.load(Ordering::Relaxed))
    }
}

/// CPU time (user + system) the calling thread has used, from
/// `clock_gettime(CLOCK_THREAD_CPUTIME_ID)`; `None` where the platform has no such clock.
#[cfg(unix)]
pub fn thread_cpu_time() -> Option<Duration> {
    let mut ts = libc::timespec {
        tv_sec: 0,
        tv_nsec: 0,
    };
    // SAFETY: clock_gettime only writes the timespec it is given.
    if unsafe { libc::clock_gettime(libc::CLOCK_THREAD_CPUTIME_ID, &mut ts) } != 0 {
        return None;
    }
    Some(Duration::new(
        u64::try_from(ts.tv_sec).ok()?,
        u32::try_from(ts.tv_nsec).ok()?,
    ))
}

/// CPU time the calling thread has used; `None` here (no per-thread CPU clock).
#[cfg(not(unix))]
pub fn thread_cpu_time() -> Option<Duration> {
    None
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Instant;

    #[test]
    fn counters_add_up() {
        let c = ModelClock::new();
        assert_eq!(c.busy_time(), Duration::ZERO);
        c.add_busy(Duration::from_millis(3));
        c.add_busy(Duration::from_micros(500));
        c.add_cpu(Duration::from_millis(2));
        assert_eq!(c.busy_time(), Duration::from_micros(3500));
        assert_eq!(c.cpu_time(), Duration::from_millis(2));
    }

    #[cfg(unix)]
    #[test]
    fn the_thread_clock_advances_with_work() {
        let t0 = thread_cpu_time().expect("a thread CPU clock on unix");
        let wall = Instant::now();
        // Spin until this thread has used 20 ms of CPU (however loaded the machine is).
        let mut x = 0u64;
        while thread_cpu_time().unwrap() - t0 < Duration::from_millis(20) {
            x = std::hint::black_box(x.wrapping_mul(31).wrapping_add(7));
            assert!(
                wall.elapsed() < Duration::from_secs(60),
                "the clock did not advance"
            );
        }
        let spun = thread_cpu_time().unwrap() - t0;
        assert!(spun >= Duration::from_millis(20), "{spun:?}");
    }
}
