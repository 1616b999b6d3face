//! 3x3x3 convolutions (stride 1, padding 1) of channels-last float32 volumes on the CPU by
//! Winograd's minimal filtering F(2x2, 3x3) in the two image axes (Lavin and Gray, "Fast
//! Algorithms for Convolutional Neural Networks", CVPR 2016), the three depth taps summed
//! directly. Eval only: no autograd.
//!
//! The regularisers' 8- and 16-channel 3D convolutions are most of the network's time at high
//! resolution (docs/performance.md). A direct convolution spends 9 products per image tap on
//! every output pixel, channel pair and depth tap; F(2x2, 3x3) gets a 2x2 block of outputs from
//! 16 products instead of 36, after an exact change of basis of the 4x4 input patch (`Bᵀ d B`,
//! sums and differences only) and of the 3x3 kernel (`G g Gᵀ`, computed once per call in
//! float64), and a change back (`Aᵀ m A`, sums and differences). The products are 16 matrix
//! products `[tiles, C_in] x [C_in, C_out]`, one per tile point, here as AVX2 fused multiply-adds
//! with 8 output channels per register and 12 tiles in flight. The result equals the direct
//! convolution up to float32 rounding (the transforms add a few roundings; the test bounds the
//! difference).
//!
//! Work is split into items of one tile row (two output rows) and a block of tiles along W, over
//! all depths: each depth slice of input is transformed once per item and kept in a ring of three
//! slices, the taps the next output slice needs.
use std::sync::atomic::{AtomicUsize, Ordering};

use tch::{Device, Kind, Tensor};

use super::Epilogue;

/// Output channels per AVX2 register.
const LANES: usize = 8;
/// Points of a transformed 4x4 tile.
const POINTS: usize = 16;
/// Depth taps of the kernel (and slices in the ring of transformed input).
const TAPS: usize = 3;
/// Tiles per step of the multiply kernel. With twelve accumulators the compiler keeps every
/// value of the inner loop in AVX2's sixteen registers; 4, 6, 8, 16 and 24 measured 1.7-4x slower
/// (spills and too few independent sums to hide the multiply-add latency).
const GROUP: usize = 12;
/// The most tiles along W per work item (a multiple of [`GROUP`]).
const MAX_BLOCK_TILES: usize = 48;
/// What a work item's transformed input and products may take (they stay in the L2 cache).
const BLOCK_BYTES: usize = 192 << 10;
/// The (C_in, C_out) pairs compiled: those of the regularisers' 3x3x3 convolutions of stride 1
/// (8 -> 8 in the BasicBlocks, 16 -> 8 after the decoder's concatenation, 16 -> 16 at half
/// resolution). The feature net's 2D convolutions (32 to 128 channels) stay with oneDNN: there
/// the same scheme, with the kernel slices streamed per block of tiles, measured 1.1-1.7x slower
/// than oneDNN's direct kernels, which run near the CPU's peak on so many channels.
const CHANNELS: [(i64, i64); 3] = [(8, 8), (16, 8), (16, 16)];
/// Volumes of fewer voxels run on the calling thread only.
const SERIAL_VOXELS: usize = 1 << 16;
/// The matrix G of F(2, 3): the kernel transform.
const G: [[f64; 3]; 4] = [
    [1.0, 0.0, 0.0],
    [0.5, 0.5, 0.5],
    [0.5, -0.5, 0.5],
    [0.0, 0.0, 1.0],
];

/// Whether autograd records operations on this thread (libtorch's grad mode).
fn grad_mode() -> bool {
    // SAFETY: torch-sys's C API: sets the thread's grad mode and returns the previous one (or -1
    // had libtorch thrown), which is put back at once.
    unsafe {
        let previous = torch_sys::at_grad_set_enabled(0);
        if previous < 0 {
            return true;
        }
        torch_sys::at_grad_set_enabled(previous);
        previous != 0
    }
}

