//! Pixel grids and the plane-sweep homography warp (the official `homography.py` and
//! `model_cas.py`), shared by the model and by fusion. Everything here is tensor code (no host
//! round trips), so a traced model keeps the cameras as inputs.
//!
//! Cameras are in the official layout (`[.., 2, 4, 4]`: `[0]` world->camera extrinsic,
//! `[1][:3, :3]` = K, `[1][3]` = (d_min, Δ, d_num, d_max)); pixel centres are at +0.5.
use tch::{Kind, Tensor};

use crate::traceable::{arange_like, ones_like_sized};

/// Homogeneous continuous pixel coordinates of an `h x w` grid, pixel centres at +0.5:
/// `[3, h*w]` rows (x, y, 1), row-major over pixels, of `like`'s kind and device (made from it:
/// a trace keeps no device constant, see [`crate::traceable`]).
pub fn pixel_grid(h: i64, w: i64, like: &Tensor) -> Tensor {
    let ys = arange_like(like, h) + 0.5;
    let xs = arange_like(like, w) + 0.5;
    let grid = Tensor::meshgrid_indexing(&[ys, xs], "ij"); // [h, w] each
    let y = grid[0].reshape([1, h * w]);
    let x = grid[1].reshape([1, h * w]);
    let ones = ones_like_sized(like, h * w).view([1, h * w]);
    Tensor::cat(&[x, y, ones], 0)
}

/// The intrinsics of `cams` (`[.., 2, 4, 4]`) for features at 1/`scale` of the input:
/// fx, fy, cx, cy divided by `scale`, as the official `scale_camera` (the skew stays). `[.., 3,
/// 3]`.
pub fn scaled_intrinsics(cams: &Tensor, scale: f64) -> Tensor {
    // Tensor ops only (no host constants), so that a trace keeps the cameras as inputs.
    let k = cams.select(-3, 1).narrow(-2, 0, 3).narrow(-1, 0, 3);
    let s = 1.0 / scale;
    let entry = |r: i64, c: i64| k.select(-2, r).narrow(-1, c, 1);
    let row0 = Tensor::cat(&[entry(0, 0) * s, entry(0, 1), entry(0, 2) * s], -1);
    let row1 = Tensor::cat(&[entry(1, 0), entry(1, 1) * s, entry(1, 2) * s], -1);
    Tensor::stack(&[row0, row1, k.select(-2, 2)], -2)
}

/// The depth range row of the reference camera: `(d_min, Δ)`, each `[B, 1, 1, 1]`.
pub fn depth_start_interval(ref_cam: &Tensor) -> (Tensor, Tensor) {
    let row = ref_cam.select(-3, 1).select(-2, 3); // [B, 4]
    let b = row.size()[0];
    (
        row.select(-1, 0).view([b, 1, 1, 1]),
        row.select(-1, 1).view([b, 1, 1, 1]),
    )
}

/// Normalised sampling coordinates (grid_sample convention, align_corners = false) of the source
/// pixel that sees each reference pixel at each hypothesis depth.
///
/// `ref_k`, `src_k`: `[B, 3, 3]` intrinsics at the feature resolution; `ref_e`, `src_e`: `[B, 4,
/// 4]` extrinsics; `depths`: `[B, D, h, w]` hypotheses. Returns `[B, D*h, w, 2]` (x, y), clamped to
/// ±1.1, without gradient. Implements H(d) = K_s R_s (I - (c_s - c_r) n_r^T / (d + 1e-9)) R_r^T
/// K_r^-1 applied to (x + 0.5, y + 0.5, 1) and divided by (z + 1e-9), normalised by the reference
/// grid size.
pub fn homography_grid(
    ref_k: &Tensor,
    ref_e: &Tensor,
    src_k: &Tensor,
    src_e: &Tensor,
    depths: &Tensor,
) -> Tensor {
    tch::no_grad(|| {
        let size = depths.size();
        let (b, d, h, w) = (size[0], size[1], size[2], size[3]);
        let kind = depths.kind();
        // Small per-batch matrices in double precision.
        let f64_ = |t: &Tensor| t.detach().to_dtype(Kind::Double, false, false);
        let (rk, re, sk, se) = (f64_(ref_k), f64_(ref_e), f64_(src_k), f64_(src_e));
        let r_ref = re.narrow(1, 0, 3).narrow(2, 0, 3);
        let t_ref = re.narrow(1, 0, 3).narrow(2, 3, 1);
        let r_src = se.narrow(1, 0, 3).narrow(2, 0, 3);
        let t_src = se.narrow(1, 0, 3).narrow(2, 3, 1);
        let r_rel = r_src.matmul(&r_ref.transpose(1, 2)); // [B, 3, 3]
                                                          // A maps a reference pixel to the source
                                                          // image at infinite depth; b/d adds the
                                                          // parallax
                                                          // of the baseline: b = K_s R_s (c_r -
                                                          // c_s) = K_s (t_s - R_rel t_r).
        let a = sk
            .matmul(&r_rel)
            .matmul(&rk.inverse())
            .to_dtype(kind, false, false);
        let t = sk
            .matmul(&(t_src - r_rel.matmul(&t_ref)))
            .to_dtype(kind, false, false); // [B, 3, 1]
        let pix = pixel_grid(h, w, &a); // [3, hw]
        let rays = a.matmul(&pix); // [B, 3, hw]
        let inv_depth = (depths.reshape([b, d, h * w]) + 1e-9).reciprocal(); // [B, D, hw]

        // One projected coordinate at a time ([B, D, hw] each, the same operations as on the
        // stacked [B, D, 3, hw]): at 1/2 of 1920x1056 with 16 hypotheses the stacked one is a
        // 97 MB block per source, whose pages a mode that returns freed blocks faults in anew.
        let proj =
            |c: i64| rays.select(1, c).unsqueeze(1) + t.select(1, c).unsqueeze(-1) * &inv_depth;
        let z = proj(2) + 1e-9;
        let x = proj(0) / &z * (2.0 / w as f64) - 1.0;
        let y = proj(1) / &z * (2.0 / h as f64) - 1.0;
        Tensor::stack(&[x, y], -1)
            .clamp(-1.1, 1.1)
            .view([b, d * h, w, 2])
    })
}

