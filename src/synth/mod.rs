//! The scene generator: occlusion-heavy synthetic scenes with exact ground truth, written in the
//! BlendedMVS layout (the official `data/` loaders) so that every loader reads them.
//!
//! A scene is a closed textured room around 3-10 primitives (boxes at random orientations,
//! spheres, cylinders), with thin poles or planks between some cameras and the cluster. Materials
//! are procedural (noise, stripes, marble, checks, weak near-uniform fields, repetitive tiles and
//! grilles) or real photographs (`photo_dir`, see `scripts/fetch_photos.sh`), some dark, some
//! glossy (a Blinn-Phong highlight that moves with the viewer); some scenes are dimly lit.
//! Views are pinhole cameras on a spherical cap (like DTU), an orbit (like BlendedMVS), a
//! forward-moving sequence (near and far surfaces in one view), or a stereo rig of nearly
//! rectified pairs. Everything is ray cast exactly in f64: colour is the mean of a jittered
//! `n x n` grid of rays per pixel; each view then goes through its own camera response (exposure,
//! white balance, blur, gamma, sensor noise, JPEG quality); depth, normal and point colour come
//! from the one ray through the pixel centre.
//!
//! Per scene directory:
//! - `blended_images/%08d.jpg` (or `.png`), `cams/%08d_cam.txt` (4-number depth line
//!   `d_min Δ num d_max`: `d_min = 0.9 *` the minimum (or a chosen percentile) of the true depths,
//!   `d_max = 1.1 *` their maximum, `Δ = (d_max - d_min) / (num - 1)`), `cams/pair.txt` (top 10
//!   sources by the score of the official `colmap2mvsnet.py`), `rendered_depth_maps/%08d.pfm`
//!   (float32 z-depth along the optical axis of the pixel-centre ray, 0 where the ray hits nothing);
//! - `occlusion/%08d_%08d.png` for each reference and each of its top `min(10, N - 1)` sources:
//!   **255 = the reference pixel's surface point is visible in the source, 0 = it is occluded
//!   there, falls outside the source image, or the reference pixel has no depth**;
//! - `gt/points.ply`: every GT depth pixel of every view back-projected, thinned to one point per
//!   voxel (spacing in `gt/scene.json`, by default the median pixel footprint `depth / fx`), with
//!   the exact surface normal and the shaded colour; `gt/scene.json`: the [`SceneSummary`].
//!
//! A dataset directory ([`render_dataset`]) holds `scene_%03d` folders, `training_list.txt`,
//! `validation_list.txt` and `synth.json` (the parameters, the seed and the summaries).
//!
//! Determinism: scene `k` uses `ChaCha8Rng` seeded with `seed + k` (stream 0 for the scene, stream
//! `1 + view` for that view's exposure and noise); the supersampling jitter is a hash of the pixel;
//! transcendental functions come from the portable `libm` crate. Rayon splits rows, views and
//! pairs, but no result depends on the split, so the files are byte-identical on every machine.
mod cameras;
pub mod job;
mod math;
mod raycast;
mod scene;
mod textures;
mod writer;

use std::path::{Path, PathBuf};
use std::sync::Arc;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

pub use cameras::{
    depth_range, look_at, pair_scores, place_cameras, select_sources, CameraLayout, Rig,
};
pub use job::SynthJob;
pub use raycast::{render_view, CameraCull, Hit, ViewRender, CULL_TILE, NO_SURFACE};
pub use scene::{Lighting, Primitive, Room, Scene, Shape};
pub use textures::{Gloss, MaterialMix, Pattern, Photo, Texture};
pub use writer::{NOT_VISIBLE, VISIBLE};

use crate::{Error, Result};

/// Image file format of `blended_images/`.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum ImageFormat {
    /// `.jpg` (what BlendedMVS ships).
    Jpg,
    /// `.png` (lossless).
    Png,
}

impl ImageFormat {
    /// The file extension, without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            ImageFormat::Jpg => "jpg",
            ImageFormat::Png => "png",
        }
    }
}