/// Whether [`conv3d`] takes these operands: a CPU with AVX2 and FMA, float32 CPU tensors, `x` a dense channels-last `[N, C_in, D, H, W]`,
/// `weight` `[C_out, C_in, 3, 3, 3]` with (C_in, C_out) 8 -> 8, 16 -> 8 or 16 -> 16, `bias`
/// `[C_out]`, and no gradient to record; an [`Epilogue::AddRelu`] residual a dense
/// channels-last float32 CPU tensor of the output's shape.
pub fn applies(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, then: Epilogue) -> bool {
    if !crate::runtime::cpu_has_avx2_fma() {
        return false;
    }
    let float_cpu = |t: &Tensor| t.device() == Device::Cpu && t.kind() == Kind::Float;
    if !(float_cpu(x) && float_cpu(weight) && bias.is_none_or(float_cpu)) {
        return false;
    }
    let (s, w) = (x.size(), weight.size());
    let shapes = s.len() == 5
        && w.len() == 5
        && w[2..] == [3, 3, 3]
        && w[1] == s[1]
        && CHANNELS.contains(&(s[1], w[0]))
        && s.iter().all(|&v| v > 0)
        && bias.is_none_or(|b| b.size() == [w[0]])
        && dense_channels_last(x);
    if !shapes {
        return false;
    }
    let residual = match then {
        Epilogue::AddRelu(r) => Some(r),
        Epilogue::Nothing | Epilogue::Relu => None,
    };
    let residual_fits = residual.is_none_or(|r| {
        float_cpu(r) && r.size() == [s[0], w[0], s[2], s[3], s[4]] && dense_channels_last(r)
    });
    let records = || {
        x.requires_grad()
            || weight.requires_grad()
            || bias.is_some_and(Tensor::requires_grad)
            || residual.is_some_and(Tensor::requires_grad)
    };
    residual_fits && !(records() && grad_mode())
}

/// `[N, C, D, H, W]` stored densely as `[N, D, H, W, C]` (strides of size-1 dimensions not
/// checked: libtorch leaves them free).
fn dense_channels_last(t: &Tensor) -> bool {
    let (size, stride) = (t.size(), t.stride());
    let mut expected = 1;
    for dim in [1, 4, 3, 2, 0] {
        if size[dim] != 1 && stride[dim] != expected {
            return false;
        }
        expected *= size[dim];
    }
    true
}

/// The shape of one call.
#[derive(Clone, Copy, Debug)]
struct Shape {
    batch: usize,
    cin: usize,
    cout: usize,
    depth: usize,
    height: usize,
    width: usize,
    /// Tile rows and columns: ⌈H/2⌉, ⌈W/2⌉.
    tile_rows: usize,
    tile_cols: usize,
    /// Tiles per work item along W: a multiple of [`GROUP`], at most [`MAX_BLOCK_TILES`], and
    /// as many as [`BLOCK_BYTES`] hold.
    block: usize,
}

impl Shape {
    fn blocks_per_row(&self) -> usize {
        self.tile_cols.div_ceil(self.block)
    }
    /// Floats of one transformed input slice of a block.
    fn slice_len(&self) -> usize {
        POINTS * self.block * self.cin
    }
    /// Offset of pixel (n, z, y, x) of a channels-last volume with `c` channels.
    fn at(&self, n: usize, z: usize, y: usize, x: usize, c: usize) -> usize {
        (((n * self.depth + z) * self.height + y) * self.width + x) * c
    }
}