/// Bilinearly samples `src` (`[B, C, h, w]`) at `grid` (`[B, D*h, w, 2]` from
/// [`homography_grid`]) with zeros padding and align_corners = false, all D hypotheses in one
/// grid_sampler call. Returns `[B, C, D, h, w]`.
pub fn warp(src: &Tensor, grid: &Tensor) -> Tensor {
    let s = src.size();
    let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
    let d = grid.size()[1] / h;
    // interpolation 0 = bilinear, padding 0 = zeros.
    src.grid_sampler(grid, 0, 0, false).view([b, c, d, h, w])
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// The grid equals, bit for bit, the same formula on the stacked `[B, D, 3, hw]` projection
    /// (how it was computed before), for random cameras (rotations perturbed, so only nearly
    /// orthonormal: the formula does not care) and per-pixel depths.
    #[test]
    fn homography_grid_equals_the_stacked_formula() {
        tch::manual_seed(3);
        let opts = (Kind::Float, Device::Cpu);
        let (b, d, h, w) = (2, 5, 6, 7);
        let k = Tensor::from_slice(&[60.0f32, 0.0, 3.5, 0.0, 55.0, 3.0, 0.0, 0.0, 1.0])
            .view([1, 3, 3])
            .repeat([b, 1, 1]);
        let pose = |shift: f64| {
            let e = Tensor::eye(4, opts).unsqueeze(0).repeat([b, 1, 1]);
            let r = Tensor::randn([b, 3, 3], opts) * 0.05 + Tensor::eye(3, opts);
            e.narrow(1, 0, 3).narrow(2, 0, 3).copy_(&r);
            e.narrow(1, 0, 3)
                .narrow(2, 3, 1)
                .copy_(&(Tensor::randn([b, 3, 1], opts) * shift));
            e
        };
        let (ref_e, src_e) = (pose(0.1), pose(0.5));
        let depths = Tensor::rand([b, d, h, w], opts) * 4.0 + 0.5;
        let got = homography_grid(&k, &ref_e, &k, &src_e, &depths);
        let want = tch::no_grad(|| {
            let f64_ = |t: &Tensor| t.to_dtype(Kind::Double, false, false);
            let (rk, re, sk, se) = (f64_(&k), f64_(&ref_e), f64_(&k), f64_(&src_e));
            let r_ref = re.narrow(1, 0, 3).narrow(2, 0, 3);
            let t_ref = re.narrow(1, 0, 3).narrow(2, 3, 1);
            let r_src = se.narrow(1, 0, 3).narrow(2, 0, 3);
            let t_src = se.narrow(1, 0, 3).narrow(2, 3, 1);
            let r_rel = r_src.matmul(&r_ref.transpose(1, 2));
            let a = sk
                .matmul(&r_rel)
                .matmul(&rk.inverse())
                .to_dtype(Kind::Float, false, false);
            let t = sk
                .matmul(&(t_src - r_rel.matmul(&t_ref)))
                .to_dtype(Kind::Float, false, false);
            let rays = a.matmul(&pixel_grid(h, w, &a)).unsqueeze(1);
            let inv_depth = (depths.reshape([b, d, 1, h * w]) + 1e-9).reciprocal();
            let proj = rays + t.unsqueeze(1) * inv_depth;
            let z = proj.select(2, 2) + 1e-9;
            let x = proj.select(2, 0) / &z * (2.0 / w as f64) - 1.0;
            let y = proj.select(2, 1) / &z * (2.0 / h as f64) - 1.0;
            Tensor::stack(&[x, y], -1)
                .clamp(-1.1, 1.1)
                .view([b, d * h, w, 2])
        });
        assert_eq!(got.size(), [b, d * h, w, 2]);
        assert!(bool::try_from(got.eq_tensor(&want).all()).unwrap());
        // Not a trivial grid: points inside and outside the source.
        assert!(bool::try_from(got.abs().lt(1.0).any()).unwrap());
    }
}