/// What to render per scene. `Default` gives 20 views of 640x512, the demo's size.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SceneConfig {
    /// Views per scene (at least 2).
    pub views: usize,
    /// Image width in pixels (the network wants a multiple of 16 at inference; not enforced).
    pub width: usize,
    /// Image height in pixels.
    pub height: usize,
    /// Number of depth hypotheses written in the cam files.
    pub depth_num: usize,
    /// Percentile of the true depths that sets `d_min` (0 = the minimum).
    pub depth_min_percentile: f64,
    /// Image format.
    pub image_format: ImageFormat,
    /// Camera arrangement.
    pub layout: CameraLayout,
    /// In a dataset, scene `k` uses `layout_cycle[k % len]` instead of `layout` (empty: `layout`
    /// for every scene), e.g. one scene of each layout.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub layout_cycle: Vec<CameraLayout>,
    /// Horizontal field of view range in degrees (drawn once per scene).
    pub fov_deg: [f64; 2],
    /// Supersampling: `n x n` colour rays per pixel on a jittered grid (1 = one jittered ray).
    pub supersampling: usize,
    /// Gaussian sensor noise, standard deviation in 8-bit levels (0 = none); each view draws
    /// its own from `[0.5, 1.5] x` this.
    pub noise_sigma: f64,
    /// Per-view exposure gain drawn from `1 ± exposure_jitter` (0 = none).
    pub exposure_jitter: f64,
    /// Per-view, per-channel white-balance gains drawn from `1 ± white_balance_jitter`.
    pub white_balance_jitter: f64,
    /// Per-view display gamma drawn from `1 ± gamma_jitter` (8-bit = linear^(1/gamma)).
    pub gamma_jitter: f64,
    /// Probability that a view is blurred (defocus, shake).
    pub blur_probability: f64,
    /// Largest blur standard deviation in pixels (a blurred view draws from `[0.3, max]`).
    pub blur_sigma_max: f64,
    /// Per-view JPEG quality range `[lo, hi]` (JPEG images only).
    pub jpeg_quality: [u8; 2],
    /// Folder of photographs for photo textures (every .png/.jpg, by name); `None` = procedural
    /// textures only. `scripts/fetch_photos.sh` fills `data/photos`.
    pub photo_dir: Option<PathBuf>,
    /// Probability that a rich material is a photograph (with `photo_dir`).
    pub photo_probability: f64,
    /// Probability that a rich material is repetitive (tiles, grilles).
    pub repetitive_probability: f64,
    /// Probability that an object's or the floor's material is glossy.
    pub gloss_probability: f64,
    /// Probability that a material is dark (10-35 % of its albedo).
    pub dark_probability: f64,
    /// Probability that a scene is dimly lit (25-55 % of the light).
    pub dim_probability: f64,
    /// Fewest primitives per scene.
    pub min_primitives: usize,
    /// Most primitives per scene.
    pub max_primitives: usize,
    /// Probability that a scene has thin occluders (1-2 poles or planks) near its cameras.
    pub thin_occluder_probability: f64,
    /// Sources per reference in pair.txt (and occlusion masks written), capped at `views - 1`.
    pub max_sources: usize,
    /// Surface samples per view for the pair score.
    pub pair_samples_per_view: usize,
    /// Voxel spacing of `gt/points.ply` in scene units; `None` = the median pixel footprint.
    pub gt_spacing: Option<f64>,
}