/// `x` `[N, C_in, D, H, W]` convolved with `weight` `[C_out, C_in, 3, 3, 3]` (stride 1, zero
/// padding 1, as `Tensor::conv3d`), plus `bias` `[C_out]`, then `then`: `[N, C_out, D, H, W]`
/// float32, channels-last, on `threads` threads. Panics unless [`applies`].
pub fn conv3d(
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    then: Epilogue,
    threads: usize,
) -> Tensor {
    assert!(
        applies(x, weight, bias, then),
        "winograd::conv3d: unsupported operands"
    );
    let (s, cout) = (x.size(), weight.size()[0] as usize);
    let cin = s[1] as usize;
    let per_tile = POINTS * std::mem::size_of::<f32>() * (TAPS * cin + cout);
    let shape = Shape {
        batch: s[0] as usize,
        cin,
        cout,
        depth: s[2] as usize,
        height: s[3] as usize,
        width: s[4] as usize,
        tile_rows: (s[3] as usize).div_ceil(2),
        tile_cols: (s[4] as usize).div_ceil(2),
        block: (BLOCK_BYTES / per_tile / GROUP * GROUP).clamp(GROUP, MAX_BLOCK_TILES),
    };
    let stored = Tensor::empty(
        [s[0], s[2], s[3], s[4], cout as i64],
        (Kind::Float, Device::Cpu),
    );
    let u = transform_weights(weight, cin, cout);
    let bias_values: Vec<f32> = match bias {
        Some(b) => to_vec(b),
        None => vec![0.0; cout],
    };
    #[cfg(target_arch = "x86_64")]
    {
        // SAFETY: `applies` checked that `x` is a dense float32 CPU tensor and nothing writes
        // it during the call; `stored` is new and contiguous, and only the items below write it.
        let input = unsafe { std::slice::from_raw_parts(x.data_ptr() as *const f32, x.numel()) };
        // SAFETY: likewise for the residual (`applies`: dense, float32, the output's size).
        let residual = match then {
            Epilogue::AddRelu(r) => {
                Some(unsafe { std::slice::from_raw_parts(r.data_ptr() as *const f32, r.numel()) })
            }
            Epilogue::Nothing | Epilogue::Relu => None,
        };
        let finish = Finish {
            bias: &bias_values,
            relu: !matches!(then, Epilogue::Nothing),
            residual,
        };
        let out = OutPtr(stored.data_ptr() as *mut f32);
        let items = shape.batch * shape.tile_rows * shape.blocks_per_row();
        let next = AtomicUsize::new(0);
        let work = || {
            let mut scratch = Scratch::new(&shape);
            loop {
                let item = next.fetch_add(1, Ordering::Relaxed);
                if item >= items {
                    break;
                }
                // SAFETY: `applies` checked AVX2 and FMA; each item writes only its own output
                // pixels (its tile row and block), which no other item writes.
                let args = (item, &shape, input, u.as_slice(), &finish);
                unsafe {
                    match (shape.cin, shape.cout) {
                        (8, 8) => run_item::<8, 8>(args, &mut scratch, &out),
                        (16, 8) => run_item::<16, 8>(args, &mut scratch, &out),
                        (16, 16) => run_item::<16, 16>(args, &mut scratch, &out),
                        _ => unreachable!("applies() admits these channel counts only"),
                    }
                };
            }
        };
        // A small volume is not worth waking a second thread for.
        let voxels = shape.batch * shape.depth * shape.height * shape.width;
        let workers = if voxels < SERIAL_VOXELS {
            1
        } else {
            threads.clamp(1, items.max(1))
        };
        if workers == 1 {
            work();
        } else {
            std::thread::scope(|scope| {
                for _ in 1..workers {
                    scope.spawn(work);
                }
                work();
            });
        }
    }
    stored.permute([0, 4, 1, 2, 3])
}

fn to_vec(t: &Tensor) -> Vec<f32> {
    let flat = t.contiguous().view(-1);
    let len = flat.numel();
    let mut v = vec![0f32; len];
    flat.copy_data(&mut v, len);
    v
}

/// `G g Gᵀ` of every 3x3 kernel slice, in float64 and rounded once: `[3 (kd), 16 (point), C_in,
/// C_out]`, the output channels contiguous.
fn transform_weights(weight: &Tensor, cin: usize, cout: usize) -> Vec<f32> {
    let w = to_vec(weight); // [C_out, C_in, 3, 3, 3]
    let mut u = vec![0f32; TAPS * POINTS * cin * cout];
    for o in 0..cout {
        for i in 0..cin {
            for kd in 0..TAPS {
                let g =
                    |r: usize, c: usize| w[(((o * cin + i) * TAPS + kd) * 3 + r) * 3 + c] as f64;
                // Gg: [4, 3].
                let mut gg = [[0f64; 3]; 4];
                for (a, row) in gg.iter_mut().enumerate() {
                    for (c, v) in row.iter_mut().enumerate() {
                        *v = (0..3).map(|r| G[a][r] * g(r, c)).sum();
                    }
                }
                for a in 0..4 {
                    for b in 0..4 {
                        let v: f64 = (0..3).map(|c| gg[a][c] * G[b][c]).sum();
                        u[((kd * POINTS + a * 4 + b) * cin + i) * cout + o] = v as f32;
                    }
                }
            }
        }
    }
    u
}

