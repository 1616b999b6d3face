//! Writes a rendered scene: images, cams, depth maps, pair.txt, occlusion masks, GT points.
use std::collections::HashSet;
use std::hash::{BuildHasherDefault, Hasher};
use std::path::Path;

use image::{GrayImage, RgbImage};
use ndarray::{Array2, ArrayView2, ArrayViewMut2, Zip};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::Serialize;

use super::cameras::{depth_range, in_frame, pair_scores, select_sources, Rig};
use super::math::{hash64, hash_combine, normal, uniform};
use super::raycast::{render_view, CameraCull, ViewRender, CULL_TILE};
use super::scene::{Scene, Shape};
use super::textures::Pattern;
use super::{OcclusionStats, PrimitiveInfo, SceneConfig, SceneSummary};
use crate::camera::{Camera, Vec3};
use crate::io::cam::write_cam;
use crate::io::image::{write_gray, write_rgb_with_quality};
use crate::io::pair::{write_pair, PairEntry, PairList};
use crate::io::pfm::write_pfm_map;
use crate::io::ply::{write_ply, PointCloud};
use crate::io::{atomic_write, Map};
use crate::{Error, Result};

/// Mask value of a reference pixel whose surface point the source sees.
pub const VISIBLE: u8 = 255;
/// Mask value of a reference pixel occluded in the source, outside it, or without depth.
pub const NOT_VISIBLE: u8 = 0;

/// Writes `value` as pretty JSON, atomically.
pub fn write_json(path: &Path, value: &impl Serialize) -> Result<()> {
    let text = serde_json::to_string_pretty(value)
        .map_err(|e| Error::Msg(format!("{}: {e}", path.display())))?;
    atomic_write(path, |w| std::io::Write::write_all(w, text.as_bytes()))
}

fn create_dir(dir: &Path) -> Result<()> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))
}

/// The camera response of one view, drawn from the view's own stream (`1 + view`) of the scene
/// seed, in this order.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Response {
    /// Exposure gain.
    gain: f64,
    /// Per-channel white-balance gains.
    white_balance: [f64; 3],
    /// Display gamma: 8-bit value = linear^(1 / gamma).
    gamma: f64,
    /// Gaussian blur (defocus, shake) standard deviation in pixels, 0 = sharp.
    blur_sigma: f64,
    /// Sensor noise standard deviation on the [0, 1] scale.
    noise_sigma: f64,
    /// JPEG quality of the written image.
    jpeg_quality: u8,
}

impl Response {
    fn draw(rng: &mut ChaCha8Rng, cfg: &SceneConfig) -> Response {
        let gain = 1.0 + uniform(rng, -cfg.exposure_jitter, cfg.exposure_jitter);
        let wb = cfg.white_balance_jitter;
        let white_balance = std::array::from_fn(|_| 1.0 + uniform(rng, -wb, wb));
        let gamma = 1.0 + uniform(rng, -cfg.gamma_jitter, cfg.gamma_jitter);
        let blur_sigma = if rng.random_bool(cfg.blur_probability) {
            uniform(rng, 0.3, cfg.blur_sigma_max.max(0.3))
        } else {
            0.0
        };
        let noise_sigma = cfg.noise_sigma * uniform(rng, 0.5, 1.5) / 255.0;
        let [q0, q1] = cfg.jpeg_quality;
        let jpeg_quality = rng.random_range(q0.min(q1)..=q0.max(q1));
        Response {
            gain,
            white_balance,
            gamma,
            blur_sigma,
            noise_sigma,
            jpeg_quality,
        }
    }
}

