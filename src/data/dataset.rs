//! One dataset type for every layout: scenes -> (light) -> reference views in pair-file order.
use std::path::{Path, PathBuf};

use image::{GrayImage, RgbImage};
use rand::seq::index::sample as sample_indices;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use tch::Tensor;

use super::config::{DatasetConfig, Mode, Size};
use super::layout::{self, Fill, Layout, LayoutPaths, TNT_ADVANCED, TNT_INTERMEDIATE};
use super::transform::{self, Augmentation, Geometry};
use crate::io::pair::{PairEntry, PairList};
use crate::{Camera, DepthRange, Error, Result};

/// A scene: its folder and pair list.
#[derive(Debug, Clone)]
pub struct Scene {
    /// The name as listed (`""` for a general layout whose root is the scene).
    pub name: String,
    /// The folder the layout's templates are relative to.
    pub dir: PathBuf,
    /// The pair file.
    pub pair_path: PathBuf,
    /// Its records, in file order.
    pub pairs: PairList,
}

/// One reference view of the dataset.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Item {
    /// Index into [`MvsDataset::scenes`].
    pub scene: usize,
    /// DTU light, for layouts with `{light}`.
    pub light: Option<usize>,
    /// The reference view id.
    pub ref_id: usize,
    /// Its record in the scene's pair list.
    pub record: usize,
}

/// Where one view's files are.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ViewFiles {
    /// The image found (`.jpg` or `.png`, ...).
    pub image: PathBuf,
    /// The camera file found.
    pub cam: PathBuf,
    /// The GT depth map, when the layout has one (it may not exist in test mode).
    pub depth: Option<PathBuf>,
}

/// Everything about a sample except its tensors.
#[derive(Debug, Clone, PartialEq)]
pub struct SampleMeta {
    /// Scene name.
    pub scene: String,
    /// DTU light.
    pub light: Option<usize>,
    /// Reference view id.
    pub ref_id: usize,
    /// The source view ids used, in order.
    pub source_ids: Vec<usize>,
    /// Fewer than `num_src` sources were available (only with `allow_fewer` in test mode).
    pub fewer_sources: bool,
    /// Reference first, then sources: cameras after resize and crop, depth ranges resolved
    /// (interval scale applied, num and max filled).
    pub cameras: Vec<(Camera, DepthRange)>,
    /// How the reference image was resized and cropped (or padded).
    pub geometry: Geometry,
    /// The reference image file.
    pub image_path: PathBuf,
}

/// One item as the network takes it.
#[derive(Debug)]
pub struct Sample {
    /// What it is and how it was made.
    pub meta: SampleMeta,
    /// `[V+1, 3, H, W]` float, reference first, BGR, ImageNet-normalised.
    pub images: Tensor,
    /// `[V+1, 2, 4, 4]` float, the official camera layout (`load_cam` in the official
    /// `utils/io_utils.py`).
    pub cams: Tensor,
    /// `[1, H, W]` GT depth (0 = invalid), bilinearly resized like the official loader.
    pub gt: Option<Tensor>,
    /// `[V, 1, H, W]`, 1 where the reference pixel is visible in that source.
    pub occlusion: Option<Tensor>,
}

impl Sample {
    /// `[3, H, W]`.
    pub fn ref_image(&self) -> Tensor {
        self.images.get(0)
    }
    /// `[V, 3, H, W]`.
    pub fn source_images(&self) -> Tensor {
        let v = self.images.size()[0] - 1;
        self.images.narrow(0, 1, v)
    }
}

/// An MVS dataset whose folder layout is data ([`LayoutPaths`]).
#[derive(Debug, Clone)]
pub struct MvsDataset {
    cfg: DatasetConfig,
    paths: LayoutPaths,
    scenes: Vec<Scene>,
    items: Vec<Item>,
}

/// The RNG of one sample: the same (seed, epoch, index) always gives the same draws, whichever
/// thread loads it.
pub fn sample_rng(seed: u64, epoch: u64, index: usize) -> ChaCha8Rng {
    let mut key = [0u8; 32];
    key[..8].copy_from_slice(&seed.to_le_bytes());
    key[8..16].copy_from_slice(&epoch.to_le_bytes());
    key[16..24].copy_from_slice(&(index as u64).to_le_bytes());
    key[24..].copy_from_slice(b"mvs-data");
    ChaCha8Rng::from_seed(key)
}

