//! Camera rigs (a DTU-like spherical cap, a BlendedMVS-like orbit, a forward-moving sequence, or
//! a stereo rig of nearly rectified pairs), depth ranges, and view selection by the colmap2mvsnet
//! score (`colmap2mvsnet.py`, function `calc_score`).
use rand::Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use super::math::uniform;
use super::raycast::CameraCull;
use super::scene::Scene;
use crate::camera::{Camera, DepthRange};
use crate::linalg::{cross, dot, norm, normalize, scale, sub, Mat3, Vec3};

/// How the cameras are arranged.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum CameraLayout {
    /// Rows on a spherical cap above the scene, in serpentine order (like DTU's 49 positions).
    Cap,
    /// One orbit around the scene with a wavy elevation (like BlendedMVS sequences).
    Orbit,
    /// A sequence walking towards the scene and past it, looking ahead (like a handheld or
    /// vehicle video): small forward baselines, near and far surfaces in one view.
    Forward,
    /// A two-camera rig (parallel optical axes, equal intrinsics, a small horizontal baseline:
    /// nearly rectified pairs) at several positions along an arc; views `2k` and `2k + 1` are the
    /// left and right camera of position `k`, and each one's partner is its first source.
    Stereo,
    /// Cap, orbit, forward or stereo, drawn per scene (30/30/20/20 %).
    Mixed,
}

/// The cameras of a scene and the points they look at.
#[derive(Debug, Clone)]
pub struct Rig {
    /// One camera per view.
    pub cameras: Vec<Camera>,
    /// The look-at point of each view.
    pub targets: Vec<Vec3>,
    /// The layout used (never `Mixed`).
    pub layout: CameraLayout,
    /// Per view, the other camera of its stereo pair (only in the `Stereo` layout).
    pub partner: Vec<Option<usize>>,
}

/// World-to-camera rotation of a camera at `eye` looking at `target` with world z up (image y
/// points down), rolled by `roll` radians about the optical axis.
pub fn look_at(eye: Vec3, target: Vec3, roll: f64) -> Mat3 {
    let z = normalize(sub(target, eye));
    let up = [0.0, 0.0, 1.0];
    let y0 = normalize(sub(scale(z, dot(up, z)), up)); // -(up - (up.z) z)
    let x0 = cross(y0, z);
    let (s, c) = (libm::sin(roll), libm::cos(roll));
    let x = [
        c * x0[0] + s * y0[0],
        c * x0[1] + s * y0[1],
        c * x0[2] + s * y0[2],
    ];
    let y = cross(z, x);
    [x, y, z]
}

/// Places `n` cameras of `width x height` pixels, horizontal field of view drawn from `fov_deg`.
/// Neighbouring views are 7-14 degrees apart as seen from the scene centre, at 2.8-3.6 units.
pub fn place_cameras(
    rng: &mut impl Rng,
    layout: CameraLayout,
    n: usize,
    width: usize,
    height: usize,
    fov_deg: [f64; 2],
) -> Rig {
    let layout = match layout {
        CameraLayout::Mixed => match rng.random_range(0..10) {
            0..=2 => CameraLayout::Cap,
            3..=5 => CameraLayout::Orbit,
            6..=7 => CameraLayout::Forward,
            _ => CameraLayout::Stereo,
        },
        l => l,
    };
    let fov = uniform(rng, fov_deg[0].min(fov_deg[1]), fov_deg[0].max(fov_deg[1])).to_radians();
    let f = 0.5 * width as f64 / libm::tan(0.5 * fov);
    let cx = width as f64 * (0.5 + uniform(rng, -0.02, 0.02));
    let cy = height as f64 * (0.5 + uniform(rng, -0.02, 0.02));
    let intrinsic = [[f, 0.0, cx], [0.0, f, cy], [0.0, 0.0, 1.0]];
    match layout {
        CameraLayout::Forward => return forward_rig(rng, n, intrinsic),
        CameraLayout::Stereo => return stereo_rig(rng, n, intrinsic),
        _ => {}
    }
    let dist = uniform(rng, 2.8, 3.6);
    let center = [0.0, 0.0, 0.35];
    let az0 = uniform(rng, 0.0, std::f64::consts::TAU);
    // (azimuth, elevation) in radians per view.
    let mut angles: Vec<(f64, f64)> = Vec::with_capacity(n);
    match layout {
        CameraLayout::Cap => {
            let spacing = uniform(rng, 8.0, 12.0);
            let cols = ((1.6 * n as f64).sqrt().ceil() as usize).clamp(1, n.max(1));
            let rows = n.div_ceil(cols).max(1);
            let e0 = uniform(rng, 20.0, 32.0);
            let row_step = if rows > 1 {
                spacing.min((72.0 - e0) / (rows - 1) as f64)
            } else {
                0.0
            };
            for i in 0..n {
                let (r, c) = (i / cols, i % cols);
                let c = if r % 2 == 1 { cols - 1 - c } else { c };
                let el = e0 + r as f64 * row_step + uniform(rng, -0.2, 0.2) * row_step.max(1.0);
                let az_step = spacing / libm::cos(el.to_radians()).max(0.3);
                let az = (c as f64 - 0.5 * (cols - 1) as f64) * az_step
                    + uniform(rng, -0.2, 0.2) * spacing;
                angles.push((az0 + az.to_radians(), el.clamp(10.0, 75.0).to_radians()));
            }
        }
        _ => {
            let spacing = uniform(rng, 7.0, 14.0).min(360.0 / n.max(1) as f64);
            let base = uniform(rng, 15.0, 40.0);
            let phase = uniform(rng, 0.0, std::f64::consts::TAU);
            for i in 0..n {
                let az = i as f64 * spacing + uniform(rng, -0.15, 0.15) * spacing;
                let el = base + 6.0 * libm::sin(phase + i as f64 * 0.7) + uniform(rng, -1.5, 1.5);
                angles.push((az0 + az.to_radians(), el.to_radians()));
            }
        }
    }
    let mut cameras = Vec::with_capacity(n);
    let mut targets = Vec::with_capacity(n);
    for (az, el) in angles {
        let r = dist * uniform(rng, 0.93, 1.07);
        let eye = [
            center[0] + r * libm::cos(el) * libm::cos(az),
            center[1] + r * libm::cos(el) * libm::sin(az),
            center[2] + r * libm::sin(el),
        ];
        let target = [
            center[0] + uniform(rng, -0.15, 0.15),
            center[1] + uniform(rng, -0.15, 0.15),
            center[2] + uniform(rng, -0.1, 0.1),
        ];
        let roll = uniform(rng, -3f64, 3.0).to_radians();
        cameras.push(camera_at(eye, target, roll, intrinsic));
        targets.push(target);
    }
    Rig {
        cameras,
        targets,
        layout,
        partner: vec![None; n],
    }
}

