//! Process-wide set-up shared by the binaries, and the crate's calls into the allocator, the
//! operating system and libtorch's CUDA half (with the CPU kernels in [`crate::kernels`], the only
//! `unsafe` code of the crate).
//!
//! Memory: libtorch allocates and frees large tensors all the time. With glibc's defaults each
//! one is a fresh `mmap` whose pages fault in again, which costs much of the CPU time; keeping
//! freed memory in glibc's heap fixes that but fragments it (peak memory grows with the number of
//! source views). With the default `jemalloc` feature the whole process, libtorch included,
//! allocates from jemalloc (unprefixed `malloc`; large blocks from the ordinary arenas,
//! `.cargo/config.toml`), and [`keep_freed_memory`] turns off its page decay for the network
//! binaries: the same speed with less peak memory. Other binaries (fusion) keep jemalloc's decay,
//! which returns idle pages after about 10 s. vismvs-infer and the model benchmark also take
//! libtorch's blocks of 64 MiB and more (the cost volumes of large images) from a pool of
//! resident pages ([`large_blocks`]): within one view no page of them faults in twice, and their
//! memory stays within their live peak. The measurements are in docs/performance.md.

pub mod large_blocks;

#[cfg(feature = "jemalloc")]
#[global_allocator]
static GLOBAL: tikv_jemallocator::Jemalloc = tikv_jemallocator::Jemalloc;

/// Keeps freed memory for reuse instead of returning it to the kernel. Call once at start-up,
/// before the first tensor.
///
/// With the `jemalloc` feature: no dirty or muzzy page decay, for every arena (existing and
/// future); without it: glibc's heap keeps freed memory (no `mmap` for large blocks, no trim).
/// Returns what could not be set (the caller decides whether to warn): memory then works, but
/// freed pages may be returned early.
pub fn keep_freed_memory() -> Vec<String> {
    let mut problems = Vec::new();
    #[cfg(feature = "jemalloc")]
    {
        use tikv_jemalloc_ctl::raw;
        let set = |name: String| {
            let c = format!("{name}\0");
            // SAFETY: a NUL-terminated name of a jemalloc control of type ssize_t.
            unsafe { raw::write(c.as_bytes(), -1isize) }
        };
        // `arenas.*` is the default of arenas created later; the arenas already initialised
        // (the main thread's) are set one by one (the all-arenas index does not take decay
        // times; indices of arenas not yet created fail and are skipped).
        // SAFETY: a NUL-terminated name of a jemalloc control of type unsigned.
        let n: u32 = unsafe { raw::read(b"arenas.narenas\0") }.unwrap_or(0);
        for kind in ["dirty", "muzzy"] {
            if let Err(e) = set(format!("arenas.{kind}_decay_ms")) {
                problems.push(format!(
                    "jemalloc arenas.{kind}_decay_ms: {e}; freed memory may be returned early"
                ));
            }
            for i in 0..n {
                let _ = set(format!("arena.{i}.{kind}_decay_ms"));
            }
        }
        if let Err(e) = purge_huge_blocks_at_once(n) {
            problems.push(format!("jemalloc huge arena: {e}"));
        }
    }
    #[cfg(not(feature = "jemalloc"))]
    // SAFETY: mallopt only changes allocator tunables; it is safe to call at any time.
    unsafe {
        // mallopt returns 0 when it refuses a setting.
        if libc::mallopt(libc::M_MMAP_MAX, 0) == 0
            || libc::mallopt(libc::M_TRIM_THRESHOLD, i32::MAX) == 0
        {
            problems
                .push("glibc mallopt refused a setting; freed memory may be returned early".into());
        }
    }
    problems
}

/// jemalloc's lean memory mode, for runs without the large-block pool: started with an
/// oversize threshold (`MALLOC_CONF=oversize_threshold:67108864,thp:always`, bytes), jemalloc
/// serves blocks of at least that size from its dedicated huge arena, and this makes that arena
/// return freed pages at once (decay 0) while every other arena keeps them. The peak RSS then
/// follows the live size of the large blocks, for the cost of faulting the pages of every new
/// one in again (docs/performance.md). `.cargo/config.toml` builds with threshold 0 (no huge
/// arena). `narenas` is `arenas.narenas`, whose last index the huge arena reserves; the arena
/// exists only after its first block, so one is allocated and freed here.
#[cfg(feature = "jemalloc")]
fn purge_huge_blocks_at_once(narenas: u32) -> Result<(), String> {
    use tikv_jemalloc_ctl::raw;
    // SAFETY: a NUL-terminated name of a jemalloc control of type size_t.
    let threshold: usize =
        unsafe { raw::read(b"opt.oversize_threshold\0") }.map_err(|e| e.to_string())?;
    if threshold == 0 || narenas == 0 {
        return Ok(());
    }
    // SAFETY: malloc/free of a block nobody else sees (black_box: the compiler would remove
    // an allocation that is never used).
    unsafe { libc::free(std::hint::black_box(libc::malloc(threshold))) };
    let huge = narenas - 1;
    for kind in ["dirty", "muzzy"] {
        let name = format!("arena.{huge}.{kind}_decay_ms\0");
        // SAFETY: a NUL-terminated name of a jemalloc control of type ssize_t.
        unsafe { raw::write(name.as_bytes(), 0isize) }.map_err(|e| format!("{name}: {e}"))?;
    }
    Ok(())
}