impl MvsDataset {
    /// Lists the scenes and reads their pair files.
    pub fn new(cfg: DatasetConfig) -> Result<Self> {
        cfg.validate()?;
        let paths = cfg.layout_paths();
        let names = scene_names(&cfg, &paths)?;
        let lights: Vec<Option<usize>> = if layout::uses(&paths.image, "light")
            || layout::uses(&paths.cam, "light")
        {
            if cfg.lights.is_empty() {
                return Err(Error::Msg(
                    "data config: the image template uses {light}: list `lights` (DTU: 0-6)".into(),
                ));
            }
            cfg.lights.iter().map(|&l| Some(l)).collect()
        } else {
            vec![None]
        };
        let mut scenes = Vec::new();
        let mut items = Vec::new();
        for name in names {
            let fill = Fill {
                scene: &name,
                ..Fill::default()
            };
            let dir = cfg.root.join(layout::expand(&paths.scene_dir, &fill)?);
            let pair_path = layout::resolve(&dir, &paths.pair, &fill)?;
            let pairs = read_pairs(&pair_path)?;
            let si = scenes.len();
            for &light in &lights {
                for (record, e) in pairs.entries.iter().enumerate() {
                    items.push(Item {
                        scene: si,
                        light,
                        ref_id: e.ref_id,
                        record,
                    });
                }
            }
            scenes.push(Scene {
                name,
                dir,
                pair_path,
                pairs,
            });
        }
        Ok(MvsDataset {
            cfg,
            paths,
            scenes,
            items,
        })
    }

    /// The number of samples.
    pub fn len(&self) -> usize {
        self.items.len()
    }
    /// Whether there are none.
    pub fn is_empty(&self) -> bool {
        self.items.is_empty()
    }
    /// The config it was built from.
    pub fn config(&self) -> &DatasetConfig {
        &self.cfg
    }
    /// The scenes.
    pub fn scenes(&self) -> &[Scene] {
        &self.scenes
    }
    /// The samples' keys, in index order.
    pub fn items(&self) -> &[Item] {
        &self.items
    }

    fn item(&self, index: usize) -> Result<&Item> {
        self.items.get(index).ok_or_else(|| {
            Error::Msg(format!(
                "sample index {index} out of range (dataset has {})",
                self.items.len()
            ))
        })
    }

    /// The files of view `view` of scene `scene` (an index into [`MvsDataset::scenes`]).
    pub fn view_files(&self, scene: usize, light: Option<usize>, view: usize) -> Result<ViewFiles> {
        let s = &self.scenes[scene];
        let fill = Fill {
            scene: &s.name,
            view,
            src: 0,
            light: light.unwrap_or(0),
        };
        let image = layout::resolve(&s.dir, &self.paths.image, &fill)?;
        let cam = layout::resolve(&s.dir, &self.paths.cam, &fill)?;
        let depth = match &self.paths.depth {
            Some(t) => Some(match layout::resolve(&s.dir, t, &fill) {
                Ok(p) => p,
                Err(_) => layout::candidates(&s.dir, t, &fill)?.swap_remove(0),
            }),
            None => None,
        };
        Ok(ViewFiles { image, cam, depth })
    }

    /// The reference view's files of sample `index`.
    pub fn files(&self, index: usize) -> Result<ViewFiles> {
        let it = *self.item(index)?;
        self.view_files(it.scene, it.light, it.ref_id)
    }

    /// The source ids of sample `index`: the first `num_src` of its pair record, or with `rng`
    /// `num_src` (or, with `num_src_min`, a count drawn from `num_src_min..=num_src`) drawn from
    /// the first `random_sources_from` (kept in pair-list order). The bool says fewer were
    /// available (only with `allow_fewer` in test mode; otherwise an error).
    pub fn sources(
        &self,
        index: usize,
        rng: Option<&mut ChaCha8Rng>,
    ) -> Result<(Vec<usize>, bool)> {
        let it = *self.item(index)?;
        let scene = &self.scenes[it.scene];
        let all: Vec<usize> = scene.pairs.entries[it.record]
            .sources
            .iter()
            .map(|s| s.0)
            .collect();
        let n = self.cfg.num_src;
        if all.len() < n {
            if self.cfg.allow_fewer && self.cfg.mode == Mode::Test && !all.is_empty() {
                return Ok((all, true));
            }
            return Err(Error::invalid(
                &scene.pair_path,
                format!(
                    "view {} has {} source view(s), num_src is {n}",
                    it.ref_id,
                    all.len()
                ),
            ));
        }
        let ids = match rng {
            Some(rng) => {
                let pool = all.len().min(self.cfg.random_sources_from.max(n));
                let n = match self.cfg.num_src_min {
                    Some(lo) if lo < n => rng.random_range(lo..=n),
                    _ => n,
                };
                let mut picked = sample_indices(rng, pool, n).into_vec();
                picked.sort_unstable();
                picked.into_iter().map(|i| all[i]).collect()
            }
            None => all[..n].to_vec(),
        };
        Ok((ids, false))
    }