/// The camera at `eye` looking at `target`, rolled by `roll` radians.
fn camera_at(eye: Vec3, target: Vec3, roll: f64, intrinsic: Mat3) -> Camera {
    camera_with(look_at(eye, target, roll), eye, intrinsic)
}

/// The camera with world-to-camera rotation `rot` centred at `eye`.
fn camera_with(rot: Mat3, eye: Vec3, intrinsic: Mat3) -> Camera {
    let t = scale([dot(rot[0], eye), dot(rot[1], eye), dot(rot[2], eye)], -1.0);
    Camera::from_rt(rot, t, intrinsic)
}

/// A forward-moving sequence: a path from 3.4-3.9 units out towards the scene, passing it at
/// 1.7-2.3 units to one side, at eye height 0.35-1.2, each view looking 2-4 units ahead along the
/// path (bent towards the cluster, pitched 10-24 degrees down, so that the floor just ahead and
/// the far walls share the view) with a slight sway; the path length is spread over the views.
fn forward_rig(rng: &mut impl Rng, n: usize, intrinsic: Mat3) -> Rig {
    let az = uniform(rng, 0.0, std::f64::consts::TAU);
    let r0 = uniform(rng, 3.4, 3.9);
    let pass = uniform(rng, 1.7, 2.3) * if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let height = uniform(rng, 0.35, 1.2);
    // Start on the circle of radius r0, end beside the cluster at lateral offset `pass`.
    let (dir, side) = (
        [-libm::cos(az), -libm::sin(az), 0.0],
        [-libm::sin(az), libm::cos(az), 0.0],
    );
    let start = [-r0 * dir[0], -r0 * dir[1], height];
    let end = [
        pass * side[0],
        pass * side[1],
        height + uniform(rng, -0.2, 0.2),
    ];
    let ahead = uniform(rng, 2.0, 4.0);
    let pull = uniform(rng, 0.1, 0.4);
    let pitch = libm::tan(uniform(rng, 10f64, 24.0).to_radians());
    let mut cameras = Vec::with_capacity(n);
    let mut targets = Vec::with_capacity(n);
    for i in 0..n {
        let s = if n > 1 {
            i as f64 / (n - 1) as f64
        } else {
            0.0
        };
        let sway = 0.04 * libm::sin(5.0 * s + az);
        let eye = [
            start[0] + s * (end[0] - start[0]) + sway * side[0],
            start[1] + s * (end[1] - start[1]) + sway * side[1],
            start[2] + s * (end[2] - start[2]) + 0.02 * libm::cos(7.0 * s),
        ];
        let heading = normalize(sub(end, start));
        // Look ahead along the path, bent towards the scene centre.
        let to_centre = normalize(sub([0.0, 0.0, 0.4], eye));
        let flat = normalize([
            (1.0 - pull) * heading[0] + pull * to_centre[0],
            (1.0 - pull) * heading[1] + pull * to_centre[1],
            0.0,
        ]);
        let look = normalize([flat[0], flat[1], -pitch + uniform(rng, -0.03, 0.03)]);
        let target = [
            eye[0] + ahead * look[0],
            eye[1] + ahead * look[1],
            eye[2] + ahead * look[2],
        ];
        cameras.push(camera_at(
            eye,
            target,
            uniform(rng, -2f64, 2.0).to_radians(),
            intrinsic,
        ));
        targets.push(target);
    }
    Rig {
        cameras,
        targets,
        layout: CameraLayout::Forward,
        partner: vec![None; n],
    }
}

