//! Geometric consistency of a reference depth map against its source depth maps (the official
//! `fusion.py`), and the three depth updates built on it (median, average, check only).
//!
//! For every reference pixel with a depth, the 3D point is projected into each source, the source
//! depth is sampled there, and that source point is projected back into the reference. The source
//! agrees when the round trip lands within `pixel_threshold` pixels of the start and its depth in
//! the reference camera is within `depth_threshold` (relative) of the reference depth.
use std::borrow::Cow;

use ndarray::{Array2, ArrayView1, ArrayView2, ArrayViewMut1, Zip};
use rayon::prelude::*;

use crate::camera::Camera;
use crate::io::Map;
use crate::kernels;
use crate::linalg::{mat_mul, mat_vec, transpose, Mat3, Vec3};

/// What a geometric pass writes into the depth map of the reference (the official `fusion.py`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PassKind {
    /// The median of the reference depth and the consistent re-projected source depths.
    Median,
    /// Their mean.
    Average,
    /// The depth is kept as it is; only the mask is applied.
    Check,
}

/// Thresholds of the consistency test.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ConsistencyThresholds {
    /// Maximum re-projection distance in pixels of the depth map.
    pub pixel_threshold: f64,
    /// Maximum relative depth difference, `|d_ref - d_reproj| < t * max(d_ref, d_reproj)`.
    pub depth_threshold: f64,
    /// Minimum number of consistent source views.
    pub min_consistent: usize,
}

/// One source view as the consistency test sees it.
pub struct SourceView<'a> {
    /// The source camera at the resolution of `depth`.
    pub camera: &'a Camera,
    /// Depth map `[H, W]`; values <= 0 (or non-finite) mean "no depth".
    pub depth: ArrayView2<'a, f32>,
}

/// The outcome of one pass for one reference view.
pub struct PassOutput {
    /// The updated depth `[H, W]`; 0 where the pixel failed.
    pub depth: Map,
    /// Consistent source views per pixel (0 where the reference had no depth). The count stops
    /// early once the outcome is decided, so for [`PassKind::Check`] it is only "at least
    /// `min_consistent`", and a failing pixel may show fewer than it has. `[H, W]`.
    pub consistent: Array2<u8>,
}

/// A ref-to-source mapping: `h = depth * a * [x, y, 1] + b` gives the homogeneous source pixel.
#[derive(Clone, Copy)]
struct Transfer {
    a: Mat3,
    b: Vec3,
}

impl Transfer {
    /// `from` pixel and depth to `to` pixel and depth.
    fn new(from: &Camera, to: &Camera) -> Transfer {
        let k_from_inv = inverse_upper(&from.intrinsic);
        let r_from = from.rotation();
        let r_to = to.rotation();
        // R_rel = R_to R_from^T, t_rel = t_to - R_rel t_from.
        let r_rel = mat_mul(&r_to, &transpose(&r_from));
        let t_from = from.translation();
        let t_to = to.translation();
        let rt = mat_vec(&r_rel, t_from);
        let t_rel = [t_to[0] - rt[0], t_to[1] - rt[1], t_to[2] - rt[2]];
        Transfer {
            a: mat_mul(&to.intrinsic, &mat_mul(&r_rel, &k_from_inv)),
            b: mat_vec(&to.intrinsic, t_rel),
        }
    }

    /// [`Transfer::map`] of the pixels `(x[j], y)` at depths `d[j]` into `u`, `v`, `z`.
    #[inline(always)]
    fn map_row(&self, x: &[f64], y: f64, d: &[f64], u: &mut [f64], v: &mut [f64], z: &mut [f64]) {
        for ((((&x, &d), u), v), z) in x.iter().zip(d).zip(u).zip(v).zip(z) {
            (*u, *v, *z) = self.map(x, y, d);
        }
    }

    /// [`Transfer::map`] of the pixels `(u[j], v[j])` at depths `d[j]`, in place: `(u, v)`
    /// becomes the target pixel, `z` the target depth.
    #[inline(always)]
    fn map_in_place(&self, u: &mut [f64], v: &mut [f64], d: &[f64], z: &mut [f64]) {
        for (((u, v), &d), z) in u.iter_mut().zip(v.iter_mut()).zip(d).zip(z) {
            (*u, *v, *z) = self.map(*u, *v, d);
        }
    }