    /// Sample `index` without randomness: the first sources, no augmentation.
    pub fn get(&self, index: usize) -> Result<Sample> {
        self.load(index, None)
    }

    /// Sample `index` as the mode wants it: in training, augmentation and random sources (when
    /// configured) drawn from `(seed, epoch, index)`; otherwise the same as [`MvsDataset::get`].
    pub fn get_seeded(&self, index: usize, seed: u64, epoch: u64) -> Result<Sample> {
        if self.cfg.mode == Mode::Train && (self.cfg.augment || self.cfg.random_sources) {
            self.load(index, Some(sample_rng(seed, epoch, index)))
        } else {
            self.load(index, None)
        }
    }

    fn load(&self, index: usize, mut rng: Option<ChaCha8Rng>) -> Result<Sample> {
        let it = *self.item(index)?;
        let scene = &self.scenes[it.scene];
        let random_sources = self.cfg.random_sources && self.cfg.mode == Mode::Train;
        let (source_ids, fewer_sources) =
            self.sources(index, rng.as_mut().filter(|_| random_sources))?;
        let (ref_files, mut images, raw_cams) = self.read_views(&it, &source_ids)?;
        let original = Size::new(images[0].width() as usize, images[0].height() as usize);
        let geometry = transform::plan(&self.cfg.resize, self.cfg.crop, original)
            .map_err(|e| Error::invalid(&ref_files.image, e.to_string()))?;
        // GT: required in training and validation.
        let gt_map = self.read_gt(&ref_files, original)?;
        let masks = self.read_masks(&it, &source_ids, original)?;

        // Augmentation (training only), on the 8-bit images before normalisation (the official
        // `train.py`).
        let augment = self.cfg.augment && self.cfg.mode == Mode::Train;
        if let (true, Some(rng)) = (augment, rng.as_mut()) {
            let draws = Augmentation::draw_many(rng, images.len());
            for (img, a) in images.iter_mut().zip(&draws) {
                a.apply(img);
            }
        }
        let (images_t, cameras) = self.to_network(&images, &raw_cams, &geometry);
        let cams_t = Tensor::stack(
            &cameras
                .iter()
                .map(|(c, r)| c.to_official_tensor(r))
                .collect::<Vec<_>>(),
            0,
        );
        let gt = gt_map.map(|m| {
            let t = transform::resize_bilinear(&transform::map_to_tensor(&m), geometry.resized);
            transform::apply_window(&t, &geometry.window)
        });
        let occlusion = masks.map(|ms| {
            let v: Vec<Tensor> = ms
                .iter()
                .map(|m| {
                    let m = transform::resize_nearest(m, geometry.resized);
                    transform::apply_window(&transform::mask_to_tensor(&m), &geometry.window)
                })
                .collect();
            Tensor::stack(&v, 0)
        });
        Ok(Sample {
            meta: SampleMeta {
                scene: scene.name.clone(),
                light: it.light,
                ref_id: it.ref_id,
                source_ids,
                fewer_sources,
                cameras,
                geometry,
                image_path: ref_files.image,
            },
            images: images_t,
            cams: cams_t,
            gt,
            occlusion,
        })
    }

