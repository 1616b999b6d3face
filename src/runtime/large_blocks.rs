//! A pool of resident pages for libtorch's large CPU blocks, bounded by their live peak.
//!
//! At high resolution the network allocates and frees the same few large volumes once per
//! source view (the pair cost volume, the regulariser's activations, the decoder's
//! concatenation: hundreds of MB each at 1920x1056). A general-purpose allocator either keeps the
//! freed pages, and then places the next, differently sized block beside them (the peak grows
//! with the gaps), or returns them, and then every volume's pages fault in again (the kernel
//! zeroes each one). This pool does neither. Every block of at least the installed size is a
//! range of its own address space (rounded up to 2 MiB; transparent huge pages asked for with
//! `madvise`), and a freed block stays resident in the pool. A request is served, in this order:
//! - by the smallest kept range that is large enough, cut to size (no system call);
//! - else by a fresh range of address space into which kept ranges are moved with `mremap`
//!   (the kernel moves their page tables; nothing is copied or zeroed), largest first, and only
//!   the part that the pool cannot fill gets new pages.
//!
//! So the blocks' resident memory (in use plus kept) never exceeds the highest total they had in
//! use at one time, and pages are faulted in only when that total grows (or after
//! [`release_kept`], which vismvs-infer calls after each view). docs/performance.md has the
//! measurements. [`install`] makes the pool libtorch's CPU allocator for blocks of at least a given
//! size (a small C++ shim, `csrc/cpu_allocator.cpp`, sends smaller ones to libtorch's own
//! `alloc_cpu`).

use std::collections::HashMap;
use std::ffi::c_void;
use std::sync::Mutex;

/// Granularity and alignment of the blocks: one transparent huge page.
pub const BLOCK_ALIGN: usize = 2 << 20;

/// Counters of the pool since [`install`] (bytes are multiples of [`BLOCK_ALIGN`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Stats {
    /// Requests served from kept pages alone.
    pub hits: u64,
    /// Requests that needed new pages.
    pub misses: u64,
    /// Bytes of the blocks in use now.
    pub live_bytes: usize,
    /// Bytes kept resident for reuse now.
    pub kept_bytes: usize,
    /// The highest `live_bytes` so far; `live_bytes + kept_bytes` never exceeds it.
    pub peak_live_bytes: usize,
    /// Bytes of new pages handed out (each faults in once).
    pub fresh_bytes: u64,
    /// Bytes of kept pages moved into a new range with `mremap`.
    pub moved_bytes: u64,
}

/// How the pool gets, moves and returns address space: the process's own mappings
/// ([`Mmap`]), wrapped by tests to count and to fail.
pub trait Pages {
    /// A fresh, [`BLOCK_ALIGN`]-aligned, readable and writable range of `len` bytes (a multiple
    /// of it) with nothing resident yet, or null.
    fn map(&mut self, len: usize) -> *mut u8;
    /// Moves the pages of `src..src + len` (inside one kernel mapping) to `dst..dst + len`
    /// (inside a range from `map`), which then replaces what was there; false when the kernel
    /// refused (nothing moved).
    fn move_to(&mut self, src: *mut u8, len: usize, dst: *mut u8) -> bool;
    /// Returns `ptr..ptr + len` to the system.
    fn unmap(&mut self, ptr: *mut u8, len: usize);
}

/// A contiguous range of address space made of segments, each inside one kernel mapping:
/// `mremap` moves only within one mapping, and the kernel keeps moved pieces as mappings of
/// their own.
#[derive(Debug)]
struct Range {
    addr: usize,
    /// Segment lengths, in address order; they sum to the range's length.
    segs: Vec<usize>,
}

impl Range {
    fn len(&self) -> usize {
        self.segs.iter().sum()
    }

    /// Keeps `..at` and returns `at..` (`at` strictly inside the range, a multiple of
    /// [`BLOCK_ALIGN`]); the segment that `at` falls in is cut in two.
    fn split_off(&mut self, at: usize) -> Range {
        let mut end = 0;
        let i = (self.segs.iter())
            .position(|&s| {
                end += s;
                end > at
            })
            .expect("split point inside the range");
        let mut rest = self.segs.split_off(i + 1);
        rest.insert(0, end - at);
        self.segs[i] -= end - at;
        if self.segs[i] == 0 {
            self.segs.pop();
        }
        Range {
            addr: self.addr + at,
            segs: rest,
        }
    }
}