    /// `(u, v, z)` in the target view of the continuous pixel `(x, y)` at depth `d`.
    #[inline(always)]
    fn map(&self, x: f64, y: f64, d: f64) -> (f64, f64, f64) {
        let a = &self.a;
        let h0 = d * (a[0][0] * x + a[0][1] * y + a[0][2]) + self.b[0];
        let h1 = d * (a[1][0] * x + a[1][1] * y + a[1][2]) + self.b[1];
        let h2 = d * (a[2][0] * x + a[2][1] * y + a[2][2]) + self.b[2];
        (h0 / h2, h1 / h2, h2)
    }
}

/// `x.floor()` for |x| < 2^52 (here x >= -0.5, inside an image), without the libm call that
/// `f64::floor` is on x86-64 without SSE4.1 (6 % of the fusion's time): the truncation, one less
/// where it rounded up.
#[inline(always)]
fn floor(x: f64) -> f64 {
    let t = x as i64 as f64;
    if t > x {
        t - 1.0
    } else {
        t
    }
}

/// A source depth map as one row-major slice `[H * W]` (borrowed when the view already is one).
struct DepthGrid<'a> {
    data: Cow<'a, [f32]>,
    width: usize,
    height: usize,
}

impl<'a> DepthGrid<'a> {
    fn new(depth: &ArrayView2<'a, f32>) -> DepthGrid<'a> {
        let (height, width) = depth.dim();
        let data = match depth.to_slice() {
            Some(slice) => Cow::Borrowed(slice),
            None => Cow::Owned(depth.iter().copied().collect()),
        };
        DepthGrid {
            data,
            width,
            height,
        }
    }

    /// The source depth at continuous pixel `(u, v)`: bilinear when the four neighbours all
    /// have a depth, otherwise the nearest pixel's depth when it has one; NaN ("no sample")
    /// outside the image or without a depth.
    #[inline(always)]
    fn sample(&self, u: f64, v: f64) -> f64 {
        let (cols, rows) = (self.width, self.height);
        let (w, h) = (cols as f64, rows as f64);
        // NaN fails these comparisons too.
        if !(u >= 0.0 && u < w && v >= 0.0 && v < h) {
            return f64::NAN;
        }
        let data = &self.data;
        let x = u - 0.5;
        let y = v - 0.5;
        let x0 = floor(x);
        let y0 = floor(y);
        let fx = x - x0;
        let fy = y - y0;
        let last_x = cols as isize - 1;
        let last_y = rows as isize - 1;
        let xa = (x0 as isize).clamp(0, last_x) as usize;
        let xb = (x0 as isize + 1).clamp(0, last_x) as usize;
        let ya = (y0 as isize).clamp(0, last_y) as usize * cols;
        let yb = (y0 as isize + 1).clamp(0, last_y) as usize * cols;
        let d00 = data[ya + xa];
        let d01 = data[ya + xb];
        let d10 = data[yb + xa];
        let d11 = data[yb + xb];
        if d00 > 0.0 && d01 > 0.0 && d10 > 0.0 && d11 > 0.0 {
            let top = d00 as f64 * (1.0 - fx) + d01 as f64 * fx;
            let bottom = d10 as f64 * (1.0 - fx) + d11 as f64 * fx;
            return top * (1.0 - fy) + bottom * fy;
        }
        let d = data[v as usize * cols + u as usize];
        if d > 0.0 && d.is_finite() {
            d as f64
        } else {
            f64::NAN
        }
    }
}

/// Runs one geometric pass for a reference depth map `[H, W]` against its sources. Pixels with
/// depth <= 0 stay 0. Parallel over rows.
///
/// A row is tested source by source over all its undecided pixels at once: the two
/// projections of a batch are branch-free loops the compiler vectorises, where a pixel-by-pixel
/// loop was one long dependency chain (projection, division, sample, projection, division) broken
/// by data-dependent branches. Each pixel still sees its sources in the same order with the same
/// early stop and the same arithmetic, so the result is the same to the bit.
pub fn geometric_pass(
    camera: &Camera,
    depth: ArrayView2<f32>,
    sources: &[SourceView],
    thresholds: &ConsistencyThresholds,
    kind: PassKind,
) -> PassOutput {
    geometric_pass_with(camera, depth, sources, thresholds, kind, true)
}

/// [`geometric_pass`], with the AVX2 variant only where `avx2` asks for it and the CPU has it
/// (the tests run the portable variant too).
fn geometric_pass_with(
    camera: &Camera,
    depth: ArrayView2<f32>,
    sources: &[SourceView],
    thresholds: &ConsistencyThresholds,
    kind: PassKind,
    avx2: bool,
) -> PassOutput {
    let test = PassSetup {
        avx2: avx2
            && kernels::consistency::available()
            && sources.iter().all(|s| avx2_sampler_fits(&s.depth)),
        forward: sources
            .iter()
            .map(|s| Transfer::new(camera, s.camera))
            .collect(),
        backward: sources
            .iter()
            .map(|s| Transfer::new(s.camera, camera))
            .collect(),
        grids: sources.iter().map(|s| DepthGrid::new(&s.depth)).collect(),
        px2: thresholds.pixel_threshold * thresholds.pixel_threshold,
        rel: thresholds.depth_threshold,
        need: thresholds.min_consistent,
        kind,
    };
    let (height, width) = depth.dim();
    let mut out_depth = Map::filled(width, height, 0.0);
    let mut consistent = Array2::<u8>::zeros((height, width));
    Zip::indexed(depth.rows())
        .and(out_depth.view_mut().rows_mut())
        .and(consistent.rows_mut())
        .into_par_iter()
        .for_each_init(
            || RowTest::new(sources.len()),
            |scratch, (row, depth_row, out_row, count_row)| {
                scratch.run(&test, row, depth_row, (out_row, count_row));
            },
        );
    PassOutput {
        depth: out_depth,
        consistent,
    }
}

/// Whether the AVX2 sampler can sample `depth` ([`kernels::consistency::grid_fits`]).
fn avx2_sampler_fits(depth: &ArrayView2<f32>) -> bool {
    let (rows, cols) = depth.dim();
    kernels::consistency::grid_fits(rows, cols)
}

/// The transfers and thresholds of one pass.
struct PassSetup<'a> {
    /// Run the AVX2 variant of [`RowTest::run`] ([`kernels::consistency`]): only true where the
    /// CPU has AVX2 and every source's depth map fits the AVX2 sampler.
    avx2: bool,
    forward: Vec<Transfer>,
    backward: Vec<Transfer>,
    /// One per source, in source order.
    grids: Vec<DepthGrid<'a>>,
    px2: f64,
    rel: f64,
    need: usize,
    kind: PassKind,
}