/// Separable Gaussian blur of an RGB image `[H, W]`, edges clamped.
fn gaussian_blur(img: &mut Array2<[f64; 3]>, sigma: f64) {
    let radius = (3.0 * sigma).ceil() as i64;
    let mut kernel: Vec<f64> = (-radius..=radius)
        .map(|i| libm::exp(-((i * i) as f64) / (2.0 * sigma * sigma)))
        .collect();
    let total: f64 = kernel.iter().sum();
    kernel.iter_mut().for_each(|k| *k /= total);
    let mut tmp = Array2::from_elem(img.dim(), [0.0; 3]);
    blur_axis(img.view(), tmp.view_mut(), &kernel, radius, true);
    blur_axis(tmp.view(), img.view_mut(), &kernel, radius, false);
}

/// One pass of [`gaussian_blur`]: `dst = kernel * src` along x (`horizontal`) or y, edges clamped.
fn blur_axis(
    src: ArrayView2<[f64; 3]>,
    dst: ArrayViewMut2<[f64; 3]>,
    kernel: &[f64],
    radius: i64,
    horizontal: bool,
) {
    let (h, w) = src.dim();
    let clamp = |v: i64, n: usize| v.clamp(0, n as i64 - 1) as usize;
    Zip::indexed(dst).for_each(|(y, x), out| {
        *out = std::array::from_fn(|c| {
            kernel
                .iter()
                .enumerate()
                .map(|(k, wt)| {
                    let o = k as i64 - radius;
                    let (sx, sy) = if horizontal {
                        (clamp(x as i64 + o, w), y)
                    } else {
                        (x, clamp(y as i64 + o, h))
                    };
                    wt * src[[sy, sx]][c]
                })
                .sum()
        });
    });
}

/// The 8-bit image of a render through the view's [`Response`]: exposure and white balance,
/// blur, gamma, then Gaussian sensor noise; also returns the JPEG quality to write it with.
fn finish_image(
    r: &ViewRender,
    cfg: &SceneConfig,
    seed: u64,
    view: usize,
) -> Result<(RgbImage, u8)> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    rng.set_stream(1 + view as u64);
    let resp = Response::draw(&mut rng, cfg);
    let (h, w) = r.color.dim();
    let mut lin = r.color.map(|c| {
        std::array::from_fn(|k| (c[k] as f64 * resp.gain * resp.white_balance[k]).clamp(0.0, 1.0))
    });
    if resp.blur_sigma > 0.0 {
        gaussian_blur(&mut lin, resp.blur_sigma);
    }
    let inv_gamma = 1.0 / resp.gamma;
    let mut buf = Vec::with_capacity(3 * lin.len());
    // Row-major (y, x, channel) order: the noise draws follow it.
    for &v in lin.iter().flatten() {
        let n = if resp.noise_sigma > 0.0 {
            resp.noise_sigma * normal(&mut rng)
        } else {
            0.0
        };
        let g = if v > 0.0 {
            libm::pow(v, inv_gamma)
        } else {
            0.0
        };
        buf.push(((g + n) * 255.0 + 0.5).clamp(0.0, 255.0) as u8);
    }
    let img = RgbImage::from_raw(w as u32, h as u32, buf)
        .ok_or_else(|| Error::Msg(format!("view {view}: image buffer of the wrong size")))?;
    Ok((img, resp.jpeg_quality))
}

/// Surface points for the view-selection score: pixel centres on a grid of about
/// `per_view` pixels in every view, back-projected with their true depth.
fn pair_samples(renders: &[ViewRender], cams: &[Camera], per_view: usize) -> Vec<Vec3> {
    let mut out = Vec::new();
    for (r, cam) in renders.iter().zip(cams) {
        let (height, width) = r.depth.dim();
        let stride = (((width * height) as f64 / per_view as f64).sqrt().floor() as usize).max(1);
        for y in (stride / 2..height).step_by(stride) {
            for x in (stride / 2..width).step_by(stride) {
                let d = r.depth[[y, x]];
                if d > 0.0 {
                    out.push(cam.unproject(x as f64 + 0.5, y as f64 + 0.5, d));
                }
            }
        }
    }
    out
}

