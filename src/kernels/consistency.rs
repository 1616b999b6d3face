//! The AVX2 loops of the point-cloud fusion's geometric consistency test
//! ([`crate::fusion::consistency`]).
//!
//! The per-source test of a batch of reference pixels, four pixels per step with the sampler's
//! loads as gathers, so that a pixel's projection, sample, back-projection and comparison stay in
//! registers. Every operation is the scalar one, in the same order, on f64 lanes (no FMA;
//! `vroundpd` is the exact floor; f32 depths convert exactly), so the result is the same to the
//! bit (tested in the fusion: `batched_pass_equals_pixel_by_pixel`, against the pixel-by-pixel
//! test with the plain sampler).
use crate::linalg::{Mat3, Vec3};

/// One source of a reference view's test, as the AVX2 loop reads it.
pub struct SourceTest<'a> {
    /// Reference pixel and depth to source pixel: `h = d * (a [x, y, 1]) + b`, `(a, b)`.
    pub forward: (&'a Mat3, &'a Vec3),
    /// Source pixel and depth back to the reference, the same form.
    pub backward: (&'a Mat3, &'a Vec3),
    /// The source depth map, row-major `[height * width]`.
    pub depth: &'a [f32],
    /// Its columns.
    pub width: usize,
    /// Its rows.
    pub height: usize,
    /// The squared pixel threshold of the round trip.
    pub px2: f64,
    /// The relative depth threshold.
    pub rel: f64,
}

/// Whether the AVX2 sampler can sample a `height x width` depth map: it indexes with i32 lanes
/// and loads the left and right neighbours as one pair.
pub fn grid_fits(height: usize, width: usize) -> bool {
    height
        .checked_mul(width)
        .is_some_and(|n| n <= i32::MAX as usize)
        && width >= 2
}

/// Whether [`test_source`] runs its AVX2 loop on this CPU (x86-64 with AVX2 and FMA).
pub fn available() -> bool {
    crate::runtime::cpu_has_avx2_fma()
}

/// The test of `t`'s source for the reference pixels `(x[j], y)` at depths `d[j]`: `z[j]` becomes
/// the re-projected depth of the source's sample, `agree[j]` whether the source agrees (round
/// trip within the pixel threshold, depth within the relative one); `u`, `v` and `sampled` are
/// scratch. All slices have one length, a multiple of 4. Returns false, touching nothing, where
/// the AVX2 loop does not apply ([`available`], [`grid_fits`]): the caller then runs the scalar
/// test.
#[allow(clippy::too_many_arguments)]
pub fn test_source(
    t: &SourceTest,
    (x, y, d): (&[f64], f64, &[f64]),
    u: &mut [f64],
    v: &mut [f64],
    sampled: &mut [f64],
    z: &mut [f64],
    agree: &mut [bool],
) -> bool {
    #[cfg(target_arch = "x86_64")]
    if available() && grid_fits(t.height, t.width) && t.depth.len() == t.width * t.height {
        // SAFETY: the CPU has AVX2 and the grid has fewer than 2^31 pixels, at least 2 columns
        // and as many values as pixels (checked above).
        unsafe { avx2::test_source(t, (x, y, d), u, v, sampled, z, agree) };
        return true;
    }
    let _ = (t, x, y, d, u, v, sampled, z, agree);
    false
}

/// `f()`, compiled with AVX2 enabled where the CPU has it: the loops of its inlined body then run
/// four f64 lanes wide instead of SSE2's two, with the same operations in the same order (Rust
/// never fuses a multiply and an add on its own), so the result is the same to the bit.
#[inline(always)]
pub fn with_avx2<R>(f: impl FnOnce() -> R) -> R {
    #[cfg(target_arch = "x86_64")]
    if available() {
        // SAFETY: the CPU has AVX2 (checked above).
        return unsafe { call_with_avx2(f) };
    }
    f()
}