impl PassSetup<'_> {
    /// Whether a pixel with `n` agreeing sources still needs source `s`: a check needs no more
    /// than enough agreeing sources, and no pass can reach the minimum with too few left.
    #[inline(always)]
    fn undecided(&self, n: usize, s: usize) -> bool {
        !((self.kind == PassKind::Check && n >= self.need)
            || n + (self.grids.len() - s) < self.need)
    }

    /// The new depth of a pixel at reference depth `d` whose agreeing sources re-projected to
    /// `values` (in source order), or `None` when too few agree.
    #[inline(always)]
    fn update(&self, d: f64, values: &mut [f64]) -> Option<f32> {
        let n = values.len() - 1;
        if n < self.need {
            return None;
        }
        Some(match self.kind {
            PassKind::Check => d as f32,
            PassKind::Average => ((values[..n].iter().sum::<f64>() + d) / (n + 1) as f64) as f32,
            PassKind::Median => {
                values[n] = d;
                // The official pick: index floor(m/2) of the m values sorted descending, i.e.
                // the lower middle for an even count.
                let k = values.len() / 2;
                let (_, kth, _) = values.select_nth_unstable_by(k, |a, b| b.total_cmp(a));
                *kth as f32
            }
        })
    }
}

/// A row's outputs: the new depths and the consistent-source counts.
type Out<'a> = (ArrayViewMut1<'a, f32>, ArrayViewMut1<'a, u8>);