    /// The reference's and the sources' images and cameras (reference first), checked; a
    /// missing source is the pair file's fault.
    #[allow(clippy::type_complexity)]
    fn read_views(
        &self,
        it: &Item,
        source_ids: &[usize],
    ) -> Result<(ViewFiles, Vec<RgbImage>, Vec<(Camera, DepthRange)>)> {
        let scene = &self.scenes[it.scene];
        let ref_files = self.view_files(it.scene, it.light, it.ref_id)?;
        let mut files = vec![ref_files.clone()];
        for &s in source_ids {
            let f = self.view_files(it.scene, it.light, s).map_err(|e| {
                Error::invalid(
                    &scene.pair_path,
                    format!("view {s}, a source of view {}, is absent: {e}", it.ref_id),
                )
            })?;
            files.push(f);
        }

        let images: Vec<RgbImage> = files
            .iter()
            .map(|f| crate::io::image::read_rgb(&f.image))
            .collect::<Result<_>>()?;
        let raw_cams: Vec<(Camera, DepthRange)> = files
            .iter()
            .map(|f| crate::io::cam::read_cam(&f.cam))
            .collect::<Result<_>>()?;
        for ((cam, _), f) in raw_cams.iter().zip(&files) {
            check_camera(cam, &f.cam)?;
        }
        let ref_range = raw_cams[0].1;
        if !(ref_range.start.is_finite()
            && ref_range.interval.is_finite()
            && ref_range.start > 0.0
            && ref_range.interval > 0.0)
        {
            return Err(Error::invalid(
                &ref_files.cam,
                format!(
                    "depth range start {} interval {}: both must be > 0",
                    ref_range.start, ref_range.interval
                ),
            ));
        }

        Ok((ref_files, images, raw_cams))
    }

    /// The reference's GT depth map (`[H, W]` at the image's `original` size), checked; None in
    /// test mode without one, an error in training and validation.
    fn read_gt(&self, ref_files: &ViewFiles, original: Size) -> Result<Option<crate::io::Map>> {
        Ok(match &ref_files.depth {
            Some(p) if self.cfg.mode != Mode::Test || p.is_file() => {
                let map = crate::io::pfm::read_pfm_map(p)?;
                if map.width() != original.width || map.height() != original.height {
                    return Err(Error::invalid(
                        p,
                        format!(
                            "depth map is {}x{} but its image {} is {}x{}",
                            map.width(),
                            map.height(),
                            ref_files.image.display(),
                            original.width,
                            original.height
                        ),
                    ));
                }
                let bad = crate::io::pfm::count_non_finite(map.as_slice());
                if bad > 0 {
                    return Err(Error::invalid(
                        p,
                        format!("{bad} non-finite depth value(s)"),
                    ));
                }
                Some(map)
            }
            Some(_) => None,
            None if self.cfg.mode != Mode::Test => {
                return Err(Error::Msg(format!(
                    "data config: mode {:?} needs GT depth but the layout has no depth template",
                    self.cfg.mode
                )))
            }
            None => None,
        })
    }

    /// Normalised, resized and cropped images `[V+1, 3, H, W]`, and each camera scaled by its
    /// own image's factors with its depth range.
    fn to_network(
        &self,
        images: &[RgbImage],
        raw_cams: &[(Camera, DepthRange)],
        geometry: &Geometry,
    ) -> (Tensor, Vec<(Camera, DepthRange)>) {
        let mut tensors = Vec::with_capacity(images.len());
        let mut cameras = Vec::with_capacity(images.len());
        for (img, (cam, range)) in images.iter().zip(raw_cams) {
            let (w, h) = (img.width() as f64, img.height() as f64);
            let t = crate::io::image::rgb_to_network(img);
            let t = transform::resize_bilinear(&t, geometry.resized);
            tensors.push(transform::apply_window(&t, &geometry.window));
            let cam = cam
                .scaled(
                    geometry.resized.width as f64 / w,
                    geometry.resized.height as f64 / h,
                )
                .cropped(geometry.window.x0 as f64, geometry.window.y0 as f64);
            cameras.push((cam, self.resolve_range(range)));
        }
        (Tensor::stack(&tensors, 0), cameras)
    }

    /// The depth range as the official loader reads it (`load_cam` in the official
    /// `utils/io_utils.py`).
    fn resolve_range(&self, r: &DepthRange) -> DepthRange {
        match (self.cfg.range_from_max, r.num, r.max) {
            (true, Some(_), Some(max)) => DepthRange::new(
                r.start,
                (max - r.start) / (self.cfg.max_d as f64 - 1.0),
                self.cfg.max_d as f64,
                max,
            ),
            _ => r.resolve(self.cfg.max_d, self.cfg.interval_scale),
        }
    }

