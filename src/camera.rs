//! Pinhole cameras in the MVSNet convention and the depth range of a reference view.
//!
//! Pixel coordinates are continuous with the centre of the top-left pixel at (0.5, 0.5), as the
//! official homography and COLMAP both read the intrinsics (the official `homography.py` and
//! `colmap2mvsnet.py`).
use ndarray::{Array2, Zip};
use tch::{Kind, Tensor};

use crate::io::Map;
use crate::linalg::{cross, dot, norm, scale, sub};
pub use crate::linalg::{Mat3, Mat4, Vec3};

/// Neighbours whose depth differs by more than this share lie across a depth edge: they are not
/// used for a normal ([`surface_normals`]).
pub const NORMAL_CONTINUITY: f64 = 0.05;

/// A pinhole camera: world-to-camera extrinsic `[R | t; 0 0 0 1]` and intrinsic `K`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Camera {
    /// World to camera, row-major.
    pub extrinsic: Mat4,
    /// `[[fx, s, cx], [0, fy, cy], [0, 0, 1]]`, row-major.
    pub intrinsic: Mat3,
}

/// The depth hypotheses of a view as written in its cam file (`load_cam` in the official
/// `utils/io_utils.py`).
///
/// `num` and `max` are optional because cam files carry 2, 3 or 4 depth numbers;
/// [`DepthRange::resolve`] fills them the way the official loader does. `num` is a float
/// because colmap2mvsnet's inverse-depth rule writes non-integer counts.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DepthRange {
    /// First hypothesis depth (d_min).
    pub start: f64,
    /// Spacing of the hypotheses (the base interval Δ).
    pub interval: f64,
    /// Number of hypotheses, if the file gives it.
    pub num: Option<f64>,
    /// Last depth, if the file gives it.
    pub max: Option<f64>,
}

impl DepthRange {
    /// A range with all four numbers.
    pub fn new(start: f64, interval: f64, num: f64, max: f64) -> Self {
        DepthRange {
            start,
            interval,
            num: Some(num),
            max: Some(max),
        }
    }

    /// The official loader's reading (`load_cam` in the official `utils/io_utils.py`): the interval
    /// is multiplied by `interval_scale`; a missing `num` becomes `max_d`; a missing `max` becomes
    /// `start + interval' * (num - 1)`. A `max` given in the file is kept as is.
    pub fn resolve(&self, max_d: usize, interval_scale: f64) -> DepthRange {
        let interval = self.interval * interval_scale;
        let num = self.num.unwrap_or(max_d as f64);
        let max = self.max.unwrap_or(self.start + interval * (num - 1.0));
        DepthRange::new(self.start, interval, num, max)
    }

    /// The number of hypotheses, or `default` when the file gave none.
    pub fn num_or(&self, default: usize) -> f64 {
        self.num.unwrap_or(default as f64)
    }
}

impl Camera {
    /// Builds a camera from `R` (world to camera), `t` and `K`.
    pub fn from_rt(rotation: Mat3, translation: Vec3, intrinsic: Mat3) -> Self {
        let mut e = [[0.0; 4]; 4];
        for i in 0..3 {
            e[i][..3].copy_from_slice(&rotation[i]);
            e[i][3] = translation[i];
        }
        e[3][3] = 1.0;
        Camera {
            extrinsic: e,
            intrinsic,
        }
    }

    /// The rotation `R` of the extrinsic (world to camera).
    pub fn rotation(&self) -> Mat3 {
        let e = &self.extrinsic;
        [
            [e[0][0], e[0][1], e[0][2]],
            [e[1][0], e[1][1], e[1][2]],
            [e[2][0], e[2][1], e[2][2]],
        ]
    }

    /// The translation `t` of the extrinsic.
    pub fn translation(&self) -> Vec3 {
        [
            self.extrinsic[0][3],
            self.extrinsic[1][3],
            self.extrinsic[2][3],
        ]
    }

