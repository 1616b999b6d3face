//! Process-wide set-up shared by the binaries.
//!
//! Memory: libtorch allocates and frees large tensors all the time. With glibc's defaults each
//! one is a fresh `mmap` whose pages fault in again, which halves CPU throughput
//! (perf-anchors.md); keeping freed memory in glibc's heap fixes that but fragments it (peak RSS
//! grew 1.27x from 2 to 10 source views at 640x512). With the default `jemalloc` feature the whole
//! process, libtorch included, allocates from jemalloc (unprefixed `malloc`), configured in
//! `.cargo/config.toml` never to purge freed pages: the same speed, 10-20 % less peak memory,
//! and 1.16x from 2 to 10 views (`scripts/bench_model.sh`).

#[cfg(feature = "jemalloc")]
#[global_allocator]
static GLOBAL: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

/// Keeps freed memory for reuse instead of returning it to the kernel. Call once at start-up,
/// before the first tensor.
///
/// With the `jemalloc` feature this is jemalloc's build-time configuration and the call does
/// nothing; without it, glibc's heap keeps freed memory (no `mmap` for large blocks, no trim).
pub fn keep_freed_memory() {
    #[cfg(not(feature = "jemalloc"))]
    // SAFETY: mallopt only changes allocator tunables; it is safe to call at any time.
    unsafe {
        libc::mallopt(libc::M_MMAP_MAX, 0);
        libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX);
    }
}

/// Sets libtorch's intra-op threads when `threads` > 0 (0 keeps libtorch's default, the core count).
pub fn set_threads(threads: usize) {
    if threads > 0 {
        tch::set_num_threads(threads as i32);
    }
}

/// Peak resident set size of this process in bytes (Linux `VmHWM`), or 0 if unknown.
pub fn peak_rss_bytes() -> u64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<u64>().ok())
            })
        })
        .map_or(0, |kb| kb * 1024)
}
