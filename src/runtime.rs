//! Process-wide set-up shared by the binaries.

/// Keeps freed memory in glibc's heap instead of returning it to the kernel.
///
/// libtorch allocates and frees large tensors all the time; with glibc's defaults each one is a
/// fresh `mmap` whose pages fault in again, which halves CPU throughput (perf-anchors.md).
/// Call once at start-up, before the first tensor.
pub fn keep_freed_memory() {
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