/// Default of `--block-pool-mib` (vismvs-infer, the model benchmark): the blocks of the cost
/// volumes of large images, not the feature maps and volumes of ordinary sizes.
pub const DEFAULT_BLOCK_POOL_MIB: f64 = 64.0;

/// Takes libtorch's CPU tensors of at least `mib` MiB from the large-block pool
/// ([`large_blocks`]) for the rest of the process; 0 leaves libtorch's allocator. Call once,
/// before the first large tensor. An error names a size that is negative or not a number.
pub fn use_block_pool(mib: f64) -> Result<(), String> {
    if !mib.is_finite() || mib < 0.0 {
        return Err(format!(
            "block pool size {mib} MiB: expected 0 (off) or more"
        ));
    }
    if mib > 0.0 {
        large_blocks::install((mib * (1u64 << 20) as f64).ceil() as usize);
    }
    Ok(())
}

/// One line on the large-block pool's use, or None when it is off.
pub fn block_pool_report() -> Option<String> {
    let s = large_blocks::stats()?;
    let gib = |b: f64| b / (1u64 << 30) as f64;
    Some(format!(
        "block pool: {} blocks reused, {} with new pages; peak {:.2} GiB, {:.2} GiB faulted in",
        s.hits,
        s.misses,
        gib(s.peak_live_bytes as f64),
        gib(s.fresh_bytes as f64)
    ))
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

/// Whether this CPU has AVX2 and FMA: the crate's own loops (the fusion's consistency test, the
/// one-pass cost volume) then run their AVX2 variants.
pub fn cpu_has_avx2_fma() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        false
    }
}

/// Whether this CPU computes bfloat16 natively (AVX-512 BF16; every CPU with AMX has it too).
/// Without it libtorch's bfloat16 convolutions leave oneDNN for a generic path, many times slower
/// than float32 on an AVX2-only CPU (docs/performance.md has the figures). Always true off
/// x86-64, where this is not known.
pub fn cpu_has_native_bf16() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        std::arch::is_x86_feature_detected!("avx512bf16")
    }
    #[cfg(not(target_arch = "x86_64"))]
    {
        true
    }
}

/// Asks the kernel to start writing `len` bytes of `file` from `offset` back to disk now
/// (`sync_file_range` with `SYNC_FILE_RANGE_WRITE` on Linux; nothing elsewhere). A hint: its
/// failure shows, if at all, in the file's final sync.
pub fn start_write_back(file: &std::fs::File, offset: u64, len: u64) {
    #[cfg(target_os = "linux")]
    {
        use std::os::fd::AsRawFd;
        // SAFETY: a valid open descriptor (borrowed for the call); the call only starts
        // write-back of pages of this range.
        unsafe {
            libc::sync_file_range(
                file.as_raw_fd(),
                offset as libc::off64_t,
                len as libc::off64_t,
                libc::SYNC_FILE_RANGE_WRITE,
            );
        }
    }
    #[cfg(not(target_os = "linux"))]
    let _ = (file, offset, len);
}

/// Loads libtorch's CUDA half, `libtorch_cuda.so`, once; returns whether it is loaded.
///
/// No binary links it (build.rs): it and the CUDA libraries it pulls in cost start-up time and
/// resident memory in every process, GPU or not (docs/performance.md has the figures). Its static initialisers register libtorch's CUDA
/// backend when it is opened, at start-up or later (as PyTorch's own extension libraries do), so
/// CUDA works once this has run. It is opened from the libtorch the crate was built against,
/// else by name (the library search path); a CPU-only libtorch has none, and CUDA then stays
/// unavailable.
pub fn load_cuda() -> bool {
    static LOADED: std::sync::OnceLock<bool> = std::sync::OnceLock::new();
    *LOADED.get_or_init(|| {
        let built = concat!(env!("VISMVS_LIBTORCH_LIB"), "/libtorch_cuda.so");
        [built, "libtorch_cuda.so"].into_iter().any(|path| {
            let path = std::ffi::CString::new(path).expect("no NUL in the path");
            // SAFETY: a NUL-terminated path; the handle is kept open for the process's life.
            let handle = unsafe { libc::dlopen(path.as_ptr(), libc::RTLD_NOW | libc::RTLD_GLOBAL) };
            !handle.is_null()
        })
    })
}