/// # Safety
/// The CPU has AVX2.
#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn call_with_avx2<R>(f: impl FnOnce() -> R) -> R {
    f()
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use std::arch::x86_64::*;

    use super::SourceTest;
    use crate::linalg::{Mat3, Vec3};

    /// A transfer `(a, b)` broadcast to four lanes.
    struct Lanes {
        a: [[__m256d; 3]; 3],
        b: [__m256d; 3],
    }

    impl Lanes {
        /// # Safety
        /// The CPU has AVX2.
        #[target_feature(enable = "avx2")]
        unsafe fn new((a, b): (&Mat3, &Vec3)) -> Lanes {
            Lanes {
                a: a.map(|row| row.map(|v| _mm256_set1_pd(v))),
                b: b.map(|v| _mm256_set1_pd(v)),
            }
        }

        /// `(x, y)` at depth `d` to `(u, v, z)`: `h = d * (a [x, y, 1]) + b`, then `(h0 / h2,
        /// h1 / h2, h2)`, the scalar transfer's operations in its order.
        ///
        /// # Safety
        /// The CPU has AVX2.
        #[inline]
        #[target_feature(enable = "avx2")]
        unsafe fn map(&self, x: __m256d, y: __m256d, d: __m256d) -> [__m256d; 3] {
            let h = |i: usize| {
                let a = &self.a[i];
                let r = _mm256_add_pd(
                    _mm256_add_pd(_mm256_mul_pd(a[0], x), _mm256_mul_pd(a[1], y)),
                    a[2],
                );
                _mm256_add_pd(_mm256_mul_pd(d, r), self.b[i])
            };
            let (h0, h1, h2) = (h(0), h(1), h(2));
            [_mm256_div_pd(h0, h2), _mm256_div_pd(h1, h2), h2]
        }
    }

    /// A source depth map as lanes: sizes, the last column and row, and the data.
    struct Grid<'a> {
        data: &'a [f32],
        w: __m256d,
        h: __m256d,
        cols: __m128i,
        last_x: __m128i,
        /// `last_x - 1`, the last column where a pair of neighbours starts.
        last_pair_x: __m128i,
        last_y: __m128i,
    }

    impl<'a> Grid<'a> {
        /// # Safety
        /// The CPU has AVX2; `data` holds `width * height` values, fewer than 2^31, and
        /// `width >= 2`.
        #[target_feature(enable = "avx2")]
        unsafe fn new(data: &'a [f32], width: usize, height: usize) -> Grid<'a> {
            Grid {
                data,
                w: _mm256_set1_pd(width as f64),
                h: _mm256_set1_pd(height as f64),
                cols: _mm_set1_epi32(width as i32),
                last_x: _mm_set1_epi32(width as i32 - 1),
                last_pair_x: _mm_set1_epi32(width as i32 - 2),
                last_y: _mm_set1_epi32(height as i32 - 1),
            }
        }

        /// The depths at flat indices `idx` (all inside the grid), as f64.
        ///
        /// # Safety
        /// The CPU has AVX2 and every index is inside the grid.
        #[inline]
        #[target_feature(enable = "avx2")]
        unsafe fn gather(&self, idx: __m128i) -> __m256d {
            _mm256_cvtps_pd(_mm_i32gather_ps::<4>(self.data.as_ptr(), idx))
        }

        /// The depths at flat indices `idx` and `idx + 1` (all inside the grid), as f64: four
        /// scalar 8-byte loads, which were faster here than four-lane gathers of pairs or values.
        ///
        /// # Safety
        /// The CPU has AVX2 and every index and its successor are inside the grid.
        #[inline]
        #[target_feature(enable = "avx2")]
        unsafe fn load_pairs(&self, idx: __m128i) -> (__m256d, __m256d) {
            let mut at = [0i32; 4];
            _mm_storeu_si128(at.as_mut_ptr().cast(), idx);
            let p = self.data.as_ptr();
            let pair = |i: i32| p.add(i as usize).cast::<i64>().read_unaligned();
            let pairs = _mm256_castsi256_pd(_mm256_setr_epi64x(
                pair(at[0]),
                pair(at[1]),
                pair(at[2]),
                pair(at[3]),
            ));
            // [a0 b0 a1 b1 a2 b2 a3 b3] -> [a0 a1 a2 a3 | b0 b1 b2 b3].
            let split = _mm256_permutevar8x32_ps(
                _mm256_castpd_ps(pairs),
                _mm256_setr_epi32(0, 2, 4, 6, 1, 3, 5, 7),
            );
            (
                _mm256_cvtps_pd(_mm256_castps256_ps128(split)),
                _mm256_cvtps_pd(_mm256_extractf128_ps::<1>(split)),
            )
        }

        /// `clamp(i, 0, last)`.
        ///
        /// # Safety
        /// The CPU has AVX2.
        #[inline]
        #[target_feature(enable = "avx2")]
        unsafe fn clamp(i: __m128i, last: __m128i) -> __m128i {
            _mm_min_epi32(_mm_max_epi32(i, _mm_setzero_si128()), last)
        }

        /// The fusion's scalar sample (bilinear where the four neighbours have a depth, else the
        /// nearest pixel's) at `(u, v)` where `z > 0`, NaN elsewhere. Every index is clamped into
        /// the grid before its load, also in the lanes whose result is NaN.
        ///
        /// # Safety
        /// The CPU has AVX2 (the grid's limits were checked by [`Grid::new`]'s caller).
        #[inline]
        #[target_feature(enable = "avx2")]
        unsafe fn sample(&self, u: __m256d, v: __m256d, z: __m256d) -> __m256d {
            let zero = _mm256_setzero_pd();
            let half = _mm256_set1_pd(0.5);
            let one = _mm256_set1_pd(1.0);
            let nan = _mm256_set1_pd(f64::NAN);
            let inside = _mm256_and_pd(
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_GE_OQ>(u, zero),
                    _mm256_cmp_pd::<_CMP_LT_OQ>(u, self.w),
                ),
                _mm256_and_pd(
                    _mm256_cmp_pd::<_CMP_GE_OQ>(v, zero),
                    _mm256_cmp_pd::<_CMP_LT_OQ>(v, self.h),
                ),
            );
            let inside = _mm256_and_pd(inside, _mm256_cmp_pd::<_CMP_GT_OQ>(z, zero));
            let x = _mm256_sub_pd(u, half);
            let y = _mm256_sub_pd(v, half);
            let x0 = _mm256_floor_pd(x);
            let y0 = _mm256_floor_pd(y);
            let fx = _mm256_sub_pd(x, x0);
            let fy = _mm256_sub_pd(y, y0);
            // Out of range (or NaN) converts to i32::MIN, which the clamp brings inside.
            let x0 = _mm256_cvttpd_epi32(x0);
            let y0 = _mm256_cvttpd_epi32(y0);
            // The left and right neighbours as one pair from column `x0` clamped to
            // `[0, last_x - 1]` (so the pair stays inside the row): left of the image both are
            // the pair's first value (column 0), right of it both its second (column last_x).
            let pair_x = Self::clamp(x0, self.last_pair_x);
            let left_out = _mm256_cvtepi32_pd(_mm_cmpgt_epi32(_mm_setzero_si128(), x0));
            let right_out = _mm256_cvtepi32_pd(_mm_cmpgt_epi32(x0, self.last_pair_x));
            let one_i = _mm_set1_epi32(1);
            let ya = _mm_mullo_epi32(Self::clamp(y0, self.last_y), self.cols);
            let yb = _mm_mullo_epi32(
                Self::clamp(_mm_add_epi32(y0, one_i), self.last_y),
                self.cols,
            );
            let (a0, a1) = self.load_pairs(_mm_add_epi32(ya, pair_x));
            let (b0, b1) = self.load_pairs(_mm_add_epi32(yb, pair_x));
            let d00 = _mm256_blendv_pd(a0, a1, right_out);
            let d01 = _mm256_blendv_pd(a1, a0, left_out);
            let d10 = _mm256_blendv_pd(b0, b1, right_out);
            let d11 = _mm256_blendv_pd(b1, b0, left_out);
            let positive = |d| _mm256_cmp_pd::<_CMP_GT_OQ>(d, zero);
            let all_four = _mm256_and_pd(
                _mm256_and_pd(positive(d00), positive(d01)),
                _mm256_and_pd(positive(d10), positive(d11)),
            );
            let gx = _mm256_sub_pd(one, fx);
            let top = _mm256_add_pd(_mm256_mul_pd(d00, gx), _mm256_mul_pd(d01, fx));
            let bottom = _mm256_add_pd(_mm256_mul_pd(d10, gx), _mm256_mul_pd(d11, fx));
            let gy = _mm256_sub_pd(one, fy);
            let bilinear = _mm256_add_pd(_mm256_mul_pd(top, gy), _mm256_mul_pd(bottom, fy));
            let sampled = if _mm256_movemask_pd(_mm256_andnot_pd(all_four, inside)) == 0 {
                bilinear
            } else {
                // The nearest pixel, where a neighbour has no depth.
                let col = Self::clamp(_mm256_cvttpd_epi32(u), self.last_x);
                let row = Self::clamp(_mm256_cvttpd_epi32(v), self.last_y);
                let dn = self.gather(_mm_add_epi32(_mm_mullo_epi32(row, self.cols), col));
                let finite = _mm256_cmp_pd::<_CMP_LT_OQ>(dn, _mm256_set1_pd(f64::INFINITY));
                let usable = _mm256_and_pd(positive(dn), finite);
                let nearest = _mm256_blendv_pd(nan, dn, usable);
                _mm256_blendv_pd(nearest, bilinear, all_four)
            };
            _mm256_blendv_pd(nan, sampled, inside)
        }
    }

    /// The test of `t`'s source for the batch `(x, d)` of row centre `y`, into `z` and `agree`,
    /// using `u`, `v` and `sampled` as scratch. All slices have the same length, a multiple of 4
    /// (the padding's results are dropped by the caller).
    ///
    /// Two loops, the projection and sample, then the back-projection and comparison: one loop
    /// was one long dependency chain per step (division, floor, index, load, division) with
    /// too few steps in flight to hide it.
    ///
    /// # Safety
    /// The CPU has AVX2, and the source grid has fewer than 2^31 pixels and at least 2 columns.
    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx2")]
    pub(super) unsafe fn test_source(
        t: &SourceTest,
        (x, y, d): (&[f64], f64, &[f64]),
        u: &mut [f64],
        v: &mut [f64],
        sampled: &mut [f64],
        z: &mut [f64],
        agree: &mut [bool],
    ) {
        let n = x.len();
        assert!(
            n % 4 == 0
                && [
                    d.len(),
                    u.len(),
                    v.len(),
                    sampled.len(),
                    z.len(),
                    agree.len()
                ]
                .iter()
                .all(|&len| len == n)
        );
        let yv = _mm256_set1_pd(y);
        let forward = Lanes::new(t.forward);
        let grid = Grid::new(t.depth, t.width, t.height);
        for j in (0..n).step_by(4) {
            let xv = _mm256_loadu_pd(x[j..j + 4].as_ptr());
            let dv = _mm256_loadu_pd(d[j..j + 4].as_ptr());
            let [uv, vv, zs] = forward.map(xv, yv, dv);
            _mm256_storeu_pd(u[j..j + 4].as_mut_ptr(), uv);
            _mm256_storeu_pd(v[j..j + 4].as_mut_ptr(), vv);
            _mm256_storeu_pd(z[j..j + 4].as_mut_ptr(), zs);
        }
        for j in (0..n).step_by(4) {
            let uv = _mm256_loadu_pd(u[j..j + 4].as_ptr());
            let vv = _mm256_loadu_pd(v[j..j + 4].as_ptr());
            let zs = _mm256_loadu_pd(z[j..j + 4].as_ptr());
            _mm256_storeu_pd(sampled[j..j + 4].as_mut_ptr(), grid.sample(uv, vv, zs));
        }
        let backward = Lanes::new(t.backward);
        let zero = _mm256_setzero_pd();
        let px2 = _mm256_set1_pd(t.px2);
        let rel = _mm256_set1_pd(t.rel);
        let abs = _mm256_castsi256_pd(_mm256_set1_epi64x(i64::MAX));
        for j in (0..n).step_by(4) {
            let xv = _mm256_loadu_pd(x[j..j + 4].as_ptr());
            let dv = _mm256_loadu_pd(d[j..j + 4].as_ptr());
            let [xr, yr, zr] = backward.map(
                _mm256_loadu_pd(u[j..j + 4].as_ptr()),
                _mm256_loadu_pd(v[j..j + 4].as_ptr()),
                _mm256_loadu_pd(sampled[j..j + 4].as_ptr()),
            );
            let dx = _mm256_sub_pd(xr, xv);
            let dy = _mm256_sub_pd(yr, yv);
            let near = _mm256_cmp_pd::<_CMP_LT_OQ>(
                _mm256_add_pd(_mm256_mul_pd(dx, dx), _mm256_mul_pd(dy, dy)),
                px2,
            );
            // Where `zr > 0`, neither `d` nor `zr` is NaN, so `max` is `f64::max`.
            let close = _mm256_cmp_pd::<_CMP_LT_OQ>(
                _mm256_and_pd(_mm256_sub_pd(dv, zr), abs),
                _mm256_mul_pd(rel, _mm256_max_pd(dv, zr)),
            );
            let ok = _mm256_and_pd(
                _mm256_cmp_pd::<_CMP_GT_OQ>(zr, zero),
                _mm256_and_pd(near, close),
            );
            _mm256_storeu_pd(z[j..j + 4].as_mut_ptr(), zr);
            let bits = _mm256_movemask_pd(ok);
            for (lane, a) in agree[j..j + 4].iter_mut().enumerate() {
                *a = bits >> lane & 1 == 1;
            }
        }
    }
}
