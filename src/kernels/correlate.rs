//! The group-wise correlation volume of one source view on the CPU in one pass (eval, float32).
//!
//! [`crate::model::cost_volume`] builds a pair cost volume with three libtorch kernels: `grid_sampler` warps
//! the 32-channel source features to every depth hypothesis, the product with the reference
//! follows, then the sums over each group of 4 channels. The warped features are 4x the volume
//! and go through memory three times. Here one loop does all three per sampled point, on
//! channels-last maps (a pixel's 32 channels are contiguous, so each bilinear corner is four
//! vector loads), and writes the volume channels-last, the layout the regulariser reads.
//!
//! The arithmetic is libtorch's, operation for operation, so the volume is bit-identical to the
//! three-kernel path (tested): the location and weights of grid_sampler's vectorised CPU kernel
//! (`GridSamplerKernel.cpp`: `ComputeLocationBase<float, align_corners = false>::unnormalize`,
//! `(g + 1) * (size / 2) - 0.5` as one fused multiply-add; `ApplyGridSample<Bilinear, Zeros>`:
//! floor, the four weights, integer bounds per corner, out-of-bounds corners read as 0, the
//! interpolation `nw` · v_nw, then + `ne` · v_ne, + `sw` · v_sw, + `se` · v_se, each a fused
//! multiply-add, as libtorch's AVX2 build compiles it), one rounded product with the reference,
//! and the outer-axis sum over a group's channels in channel order. Which operations fuse was
//! measured against libtorch 2.13 (docs/performance.md); the test checks every bit.
use tch::{Device, Kind, Tensor};

/// Feature channels per pixel.
const CHANNELS: usize = 32;
/// Correlation groups (each the sum over `CHANNELS / GROUPS` channels).
pub const GROUPS: usize = 8;
const PER_GROUP: usize = CHANNELS / GROUPS;

/// Whether [`correlate`] takes these inputs: float32 CPU tensors without gradient, `reference`
/// and `src` dense channels-last `[B, 32, h, w]` and `[B, 32, hs, ws]`, `grid` contiguous
/// `[B, D*h, w, 2]`.
pub fn applies(reference: &Tensor, src: &Tensor, grid: &Tensor) -> bool {
    let plain =
        |t: &Tensor| t.device() == Device::Cpu && t.kind() == Kind::Float && !t.requires_grad();
    if !(plain(reference) && plain(src) && plain(grid)) {
        return false;
    }
    let (r, s, g) = (reference.size(), src.size(), grid.size());
    r.len() == 4
        && s.len() == 4
        && g.len() == 4
        && r[1] == CHANNELS as i64
        && s[1] == CHANNELS as i64
        && s[0] == r[0]
        && g[0] == r[0]
        && r[2] > 0
        && g[1] % r[2] == 0
        && g[2] == r[3]
        && g[3] == 2
        && grid.is_contiguous()
        && dense_channels_last(reference)
        && dense_channels_last(src)
}

/// `[N, C, H, W]` stored densely as `[N, H, W, C]` (strides of size-1 dimensions not checked:
/// libtorch leaves them free).
fn dense_channels_last(t: &Tensor) -> bool {
    let (size, stride) = (t.size(), t.stride());
    let mut expected = 1;
    for dim in [1, 3, 2, 0] {
        if size[dim] != 1 && stride[dim] != expected {
            return false;
        }
        expected *= size[dim];
    }
    true
}

/// The storage of a dense tensor of float32 as a slice, in memory order.
///
/// # Safety
/// `t` must be a float32 CPU tensor whose `numel` elements are dense from its data pointer (any
/// dimension order), and nothing may write to it while the slice lives.
unsafe fn as_slice(t: &Tensor) -> &[f32] {
    let n = t.numel();
    if n == 0 {
        return &[];
    }
    std::slice::from_raw_parts(t.data_ptr() as *const f32, n)
}