/// The output's storage, written by several threads at disjoint pixels.
#[derive(Clone, Copy)]
struct OutPtr(*mut f32);
// SAFETY: the items write disjoint pixels (see `run_item`).
unsafe impl Send for OutPtr {}
// SAFETY: as for Send: no two threads write the same pixel, and none reads the output.
unsafe impl Sync for OutPtr {}

/// One worker's buffers: the ring of three transformed input slices `[3, block / GROUP, 16,
/// GROUP, C_in]` and the products of a block of tiles `[block, 16, C_out]`.
struct Scratch {
    ring: Vec<f32>,
    products: Vec<f32>,
}

impl Scratch {
    fn new(shape: &Shape) -> Self {
        Scratch {
            ring: vec![0.0; TAPS * shape.slice_len()],
            products: vec![0.0; shape.block * POINTS * shape.cout],
        }
    }
}

/// Work item `item`: (image, tile row, block of tiles), every output depth slice.
///
/// # Safety
/// The CPU has AVX2 and FMA; `shape` has CIN and COUT channels, `input` holds its channels-last
/// input, `out` the channels-last output, of which only this item writes its pixels.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn run_item<const CIN: usize, const COUT: usize>(
    (item, shape, input, u, finish): (usize, &Shape, &[f32], &[f32], &Finish),
    scratch: &mut Scratch,
    out: &OutPtr,
) {
    let per_image = shape.tile_rows * shape.blocks_per_row();
    let (n, rest) = (item / per_image, item % per_image);
    let (ty, block) = (rest / shape.blocks_per_row(), rest % shape.blocks_per_row());
    let tx0 = block * shape.block;
    let tiles = shape.block.min(shape.tile_cols - tx0);
    let slice_len = shape.slice_len();
    // Input slice z lives in slot z % 3; the kernel's tap kd reads slice z + kd - 1.
    let transform = |ring: &mut [f32], z: usize| {
        let slot = &mut ring[(z % TAPS) * slice_len..][..slice_len];
        transform_strip::<CIN>(input, shape, n, z, ty, tx0, tiles, slot);
    };
    transform(&mut scratch.ring, 0);
    for z in 0..shape.depth {
        if z + 1 < shape.depth {
            transform(&mut scratch.ring, z + 1);
        }
        // (kernel depth tap, ring slot) of the input slices z - 1, z, z + 1 that exist.
        let mut taps = [(0usize, 0usize); TAPS];
        let mut count = 0;
        for kd in 0..TAPS {
            if let Some(zi) = (z + kd).checked_sub(1).filter(|&zi| zi < shape.depth) {
                taps[count] = (kd, zi % TAPS);
                count += 1;
            }
        }
        multiply_block::<CIN, COUT>(
            &scratch.ring,
            shape,
            &taps[..count],
            u,
            tiles.div_ceil(GROUP),
            &mut scratch.products,
        );
        for t in 0..tiles {
            output_tile(
                &scratch.products[t * POINTS * COUT..],
                finish,
                shape,
                out,
                (n, z, ty, tx0 + t),
            );
        }
    }
}

