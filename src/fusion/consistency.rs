//! Geometric consistency of a reference depth map against its source depth maps (the official
//! `fusion.py`),
//! and the three depth updates built on it (median, average, check only).
//!
//! For every reference pixel with a depth, the 3D point is projected into each source, the source
//! depth is sampled there, and that source point is projected back into the reference. The source
//! agrees when the round trip lands within `pixel_threshold` pixels of the start and its depth in
//! the reference camera is within `depth_threshold` (relative) of the reference depth.
use ndarray::{Array2, ArrayView2, Zip};

use crate::camera::Camera;
use crate::io::Map;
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

/// The source depth at continuous pixel `(u, v)`: bilinear when the four neighbours all have a
/// depth, otherwise the nearest pixel's depth when it has one. `None` outside the image.
#[inline(always)]
fn sample_depth(src: &SourceView, u: f64, v: f64) -> Option<f64> {
    let (rows, cols) = src.depth.dim();
    let (w, h) = (cols as f64, rows as f64);
    // NaN fails these comparisons too.
    if !(u >= 0.0 && u < w && v >= 0.0 && v < h) {
        return None;
    }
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
    let ya = (y0 as isize).clamp(0, last_y) as usize;
    let yb = (y0 as isize + 1).clamp(0, last_y) as usize;
    let d00 = src.depth[[ya, xa]];
    let d01 = src.depth[[ya, xb]];
    let d10 = src.depth[[yb, xa]];
    let d11 = src.depth[[yb, xb]];
    if d00 > 0.0 && d01 > 0.0 && d10 > 0.0 && d11 > 0.0 {
        let top = d00 as f64 * (1.0 - fx) + d01 as f64 * fx;
        let bottom = d10 as f64 * (1.0 - fx) + d11 as f64 * fx;
        return Some(top * (1.0 - fy) + bottom * fy);
    }
    let d = src.depth[[v as usize, u as usize]];
    (d > 0.0 && d.is_finite()).then_some(d as f64)
}

/// Runs one geometric pass for a reference depth map `[H, W]` against its sources. Pixels with
/// depth <= 0 stay 0. Parallel over rows.
pub fn geometric_pass(
    camera: &Camera,
    depth: ArrayView2<f32>,
    sources: &[SourceView],
    thresholds: &ConsistencyThresholds,
    kind: PassKind,
) -> PassOutput {
    let forward: Vec<Transfer> = sources
        .iter()
        .map(|s| Transfer::new(camera, s.camera))
        .collect();
    let backward: Vec<Transfer> = sources
        .iter()
        .map(|s| Transfer::new(s.camera, camera))
        .collect();
    let px2 = thresholds.pixel_threshold * thresholds.pixel_threshold;
    let rel = thresholds.depth_threshold;
    let need = thresholds.min_consistent;
    let (height, width) = depth.dim();
    let mut out_depth = Map::filled(width, height, 0.0);
    let mut consistent = Array2::<u8>::zeros((height, width));
    Zip::indexed(depth.rows())
        .and(out_depth.view_mut().rows_mut())
        .and(consistent.rows_mut())
        .par_for_each(|row, depth_row, mut out_row, mut count_row| {
            let mut values: Vec<f64> = Vec::with_capacity(sources.len() + 1);
            let y = row as f64 + 0.5;
            for (col, &d) in depth_row.iter().enumerate() {
                if !(d > 0.0 && d.is_finite()) {
                    continue;
                }
                let d = d as f64;
                let x = col as f64 + 0.5;
                values.clear();
                for (s, src) in sources.iter().enumerate() {
                    // Stop once the outcome is decided: a check needs no more than enough
                    // agreeing sources, and no pass can reach the minimum with too few left.
                    let n = values.len();
                    if (kind == PassKind::Check && n >= need) || n + (sources.len() - s) < need {
                        break;
                    }
                    let (u, v, z) = forward[s].map(x, y, d);
                    if z <= 0.0 {
                        continue;
                    }
                    let Some(ds) = sample_depth(src, u, v) else {
                        continue;
                    };
                    let (xr, yr, zr) = backward[s].map(u, v, ds);
                    let dx = xr - x;
                    let dy = yr - y;
                    if zr > 0.0 && dx * dx + dy * dy < px2 && (d - zr).abs() < rel * d.max(zr) {
                        values.push(zr);
                    }
                }
                let n = values.len();
                count_row[col] = n.min(u8::MAX as usize) as u8;
                if n < thresholds.min_consistent {
                    continue;
                }
                out_row[col] = match kind {
                    PassKind::Check => d as f32,
                    PassKind::Average => ((values.iter().sum::<f64>() + d) / (n + 1) as f64) as f32,
                    PassKind::Median => {
                        values.push(d);
                        // The official pick: index floor(m/2) of the m values sorted descending,
                        // i.e. the lower middle for an even count.
                        let m = values.len();
                        let k = m / 2;
                        let (_, kth, _) = values.select_nth_unstable_by(k, |a, b| b.total_cmp(a));
                        *kth as f32
                    }
                };
            }
        });
    PassOutput {
        depth: out_depth,
        consistent,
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