impl Default for SceneConfig {
    fn default() -> Self {
        SceneConfig {
            views: 20,
            width: 640,
            height: 512,
            depth_num: 128,
            depth_min_percentile: 0.0,
            image_format: ImageFormat::Jpg,
            layout: CameraLayout::Mixed,
            layout_cycle: Vec::new(),
            fov_deg: [45.0, 60.0],
            supersampling: 2,
            noise_sigma: 2.0,
            exposure_jitter: 0.15,
            white_balance_jitter: 0.06,
            gamma_jitter: 0.15,
            blur_probability: 0.3,
            blur_sigma_max: 1.0,
            jpeg_quality: [75, 98],
            photo_dir: None,
            photo_probability: 0.4,
            repetitive_probability: 0.15,
            gloss_probability: 0.25,
            dark_probability: 0.08,
            dim_probability: 0.15,
            min_primitives: 3,
            max_primitives: 10,
            thin_occluder_probability: 0.7,
            max_sources: 10,
            pair_samples_per_view: 1024,
            gt_spacing: None,
        }
    }
}

impl SceneConfig {
    /// The first generator's look (procedural matte textures, no dark materials or dim scenes,
    /// a camera response of exposure and noise only, JPEG quality 95), with the other defaults.
    pub fn plain() -> SceneConfig {
        SceneConfig {
            exposure_jitter: 0.1,
            white_balance_jitter: 0.0,
            gamma_jitter: 0.0,
            blur_probability: 0.0,
            jpeg_quality: [95, 95],
            photo_dir: None,
            photo_probability: 0.0,
            repetitive_probability: 0.0,
            gloss_probability: 0.0,
            dark_probability: 0.0,
            dim_probability: 0.0,
            ..SceneConfig::default()
        }
    }

    /// Checks the values; `origin` names where they came from in the error.
    pub fn validate(&self, origin: &Path) -> Result<()> {
        let bad = |msg: String| {
            Err(Error::Config {
                path: origin.to_path_buf(),
                msg,
            })
        };
        if self.views < 2 {
            return bad(format!("views = {}: need at least 2", self.views));
        }
        if self.width == 0 || self.height == 0 {
            return bad(format!(
                "image size {}x{} is empty",
                self.width, self.height
            ));
        }
        if self.depth_num < 2 {
            return bad(format!("depth_num = {}: need at least 2", self.depth_num));
        }
        if !(0.0..=100.0).contains(&self.depth_min_percentile) {
            return bad(format!(
                "depth_min_percentile = {} is not in [0, 100]",
                self.depth_min_percentile
            ));
        }
        if !(1..=8).contains(&self.supersampling) {
            return bad(format!(
                "supersampling = {} is not in 1..=8",
                self.supersampling
            ));
        }
        if self.min_primitives == 0
            || self.min_primitives > self.max_primitives
            || self.max_primitives > 64
        {
            return bad(format!(
                "primitives {}..={} is not a non-empty range within 1..=64",
                self.min_primitives, self.max_primitives
            ));
        }
        let fov_ok = self
            .fov_deg
            .iter()
            .all(|f| f.is_finite() && *f > 1.0 && *f < 170.0);
        if !fov_ok {
            return bad(format!("fov_deg = {:?} must lie in (1, 170)", self.fov_deg));
        }
        let finite_nonneg = |v: f64| v.is_finite() && v >= 0.0;
        if !finite_nonneg(self.noise_sigma) || !(0.0..1.0).contains(&self.exposure_jitter) {
            return bad(format!(
                "noise_sigma = {} must be >= 0 and exposure_jitter = {} in [0, 1)",
                self.noise_sigma, self.exposure_jitter
            ));
        }
        for (name, p) in [
            ("thin_occluder_probability", self.thin_occluder_probability),
            ("blur_probability", self.blur_probability),
            ("photo_probability", self.photo_probability),
            ("repetitive_probability", self.repetitive_probability),
            ("gloss_probability", self.gloss_probability),
            ("dark_probability", self.dark_probability),
            ("dim_probability", self.dim_probability),
        ] {
            if !(0.0..=1.0).contains(&p) {
                return bad(format!("{name} = {p} is not in [0, 1]"));
            }
        }
        for (name, j) in [
            ("white_balance_jitter", self.white_balance_jitter),
            ("gamma_jitter", self.gamma_jitter),
        ] {
            if !(0.0..0.5).contains(&j) {
                return bad(format!("{name} = {j} is not in [0, 0.5)"));
            }
        }
        if !(self.blur_sigma_max.is_finite() && (0.0..=5.0).contains(&self.blur_sigma_max)) {
            return bad(format!(
                "blur_sigma_max = {} is not in [0, 5]",
                self.blur_sigma_max
            ));
        }
        let [q0, q1] = self.jpeg_quality;
        if q0 == 0 || q1 == 0 || q0 > 100 || q1 > 100 || q0 > q1 {
            return bad(format!(
                "jpeg_quality = [{q0}, {q1}] is not a range within 1..=100"
            ));
        }
        if self.max_sources == 0 || self.pair_samples_per_view == 0 {
            return bad("max_sources and pair_samples_per_view must be at least 1".into());
        }
        if let Some(s) = self.gt_spacing {
            if !(s.is_finite() && s > 0.0) {
                return bad(format!("gt_spacing = {s} must be positive"));
            }
        }
        Ok(())
    }