/// `Bᵀ d B` of the 4x4 input patches of tiles `tx0 .. tx0 + tiles` of tile row `ty` at depth `z`
/// (rows 2ty - 1 .. 2ty + 2, zeros outside the volume) into one slice of the ring,
/// `slot` `[block / GROUP, 16, GROUP, C_in]`. Neighbouring patches share two columns, so
/// `Bᵀ d` is computed once per input column and the patches combine the columns' results.
///
/// # Safety
/// The CPU has AVX2 and FMA. The slice bounds are asserted at the top; the loads inside them
/// are unchecked.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
#[allow(clippy::too_many_arguments)]
unsafe fn transform_strip<const CIN: usize>(
    input: &[f32],
    shape: &Shape,
    n: usize,
    z: usize,
    ty: usize,
    tx0: usize,
    tiles: usize,
    slot: &mut [f32],
) {
    use std::arch::x86_64::*;
    assert!(tiles <= shape.block && slot.len() >= shape.slice_len());
    assert!(
        input.len()
            >= shape.at(
                shape.batch - 1,
                shape.depth - 1,
                shape.height - 1,
                shape.width,
                CIN
            )
    );
    // The row offsets of the patch rows inside the volume.
    let rows: [Option<usize>; 4] = std::array::from_fn(|r| {
        (2 * ty + r)
            .checked_sub(1)
            .filter(|&y| y < shape.height)
            .map(|y| shape.at(n, z, y, 0, CIN))
    });
    let base = input.as_ptr();
    for cb in (0..CIN).step_by(LANES) {
        // Bᵀ d of input column x: [d0 - d2, d1 + d2, d2 - d1, d1 - d3].
        let column = |x: usize| -> [__m256; 4] {
            let mut d = [_mm256_setzero_ps(); 4];
            if let Some(x) = x.checked_sub(1).filter(|&x| x < shape.width) {
                for (value, row) in d.iter_mut().zip(rows) {
                    if let Some(row) = row {
                        // In bounds: the assertion above covers every pixel of the volume.
                        *value = _mm256_loadu_ps(base.add(row + x * CIN + cb));
                    }
                }
            }
            [
                _mm256_sub_ps(d[0], d[2]),
                _mm256_add_ps(d[1], d[2]),
                _mm256_sub_ps(d[2], d[1]),
                _mm256_sub_ps(d[1], d[3]),
            ]
        };
        // Columns are numbered from 1 (column 0 is the padding left of the volume).
        let (mut c0, mut c1) = (column(2 * tx0), column(2 * tx0 + 1));
        for t in 0..tiles {
            let x = 2 * (tx0 + t) + 1;
            let (c2, c3) = (column(x + 1), column(x + 2));
            let v = slot
                .as_mut_ptr()
                .add(((t / GROUP) * POINTS * GROUP + t % GROUP) * CIN + cb);
            for i in 0..4 {
                let points = [
                    _mm256_sub_ps(c0[i], c2[i]),
                    _mm256_add_ps(c1[i], c2[i]),
                    _mm256_sub_ps(c2[i], c1[i]),
                    _mm256_sub_ps(c1[i], c3[i]),
                ];
                for (j, value) in points.into_iter().enumerate() {
                    _mm256_storeu_ps(v.add((i * 4 + j) * GROUP * CIN), value);
                }
            }
            (c0, c1) = (c2, c3);
        }
    }
}

/// The bounds every read and write of [`multiply_block`] stays inside (`kernel_len` = C_in x
/// C_out floats per depth tap and point).
#[allow(clippy::too_many_arguments)]
fn check_operands(
    ring: &[f32],
    shape: &Shape,
    taps: &[(usize, usize)],
    u: &[f32],
    groups: usize,
    products: &[f32],
    kernel_len: usize,
    cout: usize,
) {
    assert!(groups * GROUP <= shape.block && ring.len() >= TAPS * shape.slice_len());
    assert!(u.len() >= TAPS * POINTS * kernel_len);
    assert!(products.len() >= shape.block * POINTS * cout);
    assert!(taps.iter().all(|&(kd, slot)| kd < TAPS && slot < TAPS));
}