/// Per group g: Σ over the group's channels c of `reference[c]` × `src` bilinearly sampled at
/// `grid` (grid_sample's convention: zeros padding, align_corners = false).
///
/// `reference` `[B, 32, h, w]`, `src` `[B, 32, hs, ws]` (both dense channels-last), `grid`
/// `[B, D*h, w, 2]` (x, y in [-1, 1] over the source, per hypothesis and reference pixel). Returns
/// `[B, 8, D, h, w]` float32, channels-last, computed on `threads` threads. Panics unless
/// [`applies`].
pub fn correlate(reference: &Tensor, src: &Tensor, grid: &Tensor, threads: usize) -> Tensor {
    assert!(
        applies(reference, src, grid),
        "correlate: unsupported inputs"
    );
    let (r, s) = (reference.size(), src.size());
    let (b, h, w) = (r[0] as usize, r[2] as usize, r[3] as usize);
    let (hs, ws) = (s[2] as usize, s[3] as usize);
    let d = grid.size()[1] as usize / h;
    let stored = Tensor::empty(
        [b as i64, d as i64, h as i64, w as i64, GROUPS as i64],
        (Kind::Float, Device::Cpu),
    );
    let rows = b * d * h;
    if rows > 0 && w > 0 {
        // SAFETY: `applies` checked that the inputs are dense float32 CPU tensors; `stored` is
        // new and contiguous, and only this function writes it.
        let (refs, srcs, grids) = unsafe { (as_slice(reference), as_slice(src), as_slice(grid)) };
        let out: &mut [f32] = unsafe {
            std::slice::from_raw_parts_mut(stored.data_ptr() as *mut f32, stored.numel())
        };
        let sampler = Sampler::new(hs, ws);
        let run = |first_row: usize, out: &mut [f32]| {
            for (i, out_row) in out.chunks_exact_mut(w * GROUPS).enumerate() {
                let row = first_row + i; // (batch, hypothesis, y)
                let (batch, y) = (row / (d * h), row % h);
                let image = &srcs[batch * hs * ws * CHANNELS..][..hs * ws * CHANNELS];
                let ref_row = &refs[(batch * h + y) * w * CHANNELS..][..w * CHANNELS];
                let grid_row = &grids[row * w * 2..][..w * 2];
                sampler.row(image, ref_row, grid_row, out_row);
            }
        };
        let per_thread = rows.div_ceil(threads.clamp(1, rows));
        if per_thread >= rows {
            run(0, out);
        } else {
            std::thread::scope(|scope| {
                for (k, chunk) in out.chunks_mut(per_thread * w * GROUPS).enumerate() {
                    let run = &run;
                    scope.spawn(move || run(k * per_thread, chunk));
                }
            });
        }
    }
    stored.permute([0, 4, 1, 2, 3])
}

/// Bilinear sampling of one source map (`hs` x `ws` pixels).
struct Sampler {
    height: f32,
    width: f32,
    /// grid_sampler's `scaling_factor`: size / 2.
    scale_x: f32,
    scale_y: f32,
    ws: usize,
    avx2: bool,
}

/// An out-of-bounds corner: grid_sampler's masked gather reads zeros.
static ZEROS: [f32; CHANNELS] = [0.0; CHANNELS];

impl Sampler {
    fn new(hs: usize, ws: usize) -> Self {
        Sampler {
            height: hs as f32,
            width: ws as f32,
            scale_x: ws as f32 / 2.0,
            scale_y: hs as f32 / 2.0,
            ws,
            avx2: crate::runtime::cpu_has_avx2_fma(),
        }
    }

    /// One output row: `grid_row` `[w, 2]`, `ref_row` `[w, 32]`, `out_row` `[w, 8]`, `image`
    /// `[hs, ws, 32]`.
    fn row(&self, image: &[f32], ref_row: &[f32], grid_row: &[f32], out_row: &mut [f32]) {
        #[cfg(target_arch = "x86_64")]
        if self.avx2 {
            // SAFETY: `avx2` is true only where the CPU has AVX2 and FMA (`cpu_has_avx2_fma`).
            return unsafe { self.row_avx2(image, ref_row, grid_row, out_row) };
        }
        self.row_portable(image, ref_row, grid_row, out_row)
    }

    /// [`Sampler::row`] compiled for AVX2 and FMA: the same operations, so the same bits (the
    /// portable variant's `mul_add` is a correctly rounded library call instead of one
    /// instruction; Rust contracts nothing else).
    ///
    /// # Safety
    /// The CPU has AVX2 and FMA.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx2,fma")]
    unsafe fn row_avx2(&self, image: &[f32], ref_row: &[f32], grid_row: &[f32], out: &mut [f32]) {
        self.row_portable(image, ref_row, grid_row, out)
    }