/// Scratch space of one row: its pixels with a depth, their agreeing re-projected depths, and
/// the batch of the source under test.
struct RowTest {
    /// Column of each pixel with a depth.
    cols: Vec<u32>,
    /// Its reference depth.
    depth: Vec<f64>,
    /// Agreeing sources so far.
    counts: Vec<u32>,
    /// `stride` slots per pixel: the agreeing re-projected depths, then room for the reference
    /// depth (the median's last value).
    values: Vec<f64>,
    stride: usize,
    /// The batch: pixel index, then its pixel centre and depth, the source pixel and depth, the
    /// sampled source depth and its point back in the reference.
    batch: Vec<u32>,
    x: Vec<f64>,
    d: Vec<f64>,
    u: Vec<f64>,
    v: Vec<f64>,
    z: Vec<f64>,
    sampled: Vec<f64>,
    /// Whether the source under test agrees, per batch entry.
    agree: Vec<bool>,
}

impl RowTest {
    fn new(sources: usize) -> RowTest {
        RowTest {
            cols: Vec::new(),
            depth: Vec::new(),
            counts: Vec::new(),
            values: Vec::new(),
            stride: sources + 1,
            batch: Vec::new(),
            x: Vec::new(),
            d: Vec::new(),
            u: Vec::new(),
            v: Vec::new(),
            z: Vec::new(),
            sampled: Vec::new(),
            agree: Vec::new(),
        }
    }

    /// The values slot of pixel `k`: its agreeing depths and one free slot.
    fn values_of(&mut self, k: usize) -> &mut [f64] {
        let n = self.counts[k] as usize;
        &mut self.values[k * self.stride..k * self.stride + n + 1]
    }

    /// Tests every pixel with a depth of row `row` against the sources, in source order, and
    /// writes the row's new depths and consistent-source counts.
    ///
    /// On x86-64 CPUs with AVX2 the loops run as AVX2 code (four lanes of f64 instead of SSE2's
    /// two); the operations and their order are the same, so the result is the same to the bit
    /// (Rust never fuses a multiply and an add on its own).
    fn run(&mut self, setup: &PassSetup, row: usize, depth_row: ArrayView1<f32>, out: Out) {
        if setup.avx2 {
            kernels::consistency::with_avx2(
                #[inline(always)]
                || self.run_portable(setup, row, depth_row, out),
            )
        } else {
            self.run_portable(setup, row, depth_row, out);
        }
    }

    /// The body of [`RowTest::run`], inlined into each instruction-set variant.
    #[inline(always)]
    fn run_portable(
        &mut self,
        setup: &PassSetup,
        row: usize,
        depth_row: ArrayView1<f32>,
        out: Out,
    ) {
        self.test(setup, row, depth_row);
        let (mut out_row, mut count_row) = out;
        for k in 0..self.cols.len() {
            let col = self.cols[k] as usize;
            let n = self.counts[k] as usize;
            count_row[col] = n.min(u8::MAX as usize) as u8;
            if let Some(depth) = setup.update(self.depth[k], self.values_of(k)) {
                out_row[col] = depth;
            }
        }
    }

    /// The consistency test of [`RowTest::run`]: fills `cols`, `depth`, `counts` and `values`.
    #[inline(always)]
    fn test(&mut self, setup: &PassSetup, row: usize, depth_row: ArrayView1<f32>) {
        self.cols.clear();
        self.depth.clear();
        for (col, &d) in depth_row.iter().enumerate() {
            if d > 0.0 && d.is_finite() {
                self.cols.push(col as u32);
                self.depth.push(d as f64);
            }
        }
        let pixels = self.cols.len();
        let y = row as f64 + 0.5;
        self.counts.clear();
        self.counts.resize(pixels, 0);
        self.values.resize(pixels * self.stride, 0.0);
        // The batch starts as every pixel and, after each source, keeps the pixels still
        // undecided for the next one (in column order, as a rebuild would list them).
        self.batch.clear();
        self.x.clear();
        self.d.clear();
        if setup.undecided(0, 0) {
            self.batch.extend(0..pixels as u32);
            self.x.extend(self.cols.iter().map(|&c| c as f64 + 0.5));
            self.d.extend_from_slice(&self.depth);
        }
        for s in 0..setup.grids.len() {
            let n = self.batch.len();
            if n == 0 {
                break;
            }
            if !(setup.avx2 && self.test_source_avx2(setup, s, y)) {
                self.test_source_portable(setup, s, y);
            }
            // Local slices and count: through `self`, every store reloaded the vectors'
            // pointers and lengths, and each count went through memory twice.
            let (batch, x, d) = (&mut self.batch[..], &mut self.x[..], &mut self.d[..]);
            let (counts, values, stride) =
                (&mut self.counts[..], &mut self.values[..], self.stride);
            let mut kept = 0;
            for (j, (&z, &agree)) in self.z[..n].iter().zip(&self.agree[..n]).enumerate() {
                let k = batch[j] as usize;
                let mut count = counts[k] as usize;
                if agree {
                    values[k * stride + count] = z;
                    count += 1;
                    counts[k] = count as u32;
                }
                if setup.undecided(count, s + 1) {
                    batch[kept] = k as u32;
                    x[kept] = x[j];
                    d[kept] = d[j];
                    kept += 1;
                }
            }
            self.batch.truncate(kept);
            self.x.truncate(kept);
            self.d.truncate(kept);
        }
    }

