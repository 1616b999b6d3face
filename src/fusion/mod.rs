//! Depth-map fusion into one point cloud (the official `fusion.py`; where and why we differ:
//! docs/fusion.md).
//!
//! Per reference view: a photometric filter on the three stage probability maps, then three
//! geometric passes against its top source views (median, average, check only), each applied to
//! all views at once (Jacobi style, as the official script); the surviving pixels are
//! back-projected, coloured from the reference image and given normals from the local surface of
//! the depth map, oriented towards the camera. Views run in parallel (rayon); depth maps between
//! passes live in a scratch folder behind an LRU cache ([`store`]), so memory does not grow with
//! the number of views.
//!
//! Input layout (the inference output, [`crate::io::OutputNames`]), per view `i` of an N-stage
//! network: `%08d_flowN.pfm` (depth), `%08d_flow{1..N}_prob.pfm`, `cam_%08d_flowN.txt` (camera at
//! depth resolution), `%08d.jpg`; N is read from the folder ([`OutputNames::detect`]).
//!
//! [`official`] is the official script itself, reproduced (`vismvs-fuse --mode official`).
pub mod cloud;
pub mod consistency;
pub mod job;
pub mod official;
pub mod store;

use std::path::{Path, PathBuf};

use ndarray::Zip;
use rayon::prelude::*;
use serde::Serialize;

use crate::camera::Camera;
use crate::io::pair::PairList;
use crate::io::ply::PointCloud;
use crate::io::{Map, OutputNames};
use crate::{Error, Result};
pub use consistency::{geometric_pass, ConsistencyThresholds, PassKind, SourceView};
pub use job::{FuseJob, FusionMode};
pub use official::{fuse_official, fuse_official_to_ply};

/// What a fusion reports while it runs, in order: the views that failed or were left out,
/// [`FusionEvent::Read`], a [`FusionEvent::Step`] per geometric pass (and, in the official mode,
/// for the normals), a [`FusionEvent::ViewFused`] per view in pair-list order. `vismvs-fuse`
/// prints a line for each when stderr is not a terminal.
#[derive(Debug, Clone, Copy)]
pub enum FusionEvent<'a> {
    /// A view could not be read (a missing or broken file, another size): it is left out and
    /// serves as nobody's source. Also in [`FusionSummary::failed`].
    ViewFailed {
        /// View id.
        view: usize,
        /// What is wrong, naming the file.
        reason: &'a str,
    },
    /// A view is left out by a rule of the fusion (the official `min_views`). Also in
    /// [`FusionSummary::skipped`].
    ViewSkipped {
        /// View id.
        view: usize,
        /// The rule.
        reason: &'a str,
    },
    /// Every view was read and photometrically filtered.
    Read {
        /// Views that go on to the geometric passes.
        views: usize,
        /// Seconds it took.
        seconds: f64,
    },
    /// One step over all views finished (e.g. `geometric pass 1 of 3 (median)`).
    Step {
        /// What it was.
        name: &'static str,
        /// Seconds it took.
        seconds: f64,
    },
    /// A view's points joined the cloud.
    ViewFused(&'a ViewSummary),
}