/// The products of the first `groups` groups of tiles of the ring with the transformed kernel,
/// summed over the input channels and the depth `taps`: `products` `[block, 16, C_out]`. Point by
/// point, so that a point's kernel slice (`C_in` x 8 floats per output block) stays in the L1
/// cache over the groups. The channel counts are constants, so every offset inside a group is
/// one too.
///
/// # Safety
/// The CPU has AVX2 and FMA. The operands' lengths are asserted (`check_operands`); the loads
/// and stores inside them are unchecked.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn multiply_block<const CIN: usize, const COUT: usize>(
    ring: &[f32],
    shape: &Shape,
    taps: &[(usize, usize)],
    u: &[f32],
    groups: usize,
    products: &mut [f32],
) {
    use std::arch::x86_64::*;
    let slice_len = shape.slice_len();
    check_operands(ring, shape, taps, u, groups, products, CIN * COUT, COUT);
    if COUT % (2 * LANES) == 0 {
        return multiply_block_wide::<CIN, COUT>(ring, shape, taps, u, groups, products);
    }
    for point in 0..POINTS {
        for cb in (0..COUT).step_by(LANES) {
            for group in 0..groups {
                let mut acc = [_mm256_setzero_ps(); GROUP];
                for &(kd, slot) in taps {
                    let v = ring
                        .as_ptr()
                        .add(slot * slice_len + (group * POINTS + point) * GROUP * CIN);
                    let w = u.as_ptr().add((kd * POINTS + point) * CIN * COUT + cb);
                    for c in 0..CIN {
                        let wv = _mm256_loadu_ps(w.add(c * COUT));
                        for (t, a) in acc.iter_mut().enumerate() {
                            let b = _mm256_broadcast_ss(&*v.add(t * CIN + c));
                            *a = _mm256_fmadd_ps(b, wv, *a);
                        }
                    }
                }
                for (t, a) in acc.iter().enumerate() {
                    let tile = group * GROUP + t;
                    _mm256_storeu_ps(
                        products
                            .as_mut_ptr()
                            .add((tile * POINTS + point) * COUT + cb),
                        *a,
                    );
                }
            }
        }
    }
}

/// [`multiply_block`] for a multiple of 16 output channels: two registers of output channels
/// by half a group of tiles, so that each broadcast input feeds two multiply-adds (the same
/// twelve accumulators; the same sums in the same order).
///
/// # Safety
/// As [`multiply_block`], which has checked the operands.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn multiply_block_wide<const CIN: usize, const COUT: usize>(
    ring: &[f32],
    shape: &Shape,
    taps: &[(usize, usize)],
    u: &[f32],
    groups: usize,
    products: &mut [f32],
) {
    use std::arch::x86_64::*;
    const HALF: usize = GROUP / 2;
    let slice_len = shape.slice_len();
    assert!(COUT % (2 * LANES) == 0);
    check_operands(ring, shape, taps, u, groups, products, CIN * COUT, COUT);
    for point in 0..POINTS {
        for cb in (0..COUT).step_by(2 * LANES) {
            for half in 0..2 * groups {
                let mut acc = [[_mm256_setzero_ps(); 2]; HALF];
                let (group, first) = (half / 2, (half % 2) * HALF);
                for &(kd, slot) in taps {
                    let v = ring
                        .as_ptr()
                        .add(slot * slice_len + ((group * POINTS + point) * GROUP + first) * CIN);
                    let w = u.as_ptr().add((kd * POINTS + point) * CIN * COUT + cb);
                    for c in 0..CIN {
                        let w0 = _mm256_loadu_ps(w.add(c * COUT));
                        let w1 = _mm256_loadu_ps(w.add(c * COUT + LANES));
                        for (t, a) in acc.iter_mut().enumerate() {
                            let b = _mm256_broadcast_ss(&*v.add(t * CIN + c));
                            a[0] = _mm256_fmadd_ps(b, w0, a[0]);
                            a[1] = _mm256_fmadd_ps(b, w1, a[1]);
                        }
                    }
                }
                for (t, a) in acc.iter().enumerate() {
                    let tile = group * GROUP + first + t;
                    let at = products
                        .as_mut_ptr()
                        .add((tile * POINTS + point) * COUT + cb);
                    _mm256_storeu_ps(at, a[0]);
                    _mm256_storeu_ps(at.add(LANES), a[1]);
                }
            }
        }
    }
}

/// The epilogue of a call: the bias `[C_out]`, whether a ReLU follows, and the residual added
/// before it (channels-last, the output's layout).
struct Finish<'a> {
    bias: &'a [f32],
    relu: bool,
    residual: Option<&'a [f32]>,
}