/// Per-reference result of the visibility test against its sources.
struct RefVisibility {
    valid: u64,
    occluded_any: u64,
    invisible_any: u64,
    /// Per source: (occluded, outside) counts.
    per_source: Vec<(u64, u64)>,
}

/// Computes and writes the occlusion masks of reference `r` against `sources`
/// (`occlusion/{r:08}_{s:08}.png`, [`VISIBLE`] / [`NOT_VISIBLE`]). A reference pixel's surface
/// point `X` (pixel centre at its true depth) is visible in source `s` when it projects inside the
/// source image, in front of it, and the segment from the source centre to `X` meets no primitive.
fn occlusion_masks(
    scene: &Scene,
    cams: &[Camera],
    culls: &[CameraCull],
    render: &ViewRender,
    r: usize,
    sources: &[(usize, f64)],
    dir: &Path,
) -> Result<RefVisibility> {
    let (h, w) = render.depth.dim();
    let mut masks = vec![Array2::from_elem((h, w), NOT_VISIBLE); sources.len()];
    let mut out = RefVisibility {
        valid: 0,
        occluded_any: 0,
        invisible_any: 0,
        per_source: vec![(0, 0); sources.len()],
    };
    let centers: Vec<Vec3> = sources.iter().map(|&(s, _)| cams[s].center()).collect();
    Zip::indexed(&render.depth).for_each(|(y, x), &d| {
        if d <= 0.0 {
            return;
        }
        out.valid += 1;
        let p = cams[r].unproject(x as f64 + 0.5, y as f64 + 0.5, d);
        let (mut occluded, mut invisible) = (false, false);
        for (k, &(s, _)) in sources.iter().enumerate() {
            let Some((u, v, _)) = in_frame(&cams[s], p, w, h) else {
                out.per_source[k].1 += 1;
                invisible = true;
                continue;
            };
            if scene.visible_among(centers[k], p, culls[s].at(u, v)) {
                masks[k][[y, x]] = VISIBLE;
            } else {
                out.per_source[k].0 += 1;
                occluded = true;
                invisible = true;
            }
        }
        out.occluded_any += u64::from(occluded);
        out.invisible_any += u64::from(invisible);
    });
    for (mask, &(s, _)) in masks.into_iter().zip(sources) {
        let img = GrayImage::from_raw(w as u32, h as u32, mask.into_raw_vec_and_offset().0)
            .ok_or_else(|| Error::Msg("occlusion mask of the wrong size".into()))?;
        write_gray(&dir.join(format!("{r:08}_{s:08}.png")), &img)?;
    }
    Ok(out)
}

/// A fast, fixed hasher for voxel keys (the thinning keeps insertion order, so the hash only has to
/// be quick, not random).
#[derive(Default)]
struct VoxelHasher(u64);