    /// [`RowTest::test_source_portable`] by [`kernels::consistency::test_source`], four lanes
    /// per step: the batch is padded with pixels whose results are dropped (the compaction
    /// truncates the padding away). Returns false where the kernel does not apply.
    #[inline(always)]
    fn test_source_avx2(&mut self, setup: &PassSetup, s: usize, y: f64) -> bool {
        let lanes = self.batch.len().next_multiple_of(4);
        self.x.resize(lanes, 0.5);
        self.d.resize(lanes, 1.0);
        for buffer in [&mut self.u, &mut self.v, &mut self.sampled, &mut self.z] {
            buffer.resize(lanes, 0.0);
        }
        self.agree.resize(lanes, false);
        let grid = &setup.grids[s];
        let (forward, backward) = (&setup.forward[s], &setup.backward[s]);
        let test = kernels::consistency::SourceTest {
            forward: (&forward.a, &forward.b),
            backward: (&backward.a, &backward.b),
            depth: &grid.data,
            width: grid.width,
            height: grid.height,
            px2: setup.px2,
            rel: setup.rel,
        };
        kernels::consistency::test_source(
            &test,
            (&self.x, y, &self.d),
            &mut self.u,
            &mut self.v,
            &mut self.sampled,
            &mut self.z,
            &mut self.agree,
        )
    }

    /// The test of the batch against source `s` (the reference pixels `(x[j], y)` at depths
    /// `d[j]`): `z[j]` becomes the re-projected depth of the source's sample, `agree[j]` whether
    /// the source agrees (round trip within the pixel threshold, depth within the relative one).
    #[inline(always)]
    fn test_source_portable(&mut self, setup: &PassSetup, s: usize, y: f64) {
        let n = self.batch.len();
        for buffer in [&mut self.u, &mut self.v, &mut self.sampled, &mut self.z] {
            buffer.resize(n, 0.0);
        }
        self.agree.resize(n, false);
        let grid = &setup.grids[s];
        let (u, v, z) = (&mut self.u, &mut self.v, &mut self.z);
        setup.forward[s].map_row(&self.x, y, &self.d, u, v, z);
        // "No sample" is NaN, which fails every comparison below.
        for (((sampled, &u), &v), &z) in self
            .sampled
            .iter_mut()
            .zip(&self.u)
            .zip(&self.v)
            .zip(&self.z)
        {
            *sampled = if z > 0.0 { grid.sample(u, v) } else { f64::NAN };
        }
        // The back-projection overwrites the batch's source pixel with the reference one.
        let (u, v, z) = (&mut self.u, &mut self.v, &mut self.z);
        setup.backward[s].map_in_place(u, v, &self.sampled, z);
        for j in 0..n {
            let (xr, yr, zr) = (self.u[j], self.v[j], self.z[j]);
            let (x, d) = (self.x[j], self.d[j]);
            let dx = xr - x;
            let dy = yr - y;
            self.agree[j] =
                zr > 0.0 && dx * dx + dy * dy < setup.px2 && (d - zr).abs() < setup.rel * d.max(zr);
        }
    }
}