    /// The camera centre in world coordinates, `c = -R^T t`.
    pub fn center(&self) -> Vec3 {
        let r = self.rotation();
        let t = self.translation();
        let mut c = [0.0; 3];
        for (j, cj) in c.iter_mut().enumerate() {
            *cj = -(r[0][j] * t[0] + r[1][j] * t[1] + r[2][j] * t[2]);
        }
        c
    }

    /// World point to camera coordinates.
    pub fn world_to_camera(&self, p: Vec3) -> Vec3 {
        let e = &self.extrinsic;
        let mut q = [0.0; 3];
        for (i, qi) in q.iter_mut().enumerate() {
            *qi = e[i][0] * p[0] + e[i][1] * p[1] + e[i][2] * p[2] + e[i][3];
        }
        q
    }

    /// Camera coordinates to world point.
    pub fn camera_to_world(&self, q: Vec3) -> Vec3 {
        let r = self.rotation();
        let t = self.translation();
        let d = [q[0] - t[0], q[1] - t[1], q[2] - t[2]];
        let mut p = [0.0; 3];
        for (j, pj) in p.iter_mut().enumerate() {
            *pj = r[0][j] * d[0] + r[1][j] * d[1] + r[2][j] * d[2];
        }
        p
    }

    /// Projects a world point: `(u, v, z)` with `(u, v)` continuous pixel coordinates
    /// (pixel centres at +0.5) and `z` the depth along the optical axis.
    pub fn project(&self, p: Vec3) -> (f64, f64, f64) {
        let q = self.world_to_camera(p);
        let k = &self.intrinsic;
        let x = k[0][0] * q[0] + k[0][1] * q[1] + k[0][2] * q[2];
        let y = k[1][1] * q[1] + k[1][2] * q[2];
        (x / q[2], y / q[2], q[2])
    }

    /// The world point at depth `depth` (along the optical axis) seen at continuous pixel `(u, v)`.
    pub fn unproject(&self, u: f64, v: f64, depth: f64) -> Vec3 {
        self.camera_to_world(self.unproject_to_camera(u, v, depth))
    }

    /// The same point in camera coordinates: `depth · K⁻¹ (u, v, 1)`.
    pub fn unproject_to_camera(&self, u: f64, v: f64, depth: f64) -> Vec3 {
        let k = &self.intrinsic;
        // Upper-triangular K: solve directly.
        let y = (v - k[1][2]) / k[1][1];
        let x = (u - k[0][2] - k[0][1] * y) / k[0][0];
        [x * depth, y * depth, depth]
    }

    /// The camera for an image resized by `sx` horizontally and `sy` vertically (fx, cx scaled by
    /// `sx`; fy, cy by `sy`), as the official preprocessing does.
    pub fn scaled(&self, sx: f64, sy: f64) -> Camera {
        let mut c = *self;
        c.intrinsic[0][0] *= sx;
        c.intrinsic[0][1] *= sx;
        c.intrinsic[0][2] *= sx;
        c.intrinsic[1][1] *= sy;
        c.intrinsic[1][2] *= sy;
        c
    }

    /// The camera for an image cropped to start at pixel `(x0, y0)`.
    pub fn cropped(&self, x0: f64, y0: f64) -> Camera {
        let mut c = *self;
        c.intrinsic[0][2] -= x0;
        c.intrinsic[1][2] -= y0;
        c
    }

    /// Whether `K` can be inverted (non-zero focal lengths, last row `0 0 1`).
    pub fn intrinsic_is_invertible(&self) -> bool {
        let k = &self.intrinsic;
        let det = k[0][0] * (k[1][1] * k[2][2] - k[1][2] * k[2][1])
            - k[0][1] * (k[1][0] * k[2][2] - k[1][2] * k[2][0])
            + k[0][2] * (k[1][0] * k[2][1] - k[1][1] * k[2][0]);
        det.is_finite() && det.abs() > 1e-12
    }