impl Hasher for VoxelHasher {
    fn write(&mut self, bytes: &[u8]) {
        for &b in bytes {
            self.0 = hash64(self.0 ^ b as u64);
        }
    }
    fn write_i64(&mut self, i: i64) {
        self.0 = (self.0.rotate_left(23) ^ i as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    }
    fn finish(&self) -> u64 {
        hash64(self.0)
    }
}

/// The median pixel footprint `depth / fx` over all pixels with depth.
fn median_footprint(renders: &[ViewRender], cams: &[Camera]) -> f64 {
    let mut f: Vec<f64> = renders
        .iter()
        .zip(cams)
        .flat_map(|(r, c)| {
            let fx = c.intrinsic[0][0];
            r.depth.iter().filter(|&&d| d > 0.0).map(move |&d| d / fx)
        })
        .collect();
    if f.is_empty() {
        return 0.0;
    }
    let k = f.len() / 2;
    let (_, m, _) = f.select_nth_unstable_by(k, |a, b| a.total_cmp(b));
    *m
}

/// Back-projects every pixel with depth of every view and keeps the first point (in view, row,
/// column order) of each `spacing`-sized voxel, with its exact normal and shaded colour.
fn gt_points(scene: &Scene, renders: &[ViewRender], cams: &[Camera], spacing: f64) -> PointCloud {
    let mut seen: HashSet<(i64, i64, i64), BuildHasherDefault<VoxelHasher>> = HashSet::default();
    // (view, [y, x], world point) of the first point in each voxel.
    let mut kept: Vec<(usize, [usize; 2], Vec3)> = Vec::new();
    for (v, (r, cam)) in renders.iter().zip(cams).enumerate() {
        // [H, W] world points of this view (None where there is no depth).
        let xs = Zip::indexed(&r.depth).par_map_collect(|(y, x), &d| {
            (d > 0.0).then(|| cam.unproject(x as f64 + 0.5, y as f64 + 0.5, d))
        });
        Zip::indexed(&xs).for_each(|(y, x), &p| {
            let Some(p) = p else { return };
            let key = (
                (p[0] / spacing).floor() as i64,
                (p[1] / spacing).floor() as i64,
                (p[2] / spacing).floor() as i64,
            );
            if seen.insert(key) {
                kept.push((v, [y, x], p));
            }
        });
    }
    let colors = kept
        .par_iter()
        .map(|&(v, i, p)| {
            let n = renders[v].normal[i].map(f64::from);
            let c = scene.surface_color(renders[v].surface[i] as usize, p, n);
            c.map(|v| (v * 255.0 + 0.5).clamp(0.0, 255.0) as u8)
        })
        .collect();
    PointCloud {
        points: kept.iter().map(|&(_, _, p)| p.map(|c| c as f32)).collect(),
        normals: Some(kept.iter().map(|&(v, i, _)| renders[v].normal[i]).collect()),
        colors: Some(colors),
    }
}

fn primitive_info(scene: &Scene) -> Vec<PrimitiveInfo> {
    scene
        .primitives
        .iter()
        .map(|p| PrimitiveInfo {
            kind: match p.shape {
                Shape::Box { .. } => "box",
                Shape::Sphere { .. } => "sphere",
                Shape::Cylinder { .. } => "cylinder",
            }
            .to_string(),
            center: p.center,
            bound_radius: p.bound_radius,
            thin: p.thin,
            weak_texture: p.texture.pattern == Pattern::Weak,
            material: match &p.texture.pattern {
                Pattern::Noise => "noise".to_string(),
                Pattern::Stripes { .. } => "stripes".to_string(),
                Pattern::Checks => "checks".to_string(),
                Pattern::Weak => "weak".to_string(),
                Pattern::Tiles { .. } => "tiles".to_string(),
                Pattern::Grille { .. } => "grille".to_string(),
                Pattern::Photo { photo, .. } => format!("photo:{}", photo.name),
            },
            glossy: p.texture.gloss.is_some(),
        })
        .collect()
}

/// Renders every view of `scene` and writes the whole scene directory (see the module doc).
pub fn write_scene(
    cfg: &SceneConfig,
    seed: u64,
    scene: &Scene,
    rig: &Rig,
    dir: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<SceneSummary> {
    let (w, h, n) = (cfg.width, cfg.height, cfg.views);
    let cams = &rig.cameras;
    let sub = |name: &str| dir.join(name);
    for name in [
        "blended_images",
        "cams",
        "rendered_depth_maps",
        "occlusion",
        "gt",
    ] {
        create_dir(&sub(name))?;
    }

    let mut seconds = super::StageSeconds::default();
    let mut clock = std::time::Instant::now();
    let mut lap = || {
        let t = clock.elapsed().as_secs_f64();
        clock = std::time::Instant::now();
        t
    };
    let (renders, depth_ranges, empty) = render_views(cfg, seed, scene, cams, dir, progress)?;
    seconds.render = lap();
    let samples = pair_samples(&renders, cams, cfg.pair_samples_per_view);
    let culls: Vec<CameraCull> = cams
        .par_iter()
        .map(|c| CameraCull::new(scene, c, w, h, CULL_TILE))
        .collect();
    let scores = pair_scores(scene, cams, &culls, w, h, &samples);
    let sources = select_sources(&scores, &rig.partner, cfg.max_sources.min(n - 1));
    let pairs = PairList {
        entries: sources
            .iter()
            .enumerate()
            .map(|(ref_id, s)| PairEntry {
                ref_id,
                sources: s.clone(),
            })
            .collect(),
    };
    write_pair(&sub("cams").join("pair.txt"), &pairs)?;
    progress(n as u64 + 1);
    seconds.pairs = lap();

    let occ_dir = sub("occlusion");
    let vis: Vec<RefVisibility> = (0..n)
        .into_par_iter()
        .map(|r| occlusion_masks(scene, cams, &culls, &renders[r], r, &sources[r], &occ_dir))
        .collect::<Result<_>>()?;
    let occlusion = occlusion_stats(&vis);
    progress(n as u64 + 2);
    seconds.masks = lap();

    let spacing = cfg
        .gt_spacing
        .unwrap_or_else(|| median_footprint(&renders, cams));
    let cloud = gt_points(scene, &renders, cams, spacing);
    write_ply(&sub("gt").join("points.ply"), &cloud)?;
    seconds.points = lap();

    let summary = SceneSummary {
        name: dir
            .file_name()
            .map(|s| s.to_string_lossy().into_owned())
            .unwrap_or_default(),
        seed,
        views: n,
        width: w,
        height: h,
        layout: rig.layout,
        primitives: primitive_info(scene),
        depth_ranges,
        empty_pixel_fraction: empty as f64 / (n * w * h) as f64,
        gt_spacing: spacing,
        gt_points: cloud.points.len(),
        occlusion,
        seconds,
    };
    write_json(&sub("gt").join("scene.json"), &summary)?;
    progress(n as u64 + 3);
    Ok(summary)
}

/// Renders and writes every view (image, depth, camera); returns the renders, each view's
/// depth range `[start, max]` and the number of empty pixels.
#[allow(clippy::type_complexity)]
fn render_views(
    cfg: &SceneConfig,
    seed: u64,
    scene: &Scene,
    cams: &[Camera],
    dir: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<(Vec<ViewRender>, Vec<[f64; 2]>, usize)> {
    let (w, h, n) = (cfg.width, cfg.height, cams.len());
    let sub = |name: &str| dir.join(name);
    let mut renders = Vec::with_capacity(n);
    let mut depth_ranges = Vec::with_capacity(n);
    let mut empty = 0usize;
    for (i, cam) in cams.iter().enumerate() {
        let r = render_view(
            scene,
            cam,
            w,
            h,
            cfg.supersampling,
            hash_combine(&[seed, i as u64, 0x5CA1AB1E]),
        );
        let (img, quality) = finish_image(&r, cfg, seed, i)?;
        write_rgb_with_quality(
            &sub("blended_images").join(format!("{i:08}.{}", cfg.image_format.extension())),
            &img,
            quality,
        )?;
        let map = Map::from(r.depth.mapv(|d| d as f32));
        write_pfm_map(
            &sub("rendered_depth_maps").join(format!("{i:08}.pfm")),
            &map,
        )?;
        let range = depth_range(&r.depth, cfg.depth_min_percentile, cfg.depth_num)
            .ok_or_else(|| Error::Msg(format!("{}: view {i} sees nothing", dir.display())))?;
        write_cam(&sub("cams").join(format!("{i:08}_cam.txt")), cam, &range)?;
        depth_ranges.push([range.start, range.max.unwrap_or(range.start)]);
        empty += r.depth.iter().filter(|&&d| d <= 0.0).count();
        renders.push(r);
        progress(i as u64 + 1);
    }

    Ok((renders, depth_ranges, empty))
}

/// The scene's occlusion statistics from each reference view's visibility counts.
fn occlusion_stats(vis: &[RefVisibility]) -> OcclusionStats {
    let valid: u64 = vis.iter().map(|v| v.valid).sum();
    let frac = |a: u64, b: u64| if b == 0 { 0.0 } else { a as f64 / b as f64 };
    let pair_fracs: Vec<(f64, f64)> = vis
        .iter()
        .flat_map(|v| {
            v.per_source
                .iter()
                .map(|&(o, x)| (frac(o, v.valid), frac(x, v.valid)))
        })
        .collect();
    let mean = |f: &dyn Fn(&(f64, f64)) -> f64| {
        if pair_fracs.is_empty() {
            0.0
        } else {
            pair_fracs.iter().map(f).sum::<f64>() / pair_fracs.len() as f64
        }
    };
    OcclusionStats {
        reference_pixels: valid,
        occluded_in_any: frac(vis.iter().map(|v| v.occluded_any).sum(), valid),
        invisible_in_any: frac(vis.iter().map(|v| v.invisible_any).sum(), valid),
        occluded_per_pair: mean(&|p| p.0),
        outside_per_pair: mean(&|p| p.1),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The blur keeps a constant image and the total of an impulse, and spreads the impulse with
    /// the requested variance.
    #[test]
    fn gaussian_blur_moments() {
        let (w, h, sigma) = (21, 19, 1.3);
        let mut flat = Array2::from_elem((h, w), [0.4; 3]);
        gaussian_blur(&mut flat, sigma);
        assert!(flat.iter().flatten().all(|v| (v - 0.4).abs() < 1e-12));
        let mut img = Array2::from_elem((h, w), [0.0; 3]);
        img[[9, 10]][1] = 1.0;
        gaussian_blur(&mut img, sigma);
        let (mut total, mut var_x) = (0.0, 0.0);
        for ((_, x), v) in img.indexed_iter() {
            total += v[1];
            var_x += v[1] * ((x as f64 - 10.0).powi(2));
        }
        assert!(img.iter().all(|v| v[0] == 0.0), "channels stay apart");
        assert!((total - 1.0).abs() < 1e-12);
        // The sampled, truncated (3 sigma) Gaussian's variance is within 2 % of sigma^2.
        assert!(
            (var_x - sigma * sigma).abs() < 0.02 * sigma * sigma,
            "{var_x}"
        );
    }

    /// Each view's response is drawn from its own stream: reproducible, different across views,
    /// within the configured ranges; `plain` gives the first generator's fixed response.
    #[test]
    fn responses_are_per_view_and_in_range() {
        let cfg = SceneConfig::default();
        let draw = |view: u64| {
            let mut rng = ChaCha8Rng::seed_from_u64(42);
            rng.set_stream(1 + view);
            Response::draw(&mut rng, &cfg)
        };
        assert_eq!(draw(3), draw(3));
        assert_ne!(draw(3), draw(4));
        let mut blurred = 0;
        for v in 0..200 {
            let r = draw(v);
            assert!((r.gain - 1.0).abs() <= cfg.exposure_jitter);
            assert!(r
                .white_balance
                .iter()
                .all(|g| (g - 1.0).abs() <= cfg.white_balance_jitter));
            assert!((r.gamma - 1.0).abs() <= cfg.gamma_jitter);
            assert!((cfg.jpeg_quality[0]..=cfg.jpeg_quality[1]).contains(&r.jpeg_quality));
            blurred += usize::from(r.blur_sigma > 0.0);
        }
        // blur_probability 0.3 of 200 views: 60 expected, far outside 30..=90 only if broken.
        assert!((30..=90).contains(&blurred), "{blurred}");
        let plain = SceneConfig::plain();
        let mut rng = ChaCha8Rng::seed_from_u64(42);
        let r = Response::draw(&mut rng, &plain);
        assert_eq!((r.gamma, r.blur_sigma, r.jpeg_quality), (1.0, 0.0, 95));
        assert_eq!(r.white_balance, [1.0; 3]);
    }
}