/// Receives the [`FusionEvent`]s, from one thread at a time.
pub type Progress<'a> = &'a mut (dyn FnMut(FusionEvent<'_>) + Send);

/// The names of the three geometric passes, as [`FusionEvent::Step`] reports them.
pub const PASS_STEPS: [&str; 3] = [
    "geometric pass 1 of 3 (median)",
    "geometric pass 2 of 3 (average)",
    "geometric pass 3 of 3 (check)",
];

/// Reports the views of `summary` that failed or were left out, then [`FusionEvent::Read`].
fn report_read(summary: &FusionSummary, views: usize, t0: std::time::Instant, progress: Progress) {
    for (view, reason) in &summary.failed {
        progress(FusionEvent::ViewFailed {
            view: *view,
            reason,
        });
    }
    for (view, reason) in &summary.skipped {
        progress(FusionEvent::ViewSkipped {
            view: *view,
            reason,
        });
    }
    progress(FusionEvent::Read {
        views,
        seconds: t0.elapsed().as_secs_f64(),
    });
}

/// Fusion settings. `Default` holds the official values (the official `fusion.py`).
#[derive(Debug, Clone, PartialEq)]
pub struct FusionConfig {
    /// Strict lower bounds for the stage 1, 2, 3 probability maps. A network of N < 3 stages
    /// uses the last N (so the final stage always gets the last bound: 0.8 for one stage).
    pub prob_thresholds: [f32; 3],
    /// Consistent source views a pixel needs (official `vthresh - 1` = 3).
    pub min_consistent: usize,
    /// How many of the best sources of the pair list are checked (official 10).
    pub sources: usize,
    /// Re-projection threshold in pixels of the depth map (official 1).
    pub pixel_threshold: f64,
    /// Relative depth threshold (official 0.01).
    pub depth_threshold: f64,
    /// Voxel size of the optional down-sampling of the merged cloud.
    pub voxel: Option<f64>,
    /// Where to write per-view mask PNGs (`%08d_{photo,geo,final}.png`), if anywhere.
    pub masks_dir: Option<PathBuf>,
    /// Depth maps kept in memory between passes (the LRU cache).
    pub cache_views: usize,
    /// Scratch folder for the depth maps between passes; a fresh temporary folder if `None`.
    pub scratch_dir: Option<PathBuf>,
}

impl Default for FusionConfig {
    fn default() -> Self {
        FusionConfig {
            prob_thresholds: [0.8, 0.7, 0.8],
            min_consistent: 3,
            sources: 10,
            pixel_threshold: 1.0,
            depth_threshold: 0.01,
            voxel: None,
            masks_dir: None,
            cache_views: 64,
            scratch_dir: None,
        }
    }
}

/// The files of view `id` in an inference output folder.
#[derive(Debug, Clone)]
pub struct ViewFiles {
    /// `%08d_flowN.pfm`.
    pub depth: PathBuf,
    /// `%08d_flow{1..N}_prob.pfm`, stage 1 first.
    pub probs: Vec<PathBuf>,
    /// `cam_%08d_flowN.txt`.
    pub camera: PathBuf,
    /// `%08d.jpg`.
    pub image: PathBuf,
}

impl ViewFiles {
    /// The files of view `id` under `names`.
    pub fn new(names: &OutputNames, id: usize) -> Self {
        ViewFiles {
            depth: names.depth(id),
            probs: names.probs(id),
            camera: names.cam(id),
            image: names.image(id),
        }
    }
}

/// What happened to one view.
#[derive(Debug, Clone, Default, Serialize)]
pub struct ViewSummary {
    /// View id.
    pub view: usize,
    /// Pixels with a positive depth in the input.
    pub pixels: usize,
    /// Pixels passing the photometric filter.
    pub photometric: usize,
    /// Pixels passing the first geometric check as well.
    pub geometric: usize,
    /// Points written (pixels surviving all passes).
    pub points: usize,
    /// Source views actually checked.
    pub sources_used: usize,
}

impl ViewSummary {
    /// Share of the depth map's pixels that became points.
    pub fn kept_fraction(&self) -> f64 {
        if self.pixels == 0 {
            0.0
        } else {
            self.points as f64 / self.pixels as f64
        }
    }
}

/// The summary of a fusion run.
#[derive(Debug, Clone, Default, Serialize)]
pub struct FusionSummary {
    /// Fused views in pair-list order.
    pub views: Vec<ViewSummary>,
    /// Views that could not be read (a missing or broken file), with the reason.
    pub failed: Vec<(usize, String)>,
    /// Views left out by a rule of the fusion (the official `min_views`), with the reason.
    pub skipped: Vec<(usize, String)>,
    /// Things the user should know (missing images, too few sources, ...).
    pub warnings: Vec<String>,
    /// Points before voxel down-sampling.
    pub points_before_voxel: usize,
    /// Points in the result.
    pub points: usize,
}

/// A fused cloud (points, normals, colours) and its summary.
pub struct FusedCloud {
    /// The cloud; empty (but with normal and colour arrays) when nothing survived.
    pub cloud: PointCloud,
    /// What happened.
    pub summary: FusionSummary,
}

/// A view that loaded: its camera and size.
struct LoadedView {
    id: usize,
    camera: Camera,
    pixels: usize,
    photometric: usize,
}

/// The views after the three geometric passes: their final depths are pass [`FINAL_PASS`] of
/// `store`.
struct Filtered {
    /// The inference output's file names.
    names: OutputNames,
    views: Vec<LoadedView>,
    source_lists: Vec<Vec<usize>>,
    geometric: Vec<usize>,
    /// Points of each view (pixels surviving the check).
    points: Vec<usize>,
    store: store::DepthStore,
    summary: FusionSummary,
    _scratch: Option<tempfile::TempDir>,
}

/// The store pass holding the final (checked) depths.
const FINAL_PASS: usize = 3;

/// Fuses the inference output in `data` with the views and sources of `pairs`, in memory.
///
/// A view whose files are missing or inconsistent (a probability map of another size than the
/// depth map, a broken PFM) is left out with its reason in [`FusionSummary::failed`]; it then
/// serves as a source for no one. Fails only when no view at all can be loaded or the scratch
/// folder cannot be written. [`fuse_to_ply`] writes the same cloud without holding it.
pub fn fuse(data: &Path, pairs: &PairList, cfg: &FusionConfig) -> Result<FusedCloud> {
    fuse_reporting(data, pairs, cfg, &mut |_| {})
}

/// [`fuse`], reporting to `progress` as it goes.
fn fuse_reporting(
    data: &Path,
    pairs: &PairList,
    cfg: &FusionConfig,
    progress: Progress,
) -> Result<FusedCloud> {
    let f = filter(data, pairs, cfg, progress)?;
    let per_view: Vec<Result<(PointCloud, Vec<String>)>> = (0..f.views.len())
        .into_par_iter()
        .map(|k| view_cloud(&f, k))
        .collect();
    let mut summary = f.summary.clone();
    let mut merged = PointCloud {
        points: Vec::new(),
        normals: Some(Vec::new()),
        colors: Some(Vec::new()),
    };
    for (k, r) in per_view.into_iter().enumerate() {
        let (c, w) = r?;
        summary.warnings.extend(w);
        summary.views.push(f.view_summary(k));
        progress(FusionEvent::ViewFused(
            summary.views.last().expect("pushed"),
        ));
        cloud::append(&mut merged, c);
    }
    drop(f);
    summary.points_before_voxel = merged.points.len();
    if let Some(size) = cfg.voxel {
        merged = cloud::voxel_down_sample(&merged, size);
    }
    summary.points = merged.points.len();
    if summary.points == 0 {
        summary
            .warnings
            .push("no point survived the filters: the cloud is empty".to_string());
    }
    Ok(FusedCloud {
        cloud: merged,
        summary,
    })
}

/// [`fuse`] straight into the binary PLY `out` (written atomically, the same bytes as
/// [`crate::io::ply::write_ply`] of [`fuse`]'s cloud): the views are back-projected a few at a
/// time and appended in pair-list order, so memory holds the points of those views only, never
/// the whole cloud. With `cfg.voxel` the cloud is needed whole and is built in memory.
/// `progress` hears what happens as it happens ([`FusionEvent`]).
pub fn fuse_to_ply(
    data: &Path,
    pairs: &PairList,
    cfg: &FusionConfig,
    out: &Path,
    progress: Progress,
) -> Result<FusionSummary> {
    if cfg.voxel.is_some() {
        let fused = fuse_reporting(data, pairs, cfg, progress)?;
        crate::io::ply::write_ply(out, &fused.cloud)?;
        return Ok(fused.summary);
    }
    let f = filter(data, pairs, cfg, progress)?;
    let total: usize = f.points.iter().sum();
    let mut summary = f.summary.clone();
    // Enough views in flight to keep every worker busy, few enough to bound the memory.
    let batch = 2 * rayon::current_num_threads().max(1);
    let encode = |first: usize| -> Vec<Result<(Vec<u8>, Vec<String>)>> {
        (first..(first + batch).min(f.views.len()))
            .into_par_iter()
            .map(|k| {
                let (c, warnings) = view_cloud(&f, k)?;
                Ok((crate::io::ply::ply_records(&c), warnings))
            })
            .collect()
    };
    let mut failed: Option<crate::Error> = None;
    crate::io::atomic_write(out, |w| {
        use std::io::Write;
        w.write_all(crate::io::ply::ply_header(total, true, true).as_bytes())?;
        let firsts: Vec<usize> = (0..f.views.len()).step_by(batch).collect();
        let mut encoded = firsts.first().map(|&first| encode(first));
        for (i, &first) in firsts.iter().enumerate() {
            let batch_views = encoded.take().expect("encoded before its turn");
            // A batch is written while the workers encode the next one.
            let (written, next) = rayon::join(
                || -> std::io::Result<()> {
                    for (k, r) in (first..).zip(batch_views) {
                        match r {
                            Ok((bytes, warnings)) => {
                                w.write_all(&bytes)?;
                                summary.warnings.extend(warnings);
                                summary.views.push(f.view_summary(k));
                                progress(FusionEvent::ViewFused(
                                    summary.views.last().expect("pushed"),
                                ));
                            }
                            Err(e) => {
                                failed = Some(e);
                                return Err(std::io::Error::other("a view failed"));
                            }
                        }
                    }
                    Ok(())
                },
                || firsts.get(i + 1).map(|&next| encode(next)),
            );
            written?;
            encoded = next;
        }
        Ok(())
    })
    .map_err(|e| failed.take().unwrap_or(e))?;
    summary.points_before_voxel = total;
    summary.points = total;
    if total == 0 {
        summary
            .warnings
            .push("no point survived the filters: the cloud is empty".to_string());
    }
    Ok(summary)
}

impl Drop for Filtered {
    fn drop(&mut self) {
        self.store
            .drop_pass(FINAL_PASS, self.views.iter().map(|v| v.id));
    }
}

impl Filtered {
    fn view_summary(&self, k: usize) -> ViewSummary {
        let v = &self.views[k];
        ViewSummary {
            view: v.id,
            pixels: v.pixels,
            photometric: v.photometric,
            geometric: self.geometric[k],
            points: self.points[k],
            sources_used: self.source_lists[k].len(),
        }
    }
}

/// The points of view `k` of `f` (its final depth back-projected, coloured from its image) and
/// the warnings about it.
fn view_cloud(f: &Filtered, k: usize) -> Result<(PointCloud, Vec<String>)> {
    let v = &f.views[k];
    let depth = f.store.get(FINAL_PASS, v.id)?;
    let files = ViewFiles::new(&f.names, v.id);
    let mut warnings = Vec::new();
    let image = match crate::io::image::read_rgb(&files.image) {
        Ok(img) => Some(img),
        Err(e) => {
            warnings.push(format!("view {}: no colours ({e}); points are grey", v.id));
            None
        }
    };
    Ok((
        cloud::back_project(&v.camera, &depth, image.as_ref()),
        warnings,
    ))
}

/// Loads and photometrically filters every view, then runs the three geometric passes; the
/// final depths end in `store` pass [`FINAL_PASS`].
fn filter(
    data: &Path,
    pairs: &PairList,
    cfg: &FusionConfig,
    progress: Progress,
) -> Result<Filtered> {
    let t0 = std::time::Instant::now();
    if let Some(size) = cfg.voxel {
        if !(size > 0.0 && size.is_finite()) {
            return Err(Error::Msg(format!(
                "voxel size {size} is not a positive number"
            )));
        }
    }
    let names = open_output(data, cfg)?;
    let (scratch, scratch_tmp) = scratch_dir(cfg)?;
    let store = store::DepthStore::new(&scratch, cfg.cache_views);
    let mut summary = FusionSummary::default();
    // Pass 0: load, check and photometrically filter every view.
    let views = load_views(data, pairs, &names, cfg, &store, &mut summary)?;
    report_read(&summary, views.len(), t0, progress);
    let source_lists = source_lists(&views, pairs, cfg, &mut summary);
    let thresholds = ConsistencyThresholds {
        pixel_threshold: cfg.pixel_threshold,
        depth_threshold: cfg.depth_threshold,
        min_consistent: cfg.min_consistent,
    };
    let run = |k: usize, previous: usize, kind: PassKind| {
        run_pass(
            &views,
            k,
            &source_lists[k],
            previous,
            &store,
            &thresholds,
            kind,
        )
    };
    // Passes 1 and 2 (median, average) write the next depth of every view.
    let geometric = refine_passes(&views, cfg, &store, &run, progress)?;
    // Pass 3 only checks: the surviving depths are the cloud.
    let t_check = std::time::Instant::now();
    let points: Vec<Result<usize>> = (0..views.len())
        .into_par_iter()
        .map(|k| {
            let out = run(k, 2, PassKind::Check)?;
            if let Some(dir) = &cfg.masks_dir {
                write_mask(dir, views[k].id, "final", &out.depth)?;
            }
            store.put(FINAL_PASS, views[k].id, &out.depth)?;
            Ok(out.depth.iter().filter(|&&d| d > 0.0).count())
        })
        .collect();
    let points = points.into_iter().collect::<Result<Vec<_>>>()?;
    store.drop_pass(2, views.iter().map(|v| v.id));
    progress(FusionEvent::Step {
        name: PASS_STEPS[2],
        seconds: t_check.elapsed().as_secs_f64(),
    });
    Ok(Filtered {
        names,
        views,
        source_lists,
        geometric,
        points,
        store,
        summary,
        _scratch: scratch_tmp,
    })
}

/// The file names of the inference output `data`, once it is known to be one whose stages the
/// thresholds of `cfg` cover; creates the masks folder when `cfg` asks for masks.
pub(super) fn open_output(data: &Path, cfg: &FusionConfig) -> Result<OutputNames> {
    if !data.is_dir() {
        return Err(Error::invalid(
            data,
            "not a folder (expected the inference output)",
        ));
    }
    if let Some(m) = &cfg.masks_dir {
        std::fs::create_dir_all(m).map_err(|e| Error::io(m, e))?;
    }
    let names = OutputNames::detect(data)?;
    if names.stages() > cfg.prob_thresholds.len() {
        return Err(Error::invalid(
            data,
            format!(
                "outputs of a {}-stage network, but fusion has probability thresholds for {} stages",
                names.stages(),
                cfg.prob_thresholds.len()
            ),
        ));
    }
    Ok(names)
}

/// The scratch folder for the passes' depth maps: `cfg.scratch_dir`, or a temporary folder
/// (returned too, so that it lives as long as the fusion).
fn scratch_dir(cfg: &FusionConfig) -> Result<(PathBuf, Option<tempfile::TempDir>)> {
    let mut scratch_tmp = None;
    let scratch = match &cfg.scratch_dir {
        Some(d) => {
            std::fs::create_dir_all(d).map_err(|e| Error::io(d, e))?;
            d.clone()
        }
        None => {
            let t = tempfile::Builder::new()
                .prefix("vismvs-fuse-")
                .tempdir()
                .map_err(|e| Error::io(std::env::temp_dir(), e))?;
            let p = t.path().to_path_buf();
            scratch_tmp = Some(t);
            p
        }
    };
    Ok((scratch, scratch_tmp))
}

/// Loads every view of `pairs` in parallel ([`load_view`]); the ones that fail are listed in
/// `summary.failed`. An error when none loads.
fn load_views(
    data: &Path,
    pairs: &PairList,
    names: &OutputNames,
    cfg: &FusionConfig,
    store: &store::DepthStore,
    summary: &mut FusionSummary,
) -> Result<Vec<LoadedView>> {
    let loaded: Vec<(usize, Result<LoadedView>)> = pairs
        .entries
        .par_iter()
        .map(|e| (e.ref_id, load_view(names, e.ref_id, cfg, store)))
        .collect();
    let mut views: Vec<LoadedView> = Vec::new();
    for (id, r) in loaded {
        match r {
            Ok(v) => views.push(v),
            Err(e) => summary.failed.push((id, format!("{e}"))),
        }
    }
    if views.is_empty() {
        return Err(no_view_loaded(data, summary));
    }
    Ok(views)
}

/// The error of a fusion that loaded no view: the folder, and the first view's reason.
pub(super) fn no_view_loaded(data: &Path, summary: &FusionSummary) -> Error {
    let why = summary
        .failed
        .iter()
        .chain(&summary.skipped)
        .next()
        .map(|(id, e)| format!(" (view {id}: {e})"))
        .unwrap_or_default();
    Error::invalid(data, format!("no view could be loaded for fusion{why}"))
}

/// The sources each view is checked against (indices into `views`): the best `cfg.sources` of
/// the pair list that loaded, without the view itself. Views with fewer than
/// `cfg.min_consistent` get a warning in `summary`.
fn source_lists(
    views: &[LoadedView],
    pairs: &PairList,
    cfg: &FusionConfig,
    summary: &mut FusionSummary,
) -> Vec<Vec<usize>> {
    let index: std::collections::HashMap<usize, usize> =
        views.iter().enumerate().map(|(k, v)| (v.id, k)).collect();

    let source_lists: Vec<Vec<usize>> = views
        .iter()
        .map(|v| {
            pairs
                .sources_of(v.id)
                .unwrap_or(&[])
                .iter()
                .map(|&(s, _)| s)
                .filter(|&s| s != v.id && index.contains_key(&s))
                .take(cfg.sources)
                .map(|s| index[&s])
                .collect()
        })
        .collect();
    for (v, s) in views.iter().zip(&source_lists) {
        if s.len() < cfg.min_consistent {
            summary.warnings.push(format!(
                "view {}: only {} usable source views, fewer than --min-consistent {}: it yields no points",
                v.id,
                s.len(),
                cfg.min_consistent
            ));
        }
    }
    source_lists
}

/// Passes 1 (median) and 2 (average): each writes the next depth of every view (and, after
/// pass 1, the geometric masks); `run(k, previous pass, kind)` runs one view's pass. Returns
/// the pixels each view keeps after pass 1.
fn refine_passes(
    views: &[LoadedView],
    cfg: &FusionConfig,
    store: &store::DepthStore,
    run: &(dyn Fn(usize, usize, PassKind) -> Result<consistency::PassOutput> + Sync),
    progress: Progress,
) -> Result<Vec<usize>> {
    let mut geometric = vec![0usize; views.len()];
    for (pass, kind) in [(1, PassKind::Median), (2, PassKind::Average)] {
        let t0 = std::time::Instant::now();
        let counts: Vec<Result<usize>> = (0..views.len())
            .into_par_iter()
            .map(|k| {
                let out = run(k, pass - 1, kind)?;
                let kept = out.depth.iter().filter(|&&d| d > 0.0).count();
                if pass == 1 {
                    if let Some(dir) = &cfg.masks_dir {
                        write_mask(dir, views[k].id, "geo", &out.depth)?;
                    }
                }
                store.put(pass, views[k].id, &out.depth)?;
                Ok(kept)
            })
            .collect();
        for (k, c) in counts.into_iter().enumerate() {
            let c = c?;
            if pass == 1 {
                geometric[k] = c;
            }
        }
        store.drop_pass(pass - 1, views.iter().map(|v| v.id));
        progress(FusionEvent::Step {
            name: PASS_STEPS[pass - 1],
            seconds: t0.elapsed().as_secs_f64(),
        });
    }

    Ok(geometric)
}

/// The camera of a view and its depth line, refused when the intrinsics cannot be inverted
/// (both fusions back-project with the inverse).
pub(super) fn read_camera(files: &ViewFiles) -> Result<(Camera, crate::DepthRange)> {
    let (camera, range) = crate::io::cam::read_cam(&files.camera)?;
    if !camera.intrinsic_is_invertible() {
        return Err(Error::invalid(
            &files.camera,
            "the intrinsic matrix is not invertible",
        ));
    }
    Ok((camera, range))
}

/// Loads view `id`, checks its files against each other, applies the photometric filter and
/// stores the filtered depth as pass 0.
fn load_view(
    names: &OutputNames,
    id: usize,
    cfg: &FusionConfig,
    store: &store::DepthStore,
) -> Result<LoadedView> {
    let files = ViewFiles::new(names, id);
    let (camera, _) = read_camera(&files)?;
    let mut depth = crate::io::pfm::read_pfm_map(&files.depth)?;
    let mut pixels = 0;
    for d in depth.as_slice_mut() {
        if d.is_finite() && *d > 0.0 {
            pixels += 1;
        } else {
            *d = 0.0;
        }
    }
    for (stage, path) in files.probs.iter().enumerate() {
        let prob = crate::io::pfm::read_pfm_map(path)?;
        if prob.dim() != depth.dim() {
            return Err(Error::invalid(
                path,
                format!(
                    "probability map is {}x{} but the depth map {} is {}x{}",
                    prob.width(),
                    prob.height(),
                    files.depth.display(),
                    depth.width(),
                    depth.height()
                ),
            ));
        }
        // The last N thresholds for N stages (checked in `fuse`).
        let t = cfg.prob_thresholds[cfg.prob_thresholds.len() - files.probs.len() + stage];
        Zip::from(depth.view_mut())
            .and(prob.view())
            .for_each(|d, p| {
                // Strict `>` as the official filter; NaN fails it.
                if p.partial_cmp(&t) != Some(std::cmp::Ordering::Greater) {
                    *d = 0.0;
                }
            });
    }
    let photometric = depth.iter().filter(|&&d| d > 0.0).count();
    let view = LoadedView {
        id,
        camera,
        pixels,
        photometric,
    };
    if let Some(dir) = &cfg.masks_dir {
        write_mask(dir, id, "photo", &depth)?;
    }
    store.put(0, id, &depth)?;
    Ok(view)
}

/// One geometric pass of view `k` against its sources, on the depths stored after `input_pass`.
fn run_pass(
    views: &[LoadedView],
    k: usize,
    sources: &[usize],
    input_pass: usize,
    store: &store::DepthStore,
    thresholds: &ConsistencyThresholds,
    kind: PassKind,
) -> Result<consistency::PassOutput> {
    let v = &views[k];
    let depth = store.get(input_pass, v.id)?;
    let src_depths: Vec<_> = sources
        .iter()
        .map(|&s| store.get(input_pass, views[s].id))
        .collect::<Result<_>>()?;
    let src_views: Vec<SourceView> = sources
        .iter()
        .zip(&src_depths)
        .map(|(&s, d)| SourceView {
            camera: &views[s].camera,
            depth: d.view(),
        })
        .collect();
    Ok(geometric_pass(
        &v.camera,
        depth.view(),
        &src_views,
        thresholds,
        kind,
    ))
}

/// Writes `<dir>/%08d_<what>.png`: 255 where `depth` > 0.
fn write_mask(dir: &Path, id: usize, what: &str, depth: &Map) -> Result<()> {
    let pixels: Vec<u8> = depth
        .iter()
        .map(|&d| if d > 0.0 { 255 } else { 0 })
        .collect();
    let path = dir.join(format!("{id:08}_{what}.png"));
    let img = image::GrayImage::from_raw(depth.width() as u32, depth.height() as u32, pixels)
        .ok_or_else(|| Error::invalid(&path, "mask size does not match the depth map"))?;
    crate::io::image::write_gray(&path, &img)
}