/// The policy, independent of where the pages come from.
#[derive(Debug)]
pub struct Pool<P: Pages> {
    pages: P,
    /// Blocks in use, by address.
    live: HashMap<usize, Range>,
    /// Ranges kept resident for reuse.
    kept: Vec<Range>,
    stats: Stats,
}

impl<P: Pages> Pool<P> {
    /// An empty pool that gets its address space from `pages`.
    pub fn new(pages: P) -> Self {
        Self {
            pages,
            live: HashMap::new(),
            kept: Vec::new(),
            stats: Stats::default(),
        }
    }

    /// A block of at least `bytes` bytes ([`BLOCK_ALIGN`]-aligned), or null when the system
    /// has no address space left even after every kept page was returned.
    pub fn alloc(&mut self, bytes: usize) -> *mut u8 {
        let Some(len) = bytes.max(1).checked_next_multiple_of(BLOCK_ALIGN) else {
            return std::ptr::null_mut();
        };
        let fit = (0..self.kept.len())
            .filter(|&i| self.kept[i].len() >= len)
            .min_by_key(|&i| self.kept[i].len());
        if let Some(i) = fit {
            let mut block = self.kept.swap_remove(i);
            if block.len() > len {
                self.kept.push(block.split_off(len));
            }
            self.stats.kept_bytes -= len;
            self.stats.hits += 1;
            return self.take(block);
        }
        let mut dst = self.pages.map(len);
        if dst.is_null() {
            self.release_kept();
            dst = self.pages.map(len);
            if dst.is_null() {
                return dst;
            }
        }
        // Kept ranges, largest first (fewest moves), fill the new range from its start.
        let mut segs = Vec::new();
        let mut off = 0;
        self.kept.sort_by_key(Range::len);
        while off < len {
            let Some(mut piece) = self.kept.pop() else {
                break;
            };
            if piece.len() > len - off {
                self.kept.push(piece.split_off(len - off));
            }
            let mut src = piece.addr;
            for &s in &piece.segs {
                let (from, to) = (src as *mut u8, (dst as usize + off) as *mut u8);
                if self.pages.move_to(from, s, to) {
                    self.stats.moved_bytes += s as u64;
                } else {
                    // The target keeps its fresh pages; the piece goes back to the system.
                    self.pages.unmap(from, s);
                    self.stats.fresh_bytes += s as u64;
                }
                self.stats.kept_bytes -= s;
                segs.push(s);
                src += s;
                off += s;
            }
        }
        if off < len {
            segs.push(len - off);
            self.stats.fresh_bytes += (len - off) as u64;
            self.stats.misses += 1;
        } else {
            self.stats.hits += 1;
        }
        self.take(Range {
            addr: dst as usize,
            segs,
        })
    }

    /// Takes back `ptr` if this pool handed it out (true), else leaves it alone (false).
    pub fn free(&mut self, ptr: *mut u8) -> bool {
        let Some(block) = self.live.remove(&(ptr as usize)) else {
            return false;
        };
        let len = block.len();
        self.stats.live_bytes -= len;
        self.stats.kept_bytes += len;
        self.kept.push(block);
        true
    }

    /// The counters so far.
    pub fn stats(&self) -> Stats {
        self.stats
    }

    /// Returns every kept page to the system (the blocks in use stay).
    pub fn release_kept(&mut self) {
        for r in self.kept.drain(..) {
            self.pages.unmap(r.addr as *mut u8, r.len());
        }
        self.stats.kept_bytes = 0;
    }

    fn take(&mut self, block: Range) -> *mut u8 {
        let (addr, len) = (block.addr, block.len());
        self.live.insert(addr, block);
        self.stats.live_bytes += len;
        self.stats.peak_live_bytes = self.stats.peak_live_bytes.max(self.stats.live_bytes);
        addr as *mut u8
    }
}

/// Anonymous mappings of the process, with transparent huge pages asked for.
#[derive(Debug, Default)]
pub struct Mmap;

