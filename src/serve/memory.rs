//! Handing freed heap memory back to the kernel.
//!
//! The binary tells glibc to keep freed memory (`M_TRIM_THRESHOLD` 512 MiB, no mmap below
//! 256 MiB) so that model passes reuse warm pages instead of faulting in fresh ones. After a
//! spike (a burst of large image decodes, see `decode_budget`) that would keep the spike's peak
//! resident for good, so the spike's owner calls [`release_free_memory`] once it is over.
//!
//! Not done periodically: a `malloc_trim(0)` every 30 s did not change the soak's RSS growth
//! (docs/soak.md, third run: +14.5% with it on a loaded machine, +11.7% without). The growth was
//! the number of arenas (one high-water mark each, the live heap flat), which the binary caps at
//! two per core (docs/soak.md, fourth run).

/// Hands free heap pages back to the kernel (glibc); elsewhere the allocator does its own.
pub fn release_free_memory() {
    #[cfg(all(target_os = "linux", target_env = "gnu"))]
    // SAFETY: malloc_trim only returns free memory to the system; it is thread-safe.
    unsafe {
        libc::malloc_trim(0);
    }
}