/// Where the network runs (`device:` in the inference and training configs, `--device`):
/// `cpu`, `cuda` (the first GPU), `cuda:N` (GPU N, 0-based, as PyTorch numbers them) or `auto`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceKind {
    /// The CPU (libtorch's threads: `threads`; bitwise reproducible with a fixed thread count).
    #[default]
    Cpu,
    /// CUDA GPU N; an error when there is no such GPU.
    Cuda(usize),
    /// The first CUDA GPU when there is one, else the CPU.
    Auto,
}

impl std::str::FromStr for DeviceKind {
    type Err = crate::Error;
    /// `cpu`, `cuda`, `cuda:N` or `auto`.
    fn from_str(s: &str) -> crate::Result<Self> {
        let bad = || {
            crate::Error::Msg(format!(
                "device {s:?}: expected cpu, cuda, cuda:N (N = 0, 1, ...) or auto"
            ))
        };
        match s {
            "cpu" => Ok(DeviceKind::Cpu),
            "cuda" => Ok(DeviceKind::Cuda(0)),
            "auto" => Ok(DeviceKind::Auto),
            _ => {
                let index = s.strip_prefix("cuda:").ok_or_else(bad)?;
                index.parse().map(DeviceKind::Cuda).map_err(|_| bad())
            }
        }
    }
}

impl std::fmt::Display for DeviceKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            DeviceKind::Cpu => f.write_str("cpu"),
            DeviceKind::Cuda(0) => f.write_str("cuda"),
            DeviceKind::Cuda(n) => write!(f, "cuda:{n}"),
            DeviceKind::Auto => f.write_str("auto"),
        }
    }
}

impl TryFrom<String> for DeviceKind {
    type Error = crate::Error;
    fn try_from(s: String) -> crate::Result<Self> {
        s.parse()
    }
}

impl From<DeviceKind> for String {
    fn from(d: DeviceKind) -> String {
        d.to_string()
    }
}

impl DeviceKind {
    /// The libtorch device, or an error when CUDA (GPU N) was asked for and is not available.
    /// `Cuda` and `Auto` first load libtorch's CUDA half ([`load_cuda`]).
    pub fn device(self) -> crate::Result<tch::Device> {
        if self != DeviceKind::Cpu {
            load_cuda();
        }
        let gpus = || {
            if tch::Cuda::is_available() {
                tch::Cuda::device_count().max(0) as usize
            } else {
                0
            }
        };
        match self {
            DeviceKind::Cpu => Ok(tch::Device::Cpu),
            DeviceKind::Cuda(n) if n < gpus() => Ok(tch::Device::Cuda(n)),
            DeviceKind::Cuda(_) => Err(crate::Error::Msg(match gpus() {
                0 => format!(
                    "device {self}: no CUDA device is available to libtorch (use device cpu)"
                ),
                count => format!(
                    "device {self}: libtorch sees {count} CUDA device(s), cuda:0 to cuda:{}",
                    count - 1
                ),
            })),
            DeviceKind::Auto => Ok(tch::Device::cuda_if_available()),
        }
    }
}

#[cfg(test)]
mod pool_tests {
    /// Sizes that are not a number or negative are refused; 0 installs nothing.
    #[test]
    fn use_block_pool_checks_its_size() {
        for bad in [f64::NAN, -1.0, f64::INFINITY] {
            let e = super::use_block_pool(bad).unwrap_err();
            assert!(e.contains("block pool size"), "{e}");
        }
        assert!(super::use_block_pool(0.0).is_ok());
        assert!(
            super::block_pool_report().is_none(),
            "0 leaves libtorch's allocator"
        );
    }
}

#[cfg(all(test, feature = "jemalloc"))]
mod tests {
    use tikv_jemalloc_ctl::raw;

    /// After the call, the main thread's arena and the default of new arenas keep freed pages.
    #[test]
    fn keep_freed_memory_turns_off_jemalloc_decay() {
        assert!(super::keep_freed_memory().is_empty());
        for name in [
            &b"arenas.dirty_decay_ms\0"[..],
            b"arenas.muzzy_decay_ms\0",
            b"arena.0.dirty_decay_ms\0",
            b"arena.0.muzzy_decay_ms\0",
        ] {
            // SAFETY: NUL-terminated names of jemalloc controls of type ssize_t.
            let v: isize = unsafe { raw::read(name) }.unwrap();
            assert_eq!(v, -1, "{}", String::from_utf8_lossy(name));
        }
        // A thread started afterwards allocates from an arena that keeps its pages too.
        std::thread::spawn(|| {
            let v = vec![1u8; 1 << 20];
            // SAFETY: as above; `thread.arena` is an unsigned.
            let i: u32 = unsafe { raw::read(b"thread.arena\0") }.unwrap();
            let name = format!("arena.{i}.dirty_decay_ms\0");
            let d: isize = unsafe { raw::read(name.as_bytes()) }.unwrap();
            assert_eq!(d, -1, "arena {i}");
            drop(v);
        })
        .join()
        .unwrap();
    }
}