/// A stereo rig at `ceil(n / 2)` positions, 6-12 degrees apart on an arc of radius 2.6-3.6 around
/// the scene: the left camera looks at the scene, the right one is displaced along the left's
/// image x axis by a baseline of 3-8 % of the distance, with the same rotation up to a residual
/// of at most 0.15 degrees (nearly, not exactly, rectified, as calibrated rigs are).
fn stereo_rig(rng: &mut impl Rng, n: usize, intrinsic: Mat3) -> Rig {
    let positions = n.div_ceil(2);
    let dist = uniform(rng, 2.6, 3.6);
    let baseline = dist * uniform(rng, 0.03, 0.08);
    let az0 = uniform(rng, 0.0, std::f64::consts::TAU);
    let step = uniform(rng, 6.0, 12.0).to_radians();
    let el = uniform(rng, 12.0, 35.0).to_radians();
    let mut cameras = Vec::with_capacity(n);
    let mut targets = Vec::with_capacity(n);
    let mut partner = vec![None; n];
    for k in 0..positions {
        let az = az0 + k as f64 * step + uniform(rng, -0.1, 0.1) * step;
        let r = dist * uniform(rng, 0.95, 1.05);
        let eye = [
            r * libm::cos(el) * libm::cos(az),
            r * libm::cos(el) * libm::sin(az),
            0.35 + r * libm::sin(el),
        ];
        let target = [
            uniform(rng, -0.2, 0.2),
            uniform(rng, -0.2, 0.2),
            0.35 + uniform(rng, -0.1, 0.1),
        ];
        let left = camera_at(
            eye,
            target,
            uniform(rng, -2f64, 2.0).to_radians(),
            intrinsic,
        );
        cameras.push(left);
        targets.push(target);
        if cameras.len() == n {
            break;
        }
        // The right camera: same orientation, up to a tiny residual rotation.
        let rot = left.rotation();
        let residual = 0.15f64.to_radians();
        let tilt = super::math::rotation_z_then_x(
            uniform(rng, -residual, residual),
            uniform(rng, -residual, residual),
        );
        let rot_r = crate::linalg::mat_mul(&tilt, &rot);
        let eye_r = [
            eye[0] + baseline * rot[0][0],
            eye[1] + baseline * rot[0][1],
            eye[2] + baseline * rot[0][2],
        ];
        cameras.push(camera_with(rot_r, eye_r, intrinsic));
        targets.push([
            target[0] + baseline * rot[0][0],
            target[1] + baseline * rot[0][1],
            target[2] + baseline * rot[0][2],
        ]);
        let (l, r) = (cameras.len() - 2, cameras.len() - 1);
        partner[l] = Some(r);
        partner[r] = Some(l);
    }
    Rig {
        cameras,
        targets,
        layout: CameraLayout::Stereo,
        partner,
    }
}

/// The cam-file depth range of a view from its true depths (0 = no hit, skipped):
/// `d_min = 0.9 * q`, where `q` is the `percentile`-th percentile (0 = the minimum),
/// `d_max = 1.1 * max`, `num` hypotheses, interval `(d_max - d_min) / (num - 1)`.
/// `None` when the view has no valid depth.
pub fn depth_range<'a>(
    depth: impl IntoIterator<Item = &'a f64>,
    percentile: f64,
    num: usize,
) -> Option<DepthRange> {
    let mut valid: Vec<f64> = depth.into_iter().copied().filter(|&d| d > 0.0).collect();
    if valid.is_empty() {
        return None;
    }
    let max = valid.iter().copied().fold(f64::MIN, f64::max);
    let k = ((percentile.clamp(0.0, 100.0) / 100.0) * valid.len() as f64) as usize;
    let k = k.min(valid.len() - 1);
    let (_, q, _) = valid.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    let (d_min, d_max) = (0.9 * *q, 1.1 * max);
    let num = num.max(2) as f64;
    Some(DepthRange::new(
        d_min,
        (d_max - d_min) / (num - 1.0),
        num,
        d_max,
    ))
}