    /// Progress units of one scene, as counted by the `progress` callbacks: one per rendered view,
    /// then one each for the view selection, the occlusion masks and the GT point cloud.
    pub fn progress_units(&self) -> u64 {
        self.views as u64 + 3
    }
}

/// How much occlusion the scene has, over the reference pixels with depth and their top sources.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OcclusionStats {
    /// Reference pixels with depth, over all views.
    pub reference_pixels: u64,
    /// Fraction of them occluded (inside the source image but hidden) in at least one top source.
    pub occluded_in_any: f64,
    /// Fraction of them occluded or outside the image in at least one top source.
    pub invisible_in_any: f64,
    /// Mean over (reference, source) pairs of the fraction of occluded reference pixels.
    pub occluded_per_pair: f64,
    /// Mean over (reference, source) pairs of the fraction of reference pixels outside the source.
    pub outside_per_pair: f64,
}

/// One primitive as recorded in the summary.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PrimitiveInfo {
    /// "box", "sphere" or "cylinder".
    pub kind: String,
    /// World centre.
    pub center: [f64; 3],
    /// Bounding radius.
    pub bound_radius: f64,
    /// A thin occluder near the cameras.
    pub thin: bool,
    /// A weakly textured one.
    pub weak_texture: bool,
    /// The material's pattern ("noise", "stripes", "checks", "weak", "tiles", "grille", or
    /// "photo:NAME").
    #[serde(default)]
    pub material: String,
    /// A glossy material.
    #[serde(default)]
    pub glossy: bool,
}

/// What [`render_scene`] wrote.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct SceneSummary {
    /// The scene directory's name (relative, so the summary does not depend on where it was
    /// written).
    pub name: String,
    /// The scene's seed.
    pub seed: u64,
    /// Number of views.
    pub views: usize,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// The camera layout drawn.
    pub layout: CameraLayout,
    /// The primitives.
    pub primitives: Vec<PrimitiveInfo>,
    /// `[d_min, d_max]` written per view.
    pub depth_ranges: Vec<[f64; 2]>,
    /// Fraction of pixels, over all views, whose centre ray hits nothing (depth 0).
    pub empty_pixel_fraction: f64,
    /// Voxel spacing of gt/points.ply (scene units).
    pub gt_spacing: f64,
    /// Points in gt/points.ply.
    pub gt_points: usize,
    /// Occlusion statistics of the written masks.
    pub occlusion: OcclusionStats,
    /// Wall-clock seconds per stage (not written: the files must not depend on the machine).
    #[serde(skip)]
    pub seconds: StageSeconds,
}

/// Wall-clock seconds of the stages of [`render_scene`].
#[derive(Debug, Clone, Default, PartialEq)]
pub struct StageSeconds {
    /// Ray casting and writing images, depth maps and cams.
    pub render: f64,
    /// View selection and pair.txt.
    pub pairs: f64,
    /// Occlusion masks.
    pub masks: f64,
    /// The GT point cloud.
    pub points: f64,
}

