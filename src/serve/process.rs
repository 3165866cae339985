//! The process's own CPU, memory, file descriptors and threads, under the standard Prometheus
//! `process_*` names (what client libraries' process collectors export, so stock dashboards and
//! alerts work), plus the allocator's view of the heap. Read from `/proc/self` at scrape time:
//! nothing runs between scrapes. Other systems export none of these.
//!
//! The heap figures are glibc's `mallinfo2`: bytes handed out to the program (in use) and bytes
//! the allocator holds free. Set against `process_resident_memory_bytes` they tell heap growth
//! (in use rises) from pages the allocator keeps (free rises) from memory outside the heap
//! (neither: e.g. memory-mapped weights paged in). `mallinfo2` walks the free lists of every
//! arena under its lock, so its cost grows with the free chunks; it runs once per scrape only.

use std::fmt::Write;

use super::metrics;

/// One sample of the process's figures (absent ones could not be read).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct ProcessSample {
    /// User plus system CPU time, seconds.
    pub cpu_seconds: Option<f64>,
    /// Resident set size, bytes.
    pub resident_bytes: Option<f64>,
    /// Virtual memory size, bytes.
    pub virtual_bytes: Option<f64>,
    /// Open file descriptors.
    pub open_fds: Option<f64>,
    /// Soft limit on open file descriptors.
    pub max_fds: Option<f64>,
    /// Start time, seconds since the Unix epoch.
    pub start_time_seconds: Option<f64>,
    /// Threads of the process.
    pub threads: Option<f64>,
    /// Bytes allocated and not freed (glibc `mallinfo2`: `uordblks + hblkhd`).
    pub heap_in_use_bytes: Option<f64>,
    /// Free bytes the allocator keeps (`fordblks`).
    pub heap_free_bytes: Option<f64>,
}

/// The fields of `/proc/<pid>/stat` used here, from its text.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Stat {
    /// User plus system time, clock ticks.
    pub cpu_ticks: u64,
    /// Number of threads (field 20).
    pub threads: u64,
    /// Start time after boot, clock ticks.
    pub start_ticks: u64,
    /// Virtual memory size, bytes (field 23).
    pub vsize_bytes: u64,
    /// Resident set size, pages (field 24).
    pub rss_pages: u64,
}

/// Parses `/proc/<pid>/stat`. The command name (field 2) is in parentheses and may hold spaces
/// or parentheses itself, so fields are counted from the last `)`.
pub fn parse_stat(text: &str) -> Option<Stat> {
    let rest = &text[text.rfind(')')? + 1..];
    // After the name, field 3 (state) is index 0: field N is index N - 3.
    let f: Vec<&str> = rest.split_whitespace().collect();
    let num = |n: usize| f.get(n - 3)?.parse::<u64>().ok();
    Some(Stat {
        cpu_ticks: num(14)?.checked_add(num(15)?)?,
        threads: num(20)?,
        start_ticks: num(22)?,
        vsize_bytes: num(23)?,
        rss_pages: num(24)?,
    })
}

/// The soft limit on open files from `/proc/<pid>/limits` (`None` when unlimited or absent).
pub fn parse_max_fds(limits: &str) -> Option<u64> {
    let line = limits.lines().find(|l| l.starts_with("Max open files"))?;
    line["Max open files".len()..]
        .split_whitespace()
        .next()?
        .parse()
        .ok()
}

/// The boot time (seconds since the epoch) from `/proc/stat`'s `btime` line.
pub fn parse_boot_time(stat: &str) -> Option<u64> {
    stat.lines()
        .find_map(|l| l.strip_prefix("btime "))?
        .trim()
        .parse()
        .ok()
}

/// Reads the figures now. Cheap: four small files, one directory listing, one `mallinfo2`.
pub fn sample() -> ProcessSample {
    let mut s = ProcessSample::default();
    #[cfg(target_os = "linux")]
    {
        let read = |p: &str| std::fs::read_to_string(p).ok();
        // SAFETY: sysconf only reads a configuration value.
        let (ticks, page) = unsafe {
            (
                libc::sysconf(libc::_SC_CLK_TCK),
                libc::sysconf(libc::_SC_PAGESIZE),
            )
        };
        if let Some(st) = read("/proc/self/stat").as_deref().and_then(parse_stat) {
            if ticks > 0 {
                let ticks = ticks as f64;
                s.cpu_seconds = Some(st.cpu_ticks as f64 / ticks);
                let boot = read("/proc/stat").as_deref().and_then(parse_boot_time);
                s.start_time_seconds = boot.map(|b| b as f64 + st.start_ticks as f64 / ticks);
            }
            if page > 0 {
                s.resident_bytes = Some(st.rss_pages as f64 * page as f64);
            }
            s.virtual_bytes = Some(st.vsize_bytes as f64);
            s.threads = Some(st.threads as f64);
        }
        // The listing's own descriptor is counted too, as every process collector does.
        s.open_fds = std::fs::read_dir("/proc/self/fd")
            .ok()
            .map(|d| d.count() as f64);
        s.max_fds = read("/proc/self/limits")
            .as_deref()
            .and_then(parse_max_fds)
            .map(|n| n as f64);
    }
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    {
        // SAFETY: mallinfo2 only reads the allocator's statistics (under its own locks).
        let m = unsafe { libc::mallinfo2() };
        // In use: chunks handed out from the arenas plus mmap-ed blocks (large allocations).
        s.heap_in_use_bytes = Some((m.uordblks + m.hblkhd) as f64);
        s.heap_free_bytes = Some(m.fordblks as f64);
    }
    s
}