    /// The occlusion masks of the sources: all or none must exist.
    fn read_masks(
        &self,
        it: &Item,
        sources: &[usize],
        size: Size,
    ) -> Result<Option<Vec<GrayImage>>> {
        let Some(t) = &self.paths.occlusion else {
            return Ok(None);
        };
        let s = &self.scenes[it.scene];
        let mut paths = Vec::new();
        for &src in sources {
            let fill = Fill {
                scene: &s.name,
                view: it.ref_id,
                src,
                light: it.light.unwrap_or(0),
            };
            let c = layout::candidates(&s.dir, t, &fill)?;
            paths.push(c.iter().find(|p| p.is_file()).cloned().ok_or(c[0].clone()));
        }
        let found = paths.iter().filter(|p| p.is_ok()).count();
        if found == 0 {
            return Ok(None);
        }
        let mut masks = Vec::new();
        for p in paths {
            let p = p.map_err(|missing| {
                Error::io(
                    &missing,
                    std::io::Error::new(
                        std::io::ErrorKind::NotFound,
                        "occlusion mask missing (other sources of this view have one)",
                    ),
                )
            })?;
            let bytes = crate::io::read_bytes(&p)?;
            let m = image::load_from_memory(&bytes)
                .map_err(|e| Error::invalid(&p, format!("not a readable mask image: {e}")))?
                .into_luma8();
            if m.width() as usize != size.width || m.height() as usize != size.height {
                return Err(Error::invalid(
                    &p,
                    format!(
                        "mask is {}x{} but the reference image is {}x{}",
                        m.width(),
                        m.height(),
                        size.width,
                        size.height
                    ),
                ));
            }
            masks.push(m);
        }
        Ok(Some(masks))
    }
}

/// Finite extrinsic and an invertible intrinsic.
fn check_camera(cam: &Camera, path: &Path) -> Result<()> {
    let finite = cam.extrinsic.iter().flatten().all(|x| x.is_finite())
        && cam.intrinsic.iter().flatten().all(|x| x.is_finite());
    if !finite {
        return Err(Error::invalid(path, "camera has non-finite entries"));
    }
    if !cam.intrinsic_is_invertible() {
        return Err(Error::invalid(path, "intrinsic matrix is not invertible"));
    }
    Ok(())
}

/// A pair list: `pair.txt`, or a JSON list of source lists (DTU's `list/pair.json`, record k = view
/// k).
fn read_pairs(path: &Path) -> Result<PairList> {
    if path.extension().is_some_and(|e| e == "json") {
        let text = crate::io::read_text(path)?;
        let lists: Vec<Vec<usize>> = serde_json::from_str(&text).map_err(|e| {
            Error::parse(
                path,
                e.line(),
                format!("expected a JSON list of id lists: {e}"),
            )
        })?;
        return Ok(PairList {
            entries: lists
                .into_iter()
                .enumerate()
                .map(|(i, l)| PairEntry {
                    ref_id: i,
                    sources: l.into_iter().map(|s| (s, 0.0)).collect(),
                })
                .collect(),
        });
    }
    crate::io::pair::read_pair(path)
}

/// A scene-list file: one scene per line, blank lines and `#` comments ignored.
pub fn read_scene_list(path: &Path) -> Result<Vec<String>> {
    let text = crate::io::read_text(path)?;
    let names: Vec<String> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty() && !l.starts_with('#'))
        .map(str::to_string)
        .collect();
    if names.is_empty() {
        return Err(Error::invalid(path, "scene list is empty"));
    }
    Ok(names)
}

fn scene_names(cfg: &DatasetConfig, paths: &LayoutPaths) -> Result<Vec<String>> {
    if !cfg.scenes.is_empty() {
        return Ok(cfg.scenes.clone());
    }
    if let Some(list) = &cfg.scene_list {
        return read_scene_list(&cfg.root.join(list));
    }
    if !layout::uses(&paths.scene_dir, "scene") && !layout::uses(&paths.image, "scene") {
        // The root is the only scene (general layout).
        return Ok(vec![String::new()]);
    }
    match cfg.layout {
        Layout::Tnt => {
            // Every official scene folder present, intermediate first.
            let found: Vec<String> = TNT_INTERMEDIATE
                .iter()
                .map(|s| format!("intermediate/{s}"))
                .chain(TNT_ADVANCED.iter().map(|s| format!("advanced/{s}")))
                .filter(|s| cfg.root.join(s).is_dir())
                .collect();
            if found.is_empty() {
                return Err(Error::invalid(
                    &cfg.root,
                    "no Tanks and Temples scene folder (intermediate/<scene> or advanced/<scene>)",
                ));
            }
            Ok(found)
        }
        Layout::Dtu if cfg.mode == Mode::Test => Ok(layout::DTU_EVAL_SCANS
            .iter()
            .map(|s| format!("scan{s}"))
            .collect()),
        _ => Err(Error::Msg(format!(
            "data config: layout {:?} needs `scenes` or `scene_list`",
            cfg.layout
        ))),
    }
}
