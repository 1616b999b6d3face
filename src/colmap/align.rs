//! Similarity alignment of two point sets (Umeyama 1991, "Least-squares estimation of
//! transformation parameters between two point patterns"), used to compare an SfM reconstruction,
//! which has its own gauge, with ground-truth cameras.
use tch::{Kind, Tensor};

use crate::camera::Camera;
use crate::linalg::{mat_mul, transpose, Mat3, Vec3};
use crate::{Error, Result};

/// `x -> scale * rotation * x + translation`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// Isotropic scale.
    pub scale: f64,
    /// Rotation, row-major.
    pub rotation: Mat3,
    /// Translation.
    pub translation: Vec3,
}

impl Similarity {
    /// Maps a point.
    pub fn apply(&self, x: Vec3) -> Vec3 {
        let r = &self.rotation;
        let mut y = self.translation;
        for (i, yi) in y.iter_mut().enumerate() {
            *yi += self.scale * (r[i][0] * x[0] + r[i][1] * x[1] + r[i][2] * x[2]);
        }
        y
    }
}

/// The mean of the points `p` (each coordinate summed as `q / n`, in order).
pub fn centroid(p: &[Vec3]) -> Vec3 {
    let n = p.len() as f64;
    let mut m = [0.0; 3];
    for q in p {
        for k in 0..3 {
            m[k] += q[k] / n;
        }
    }
    m
}

/// The similarity minimizing `Σ |dst_i − (s R src_i + t)|²` (Umeyama's closed form with the
/// reflection fix). Needs at least 3 non-collinear pairs.
pub fn umeyama(src: &[Vec3], dst: &[Vec3]) -> Result<Similarity> {
    if src.len() != dst.len() || src.len() < 3 {
        return Err(Error::Msg(format!(
            "umeyama: need at least 3 point pairs of equal count, got {} and {}",
            src.len(),
            dst.len()
        )));
    }
    let n = src.len() as f64;
    let (ms, md) = (centroid(src), centroid(dst));
    let mut cov = [0.0f64; 9];
    let mut var_src = 0.0;
    for (s, d) in src.iter().zip(dst) {
        for i in 0..3 {
            for j in 0..3 {
                cov[i * 3 + j] += (d[i] - md[i]) * (s[j] - ms[j]) / n;
            }
            var_src += (s[i] - ms[i]).powi(2) / n;
        }
    }
    if var_src <= 0.0 {
        return Err(Error::Msg("umeyama: the source points coincide".into()));
    }
    // [3, 3] SVD of the cross-covariance: cov = U diag(σ) Vᵀ (torch.svd returns V).
    let (u, sigma, v) = Tensor::from_slice(&cov).view([3, 3]).f_svd(true, true)?;
    let vt = v.tr();
    let to_mat = |t: &Tensor| -> Result<Mat3> {
        let v = Vec::<f64>::try_from(t.to_kind(Kind::Double).contiguous().view([-1]))?;
        Ok([[v[0], v[1], v[2]], [v[3], v[4], v[5]], [v[6], v[7], v[8]]])
    };
    let (u, vt) = (to_mat(&u)?, to_mat(&vt)?);
    let sigma = Vec::<f64>::try_from(sigma.to_kind(Kind::Double))?;
    if sigma[1] <= 1e-12 * sigma[0].max(1e-300) {
        return Err(Error::Msg("umeyama: the points are collinear".into()));
    }
    let sign = if det(&u) * det(&vt) < 0.0 { -1.0 } else { 1.0 };
    let diag = [1.0, 1.0, sign];
    let mut rotation = [[0.0; 3]; 3];
    for (i, row) in rotation.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..3).map(|k| u[i][k] * diag[k] * vt[k][j]).sum();
        }
    }
    let scale = (sigma[0] * diag[0] + sigma[1] * diag[1] + sigma[2] * diag[2]) / var_src;
    let mut similarity = Similarity {
        scale,
        rotation,
        translation: [0.0; 3],
    };
    let moved = similarity.apply(ms);
    similarity.translation = [md[0] - moved[0], md[1] - moved[1], md[2] - moved[2]];
    Ok(similarity)
}

/// Estimated cameras compared with true ones after the similarity that best maps the estimated
/// camera centres onto the true ones.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraComparison {
    /// Estimated world -> true world.
    pub similarity: Similarity,
    /// Per camera: distance between the aligned estimated centre and the true centre (true units).
    pub center_errors: Vec<f64>,
    /// Per camera: angle in degrees between the aligned estimated rotation and the true one. It
    /// includes the alignment's own rotation error, which centres alone pin down poorly when they
    /// span little (a small cap of views): then read `relative_rotation_errors_deg`.
    pub rotation_errors_deg: Vec<f64>,
    /// Per pair `(i, j)`, `i < j`, in the order (0, 1), (0, 2), ..., (1, 2), ...: the angle in
    /// degrees between the estimated relative rotation `R_i R_jᵀ` and the true one. Independent of
    /// any alignment (the gauge cancels).
    pub relative_rotation_errors_deg: Vec<f64>,
}