/// `Aᵀ m A` of one tile's products `m` `[16, C_out]`, plus the bias, the residual and the ReLU
/// of `finish`: the 2x2 output pixels of tile (ty, tx) at depth z (those inside the volume).
///
/// # Safety
/// The CPU has AVX2 and FMA; `out` points to a channels-last output of `shape` that nothing
/// else reads or writes at these pixels while the call runs (each work item writes its own
/// tiles). The lengths of `m`, the bias and the residual are asserted.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn output_tile(
    m: &[f32],
    finish: &Finish,
    shape: &Shape,
    out: &OutPtr,
    (n, z, ty, tx): (usize, usize, usize, usize),
) {
    use std::arch::x86_64::*;
    let (cout, bias) = (shape.cout, finish.bias);
    assert!(m.len() >= POINTS * cout && bias.len() >= cout);
    let volume = shape.at(shape.batch, 0, 0, 0, cout);
    assert!(finish.residual.is_none_or(|r| r.len() >= volume));
    let zero = _mm256_setzero_ps();
    for cb in (0..cout).step_by(LANES) {
        let p = |i: usize| _mm256_loadu_ps(m.as_ptr().add(i * cout + cb));
        // Aᵀ m: two rows of four.
        let s: [[__m256; 4]; 2] = [
            std::array::from_fn(|c| _mm256_add_ps(_mm256_add_ps(p(c), p(4 + c)), p(8 + c))),
            std::array::from_fn(|c| _mm256_sub_ps(_mm256_sub_ps(p(4 + c), p(8 + c)), p(12 + c))),
        ];
        let b = _mm256_loadu_ps(bias.as_ptr().add(cb));
        for (r, row) in s.iter().enumerate() {
            let y = 2 * ty + r;
            if y >= shape.height {
                continue;
            }
            let pixels = [
                _mm256_add_ps(_mm256_add_ps(row[0], row[1]), row[2]),
                _mm256_sub_ps(_mm256_sub_ps(row[1], row[2]), row[3]),
            ];
            for (c, value) in pixels.into_iter().enumerate() {
                let x = 2 * tx + c;
                if x < shape.width {
                    let at = shape.at(n, z, y, x, cout) + cb;
                    let mut value = _mm256_add_ps(value, b);
                    if let Some(residual) = finish.residual {
                        value = _mm256_add_ps(value, _mm256_loadu_ps(residual.as_ptr().add(at)));
                    }
                    if finish.relu {
                        // max(0, NaN) is NaN, as libtorch's ReLU gives.
                        value = _mm256_max_ps(zero, value);
                    }
                    _mm256_storeu_ps(out.0.add(at), value);
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::layout::{channels_last, is_channels_last};
    use super::*;

    /// The largest |a - b| relative to the largest |b|.
    fn relative_error(a: &Tensor, b: &Tensor) -> f64 {
        let diff = (a - b).abs().max().double_value(&[]);
        diff / b.abs().max().double_value(&[]).max(1e-30)
    }

    /// Equal to libtorch's conv3d up to float32 rounding, with and without bias, on odd and even
    /// sizes (partial tiles, partial blocks of tiles), one and two images, every compiled channel
    /// pair, and 1 to 3 threads; depth 1 and 2 (missing taps) included.
    #[test]
    fn equals_the_direct_convolution() {
        if !crate::runtime::cpu_has_avx2_fma() {
            return;
        }
        let _guard = tch::no_grad_guard();
        tch::manual_seed(11);
        let opts = (Kind::Float, Device::Cpu);
        let volumes = [
            (1, 8, 8, 5, 7, 9, 1),
            (2, 16, 8, 3, 6, 101, 2),
            (1, 16, 16, 1, 5, 4, 3),
            (1, 16, 16, 2, 1, 1, 2),
            (1, 8, 8, 4, 12, 130, 2),
            (1, 8, 8, 3, 40, 64, 2),
        ];
        for (n, cin, cout, d, h, w, threads) in volumes {
            let x = channels_last(&Tensor::randn([n, cin, d, h, w], opts));
            let weight = Tensor::randn([cout, cin, 3, 3, 3], opts) * 0.2;
            let bias = Tensor::randn([cout], opts);
            for b in [None, Some(&bias)] {
                assert!(applies(&x, &weight, b, Epilogue::Nothing));
                let got = conv3d(&x, &weight, b, Epilogue::Nothing, threads);
                let want = x.conv3d(&weight, b, [1, 1, 1], [1, 1, 1], [1, 1, 1], 1);
                assert_eq!(got.size(), want.size());
                assert!(is_channels_last(&got));
                let err = relative_error(&got, &want);
                assert!(
                    err < 2e-6,
                    "{n} {cin}->{cout} {d}x{h}x{w}: relative error {err}"
                );
            }
            // The epilogues: the ReLU of the sum, and of the sum plus a residual (NaN kept).
            let residual = channels_last(&Tensor::randn([n, cout, d, h, w], opts));
            let _ = residual.get(0).get(0).get(0).get(0).get(0).fill_(f64::NAN);
            let plain = conv3d(&x, &weight, Some(&bias), Epilogue::Nothing, threads);
            let relu = conv3d(&x, &weight, Some(&bias), Epilogue::Relu, threads);
            assert!(relu.equal(&plain.relu()), "{cin}->{cout}: fused ReLU");
            assert!(applies(&x, &weight, None, Epilogue::AddRelu(&residual)));
            let got = conv3d(
                &x,
                &weight,
                Some(&bias),
                Epilogue::AddRelu(&residual),
                threads,
            );
            let want = (&plain + &residual).relu();
            assert!(got
                .get(0)
                .get(0)
                .get(0)
                .get(0)
                .get(0)
                .double_value(&[])
                .is_nan());
            assert!(
                got.isnan().logical_not().all().int64_value(&[]) == 0
                    && got
                        .nan_to_num(0.0, None, None)
                        .equal(&want.nan_to_num(0.0, None, None)),
                "{cin}->{cout}: fused residual and ReLU"
            );
        }
    }

    /// Declined: contiguous (NCDHW) input, channel pairs not compiled, other kernels, float64
    /// and gradients to record.
    #[test]
    fn declines_what_it_does_not_compute() {
        let opts = (Kind::Float, Device::Cpu);
        let x = channels_last(&Tensor::randn([1, 8, 4, 6, 6], opts));
        let w = Tensor::randn([8, 8, 3, 3, 3], opts);
        if !crate::runtime::cpu_has_avx2_fma() {
            assert!(!applies(&x, &w, None, Epilogue::Nothing));
            return;
        }
        let _guard = tch::no_grad_guard();
        let takes = |x: &Tensor, w: &Tensor| applies(x, w, None, Epilogue::Nothing);
        let randn = |shape: &[i64]| Tensor::randn(shape, opts);
        let map = channels_last(&randn(&[1, 8, 6, 6]));
        assert!(takes(&x, &w));
        assert!(!takes(&x.contiguous(), &w));
        assert!(!takes(
            &channels_last(&randn(&[1, 4, 4, 6, 6])),
            &randn(&[8, 4, 3, 3, 3])
        ));
        assert!(!takes(&x, &randn(&[4, 8, 3, 3, 3])));
        assert!(!takes(&x, &randn(&[8, 8, 1, 3, 3])));
        assert!(!takes(&x, &randn(&[8, 8, 3, 3])));
        assert!(!takes(&map, &randn(&[8, 8, 3, 3])));
        assert!(!takes(&x, &randn(&[16, 8, 3, 3, 3])));
        assert!(!takes(&x.to_kind(Kind::Double), &w.to_kind(Kind::Double)));
        let short_bias = Tensor::zeros([4], opts);
        assert!(!applies(&x, &w, Some(&short_bias), Epilogue::Nothing));
        // A residual of another shape or layout.
        let wrong = channels_last(&randn(&[1, 8, 4, 6, 5]));
        assert!(!applies(&x, &w, None, Epilogue::AddRelu(&wrong)));
        assert!(!applies(&x, &w, None, Epilogue::AddRelu(&x.contiguous())));
        assert!(applies(&x, &w, None, Epilogue::AddRelu(&x)));
        // A 2D block's operands with its residual (the residual's shape is read only for 5D).
        let w2 = randn(&[8, 8, 3, 3]);
        assert!(!applies(&map, &w2, None, Epilogue::AddRelu(&map)));
        assert!(takes(&x, &w));
        drop(_guard);
        let trained = w.set_requires_grad(true);
        assert!(!takes(&x, &trained));
        assert!(tch::no_grad(|| takes(&x, &trained)));
    }
}