#[cfg(test)]
mod cuda_tests {
    use super::DeviceKind;
    use tch::{Device, Kind, Tensor};

    fn cuda_is_mapped() -> bool {
        std::fs::read_to_string("/proc/self/maps").is_ok_and(|m| m.contains("libtorch_cuda"))
    }

    /// The error of moving a tensor to the GPU: until [`super::load_cuda`] has opened libtorch's
    /// CUDA half, no operator has a kernel for the CUDA backend.
    fn cuda_error() -> Option<String> {
        let t = Tensor::zeros([2], (Kind::Float, Device::Cpu));
        t.f_to_device(Device::Cuda(0)).err().map(|e| e.to_string())
    }

    /// The CPU device loads nothing; `auto` opens libtorch_cuda (when the libtorch has one), after
    /// which libtorch's CUDA backend is registered (moving a tensor to the GPU fails, without a
    /// GPU, for want of a device, not of the library), and CPU work goes on as before.
    #[test]
    fn cuda_is_loaded_when_asked_for() {
        assert_eq!(DeviceKind::Cpu.device().unwrap(), Device::Cpu);
        let has_cuda_half =
            std::path::Path::new(concat!(env!("VISMVS_LIBTORCH_LIB"), "/libtorch_cuda.so"))
                .exists();
        if !cuda_is_mapped() {
            let e = cuda_error().expect("no CUDA half, so no CUDA tensor");
            assert!(e.contains("from the 'CUDA' backend"), "{e}");
        }
        let auto = DeviceKind::Auto.device().unwrap();
        assert_eq!(super::load_cuda(), has_cuda_half);
        if !has_cuda_half {
            return;
        }
        assert!(cuda_is_mapped());
        if tch::Cuda::is_available() {
            assert_eq!(auto, Device::Cuda(0));
            assert!(cuda_error().is_none());
        } else {
            assert_eq!(auto, Device::Cpu);
            let e = cuda_error().expect("no GPU here");
            assert!(!e.contains("from the 'CUDA' backend"), "{e}");
            let e = DeviceKind::Cuda(0).device().unwrap_err().to_string();
            assert!(e.contains("no CUDA device"), "{e}");
            let e = DeviceKind::Cuda(1).device().unwrap_err().to_string();
            assert!(e.contains("device cuda:1"), "{e}");
        }
        let x = Tensor::ones([1, 1, 4, 4], (Kind::Float, Device::Cpu));
        let w = Tensor::ones([1, 1, 3, 3], (Kind::Float, Device::Cpu));
        let y = x.conv2d(&w, None::<Tensor>, [1, 1], [0, 0], [1, 1], 1);
        assert_eq!(y.sum(Kind::Float).double_value(&[]), 36.0);
    }
}

#[cfg(test)]
mod device_tests {
    use super::DeviceKind;

    /// Every spelling parses to its device and back, in configs (YAML) and on the command line.
    #[test]
    fn device_names_round_trip() {
        for (name, kind) in [
            ("cpu", DeviceKind::Cpu),
            ("cuda", DeviceKind::Cuda(0)),
            ("cuda:1", DeviceKind::Cuda(1)),
            ("cuda:12", DeviceKind::Cuda(12)),
            ("auto", DeviceKind::Auto),
        ] {
            assert_eq!(name.parse::<DeviceKind>().unwrap(), kind, "{name}");
            assert_eq!(kind.to_string(), name);
            let yaml = serde_yaml_ng::to_string(&kind).unwrap();
            assert_eq!(yaml.trim(), name);
            assert_eq!(serde_yaml_ng::from_str::<DeviceKind>(&yaml).unwrap(), kind);
        }
        assert_eq!("cuda:0".parse::<DeviceKind>().unwrap(), DeviceKind::Cuda(0));
        for bad in ["gpu", "cuda:", "cuda:x", "cuda:-1", "CPU", "cuda1"] {
            let e = bad.parse::<DeviceKind>().unwrap_err().to_string();
            assert!(e.contains("cuda:N"), "{bad}: {e}");
        }
        assert!(serde_yaml_ng::from_str::<DeviceKind>("cuda:x").is_err());
    }
}