impl Pages for Mmap {
    fn map(&mut self, len: usize) -> *mut u8 {
        // Over-map by one alignment and trim both ends: mmap only promises 4 KiB alignment.
        let Some(span) = len.checked_add(BLOCK_ALIGN) else {
            return std::ptr::null_mut();
        };
        // SAFETY: a fresh private anonymous mapping; no existing memory is touched.
        let base = unsafe {
            libc::mmap(
                std::ptr::null_mut(),
                span,
                libc::PROT_READ | libc::PROT_WRITE,
                libc::MAP_PRIVATE | libc::MAP_ANONYMOUS,
                -1,
                0,
            )
        };
        if base == libc::MAP_FAILED {
            return std::ptr::null_mut();
        }
        let start = (base as usize).next_multiple_of(BLOCK_ALIGN);
        let head = start - base as usize;
        let tail = span - head - len;
        // SAFETY: the trimmed pieces lie inside the mapping just made and nobody uses them;
        // madvise only gives a hint about the block's own pages.
        unsafe {
            if head > 0 {
                libc::munmap(base, head);
            }
            if tail > 0 {
                libc::munmap((start + len) as *mut c_void, tail);
            }
            #[cfg(target_os = "linux")]
            libc::madvise(start as *mut c_void, len, libc::MADV_HUGEPAGE);
        }
        start as *mut u8
    }

    /// Linux only; elsewhere nothing moves, and the pool gives such requests new pages.
    fn move_to(&mut self, src: *mut u8, len: usize, dst: *mut u8) -> bool {
        #[cfg(target_os = "linux")]
        {
            // SAFETY: both ranges are the pool's and nobody else uses them; MREMAP_FIXED
            // replaces the fresh pages at `dst`, as the trait promises.
            let moved = unsafe {
                libc::mremap(
                    src as *mut c_void,
                    len,
                    len,
                    libc::MREMAP_MAYMOVE | libc::MREMAP_FIXED,
                    dst as *mut c_void,
                )
            };
            moved != libc::MAP_FAILED
        }
        #[cfg(not(target_os = "linux"))]
        {
            let _ = (src, len, dst);
            false
        }
    }

    fn unmap(&mut self, ptr: *mut u8, len: usize) {
        // SAFETY: `ptr..ptr + len` is the pool's and nobody uses it any more.
        unsafe { libc::munmap(ptr as *mut c_void, len) };
    }
}

static POOL: Mutex<Option<Pool<Mmap>>> = Mutex::new(None);

fn with_pool<R>(f: impl FnOnce(&mut Pool<Mmap>) -> R) -> Option<R> {
    // No operation panics half-way, so a poisoned lock still guards a consistent pool.
    let mut guard = POOL.lock().unwrap_or_else(|e| e.into_inner());
    guard.as_mut().map(f)
}

/// Called by the C++ shim for every CPU block of at least the installed size: a block, or null
/// (the shim then asks libtorch's allocator, which reports the out-of-memory error).
#[no_mangle]
extern "C" fn vismvs_large_block_alloc(bytes: usize) -> *mut c_void {
    with_pool(|p| p.alloc(bytes) as *mut c_void).unwrap_or(std::ptr::null_mut())
}

/// Called by the C++ shim for every CPU block its allocator handed out: 1 when the block was
/// the pool's (now kept), 0 when it is libtorch's to free.
#[no_mangle]
extern "C" fn vismvs_large_block_free(ptr: *mut c_void) -> i32 {
    // Cheap test first: only the pool's blocks are aligned to 2 MiB (small ones rarely are).
    if ptr as usize % BLOCK_ALIGN != 0 {
        return 0;
    }
    with_pool(|p| p.free(ptr as *mut u8) as i32).unwrap_or(0)
}

extern "C" {
    fn vismvs_install_cpu_allocator(min_bytes: usize);
}

/// Makes libtorch's CPU tensors of at least `min_bytes` bytes come from the pool (once per
/// process, before the first large tensor; later calls change nothing). Smaller tensors keep
/// libtorch's own allocator (`malloc`).
pub fn install(min_bytes: usize) {
    let mut guard = POOL.lock().unwrap_or_else(|e| e.into_inner());
    if guard.is_some() {
        return;
    }
    *guard = Some(Pool::new(Mmap));
    drop(guard);
    // SAFETY: registers a never-destroyed allocator object with libtorch; its callbacks are
    // the two functions above, valid for the whole process.
    unsafe { vismvs_install_cpu_allocator(min_bytes.max(1)) };
}

/// The counters, or None when [`install`] was not called.
pub fn stats() -> Option<Stats> {
    with_pool(|p| p.stats())
}