    #[inline(always)]
    fn row_portable(&self, image: &[f32], ref_row: &[f32], grid_row: &[f32], out: &mut [f32]) {
        for ((g, r), o) in grid_row
            .chunks_exact(2)
            .zip(ref_row.chunks_exact(CHANNELS))
            .zip(out.chunks_exact_mut(GROUPS))
        {
            let r: &[f32; CHANNELS] = r.try_into().unwrap();
            let o: &mut [f32; GROUPS] = o.try_into().unwrap();
            self.point(image, g[0], g[1], r, o);
        }
    }

    /// One sampled point at grid (gx, gy) correlated with the reference pixel `r`.
    #[inline(always)]
    fn point(&self, image: &[f32], gx: f32, gy: f32, r: &[f32; CHANNELS], o: &mut [f32; GROUPS]) {
        let x = (gx + 1.0).mul_add(self.scale_x, -0.5);
        let y = (gy + 1.0).mul_add(self.scale_y, -0.5);
        let x_w = x.floor();
        let y_n = y.floor();
        let dist_w = x - x_w;
        let dist_e = 1.0 - dist_w;
        let dist_n = y - y_n;
        let dist_s = 1.0 - dist_n;
        let (nw, ne, sw, se) = (
            dist_s * dist_e,
            dist_s * dist_w,
            dist_n * dist_e,
            dist_n * dist_w,
        );
        // Bounds on the floats (false for NaN: grid_sampler's integer conversion gives
        // INT_MIN there, out of bounds too).
        let x_e = x_w + 1.0;
        let y_s = y_n + 1.0;
        let in_x = |v: f32| v > -1.0 && v < self.width;
        let in_y = |v: f32| v > -1.0 && v < self.height;
        let corner = |cx: f32, cy: f32, ok: bool| -> &[f32; CHANNELS] {
            if ok {
                let at = (cy as usize * self.ws + cx as usize) * CHANNELS;
                image[at..at + CHANNELS].try_into().unwrap()
            } else {
                &ZEROS
            }
        };
        let (w_ok, e_ok, n_ok, s_ok) = (in_x(x_w), in_x(x_e), in_y(y_n), in_y(y_s));
        let v_nw = corner(x_w, y_n, w_ok && n_ok);
        let v_ne = corner(x_e, y_n, e_ok && n_ok);
        let v_sw = corner(x_w, y_s, w_ok && s_ok);
        let v_se = corner(x_e, y_s, e_ok && s_ok);
        let mut product = [0.0f32; CHANNELS];
        for c in 0..CHANNELS {
            let warped =
                v_se[c].mul_add(se, v_sw[c].mul_add(sw, v_ne[c].mul_add(ne, v_nw[c] * nw)));
            product[c] = warped * r[c];
        }
        for (g, out) in o.iter_mut().enumerate() {
            let p = &product[g * PER_GROUP..(g + 1) * PER_GROUP];
            let mut sum = p[0];
            for &v in &p[1..] {
                sum += v;
            }
            *out = sum;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::layout::{channels_last, is_channels_last};
    use super::*;

    /// Whether libtorch dispatches to its AVX2 kernels here: it takes the best the CPU has.
    fn libtorch_runs_avx2_kernels() -> bool {
        #[cfg(target_arch = "x86_64")]
        {
            crate::runtime::cpu_has_avx2_fma() && !std::arch::is_x86_feature_detected!("avx512f")
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            false
        }
    }

    /// libtorch's three kernels: grid_sampler, the product, the group sums.
    fn three_kernels(reference: &Tensor, src: &Tensor, grid: &Tensor) -> Tensor {
        let r = reference.size();
        let (b, h, w) = (r[0], r[2], r[3]);
        let d = grid.size()[1] / h;
        let warped =
            src.grid_sampler(grid, 0, 0, false)
                .view([b, GROUPS as i64, PER_GROUP as i64, d, h, w]);
        let groups = reference
            .contiguous()
            .view([b, GROUPS as i64, PER_GROUP as i64, 1, h, w]);
        (warped * groups).sum_dim_intlist(2, false, Kind::Float)
    }

    /// Bit-identical to libtorch's kernels, on a batch of 2, a source map of another size than
    /// the reference, grid points inside, on the border, outside (up to ±1.1, as the homography
    /// grid is clamped) and NaN; on 1, 2 and 3 threads; in the AVX2 and the portable variant.
    /// (Bit for bit where libtorch runs its AVX2 kernels, whose fused multiply-adds were measured;
    /// elsewhere, its portable or AVX-512 build, the bound is float32 noise.)
    #[test]
    fn correlate_equals_grid_sampler_product_and_sums_bit_for_bit() {
        tch::manual_seed(5);
        let opts = (Kind::Float, Device::Cpu);
        let (b, h, w, d, hs, ws) = (2, 5, 7, 3, 6, 9);
        let reference = channels_last(&Tensor::randn([b, 32, h, w], opts));
        let src = channels_last(&Tensor::randn([b, 32, hs, ws], opts));
        let grid = Tensor::rand([b, d * h, w, 2], opts) * 2.4 - 1.2;
        // Exact corners and edges, and a NaN.
        for (batch, row, x, point) in [
            (0, 0, 0, [-1.0f32, -1.0]),
            (0, 0, 1, [1.0, 1.0]),
            (1, 2, 3, [f32::NAN, 0.5]),
            (1, 4, 6, [0.0, 0.0]),
        ] {
            grid.get(batch)
                .get(row)
                .get(x)
                .copy_(&Tensor::from_slice(&point));
        }
        let want = three_kernels(&reference, &src, &grid);
        assert!(applies(&reference, &src, &grid));
        for threads in 1..=3 {
            let got = correlate(&reference, &src, &grid, threads);
            assert_eq!(got.size(), [b, 8, d, h, w]);
            assert!(is_channels_last(&got));
            // NaN where libtorch has NaN, equal bits elsewhere.
            let close = if libtorch_runs_avx2_kernels() {
                got.eq_tensor(&want)
            } else {
                (&got - &want).abs().le(1e-5)
            };
            let same = close.logical_or(&got.isnan().logical_and(&want.isnan()));
            assert!(bool::try_from(same.all()).unwrap(), "{threads} threads");
            assert!(bool::try_from(want.isnan().any()).unwrap());
        }
        // The portable variant, row by row.
        let mut sampler = Sampler::new(hs as usize, ws as usize);
        sampler.avx2 = false;
        let got = correlate(&reference, &src, &grid, 1);
        let flat = |t: &Tensor| {
            Vec::<f32>::try_from(t.permute([0, 2, 3, 4, 1]).contiguous().flatten(0, -1)).unwrap()
        };
        let (refs, srcs, grids) = (
            flat(&reference.unsqueeze(2)),
            flat(&src.unsqueeze(2)),
            Vec::<f32>::try_from(grid.flatten(0, -1)).unwrap(),
        );
        let expected = flat(&got);
        let (w_, h_, hs_, ws_) = (w as usize, h as usize, hs as usize, ws as usize);
        for row in 0..(b * d * h) as usize {
            let (batch, y) = (row / (d as usize * h_), row % h_);
            let mut out = vec![0.0f32; w_ * GROUPS];
            sampler.row(
                &srcs[batch * hs_ * ws_ * 32..][..hs_ * ws_ * 32],
                &refs[(batch * h_ + y) * w_ * 32..][..w_ * 32],
                &grids[row * w_ * 2..][..w_ * 2],
                &mut out,
            );
            let e = &expected[row * w_ * GROUPS..][..w_ * GROUPS];
            for (a, b) in out.iter().zip(e) {
                assert!(
                    a.to_bits() == b.to_bits() || (a.is_nan() && b.is_nan()),
                    "row {row}"
                );
            }
        }
    }

    /// Inputs it does not take go to the three-kernel path: NCHW features, gradients, float64,
    /// another channel count.
    #[test]
    fn correlate_declines_what_it_does_not_compute() {
        let opts = (Kind::Float, Device::Cpu);
        let reference = channels_last(&Tensor::randn([1, 32, 4, 5], opts));
        let src = channels_last(&Tensor::randn([1, 32, 4, 5], opts));
        let grid = Tensor::zeros([1, 8, 5, 2], opts);
        assert!(applies(&reference, &src, &grid));
        assert!(!applies(&reference.contiguous(), &src, &grid));
        assert!(!applies(&reference, &src.set_requires_grad(true), &grid));
        assert!(!applies(&reference, &src.to_kind(Kind::Double), &grid));
        assert!(!applies(
            &reference,
            &src,
            &Tensor::zeros([1, 7, 5, 2], opts)
        ));
        let narrow = channels_last(&Tensor::randn([1, 16, 4, 5], opts));
        assert!(!applies(&narrow, &narrow, &grid));
    }
}