fn inverse_upper(k: &Mat3) -> Mat3 {
    // K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]].
    let (fx, s, cx, fy, cy) = (k[0][0], k[0][1], k[0][2], k[1][1], k[1][2]);
    [
        [1.0 / fx, -s / (fx * fy), (s * cy - cx * fy) / (fx * fy)],
        [0.0, 1.0 / fy, -cy / fy],
        [0.0, 0.0, 1.0],
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    fn cam(tx: f64) -> Camera {
        let k = [[100.0, 0.0, 32.0], [0.0, 100.0, 24.0], [0.0, 0.0, 1.0]];
        let r = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        Camera::from_rt(r, [tx, 0.0, 0.0], k)
    }

    /// The inline floor is `f64::floor` on both sides of zero, on and between integers.
    #[test]
    fn floor_equals_the_libm_floor() {
        for x in [
            -0.5,
            -0.25,
            -0.0,
            0.0,
            0.3,
            1.0,
            1.999_999_9,
            2.0,
            799.5,
            1e9 + 0.5,
        ] {
            assert_eq!(floor(x), x.floor(), "{x}");
            assert_eq!(floor(-x), (-x).floor(), "{}", -x);
        }
        let mut x = -3.0;
        while x < 3.0 {
            assert_eq!(floor(x), x.floor(), "{x}");
            x += 0.0625;
        }
    }

    /// The transfer agrees with unproject + project of the camera type.
    #[test]
    fn transfer_matches_camera_projection() {
        let a = cam(0.0);
        let mut b = cam(0.3);
        b.extrinsic[1][3] = -0.1;
        let t = Transfer::new(&a, &b);
        let (u, v, z) = t.map(10.5, 7.5, 4.0);
        let (u2, v2, z2) = b.project(a.unproject(10.5, 7.5, 4.0));
        assert!((u - u2).abs() < 1e-9 && (v - v2).abs() < 1e-9 && (z - z2).abs() < 1e-9);
    }

    /// The pixel-by-pixel form of the pass (the official loop order: pixel, then sources).
    fn pass_pixel_by_pixel(
        camera: &Camera,
        depth: &Map,
        sources: &[SourceView],
        th: &ConsistencyThresholds,
        kind: PassKind,
    ) -> (Map, Array2<u8>) {
        let grids: Vec<DepthGrid> = sources.iter().map(|s| DepthGrid::new(&s.depth)).collect();
        let (height, width) = depth.dim();
        let mut out = Map::filled(width, height, 0.0);
        let mut counts = Array2::<u8>::zeros((height, width));
        for ((row, col), &d) in depth.view().indexed_iter() {
            if !(d > 0.0 && d.is_finite()) {
                continue;
            }
            let (x, y, d) = (col as f64 + 0.5, row as f64 + 0.5, d as f64);
            let mut values = Vec::new();
            for (s, src) in sources.iter().enumerate() {
                let n = values.len();
                if (kind == PassKind::Check && n >= th.min_consistent)
                    || n + (sources.len() - s) < th.min_consistent
                {
                    break;
                }
                let (u, v, z) = Transfer::new(camera, src.camera).map(x, y, d);
                let ds = if z > 0.0 {
                    grids[s].sample(u, v)
                } else {
                    f64::NAN
                };
                let (xr, yr, zr) = Transfer::new(src.camera, camera).map(u, v, ds);
                let (dx, dy) = (xr - x, yr - y);
                let px2 = th.pixel_threshold * th.pixel_threshold;
                if zr > 0.0
                    && dx * dx + dy * dy < px2
                    && (d - zr).abs() < th.depth_threshold * d.max(zr)
                {
                    values.push(zr);
                }
            }
            counts[[row, col]] = values.len() as u8;
            if values.len() < th.min_consistent {
                continue;
            }
            let n = values.len() as f64;
            out[[row, col]] = match kind {
                PassKind::Check => d as f32,
                PassKind::Average => ((values.iter().sum::<f64>() + d) / (n + 1.0)) as f32,
                PassKind::Median => {
                    values.push(d);
                    values.sort_by(|a, b| b.total_cmp(a));
                    values[values.len() / 2] as f32
                }
            };
        }
        (out, counts)
    }

    /// The batched pass equals the pixel-by-pixel one to the bit, for every kind and in both
    /// variants (AVX2, portable), on noisy depths with holes, infinite, NaN and negative depths
    /// (so that sources agree, disagree, sample the nearest pixel or fall outside), with one
    /// source smaller than the reference.
    #[test]
    fn batched_pass_equals_pixel_by_pixel() {
        let (w, h) = (40, 30);
        let cams = [cam(0.0), cam(0.15), cam(-0.1), cam(0.3), cam(0.05)];
        let noisy = |seed: u32, (w, h): (usize, usize)| {
            let mut m = Map::filled(w, h, 0.0);
            for ((y, x), d) in m.view_mut().indexed_iter_mut() {
                let k = (x as u32 * 7919 + y as u32 * 104_729 + seed * 15_485_863) % 1000;
                // 4 % holes, 1 % special values, otherwise a fronto-parallel plane with +-0.4 %
                // noise.
                *d = match k {
                    0..40 => 0.0,
                    40..43 => f32::INFINITY,
                    43..46 => f32::NAN,
                    46..50 => -5.0,
                    _ => 5.0 * (1.0 + (k as f32 - 500.0) * 8e-6),
                };
            }
            m
        };
        let sizes = [(w, h), (w, h), (w, h), (w, h), (w - 7, h - 5)];
        let maps: Vec<Map> = (0..5).map(|i| noisy(i as u32, sizes[i])).collect();
        let sources: Vec<SourceView> = (1..5)
            .map(|i| SourceView {
                camera: &cams[i],
                depth: maps[i].view(),
            })
            .collect();
        let th = ConsistencyThresholds {
            pixel_threshold: 1.0,
            depth_threshold: 0.004,
            min_consistent: 3,
        };
        // The AVX2 variant (where the CPU has it) and the portable one.
        for (kind, avx2) in [PassKind::Median, PassKind::Average, PassKind::Check]
            .into_iter()
            .flat_map(|k| [(k, true), (k, false)])
        {
            let out = geometric_pass_with(&cams[0], maps[0].view(), &sources, &th, kind, avx2);
            let (depth, counts) = pass_pixel_by_pixel(&cams[0], &maps[0], &sources, &th, kind);
            let kept = depth.iter().filter(|&&d| d > 0.0).count();
            assert!(kept > 100 && kept < w * h * 9 / 10, "{kind:?}: {kept} kept");
            assert_eq!(out.consistent, counts, "{kind:?}, avx2 {avx2}");
            let same = out
                .depth
                .iter()
                .zip(depth.iter())
                .all(|(a, b)| a.to_bits() == b.to_bits());
            assert!(same, "{kind:?}, avx2 {avx2}");
        }
    }

    /// The AVX2 sampler's limits: neighbours loaded in pairs need two columns, i32 lanes index
    /// fewer than 2^31 pixels.
    #[test]
    fn avx2_sampler_limits() {
        assert!(avx2_sampler_fits(&Map::filled(2, 3, 1.0).view()));
        assert!(!avx2_sampler_fits(&Map::filled(1, 3, 1.0).view()));
        let one = ndarray::arr0(1.0f32);
        let huge = one.broadcast((1 << 15, 1 << 16)).unwrap();
        assert!(!avx2_sampler_fits(&huge.into_dimensionality().unwrap()));
        let large = one.broadcast(((1 << 15) - 1, 1 << 16)).unwrap();
        assert!(avx2_sampler_fits(&large.into_dimensionality().unwrap()));
    }

    /// Fronto-parallel plane seen by three translated cameras: every pixel whose projection stays
    /// inside both sources is consistent with both; a depth off by 5 % with none.
    #[test]
    fn plane_is_consistent() {
        let (w, h) = (64, 48);
        let cams = [cam(0.0), cam(0.2), cam(-0.2)];
        let plane = Map::filled(w, h, 5.0);
        let sources: Vec<SourceView> = cams[1..]
            .iter()
            .map(|c| SourceView {
                camera: c,
                depth: plane.view(),
            })
            .collect();
        let th = ConsistencyThresholds {
            pixel_threshold: 1.0,
            depth_threshold: 0.01,
            min_consistent: 2,
        };
        let out = geometric_pass(&cams[0], plane.view(), &sources, &th, PassKind::Median);
        // Disparity 100 * 0.2 / 5 = 4 px: columns 4..60 see both sources.
        for x in 5..59 {
            assert_eq!(out.consistent[[10, x]], 2, "column {x}");
            assert!((out.depth[[10, x]] - 5.0).abs() < 1e-5);
        }
        let off = Map::filled(w, h, 5.25);
        let out = geometric_pass(&cams[0], off.view(), &sources, &th, PassKind::Check);
        assert!(out.consistent.iter().all(|&n| n == 0));
        assert!(out.depth.iter().all(|&d| d == 0.0));
    }
}