/// Aligns `estimated` to `truth` (pairs by index) with [`umeyama`] on the camera centres and
/// measures the remaining centre and rotation errors. A world-to-camera rotation `R` becomes
/// `R Sᵀ` in the true world when `S` is the similarity's rotation.
pub fn compare_cameras(estimated: &[Camera], truth: &[Camera]) -> Result<CameraComparison> {
    let src: Vec<Vec3> = estimated.iter().map(Camera::center).collect();
    let dst: Vec<Vec3> = truth.iter().map(Camera::center).collect();
    let similarity = umeyama(&src, &dst)?;
    let s = &similarity.rotation;
    let mut center_errors = Vec::new();
    let mut rotation_errors_deg = Vec::new();
    for ((e, t), c) in estimated.iter().zip(truth).zip(&src) {
        let moved = similarity.apply(*c);
        let d = t.center();
        center_errors.push(
            ((moved[0] - d[0]).powi(2) + (moved[1] - d[1]).powi(2) + (moved[2] - d[2]).powi(2))
                .sqrt(),
        );
        let aligned = mat_mul(&e.rotation(), &transpose(s));
        rotation_errors_deg.push(rotation_angle_deg(&aligned, &t.rotation()));
    }
    let mut relative_rotation_errors_deg = Vec::new();
    for i in 0..estimated.len() {
        for j in i + 1..estimated.len() {
            let relative = |c: &[Camera]| mat_mul(&c[i].rotation(), &transpose(&c[j].rotation()));
            let (e, t) = (relative(estimated), relative(truth));
            relative_rotation_errors_deg.push(rotation_angle_deg(&e, &t));
        }
    }
    Ok(CameraComparison {
        similarity,
        center_errors,
        rotation_errors_deg,
        relative_rotation_errors_deg,
    })
}

/// The angle in degrees of the rotation `a bᵀ` (the angle between rotations `a` and `b`).
pub fn rotation_angle_deg(a: &Mat3, b: &Mat3) -> f64 {
    let trace: f64 = (0..3)
        .map(|i| (0..3).map(|k| a[i][k] * b[i][k]).sum::<f64>())
        .sum();
    ((trace - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
}

fn det(m: &Mat3) -> f64 {
    m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
        - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
        + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::linalg::mat_vec;

    #[test]
    fn recovers_a_known_similarity() {
        let rotation = crate::colmap::model::quaternion_to_rotation([0.8, -0.2, 0.5, 0.1]);
        let truth = Similarity {
            scale: 2.5,
            rotation,
            translation: [1.0, -3.0, 0.5],
        };
        let src: Vec<Vec3> = (0..8)
            .map(|i| {
                let a = i as f64;
                [a.cos() * 3.0, a.sin() * 2.0, 0.3 * a - 1.0]
            })
            .collect();
        let dst: Vec<Vec3> = src.iter().map(|p| truth.apply(*p)).collect();
        let fit = umeyama(&src, &dst).unwrap();
        assert!((fit.scale - 2.5).abs() < 1e-9);
        assert!(rotation_angle_deg(&fit.rotation, &rotation) < 1e-6);
        for k in 0..3 {
            assert!((fit.translation[k] - truth.translation[k]).abs() < 1e-9);
        }
        assert!(umeyama(&src[..2], &dst[..2]).is_err());

        // Cameras: the estimated world is the true one mapped by the inverse similarity.
        let k = [[100.0, 0.0, 50.0], [0.0, 100.0, 40.0], [0.0, 0.0, 1.0]];
        let truth_cams: Vec<Camera> = (0..5)
            .map(|i| {
                let r =
                    crate::colmap::model::quaternion_to_rotation([1.0, 0.1 * i as f64, 0.2, -0.1]);
                Camera::from_rt(r, [i as f64, 0.5 * (i * i) as f64, 3.0], k)
            })
            .collect();
        // With x_true = s S x_est + t, a true camera (R, t_cam) is (R S, (R t + t_cam) / s) in the
        // estimated world (camera coordinates divided by s, which projection ignores).
        let est: Vec<Camera> = truth_cams
            .iter()
            .map(|c| {
                let (r, tc) = (c.rotation(), c.translation());
                let rt = mat_vec(&r, truth.translation);
                let t = [0, 1, 2].map(|i| (rt[i] + tc[i]) / 2.5);
                Camera::from_rt(mat_mul(&r, &rotation), t, k)
            })
            .collect();
        let cmp = compare_cameras(&est, &truth_cams).unwrap();
        assert!((cmp.similarity.scale - 2.5).abs() < 1e-9);
        assert!(
            cmp.center_errors.iter().all(|e| *e < 1e-9),
            "{:?}",
            cmp.center_errors
        );
        assert!(
            cmp.rotation_errors_deg.iter().all(|e| *e < 1e-5),
            "{:?}",
            cmp.rotation_errors_deg
        );
        assert_eq!(cmp.relative_rotation_errors_deg.len(), 10);
        assert!(
            cmp.relative_rotation_errors_deg.iter().all(|e| *e < 1e-5),
            "{:?}",
            cmp.relative_rotation_errors_deg
        );

        // One estimated camera turned by 2 degrees about its optical axis: every pair with it has a
        // relative error of 2 degrees, the others none.
        let mut turned = est.clone();
        let a = 2f64.to_radians();
        let roll = [
            [a.cos(), -a.sin(), 0.0],
            [a.sin(), a.cos(), 0.0],
            [0.0, 0.0, 1.0],
        ];
        let rr = mat_mul(&roll, &turned[3].rotation());
        // Keep its centre: t = -R c.
        let t = mat_vec(&rr, turned[3].center()).map(|v| -v);
        turned[3] = Camera::from_rt(rr, t, k);
        let cmp = compare_cameras(&turned, &truth_cams).unwrap();
        let mut pair = 0;
        for i in 0..5 {
            for j in i + 1..5 {
                let want = if i == 3 || j == 3 { 2.0 } else { 0.0 };
                let got = cmp.relative_rotation_errors_deg[pair];
                assert!((got - want).abs() < 1e-5, "pair ({i}, {j}): {got}");
                pair += 1;
            }
        }
        assert!(cmp.center_errors.iter().all(|e| *e < 1e-9));
        let line: Vec<Vec3> = (0..5).map(|i| [i as f64, 0.0, 0.0]).collect();
        assert!(umeyama(&line, &line).is_err());
    }
}