    /// The official 2x4x4 camera layout (`load_cam` in the official `utils/io_utils.py`): `[0]` =
    /// extrinsic, `[1][:3,:3]` = K, `[1][3]` = (d_min, Δ, d_num, d_max). Returns a float32 tensor
    /// `[2, 4, 4]` on the CPU.
    pub fn to_official_tensor(&self, depth: &DepthRange) -> Tensor {
        let mut v = [0f32; 32];
        for i in 0..4 {
            for j in 0..4 {
                v[i * 4 + j] = self.extrinsic[i][j] as f32;
            }
        }
        for i in 0..3 {
            for j in 0..3 {
                v[16 + i * 4 + j] = self.intrinsic[i][j] as f32;
            }
        }
        let num = depth.num.unwrap_or(0.0);
        let max = depth
            .max
            .unwrap_or(depth.start + depth.interval * (num - 1.0));
        v[28] = depth.start as f32;
        v[29] = depth.interval as f32;
        v[30] = num as f32;
        v[31] = max as f32;
        Tensor::from_slice(&v).view([2, 4, 4])
    }

    /// Reads the official layout back (inverse of [`Camera::to_official_tensor`]).
    /// `t` is `[2, 4, 4]`, any float kind and device.
    pub fn from_official_tensor(t: &Tensor) -> (Camera, DepthRange) {
        let v: Vec<f64> = Vec::<f64>::try_from(
            t.to_device(tch::Device::Cpu)
                .to_kind(Kind::Double)
                .contiguous()
                .view([-1]),
        )
        .unwrap_or_else(|_| vec![0.0; 32]);
        let mut e = [[0.0; 4]; 4];
        let mut k = [[0.0; 3]; 3];
        for i in 0..4 {
            for j in 0..4 {
                e[i][j] = v[i * 4 + j];
            }
        }
        for i in 0..3 {
            for j in 0..3 {
                k[i][j] = v[16 + i * 4 + j];
            }
        }
        (
            Camera {
                extrinsic: e,
                intrinsic: k,
            },
            DepthRange::new(v[28], v[29], v[30], v[31]),
        )
    }
}

/// Unit normals `[H, W]` of the surface seen in `depth` (`[H, W]`, 0 = no surface), in the
/// camera frame and facing the camera (COLMAP's convention), one per pixel (None without depth):
/// the cross product of the horizontal and vertical tangents, each from central differences, or
/// one-sided ones at the border and at depth edges (a neighbour more than
/// [`NORMAL_CONTINUITY`] off in depth). A pixel without a usable neighbour in a direction gets
/// the reversed viewing ray. Pixel centres are at +0.5.
pub fn surface_normals(camera: &Camera, depth: &Map) -> Array2<Option<Vec3>> {
    let (h, w) = depth.dim();
    // [H, W] camera-frame surface points.
    let grid = Zip::indexed(depth.view()).map_collect(|(y, x), &d| {
        let d = d as f64;
        (d > 0.0).then(|| camera.unproject_to_camera(x as f64 + 0.5, y as f64 + 0.5, d))
    });
    Zip::indexed(&grid).map_collect(|(y, x), &c| {
        let c = c?;
        let near = |y: usize, x: usize| {
            grid[[y, x]].filter(|q| (q[2] - c[2]).abs() <= NORMAL_CONTINUITY * c[2])
        };
        let tangent = |prev: Option<Vec3>, next: Option<Vec3>| match (prev, next) {
            (Some(p), Some(n)) => Some(sub(n, p)),
            (Some(p), None) => Some(sub(c, p)),
            (None, Some(n)) => Some(sub(n, c)),
            (None, None) => None,
        };
        let tx = tangent(
            (x > 0).then(|| near(y, x - 1)).flatten(),
            (x + 1 < w).then(|| near(y, x + 1)).flatten(),
        );
        let ty = tangent(
            (y > 0).then(|| near(y - 1, x)).flatten(),
            (y + 1 < h).then(|| near(y + 1, x)).flatten(),
        );
        let to_cam = scale(c, -1.0);
        let mut n = match (tx, ty) {
            (Some(a), Some(b)) => cross(a, b),
            _ => to_cam,
        };
        if !(norm(n) > 0.0 && norm(n).is_finite()) {
            n = to_cam;
        }
        let sign = if dot(n, to_cam) < 0.0 { -1.0 } else { 1.0 };
        Some(scale(n, sign / norm(n).max(f64::MIN_POSITIVE)))
    })
}