/// The photographs of `cfg.photo_dir` (none without one).
pub fn load_photos(cfg: &SceneConfig) -> Result<Vec<Arc<Photo>>> {
    match &cfg.photo_dir {
        Some(dir) => Photo::read_dir(dir),
        None => Ok(Vec::new()),
    }
}

/// The material mix of `cfg` over `photos`.
pub fn material_mix<'a>(cfg: &SceneConfig, photos: &'a [Arc<Photo>]) -> MaterialMix<'a> {
    MaterialMix {
        photos,
        photo_probability: cfg.photo_probability,
        repetitive_probability: cfg.repetitive_probability,
        gloss_probability: cfg.gloss_probability,
        dark_probability: cfg.dark_probability,
    }
}

/// Builds the scene and its cameras for a seed (the geometry [`render_scene`] renders), with
/// photo textures drawn from `photos` (see [`load_photos`]).
pub fn build_scene(cfg: &SceneConfig, seed: u64, photos: &[Arc<Photo>]) -> (Scene, Rig) {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mix = material_mix(cfg, photos);
    let room = Room::random(&mut rng, &mix);
    let rig = place_cameras(
        &mut rng,
        cfg.layout,
        cfg.views,
        cfg.width,
        cfg.height,
        cfg.fov_deg,
    );
    let count = rng.random_range(cfg.min_primitives..=cfg.max_primitives);
    let centers: Vec<_> = rig.cameras.iter().map(|c| c.center()).collect();
    let place = scene::Placement {
        centers: &centers,
        targets: &rig.targets,
    };
    let primitives = scene::random_primitives(
        &mut rng,
        &room,
        count,
        cfg.thin_occluder_probability,
        &place,
        &mix,
    );
    let lighting = Lighting::random(&mut rng, cfg.dim_probability);
    (
        Scene {
            room,
            primitives,
            lighting,
        },
        rig,
    )
}