/// Returns the pool's kept pages to the system. vismvs-infer calls it after each view's network
/// run: the pages then do not stay resident beside the memory that writing the outputs and
/// reading the next view take, and faulting them in once per view is cheap beside the reuse
/// within the view (seven source views at the Tanks and Temples setting).
pub fn release_kept() {
    with_pool(Pool::release_kept);
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The process's mappings, with every call counted and failures on demand.
    #[derive(Default)]
    struct Counted {
        maps: Vec<usize>,
        moves: Vec<usize>,
        unmaps: Vec<usize>,
        refuse_moves: bool,
        refuse_maps: bool,
    }

    impl Pages for Counted {
        fn map(&mut self, len: usize) -> *mut u8 {
            if self.refuse_maps {
                return std::ptr::null_mut();
            }
            self.maps.push(len);
            Mmap.map(len)
        }
        fn move_to(&mut self, src: *mut u8, len: usize, dst: *mut u8) -> bool {
            if self.refuse_moves {
                return false;
            }
            self.moves.push(len);
            Mmap.move_to(src, len, dst)
        }
        fn unmap(&mut self, ptr: *mut u8, len: usize) {
            self.unmaps.push(len);
            Mmap.unmap(ptr, len)
        }
    }

    const MB: usize = 1 << 20;

    /// Writes `len` bytes of `v` at `p`.
    fn fill(p: *mut u8, len: usize, v: u8) {
        // SAFETY: the tests only fill blocks the pool handed out, within their length.
        unsafe { p.write_bytes(v, len) }
    }

    fn byte(p: *mut u8, off: usize) -> u8 {
        // SAFETY: as in `fill`.
        unsafe { *p.add(off) }
    }

    #[test]
    fn a_freed_block_is_reused_and_sizes_round_up_to_2_mib() {
        let mut pool = Pool::new(Counted::default());
        let a = pool.alloc(5 * MB + 1);
        assert_eq!(a as usize % BLOCK_ALIGN, 0);
        fill(a, 6 * MB, 3);
        assert!(pool.free(a));
        let b = pool.alloc(6 * MB);
        assert_eq!(a, b, "5 MiB + 1 rounds to 6 MiB: the kept block fits");
        assert_eq!(byte(b, 6 * MB - 1), 3, "the same pages");
        let s = pool.stats();
        assert_eq!(
            (s.hits, s.misses, s.live_bytes, s.kept_bytes),
            (1, 1, 6 * MB, 0)
        );
        assert_eq!(pool.pages.maps, vec![6 * MB]);
        assert!(pool.free(b));
        assert!(!pool.free(b), "a block is taken back once");
        pool.release_kept();
        assert_eq!(pool.pages.unmaps, vec![6 * MB]);
        assert_eq!(pool.stats().kept_bytes, 0);
    }

    /// A larger kept block is cut: the request takes its start, the rest stays kept.
    #[test]
    fn the_smallest_large_enough_block_is_cut_to_size() {
        let mut pool = Pool::new(Counted::default());
        let (a, b) = (pool.alloc(10 * MB), pool.alloc(6 * MB));
        pool.free(a);
        pool.free(b);
        assert_eq!(pool.alloc(4 * MB), b, "6 MiB is the smallest that fits");
        let rest = pool.alloc(2 * MB);
        assert_eq!(rest as usize, b as usize + 4 * MB, "the cut-off rest of b");
        assert_eq!(pool.alloc(10 * MB), a);
        let s = pool.stats();
        assert_eq!((s.hits, s.misses, s.kept_bytes), (3, 2, 0));
        assert_eq!(
            pool.pages.maps.len(),
            2,
            "no new range for the three requests"
        );
    }

    /// Two kept blocks too small on their own make one larger block: their pages move into a
    /// new range (the data comes along, so nothing was zeroed), and only the shortfall is new.
    #[cfg(target_os = "linux")] // pages move with mremap
    #[test]
    fn kept_blocks_move_into_a_larger_request_and_only_the_shortfall_is_new() {
        let mut pool = Pool::new(Counted::default());
        let (a, b) = (pool.alloc(4 * MB), pool.alloc(6 * MB));
        fill(a, 4 * MB, 1);
        fill(b, 6 * MB, 2);
        pool.free(a);
        pool.free(b);
        let c = pool.alloc(14 * MB);
        // Largest first: b's pages at the start, then a's, then 4 MiB of new pages.
        assert_eq!(pool.pages.moves, vec![6 * MB, 4 * MB]);
        assert_eq!((byte(c, 0), byte(c, 6 * MB - 1)), (2, 2));
        assert_eq!((byte(c, 6 * MB), byte(c, 10 * MB - 1)), (1, 1));
        assert_eq!(byte(c, 10 * MB), 0, "new pages are zero");
        fill(c, 14 * MB, 5);
        let s = pool.stats();
        assert_eq!(
            (s.fresh_bytes, s.moved_bytes),
            (14 * MB as u64, 10 * MB as u64)
        );
        assert_eq!(
            (s.live_bytes, s.kept_bytes, s.peak_live_bytes),
            (14 * MB, 0, 14 * MB)
        );
        // The assembled block (three mappings now) is cut and moved again like any other.
        pool.free(c);
        let d = pool.alloc(5 * MB + 1);
        assert_eq!(d, c);
        let e = pool.alloc(16 * MB);
        assert_eq!(pool.pages.moves, vec![6 * MB, 4 * MB, 4 * MB, 4 * MB]);
        assert_eq!((byte(e, 0), byte(e, 8 * MB - 1)), (5, 5));
        assert_eq!(pool.stats().peak_live_bytes, 22 * MB);
        assert_eq!(pool.stats().live_bytes, 22 * MB);
    }

    /// In use plus kept never exceeds the peak in use, whatever the order of requests.
    #[cfg(target_os = "linux")] // pages move with mremap
    #[test]
    fn resident_bytes_stay_within_the_live_peak() {
        let mut pool = Pool::new(Counted::default());
        let mut live: Vec<*mut u8> = Vec::new();
        let mut state = 12345u64;
        for step in 0..400 {
            state = state
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            let r = (state >> 33) as usize;
            if live.len() > 6 || (!live.is_empty() && r % 3 == 0) {
                let p = live.swap_remove(r % live.len());
                assert!(pool.free(p));
            } else {
                let p = pool.alloc((1 + r % 7) * BLOCK_ALIGN - r % 3);
                assert!(!p.is_null());
                fill(p, BLOCK_ALIGN, step as u8);
                live.push(p);
            }
            let s = pool.stats();
            assert!(
                s.live_bytes + s.kept_bytes <= s.peak_live_bytes,
                "step {step}: {s:?}"
            );
        }
        let s = pool.stats();
        assert!(s.fresh_bytes <= s.peak_live_bytes as u64, "{s:?}");
        assert!(s.hits > s.misses, "{s:?}");
    }

    /// A repeated pattern of requests gets its pages once, then only reuses them.
    #[cfg(target_os = "linux")] // pages move with mremap
    #[test]
    fn a_repeated_pattern_faults_its_pages_in_once() {
        let mut pool = Pool::new(Counted::default());
        for _ in 0..5 {
            let volume = pool.alloc(8 * MB);
            let a = pool.alloc(4 * MB);
            let b = pool.alloc(4 * MB);
            pool.free(a);
            pool.free(b);
            let cat = pool.alloc(8 * MB);
            pool.free(volume);
            pool.free(cat);
        }
        let s = pool.stats();
        assert_eq!(s.fresh_bytes, 16 * MB as u64, "{s:?}");
        assert_eq!(s.peak_live_bytes, 16 * MB);
    }

    #[test]
    fn refused_moves_and_maps_are_survived() {
        let mut pool = Pool::new(Counted::default());
        let a = pool.alloc(4 * MB);
        pool.free(a);
        pool.pages.refuse_moves = true;
        let b = pool.alloc(6 * MB);
        assert!(!b.is_null());
        fill(b, 6 * MB, 9);
        assert_eq!(
            pool.pages.unmaps,
            vec![4 * MB],
            "the piece that did not move went back"
        );
        let s = pool.stats();
        assert_eq!(
            (s.kept_bytes, s.live_bytes, s.fresh_bytes),
            (0, 6 * MB, 10 * MB as u64)
        );
        pool.free(b);
        pool.pages.refuse_maps = true;
        assert!(pool.alloc(8 * MB).is_null());
        assert_eq!(
            pool.stats().kept_bytes,
            0,
            "kept pages went back before giving up"
        );
        assert!(
            pool.alloc(usize::MAX).is_null(),
            "an impossible size is refused"
        );
        assert!(!pool.free(std::ptr::null_mut()));
    }

    #[test]
    fn split_off_cuts_segments() {
        let mut r = Range {
            addr: 0,
            segs: vec![4, 6, 2],
        };
        let rest = r.split_off(7);
        assert_eq!(
            (r.segs.clone(), rest.addr, rest.segs.clone()),
            (vec![4, 3], 7, vec![3, 2])
        );
        let rest2 = r.split_off(4);
        assert_eq!((r.segs, rest2.addr, rest2.segs), (vec![4], 4, vec![3]));
    }
}