/// Appends `s` as Prometheus text (each family with its HELP and TYPE).
pub fn render(s: &ProcessSample, out: &mut String) {
    let families: [(&str, &str, &str, Option<f64>); 9] = [
        (
            metrics::PROCESS_CPU_SECONDS_TOTAL,
            "counter",
            "User and system CPU time spent, seconds.",
            s.cpu_seconds,
        ),
        (
            metrics::PROCESS_RESIDENT_MEMORY_BYTES,
            "gauge",
            "Resident memory size, bytes.",
            s.resident_bytes,
        ),
        (
            metrics::PROCESS_VIRTUAL_MEMORY_BYTES,
            "gauge",
            "Virtual memory size, bytes.",
            s.virtual_bytes,
        ),
        (
            metrics::PROCESS_OPEN_FDS,
            "gauge",
            "Open file descriptors.",
            s.open_fds,
        ),
        (
            metrics::PROCESS_MAX_FDS,
            "gauge",
            "Most open file descriptors allowed (soft limit).",
            s.max_fds,
        ),
        (
            metrics::PROCESS_START_TIME_SECONDS,
            "gauge",
            "Start time of the process, seconds since the Unix epoch.",
            s.start_time_seconds,
        ),
        (
            metrics::PROCESS_THREADS,
            "gauge",
            "OS threads in the process.",
            s.threads,
        ),
        (
            metrics::HEAP_IN_USE_BYTES,
            "gauge",
            "Heap bytes allocated and not freed (glibc mallinfo2: uordblks + hblkhd).",
            s.heap_in_use_bytes,
        ),
        (
            metrics::HEAP_FREE_BYTES,
            "gauge",
            "Free heap bytes the allocator keeps instead of returning them (glibc mallinfo2: fordblks).",
            s.heap_free_bytes,
        ),
    ];
    if !out.is_empty() && !out.ends_with('\n') {
        out.push('\n');
    }
    for (name, kind, help, value) in families {
        if let Some(v) = value {
            // Writing to a String cannot fail.
            let _ = write!(
                out,
                "# HELP {name} {help}\n# TYPE {name} {kind}\n{name} {v}\n\n"
            );
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stat_fields_are_counted_from_the_last_parenthesis() {
        // A command name with a space and a parenthesis, as a thread may rename itself.
        let text = "4242 (imle (model) 0) S 1 4242 4242 0 -1 4194560 900 0 0 0 250 50 0 0 20 0 \
                    17 0 123456 987654321 4096 18446744073709551615 1 2 3 4 5";
        let s = parse_stat(text).unwrap();
        assert_eq!(
            s,
            Stat {
                cpu_ticks: 300,
                threads: 17,
                start_ticks: 123456,
                vsize_bytes: 987654321,
                rss_pages: 4096,
            }
        );
        assert_eq!(parse_stat("4242 (cut short) S 1 2"), None);
        assert_eq!(parse_stat("no parenthesis"), None);
    }

    #[test]
    fn limits_and_boot_time() {
        let limits = "Limit                     Soft Limit           Hard Limit           Units     \n\
                      Max processes             63304                63304                processes \n\
                      Max open files            1024                 524288               files     \n";
        assert_eq!(parse_max_fds(limits), Some(1024));
        let unlimited =
            "Max open files            unlimited            unlimited            files\n";
        assert_eq!(parse_max_fds(unlimited), None);
        assert_eq!(
            parse_boot_time("cpu  1 2 3\nbtime 1766050000\nprocesses 9\n"),
            Some(1766050000)
        );
        assert_eq!(parse_boot_time("cpu 1 2 3\n"), None);
    }

    #[test]
    fn renders_only_what_was_read_with_help_and_type() {
        let s = ProcessSample {
            cpu_seconds: Some(1.5),
            threads: Some(9.0),
            ..Default::default()
        };
        let mut out = String::from("imle_vla_queue_depth 0");
        render(&s, &mut out);
        assert!(out.starts_with("imle_vla_queue_depth 0\n# HELP process_cpu_seconds_total"));
        assert!(out
            .contains("# TYPE process_cpu_seconds_total counter\nprocess_cpu_seconds_total 1.5\n"));
        assert!(out.contains("# TYPE process_threads gauge\nprocess_threads 9\n"));
        assert!(!out.contains("process_open_fds"), "{out}");
    }

    #[cfg(target_os = "linux")]
    #[test]
    fn this_process_reads_sensibly() {
        let s = sample();
        let rss = s.resident_bytes.unwrap();
        assert!(rss > 1e6, "rss {rss}");
        assert!(s.virtual_bytes.unwrap() >= rss);
        let fds = s.open_fds.unwrap();
        assert!(fds >= 3.0 && s.max_fds.is_none_or(|m| fds <= m), "{s:?}");
        assert!(s.threads.unwrap() >= 1.0);
        let now = std::time::SystemTime::now()
            .duration_since(std::time::UNIX_EPOCH)
            .unwrap()
            .as_secs_f64();
        let started = s.start_time_seconds.unwrap();
        assert!(
            started <= now + 1.0 && started > now - 86_400.0,
            "{started} vs {now}"
        );
        assert!(s.cpu_seconds.unwrap() >= 0.0);
    }
}