/// Renders one scene into `out_dir` (created if needed) and returns what it wrote.
/// `progress` is called with the number of units finished (see [`SceneConfig::progress_units`]).
pub fn render_scene_with_progress(
    cfg: &SceneConfig,
    seed: u64,
    out_dir: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<SceneSummary> {
    let photos = load_photos(cfg)?;
    render_scene_with_photos(cfg, seed, &photos, out_dir, progress)
}

/// [`render_scene_with_progress`] with the photographs already loaded (a dataset loads them once).
pub fn render_scene_with_photos(
    cfg: &SceneConfig,
    seed: u64,
    photos: &[Arc<Photo>],
    out_dir: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<SceneSummary> {
    cfg.validate(Path::new("<SceneConfig>"))?;
    let (scene, rig) = build_scene(cfg, seed, photos);
    writer::write_scene(cfg, seed, &scene, &rig, out_dir, progress)
}

/// Renders one scene into `out_dir` (see the module doc for the files).
pub fn render_scene(cfg: &SceneConfig, seed: u64, out_dir: &Path) -> Result<SceneSummary> {
    render_scene_with_progress(cfg, seed, out_dir, &|_| {})
}

/// The dataset-level record written to `DIR/synth.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DatasetSummary {
    /// Which program wrote it.
    pub generator: String,
    /// The base seed; scene `k` uses `seed + k`.
    pub seed: u64,
    /// The per-scene parameters.
    pub config: SceneConfig,
    /// Scene names in `training_list.txt`.
    pub training: Vec<String>,
    /// Scene names in `validation_list.txt`.
    pub validation: Vec<String>,
    /// One summary per scene, in order.
    pub scenes: Vec<SceneSummary>,
}

/// The name of scene `k`.
pub fn scene_name(k: usize) -> String {
    format!("scene_{k:03}")
}

/// Splits `k` scenes: the last ~10% (at least 1 when `k >= 2`) for validation; with one scene,
/// both lists name it.
pub fn split_scenes(k: usize) -> (Vec<String>, Vec<String>) {
    let names: Vec<String> = (0..k).map(scene_name).collect();
    if k <= 1 {
        return (names.clone(), names);
    }
    let n_val = ((k as f64 * 0.1).round() as usize).clamp(1, k - 1);
    let (train, val) = names.split_at(k - n_val);
    (train.to_vec(), val.to_vec())
}

/// Makes `out` ready for a new dataset. A folder that holds anything is refused (the files of an
/// earlier, larger dataset would stay beside the new ones) unless `overwrite`, which first removes
/// what the generator writes there (`scene_NNN` folders, the two lists, `synth.json`); other
/// files stay. Returns how many entries were removed.
pub fn prepare_output(out: &Path, overwrite: bool) -> Result<usize> {
    let Ok(entries) = std::fs::read_dir(out) else {
        return Ok(0);
    };
    let mut names: Vec<String> = entries
        .map(|e| e.map(|e| e.file_name().to_string_lossy().into_owned()))
        .collect::<std::io::Result<_>>()
        .map_err(|e| Error::io(out, e))?;
    names.sort();
    if names.is_empty() {
        return Ok(0);
    }
    if !overwrite {
        return Err(Error::invalid(
            out,
            format!(
                "is not empty ({} entries, e.g. {}): an earlier dataset's files would stay beside \
                 the new ones; add --overwrite to replace the generator's files there, or choose \
                 an empty --out",
                names.len(),
                names[0]
            ),
        ));
    }
    let ours = |n: &str| {
        n == "training_list.txt"
            || n == "validation_list.txt"
            || n == "synth.json"
            || n.strip_prefix("scene_")
                .is_some_and(|k| k.len() >= 3 && k.bytes().all(|b| b.is_ascii_digit()))
    };
    let mut removed = 0;
    for n in names.iter().filter(|n| ours(n)) {
        let p = out.join(n);
        let r = if p.is_dir() {
            std::fs::remove_dir_all(&p)
        } else {
            std::fs::remove_file(&p)
        };
        r.map_err(|e| Error::io(&p, e))?;
        removed += 1;
    }
    Ok(removed)
}

/// Renders `scenes` scenes into `out` (BlendedMVS layout, see the module doc) with the lists and
/// `synth.json`. `progress` gets the units finished so far over all scenes.
pub fn render_dataset(
    cfg: &SceneConfig,
    scenes: usize,
    seed: u64,
    out: &Path,
    progress: &(dyn Fn(u64) + Sync),
) -> Result<DatasetSummary> {
    if scenes == 0 {
        return Err(Error::Msg("render_dataset: need at least one scene".into()));
    }
    cfg.validate(Path::new("<SceneConfig>"))?;
    let photos = load_photos(cfg)?;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let mut summaries = Vec::with_capacity(scenes);
    for k in 0..scenes {
        let base = k as u64 * cfg.progress_units();
        let tick = |n: u64| progress(base + n);
        let dir = out.join(scene_name(k));
        let scene_cfg = match cfg.layout_cycle.get(k % cfg.layout_cycle.len().max(1)) {
            Some(&layout) => SceneConfig {
                layout,
                ..cfg.clone()
            },
            None => cfg.clone(),
        };
        summaries.push(render_scene_with_photos(
            &scene_cfg,
            seed.wrapping_add(k as u64),
            &photos,
            &dir,
            &tick,
        )?);
    }
    let (training, validation) = split_scenes(scenes);
    let list = |names: &[String]| names.iter().map(|n| format!("{n}\n")).collect::<String>();
    for (file, names) in [
        ("training_list.txt", &training),
        ("validation_list.txt", &validation),
    ] {
        let text = list(names);
        let path = out.join(file);
        crate::io::atomic_write(&path, |w| std::io::Write::write_all(w, text.as_bytes()))?;
    }
    let summary = DatasetSummary {
        generator: format!("vismvs-synth {}", env!("CARGO_PKG_VERSION")),
        seed,
        config: cfg.clone(),
        training,
        validation,
        scenes: summaries,
    };
    writer::write_json(&out.join("synth.json"), &summary)?;
    Ok(summary)
}