/// Whether world point `x` projects inside the image of `cam` (`[0, w) x [0, h)`, in front).
#[inline]
pub fn in_frame(cam: &Camera, x: Vec3, width: usize, height: usize) -> Option<(f64, f64, f64)> {
    let (u, v, z) = cam.project(x);
    (z > 0.0 && u >= 0.0 && v >= 0.0 && u < width as f64 && v < height as f64).then_some((u, v, z))
}

/// The colmap2mvsnet view-selection score of every ordered pair `[i][j]` (the official
/// `colmap2mvsnet.py`): over the surface `samples` seen by both views (in frame and unoccluded),
/// the sum of `exp(-(θ - θ0)² / (2σ²))`, θ the angle in degrees at the point between the rays to
/// the two centres, θ0 = 5, σ = 1 below θ0 and 10 above. The diagonal is 0. `culls` are the
/// cameras' [`CameraCull`]s.
pub fn pair_scores(
    scene: &Scene,
    cameras: &[Camera],
    culls: &[CameraCull],
    width: usize,
    height: usize,
    samples: &[Vec3],
) -> Vec<Vec<f64>> {
    let n = cameras.len();
    let centers: Vec<Vec3> = cameras.iter().map(|c| c.center()).collect();
    // [samples][views] visibility.
    let vis: Vec<Vec<bool>> = samples
        .par_iter()
        .map(|&x| {
            (0..n)
                .map(|j| match in_frame(&cameras[j], x, width, height) {
                    Some((u, v, _)) => scene.visible_among(centers[j], x, culls[j].at(u, v)),
                    None => false,
                })
                .collect()
        })
        .collect();
    (0..n)
        .into_par_iter()
        .map(|i| {
            let mut row = vec![0.0; n];
            for (x, v) in samples.iter().zip(&vis) {
                if !v[i] {
                    continue;
                }
                let a = sub(centers[i], *x);
                let na = norm(a);
                for j in 0..n {
                    if j == i || !v[j] {
                        continue;
                    }
                    let b = sub(centers[j], *x);
                    let cos = (dot(a, b) / (na * norm(b))).clamp(-1.0, 1.0);
                    let theta = libm::acos(cos).to_degrees();
                    let sigma = if theta <= 5.0 { 1.0 } else { 10.0 };
                    row[j] += libm::exp(-(theta - 5.0) * (theta - 5.0) / (2.0 * sigma * sigma));
                }
            }
            row
        })
        .collect()
}

/// The `max` best sources of each view by score, descending (ties by lower id), never itself;
/// a view with a stereo `partner` lists it first, whatever its score (a rectified pair is what a
/// stereo user matches; the colmap2mvsnet score, which prefers 5-degree angles, ranks the small
/// baseline low).
pub fn select_sources(
    scores: &[Vec<f64>],
    partner: &[Option<usize>],
    max: usize,
) -> Vec<Vec<(usize, f64)>> {
    scores
        .iter()
        .enumerate()
        .map(|(i, row)| {
            let mut s: Vec<(usize, f64)> = row
                .iter()
                .copied()
                .enumerate()
                .filter(|&(j, _)| j != i)
                .collect();
            s.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            if let Some(p) = partner.get(i).copied().flatten() {
                if let Some(k) = s.iter().position(|&(j, _)| j == p) {
                    let first = s.remove(k);
                    s.insert(0, first);
                }
            }
            s.truncate(max);
            s
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;

    #[test]
    fn look_at_centres_the_target() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
        for layout in [CameraLayout::Cap, CameraLayout::Orbit] {
            let rig = place_cameras(&mut rng, layout, 12, 64, 48, [45.0, 60.0]);
            for (cam, &g) in rig.cameras.iter().zip(&rig.targets) {
                let (u, v, z) = cam.project(g);
                let k = cam.intrinsic;
                assert!((u - k[0][2]).abs() < 1e-9 && (v - k[1][2]).abs() < 1e-9 && z > 2.0);
                // Image up is world up: a point above the target is higher in the image.
                let (_, v2, _) = cam.project([g[0], g[1], g[2] + 0.1]);
                assert!(v2 < v);
                let r = cam.rotation();
                let det = dot(r[0], cross(r[1], r[2]));
                assert!((det - 1.0).abs() < 1e-12);
            }
        }
    }

    #[test]
    fn depth_range_rule() {
        let d: Vec<f64> = (0..101)
            .map(|i| if i == 0 { 0.0 } else { i as f64 })
            .collect();
        let r = depth_range(&d, 0.0, 128).unwrap();
        assert!((r.start - 0.9).abs() < 1e-12);
        assert!((r.max.unwrap() - 110.0).abs() < 1e-12);
        assert!((r.start + r.interval * 127.0 - 110.0).abs() < 1e-9);
        assert!(depth_range(&[0.0; 4], 0.0, 128).is_none());
    }
}
