//! Evaluation: depth maps against ground truth (the official `val.py`), the pair uncertainty as an
//! occlusion detector (AUROC), and point clouds against a ground-truth cloud (DTU-style accuracy
//! and completeness, Tanks-and-Temples-style precision, recall and F-score).
use std::path::{Path, PathBuf};

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use ndarray::{Array2, ArrayView2, Zip};
use rayon::prelude::*;
use serde::Serialize;

use crate::data::layout::{self, Fill, LayoutPaths};
use crate::data::Layout;
use crate::io::ply::PointCloud;
use crate::io::{Map, OutputNames};
use crate::{Error, Result};

// ---------------------------------------------------------------------------------------------
// Depth maps

/// Depth errors of one map, in units of the base depth interval Δ (the official `val.py`).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct DepthMetrics {
    /// Mean `|pred - gt| / Δ` over the valid pixels (NaN when there are none).
    pub l1: f64,
    /// Share of valid pixels with an error under 1 Δ.
    pub less1: f64,
    /// Share of valid pixels with an error under 3 Δ.
    pub less3: f64,
    /// Pixels whose ground truth lies in `[d_min, d_min + (max_d - 2) Δ]`.
    pub valid_pixels: usize,
}

/// The GT depths that count (the official `val.py`): `[d_min, d_min + (max_d - 2) * interval]`
/// (NaN is outside).
pub fn valid_depths(d_min: f64, interval: f64, max_d: f64) -> std::ops::RangeInclusive<f64> {
    d_min..=d_min + (max_d - 2.0) * interval
}

/// The official validation metrics (the official `val.py`) of `pred` against `gt`, both `[H, W]`
/// and of the same size (resize the ground truth first with [`resize_bilinear`], as the official
/// code does). Valid pixels: `d_min <= gt <= d_min + (max_d - 2) * interval`. `interval` is the
/// base Δ (including any interval scale); `max_d` the number of hypotheses.
pub fn depth_metrics(
    pred: &Map,
    gt: &Map,
    d_min: f64,
    interval: f64,
    max_d: f64,
) -> Result<DepthMetrics> {
    if pred.dim() != gt.dim() {
        return Err(Error::Msg(format!(
            "depth_metrics: prediction is {}x{} but ground truth {}x{}",
            pred.width(),
            pred.height(),
            gt.width(),
            gt.height()
        )));
    }
    if !(interval > 0.0 && interval.is_finite()) {
        return Err(Error::Msg(format!(
            "depth_metrics: the depth interval {interval} is not positive"
        )));
    }
    let valid = valid_depths(d_min, interval, max_d);
    let mut pool = ErrorPool::default();
    // Serial, in row-major order: the f64 sum is the same bits on every run.
    Zip::from(pred.view()).and(gt.view()).for_each(|&p, &g| {
        let g = g as f64;
        if valid.contains(&g) {
            pool.add((p as f64 - g).abs() / interval);
        }
    });
    Ok(pool.metrics())
}

/// Depth errors (in Δ) pooled over pixels: the sums behind [`DepthMetrics`], so that pixels of
/// many maps, or one class of pixels (e.g. those some source cannot see), give one figure.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct ErrorPool {
    n: usize,
    sum: f64,
    n1: usize,
    n3: usize,
}

impl ErrorPool {
    /// Adds one pixel's error `|pred - gt| / Δ`; a non-finite error (a non-finite prediction)
    /// counts as a miss with an infinite error.
    pub fn add(&mut self, err: f64) {
        let err = if err.is_finite() { err } else { f64::INFINITY };
        self.n += 1;
        self.sum += err;
        self.n1 += (err < 1.0) as usize;
        self.n3 += (err < 3.0) as usize;
    }

    /// Adds the pixels of `other`.
    pub fn merge(&mut self, other: &ErrorPool) {
        self.n += other.n;
        self.sum += other.sum;
        self.n1 += other.n1;
        self.n3 += other.n3;
    }

    /// The pooled metrics (NaN when no pixel was added).
    pub fn metrics(&self) -> DepthMetrics {
        let share = |k: usize| {
            if self.n == 0 {
                f64::NAN
            } else {
                k as f64 / self.n as f64
            }
        };
        DepthMetrics {
            l1: if self.n == 0 {
                f64::NAN
            } else {
                self.sum / self.n as f64
            },
            less1: share(self.n1),
            less3: share(self.n3),
            valid_pixels: self.n,
        }
    }
}

/// The errors of `pred` against `gt` (both `[H, W]`, valid pixels as in [`depth_metrics`]) split
/// by visibility: `[visible, occluded]`, where a pixel is visible when every source's mask
/// (`[H, W]`, 1 = the source sees the reference pixel, values >= 0.5 count as seen) sees it.
pub fn visibility_split(
    pred: &Map,
    gt: &Map,
    masks: &[Map],
    d_min: f64,
    interval: f64,
    max_d: f64,
) -> Result<[ErrorPool; 2]> {
    if let Some(m) = std::iter::once(pred)
        .chain(masks)
        .find(|m| m.dim() != gt.dim())
    {
        return Err(Error::Msg(format!(
            "visibility_split: a map is {}x{} but the ground truth {}x{}",
            m.width(),
            m.height(),
            gt.width(),
            gt.height()
        )));
    }
    let valid = valid_depths(d_min, interval, max_d);
    let mut pools = [ErrorPool::default(); 2];
    Zip::indexed(pred.view())
        .and(gt.view())
        .for_each(|(y, x), &p, &g| {
            let g = g as f64;
            if valid.contains(&g) {
                let seen_by_all = masks.iter().all(|m| m[[y, x]] >= 0.5);
                pools[usize::from(!seen_by_all)].add((p as f64 - g).abs() / interval);
            }
        });
    Ok(pools)
}

/// Bilinear resize with half-pixel centres (PyTorch `interpolate(mode="bilinear",
/// align_corners=False)`; equal to OpenCV `INTER_LINEAR` for integer factors, so a 2x reduction
/// averages each 2x2 block). As in the official code, invalid zeros are blended in: at the edge
/// of a surface the result is a fraction of the true depth, and such pixels can still fall inside
/// the valid range (the official quirk, kept so that numbers compare).
pub fn resize_bilinear(map: &Map, width: usize, height: usize) -> Map {
    if map.is_empty() {
        return Map::filled(width, height, 0.0);
    }
    // The two source indices and the weight of the second, per output column and per row.
    let taps = |n_out: usize, n_in: usize| -> Vec<(usize, usize, f64)> {
        let scale = n_in as f64 / n_out as f64;
        (0..n_out)
            .map(|i| {
                let s = ((i as f64 + 0.5) * scale - 0.5).max(0.0);
                let i0 = (s.floor() as usize).min(n_in - 1);
                (i0, (i0 + 1).min(n_in - 1), s - i0 as f64)
            })
            .collect()
    };
    let (xs, ys) = (taps(width, map.width()), taps(height, map.height()));
    Map::from(Array2::from_shape_fn((height, width), |(y, x)| {
        let ((x0, x1, fx), (y0, y1, fy)) = (xs[x], ys[y]);
        let top = map[[y0, x0]] as f64 * (1.0 - fx) + map[[y0, x1]] as f64 * fx;
        let bottom = map[[y1, x0]] as f64 * (1.0 - fx) + map[[y1, x1]] as f64 * fx;
        (top * (1.0 - fy) + bottom * fy) as f32
    }))
}

/// Nearest resize of a `[h, w]` grid to `[height, width]`: source index `floor(dst * scale)`
/// (PyTorch `nearest` and OpenCV `INTER_NEAREST`).
pub fn resize_nearest<T: Copy>(grid: ArrayView2<T>, width: usize, height: usize) -> Array2<T> {
    let (h, w) = grid.dim();
    Array2::from_shape_fn((height, width), |(y, x)| {
        grid[[((y * h) / height).min(h - 1), ((x * w) / width).min(w - 1)]]
    })
}

/// Area under the ROC curve of `scores` as a detector of `positives` (higher score = more likely
/// positive), by the rank-sum (Mann-Whitney) formula with ties at their average rank. Pairs with
/// a non-finite score are left out. `None` when there is no positive or no negative left, or the
/// lengths differ.
pub fn auroc(scores: &[f32], positives: &[bool]) -> Option<f64> {
    if scores.len() != positives.len() {
        return None;
    }
    let mut items: Vec<(f32, bool)> = scores
        .iter()
        .zip(positives)
        .filter(|(s, _)| s.is_finite())
        .map(|(&s, &p)| (s, p))
        .collect();
    items.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
    let n_pos = items.iter().filter(|i| i.1).count() as f64;
    let n_neg = items.len() as f64 - n_pos;
    if n_pos == 0.0 || n_neg == 0.0 {
        return None;
    }
    let mut rank_sum = 0f64;
    let mut i = 0;
    while i < items.len() {
        let mut j = i;
        while j < items.len() && items[j].0 == items[i].0 {
            j += 1;
        }
        // Ranks i+1 ..= j share their mean.
        let avg_rank = (i + 1 + j) as f64 / 2.0;
        let pos = items[i..j].iter().filter(|t| t.1).count() as f64;
        rank_sum += avg_rank * pos;
        i = j;
    }
    Some((rank_sum - n_pos * (n_pos + 1.0) / 2.0) / (n_pos * n_neg))
}

/// Settings of [`evaluate_depth`].
#[derive(Debug, Clone, Default)]
pub struct DepthEvalConfig {
    /// The scene's folder layout, as `vismvs-infer --layout` (`None`: the one the prediction
    /// folder's run fingerprint names, else blended).
    pub layout: Option<Layout>,
    /// The DTU scan (`None`: the fingerprint's); only for the dtu layout.
    pub scan: Option<u32>,
    /// Hypotheses when the scene's cam file gives none. `None`: the number in the cam file
    /// inference wrote beside each map (else 128, as BlendedMVS training).
    pub max_d: Option<f64>,
    /// Multiplies the scene's cam file interval (the official `--interval_scale`). `None`: the
    /// interval of the cam file inference wrote beside each map (else 1).
    pub interval_scale: Option<f64>,
    /// Pair uncertainty file names in the prediction folder; `{ref}` and `{src}` (or `{ref:08}`,
    /// `{src:08}`) become the zero-padded view ids. `None`: the folder's own names
    /// ([`OutputNames::uncertainty`], `%08d_flowN_uncert_%08d.pfm`).
    pub uncert_pattern: Option<String>,
}

/// The ground truth of a scene, read through its layout's path templates
/// ([`crate::data::layout`], the same ones inference reads).
struct GtScene {
    /// The folder the templates are relative to.
    dir: PathBuf,
    /// `scanN` for DTU, else empty.
    scene: String,
    layout: Layout,
    paths: LayoutPaths,
}

impl GtScene {
    /// The scene `gt` (its own folder, or the DTU root with `scan`) in `layout`.
    fn open(gt: &Path, layout: Layout, scan: Option<u32>) -> Result<Self> {
        let paths = layout.paths();
        let scene = match (layout, scan) {
            (Layout::Dtu, Some(n)) => format!("scan{n}"),
            (Layout::Dtu, None) => {
                return Err(Error::Msg(
                    "depth evaluation: the dtu layout needs the scan (--scan N)".into(),
                ))
            }
            _ => String::new(),
        };
        if paths.depth.is_none() {
            return Err(Error::invalid(
                gt,
                format!(
                    "the {} layout has no ground-truth depth maps",
                    layout_name(layout)
                ),
            ));
        }
        Ok(GtScene {
            // As inference: the scene folder itself, or the DTU root (the templates name scanN).
            dir: gt.to_path_buf(),
            scene,
            layout,
            paths,
        })
    }

    fn fill(&self, view: usize, src: usize) -> Fill<'_> {
        Fill {
            scene: &self.scene,
            view,
            src,
            light: 0,
        }
    }

    /// The GT depth map of `view`.
    fn depth(&self, view: usize) -> Result<PathBuf> {
        let t = self.paths.depth.as_deref().expect("checked in open");
        layout::resolve(&self.dir, t, &self.fill(view, 0))
    }

    /// The scene's camera file of `view`.
    fn cam(&self, view: usize) -> Result<PathBuf> {
        layout::resolve(&self.dir, &self.paths.cam, &self.fill(view, 0))
    }

    /// The occlusion mask of (`view`, `src`), if the layout has them.
    fn occlusion(&self, view: usize, src: usize) -> Option<PathBuf> {
        let t = self.paths.occlusion.as_deref()?;
        layout::resolve(&self.dir, t, &self.fill(view, src)).ok()
    }

    /// The scene's pair list, if it reads.
    fn pairs(&self) -> Option<crate::io::pair::PairList> {
        let p = layout::resolve(&self.dir, &self.paths.pair, &self.fill(0, 0)).ok()?;
        crate::io::pair::read_pair(&p).ok()
    }

    /// The occlusion masks' folder, for messages.
    fn occlusion_hint(&self) -> String {
        match &self.paths.occlusion {
            Some(t) => self.dir.join(t).display().to_string(),
            None => format!("(the {} layout has none)", layout_name(self.layout)),
        }
    }
}

fn layout_name(l: Layout) -> String {
    serde_json::to_string(&l)
        .unwrap_or_default()
        .trim_matches('"')
        .to_string()
}

/// The depth units of one map: d_min, Δ (interval scale included) and the number of hypotheses.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Units {
    start: f64,
    interval: f64,
    max_d: f64,
}

impl Units {
    fn close(&self, o: &Units) -> bool {
        let near = |a: f64, b: f64| (a - b).abs() <= 1e-6 * a.abs().max(b.abs()).max(1e-12);
        near(self.start, o.start) && near(self.interval, o.interval) && near(self.max_d, o.max_d)
    }
}

/// The units of view `id`: those of the cam file inference wrote beside the map, unless the
/// flags of `cfg` say otherwise (then the scene's cam file read with them, and a warning when
/// the two disagree); without such a cam file, the scene's with the flags (or 1 and 128).
fn view_units(
    names: &OutputNames,
    scene: &GtScene,
    id: usize,
    cfg: &DepthEvalConfig,
) -> Result<(Units, Option<String>)> {
    let pred_cam = names.cam(id);
    let written = if pred_cam.is_file() {
        let (_, r) = crate::io::cam::read_cam(&pred_cam)?;
        Some(Units {
            start: r.start,
            interval: r.interval,
            max_d: r.num.unwrap_or(cfg.max_d.unwrap_or(128.0)),
        })
    } else {
        None
    };
    let flags = cfg.interval_scale.is_some() || cfg.max_d.is_some();
    if let (Some(w), false) = (written, flags) {
        return Ok((w, None));
    }
    let (_, r) = crate::io::cam::read_cam(&scene.cam(id)?)?;
    let scale = cfg
        .interval_scale
        .or(written.map(|w| w.interval / r.interval))
        .unwrap_or(1.0);
    let from_flags = Units {
        start: r.start,
        interval: r.interval * scale,
        max_d: r
            .num
            .or(cfg.max_d)
            .or(written.map(|w| w.max_d))
            .unwrap_or(128.0),
    };
    let warning = written.filter(|w| !w.close(&from_flags)).map(|w| {
        format!(
            "view {id}: the flags give d_min {}, interval {}, {} hypotheses, but {} (written by              inference) says d_min {}, interval {}, {} hypotheses; scoring with the flags",
            from_flags.start,
            from_flags.interval,
            from_flags.max_d,
            pred_cam.display(),
            w.start,
            w.interval,
            w.max_d
        )
    });
    Ok((from_flags, warning))
}

/// The depth metrics of one view.
#[derive(Debug, Clone, Serialize)]
pub struct ViewDepthReport {
    /// View id.
    pub view: usize,
    /// `(stage, metrics)` for every stage whose depth map exists (the last = the final depth).
    pub stages: Vec<(usize, DepthMetrics)>,
    /// AUROC of the pair uncertainty for the GT occlusion, pooled over the view's pairs.
    pub auroc: Option<f64>,
    /// Source views whose uncertainty map and occlusion mask were both found.
    pub auroc_pairs: usize,
}

/// The depth evaluation of a prediction folder.
#[derive(Debug, Clone, Serialize)]
pub struct DepthReport {
    /// Stages of the network that made the predictions (N of `%08d_flowN.pfm`).
    pub stages: usize,
    /// Per view, in id order.
    pub views: Vec<ViewDepthReport>,
    /// `(stage, mean l1, mean <1, mean <3, views)` over views with a finite l1 (as val.py).
    pub mean: Vec<(usize, f64, f64, f64, usize)>,
    /// Mean of the per-view AUROCs, if any.
    pub mean_auroc: Option<f64>,
    /// Views that could not be scored (missing GT, broken file, ...), with the reason.
    pub skipped: Vec<(usize, String)>,
    /// Notes (no uncertainty maps, ...).
    pub notes: Vec<String>,
    /// Flags that disagree with the units inference wrote beside the maps, per view.
    pub warnings: Vec<String>,
}

/// Evaluates every final depth map `%08d_flowN.pfm` in `pred` (N stages, [`OutputNames::detect`];
/// the earlier stages' `%08d_flow{1..N-1}.pfm` where present) against the scene `gt`, read
/// through its layout's templates as inference reads it (the GT depth maps, for the AUROC the
/// pair list and occlusion masks). The GT is bilinearly resized to each prediction's size
/// ([`resize_bilinear`]). d_min, Δ and the number of hypotheses come from the
/// `cam_%08d_flowN.txt` inference wrote beside each map (the interval scale it used included);
/// the flags of `cfg` override them (with a warning where they disagree), and a folder without
/// those cam files is scored with the scene's cam files and the flags. A folder whose run
/// fingerprints differ is an error ([`crate::inference::folder_fingerprint`]).
pub fn evaluate_depth(pred: &Path, gt: &Path, cfg: &DepthEvalConfig) -> Result<DepthReport> {
    evaluate_depth_reporting(pred, gt, cfg, &|_| {})
}

/// What [`evaluate_depth_reporting`] reports while it runs: [`DepthEvent::Started`] once, then
/// a [`DepthEvent::ViewScored`] or [`DepthEvent::ViewSkipped`] per view as each finishes (in no
/// fixed order: views are scored in parallel).
#[derive(Debug, Clone, Copy)]
pub enum DepthEvent<'a> {
    /// The depth maps were found.
    Started {
        /// Views to score.
        views: usize,
    },
    /// A view was scored.
    ViewScored(&'a ViewDepthReport),
    /// A view could not be scored (also in [`DepthReport::skipped`]).
    ViewSkipped {
        /// View id.
        view: usize,
        /// Why, naming the file.
        reason: &'a str,
    },
}

/// [`evaluate_depth`], telling `progress` about each view as it finishes; `progress` is called
/// from the worker threads.
pub fn evaluate_depth_reporting(
    pred: &Path,
    gt: &Path,
    cfg: &DepthEvalConfig,
    progress: &(dyn Fn(DepthEvent<'_>) + Sync),
) -> Result<DepthReport> {
    // Maps of runs with different settings are not one prediction.
    let fingerprint = crate::inference::folder_fingerprint(pred)?;
    let layout = cfg
        .layout
        .or(fingerprint.as_ref().map(|f| f.layout))
        .unwrap_or_default();
    let scan = cfg.scan.or(fingerprint.as_ref().and_then(|f| f.scan));
    let scene = GtScene::open(gt, layout, scan)?;
    let names = OutputNames::detect(pred)?;
    let ids = names.views()?;
    if ids.is_empty() {
        return Err(Error::invalid(
            pred,
            format!(
                "no %08d_flow{}.pfm depth map in this folder",
                names.stages()
            ),
        ));
    }
    let pairs = scene.pairs();
    let mut notes = Vec::new();
    let mut skipped = Vec::new();
    let mut warnings = Vec::new();
    progress(DepthEvent::Started { views: ids.len() });
    let views: Vec<ViewResult> = ids
        .par_iter()
        .map(|&id| {
            let r = evaluate_view(&names, &scene, id, pairs.as_ref(), cfg);
            match &r {
                Ok((v, _)) => progress(DepthEvent::ViewScored(v)),
                Err((view, e)) => progress(DepthEvent::ViewSkipped {
                    view: *view,
                    reason: &e.to_string(),
                }),
            }
            r
        })
        .collect();
    let mut reports = Vec::new();
    for v in views {
        match v {
            Ok((r, w)) => {
                reports.push(r);
                warnings.extend(w);
            }
            Err((id, e)) => skipped.push((id, e.to_string())),
        }
    }
    let mut mean = Vec::new();
    for stage in 1..=names.stages() {
        let ms: Vec<DepthMetrics> = reports
            .iter()
            .flat_map(|r| r.stages.iter().filter(|s| s.0 == stage).map(|s| s.1))
            .filter(|m| m.l1.is_finite())
            .collect();
        if !ms.is_empty() {
            let k = ms.len() as f64;
            mean.push((
                stage,
                ms.iter().map(|m| m.l1).sum::<f64>() / k,
                ms.iter().map(|m| m.less1).sum::<f64>() / k,
                ms.iter().map(|m| m.less3).sum::<f64>() / k,
                ms.len(),
            ));
        }
    }
    let aurocs: Vec<f64> = reports.iter().filter_map(|r| r.auroc).collect();
    let mean_auroc = (!aurocs.is_empty()).then(|| aurocs.iter().sum::<f64>() / aurocs.len() as f64);
    if reports.iter().all(|r| r.auroc_pairs == 0) {
        notes.push(format!(
            "AUROC skipped: no pair uncertainty map like {} with an occlusion mask in {}",
            uncert_path(&names, cfg, ids[0], ids[0] + 1).display(),
            scene.occlusion_hint()
        ));
    }
    Ok(DepthReport {
        stages: names.stages(),
        views: reports,
        skipped,
        mean,
        mean_auroc,
        notes,
        warnings,
    })
}

/// The pair uncertainty file of (`ref_id`, `src_id`): the pattern of `cfg`, else the folder's name.
fn uncert_path(
    names: &OutputNames,
    cfg: &DepthEvalConfig,
    ref_id: usize,
    src_id: usize,
) -> PathBuf {
    match &cfg.uncert_pattern {
        Some(p) => names.dir().join(uncert_name(p, ref_id, src_id)),
        None => names.uncertainty(ref_id, src_id),
    }
}

/// A view's report and its units warning, or the view and why it could not be scored.
type ViewResult = std::result::Result<(ViewDepthReport, Option<String>), (usize, Error)>;

fn evaluate_view(
    names: &OutputNames,
    scene: &GtScene,
    id: usize,
    pairs: Option<&crate::io::pair::PairList>,
    cfg: &DepthEvalConfig,
) -> ViewResult {
    evaluate_view_inner(names, scene, id, pairs, cfg).map_err(|e| (id, e))
}

fn evaluate_view_inner(
    names: &OutputNames,
    scene: &GtScene,
    id: usize,
    pairs: Option<&crate::io::pair::PairList>,
    cfg: &DepthEvalConfig,
) -> Result<(ViewDepthReport, Option<String>)> {
    let gt_depth = crate::io::pfm::read_pfm_map(&scene.depth(id)?)?;
    let (units, warning) = view_units(names, scene, id, cfg)?;
    let Units {
        start,
        interval,
        max_d,
    } = units;
    let mut stages = Vec::new();
    for stage in 1..=names.stages() {
        let path = names.stage_depth(id, stage);
        if stage < names.stages() && !path.exists() {
            continue;
        }
        let p = crate::io::pfm::read_pfm_map(&path)?;
        let g = resize_bilinear(&gt_depth, p.width(), p.height());
        stages.push((stage, depth_metrics(&p, &g, start, interval, max_d)?));
    }
    let (mut scores, mut labels, mut n_pairs) = (Vec::new(), Vec::new(), 0);
    for &(src, _) in pairs.and_then(|p| p.sources_of(id)).unwrap_or(&[]) {
        let up = uncert_path(names, cfg, id, src);
        let Some(occ_path) = scene.occlusion(id, src) else {
            continue;
        };
        if !up.exists() {
            continue;
        }
        let u = crate::io::pfm::read_pfm_map(&up)?;
        let occ = image::load_from_memory(&crate::io::read_bytes(&occ_path)?)
            .map_err(|e| Error::invalid(&occ_path, format!("cannot read the occlusion mask: {e}")))?
            .to_luma8();
        let occ_small = resize_nearest(crate::io::image::luma_view(&occ), u.width(), u.height());
        let g = resize_bilinear(&gt_depth, u.width(), u.height());
        let valid = valid_depths(start, interval, max_d);
        Zip::from(u.view())
            .and(g.view())
            .and(&occ_small)
            .for_each(|&s, &gd, &o| {
                if valid.contains(&(gd as f64)) {
                    scores.push(s);
                    labels.push(o < 128);
                }
            });
        n_pairs += 1;
    }
    let report = ViewDepthReport {
        view: id,
        stages,
        auroc: auroc(&scores, &labels),
        auroc_pairs: n_pairs,
    };
    Ok((report, warning))
}

/// `pattern` with `{ref}`/`{ref:08}` and `{src}`/`{src:08}` replaced by 8-digit ids.
pub fn uncert_name(pattern: &str, ref_id: usize, src_id: usize) -> String {
    pattern
        .replace("{ref:08}", &format!("{ref_id:08}"))
        .replace("{src:08}", &format!("{src_id:08}"))
        .replace("{ref}", &format!("{ref_id:08}"))
        .replace("{src}", &format!("{src_id:08}"))
}

// ---------------------------------------------------------------------------------------------
// Point clouds

/// Settings of [`point_metrics`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PointMetricsConfig {
    /// Distance threshold of precision and recall; both clouds are voxel-down-sampled at `tau / 2`
    /// for them.
    pub tau: f64,
    /// Minimum spacing of the thinned clouds used for accuracy and completeness (none if `None`).
    pub thin: Option<f64>,
    /// Distances above this are outliers, left out of accuracy and completeness (none if `None`).
    pub max_dist: Option<f64>,
}

/// The scores of a predicted cloud against a ground-truth cloud (units of the clouds).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct PointMetrics {
    /// Mean distance of the thinned prediction to the thinned GT (outliers dropped).
    pub accuracy: f64,
    /// Mean distance of the thinned GT to the thinned prediction (outliers dropped).
    pub completeness: f64,
    /// Mean of accuracy and completeness.
    pub overall: f64,
    /// Share of the down-sampled prediction within `tau` of the down-sampled GT.
    pub precision: f64,
    /// Share of the down-sampled GT within `tau` of the down-sampled prediction.
    pub recall: f64,
    /// Harmonic mean of precision and recall (0 when both are 0).
    pub f_score: f64,
    /// The threshold used.
    pub tau: f64,
    /// Points of the inputs.
    pub pred_points: usize,
    /// Points of the inputs.
    pub gt_points: usize,
    /// Points after thinning (accuracy / completeness).
    pub pred_thinned: usize,
    /// Points after thinning (accuracy / completeness).
    pub gt_thinned: usize,
}

/// Scores `pred` against `gt` and returns the thinned prediction with its distance to the GT
/// (for [`error_colors`]). Parallel nearest-neighbour queries on kd-trees.
pub fn point_metrics(
    pred: &[[f32; 3]],
    gt: &[[f32; 3]],
    cfg: &PointMetricsConfig,
) -> Result<(PointMetrics, Vec<[f32; 3]>, Vec<f32>)> {
    if !(cfg.tau > 0.0 && cfg.tau.is_finite()) {
        return Err(Error::Msg(format!(
            "tau {} is not a positive number",
            cfg.tau
        )));
    }
    let pred_t = match cfg.thin {
        Some(d) => thin(pred, d),
        None => pred.to_vec(),
    };
    let gt_t = match cfg.thin {
        Some(d) => thin(gt, d),
        None => gt.to_vec(),
    };
    let d_pred = nearest_distances(&pred_t, &gt_t);
    let d_gt = nearest_distances(&gt_t, &pred_t);
    let cut = cfg.max_dist.unwrap_or(f64::INFINITY);
    let mean_below = |d: &[f32]| {
        let kept: Vec<f64> = d.iter().map(|&v| v as f64).filter(|&v| v <= cut).collect();
        if kept.is_empty() {
            f64::NAN
        } else {
            kept.iter().sum::<f64>() / kept.len() as f64
        }
    };
    let accuracy = mean_below(&d_pred);
    let completeness = mean_below(&d_gt);

    let voxel = |p: &[[f32; 3]]| {
        let c = PointCloud {
            points: p.to_vec(),
            normals: None,
            colors: None,
        };
        crate::fusion::cloud::voxel_down_sample(&c, cfg.tau / 2.0).points
    };
    let pred_v = voxel(pred);
    let gt_v = voxel(gt);
    let share_within = |from: &[[f32; 3]], to: &[[f32; 3]]| {
        if from.is_empty() {
            return 0.0;
        }
        let d = nearest_distances(from, to);
        d.iter().filter(|&&v| (v as f64) < cfg.tau).count() as f64 / from.len() as f64
    };
    let precision = share_within(&pred_v, &gt_v);
    let recall = share_within(&gt_v, &pred_v);
    let f_score = if precision + recall > 0.0 {
        2.0 * precision * recall / (precision + recall)
    } else {
        0.0
    };
    let m = PointMetrics {
        accuracy,
        completeness,
        overall: (accuracy + completeness) / 2.0,
        precision,
        recall,
        f_score,
        tau: cfg.tau,
        pred_points: pred.len(),
        gt_points: gt.len(),
        pred_thinned: pred_t.len(),
        gt_thinned: gt_t.len(),
    };
    Ok((m, pred_t, d_pred))
}

/// Distance from each point of `from` to its nearest neighbour in `to` (infinite when `to` is
/// empty). Parallel.
pub fn nearest_distances(from: &[[f32; 3]], to: &[[f32; 3]]) -> Vec<f32> {
    if to.is_empty() {
        return vec![f32::INFINITY; from.len()];
    }
    let tree: ImmutableKdTree<f32, 3> = ImmutableKdTree::new_from_slice(to);
    from.par_iter()
        .map(|q| tree.nearest_one::<SquaredEuclidean>(q).distance.sqrt())
        .collect()
}

/// Greedy thinning as DTU's evaluation: points in input order, each kept unless a point kept
/// before it lies within `spacing`. A grid of cell `spacing` (`CellGrid`) finds the kept
/// neighbours.
pub fn thin(points: &[[f32; 3]], spacing: f64) -> Vec<[f32; 3]> {
    if spacing.is_nan() || spacing <= 0.0 {
        return points.to_vec();
    }
    let mut grid = CellGrid::new(spacing);
    let mut kept: Vec<[f32; 3]> = Vec::new();
    let s2 = spacing * spacing;
    for p in points {
        if !p.iter().all(|v| v.is_finite()) {
            continue;
        }
        let c = grid.cell(p.map(f64::from));
        let near = grid.any_near(c, |k| {
            let q = kept[k as usize];
            let d2: f64 = (0..3).map(|i| (p[i] as f64 - q[i] as f64).powi(2)).sum();
            d2 < s2
        });
        if !near {
            grid.insert(c, kept.len() as u32);
            kept.push(*p);
        }
    }
    kept
}

/// Point ids by grid cell `floor(p / size)`, for greedy thinning: with `size` at least the
/// thinning distance, a point's neighbours within it lie in its cell or the 26 around it.
pub(crate) struct CellGrid {
    size: f64,
    cells: rustc_hash::FxHashMap<[i64; 3], Vec<u32>>,
}

/// The offsets of a grid cell and its 26 neighbours, the cell itself first.
const NEIGHBOUR_CELLS: [[i64; 3]; 27] = {
    let mut cells = [[0i64; 3]; 27];
    let mut n = 1;
    let mut k = 0;
    while k < 27 {
        let d = [k / 9 - 1, (k / 3) % 3 - 1, k % 3 - 1];
        if d[0] != 0 || d[1] != 0 || d[2] != 0 {
            cells[n] = d;
            n += 1;
        }
        k += 1;
    }
    cells
};

impl CellGrid {
    /// An empty grid of cubes of side `size`.
    pub(crate) fn new(size: f64) -> Self {
        CellGrid {
            size,
            cells: rustc_hash::FxHashMap::default(),
        }
    }

    /// The cell of `p`.
    pub(crate) fn cell(&self, p: [f64; 3]) -> [i64; 3] {
        p.map(|v| (v / self.size).floor() as i64)
    }

    /// Whether `near` holds for an id in cell `c` or the 26 around it; the cell itself is
    /// searched first (in a dense cloud most thinned points find their neighbour there).
    pub(crate) fn any_near(&self, c: [i64; 3], mut near: impl FnMut(u32) -> bool) -> bool {
        NEIGHBOUR_CELLS.iter().any(|d| {
            self.cells
                .get(&[c[0] + d[0], c[1] + d[1], c[2] + d[2]])
                .is_some_and(|ids| ids.iter().any(|&k| near(k)))
        })
    }

    /// Adds `id` to cell `c`.
    pub(crate) fn insert(&mut self, c: [i64; 3], id: u32) {
        self.cells.entry(c).or_default().push(id);
    }
}

/// A blue-green-yellow-red ramp of `dist / max` (red at and above `max`), for a look in MeshLab.
pub fn error_colors(dist: &[f32], max: f64) -> Vec<[u8; 3]> {
    dist.iter()
        .map(|&d| {
            let t = (d as f64 / max).clamp(0.0, 1.0);
            let t = if t.is_finite() { t } else { 1.0 };
            // Piecewise linear through blue (0), cyan, green, yellow, red (1).
            let stops = [
                [0.0, 0.0, 1.0],
                [0.0, 1.0, 1.0],
                [0.0, 1.0, 0.0],
                [1.0, 1.0, 0.0],
                [1.0, 0.0, 0.0],
            ];
            let x = t * 4.0;
            let i = (x.floor() as usize).min(3);
            let f = x - i as f64;
            let c: Vec<u8> = (0..3)
                .map(|k| ((stops[i][k] * (1.0 - f) + stops[i + 1][k] * f) * 255.0).round() as u8)
                .collect();
            [c[0], c[1], c[2]]
        })
        .collect()
}

/// Reads both clouds, scores them, and returns the metrics with the thinned prediction coloured
/// by its distance to the GT (blue 0 to red at `2 tau`).
pub fn evaluate_points(
    pred: &Path,
    gt: &Path,
    cfg: &PointMetricsConfig,
) -> Result<(PointMetrics, PointCloud)> {
    let p = crate::io::ply::read_ply(pred)?;
    let g = crate::io::ply::read_ply(gt)?;
    if g.points.is_empty() {
        return Err(Error::invalid(gt, "the ground-truth cloud has no points"));
    }
    let (m, thinned, dist) = point_metrics(&p.points, &g.points, cfg)?;
    let colors = error_colors(&dist, 2.0 * cfg.tau);
    Ok((
        m,
        PointCloud {
            points: thinned,
            normals: None,
            colors: Some(colors),
        },
    ))
}

/// Where the error-coloured prediction goes by default: `<pred stem>_error.ply` beside it.
pub fn default_error_ply(pred: &Path) -> PathBuf {
    let stem = pred
        .file_stem()
        .map(|s| s.to_string_lossy().into_owned())
        .unwrap_or_default();
    pred.with_file_name(format!("{stem}_error.ply"))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn map(width: usize, data: &[f32]) -> Map {
        Map::from_vec(width, data.len() / width, data.to_vec())
    }

    /// Known answers on a 4x1 map (Δ = 2, range [10, 10 + 6·2]): pixel 3 is out of range, pixel 1
    /// is hidden from the second source; the two classes together give `depth_metrics`.
    #[test]
    fn visibility_split_known_answer() {
        let gt = map(4, &[10.0, 12.0, 20.0, 30.0]);
        let pred = map(4, &[11.0, 20.0, 20.0, 0.0]);
        let seen = map(4, &[1.0; 4]);
        let hidden = map(4, &[1.0, 0.0, 1.0, 0.0]);
        let [vis, occ] =
            visibility_split(&pred, &gt, &[seen.clone(), hidden], 10.0, 2.0, 8.0).unwrap();
        let (v, o) = (vis.metrics(), occ.metrics());
        assert_eq!(
            (v.valid_pixels, v.l1, v.less1, v.less3),
            (2, 0.25, 1.0, 1.0)
        );
        assert_eq!((o.valid_pixels, o.l1, o.less1, o.less3), (1, 4.0, 0.0, 0.0));
        let mut all = vis;
        all.merge(&occ);
        assert_eq!(
            all.metrics(),
            depth_metrics(&pred, &gt, 10.0, 2.0, 8.0).unwrap()
        );
        // Pixel 3's mask says hidden but it is out of range: no occluded pixel counted for it.
        let [vis, occ] = visibility_split(&pred, &gt, &[seen], 10.0, 2.0, 8.0).unwrap();
        assert_eq!(
            (vis.metrics().valid_pixels, occ.metrics().valid_pixels),
            (3, 0)
        );
        assert!(occ.metrics().l1.is_nan());
        assert!(visibility_split(&pred, &gt, &[map(2, &[1.0; 4])], 10.0, 2.0, 8.0).is_err());
    }

    #[test]
    fn auroc_known_answers() {
        assert_eq!(
            auroc(&[0.1, 0.2, 0.8, 0.9], &[false, false, true, true]),
            Some(1.0)
        );
        assert_eq!(
            auroc(&[0.9, 0.8, 0.2, 0.1], &[false, false, true, true]),
            Some(0.0)
        );
        assert_eq!(auroc(&[0.5; 4], &[false, true, false, true]), Some(0.5));
        // Positives at 0.3 and 0.7, negatives at 0.1, 0.5 and 0.7: of the 6 pairs, 0.3 wins 1,
        // 0.7 wins 2 and ties 1 (half a win).
        let a = auroc(
            &[0.3, 0.7, 0.1, 0.5, 0.7],
            &[true, true, false, false, false],
        )
        .unwrap();
        assert!((a - 3.5 / 6.0).abs() < 1e-12);
        assert_eq!(auroc(&[0.1, 0.2], &[true, true]), None);
        assert_eq!(auroc(&[0.1], &[true, false]), None);
    }

    #[test]
    fn depth_metrics_known_answer() {
        let gt = map(4, &[10.0, 12.0, 0.0, 100.0]);
        let pred = map(4, &[10.5, 14.0, 5.0, 100.0]);
        // d_min 10, Δ 1, max_d 12: valid range [10, 20]; pixels 0 and 1 are valid.
        let m = depth_metrics(&pred, &gt, 10.0, 1.0, 12.0).unwrap();
        assert_eq!(m.valid_pixels, 2);
        assert!((m.l1 - 1.25).abs() < 1e-12);
        assert_eq!((m.less1, m.less3), (0.5, 1.0));
        assert!(depth_metrics(&pred, &Map::filled(2, 2, 1.0), 10.0, 1.0, 12.0).is_err());
    }

    #[test]
    fn bilinear_halving_averages_blocks() {
        let m = map(4, &[1.0, 3.0, 0.0, 8.0, 5.0, 7.0, 0.0, 0.0]);
        let r = resize_bilinear(&m, 2, 1);
        assert_eq!(r.as_slice(), &[4.0, 2.0]);
        let grid = ndarray::arr2(&[[1, 2], [3, 4]]);
        assert_eq!(resize_nearest(grid.view(), 1, 1), ndarray::arr2(&[[1]]));
    }

    #[test]
    fn thinning_keeps_spacing() {
        let pts: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 0.1, 0.0, 0.0]).collect();
        let t = thin(&pts, 0.25);
        // Kept: 0, 0.3, 0.6, ... (0.2 is within 0.25 of 0).
        assert_eq!(t.len(), 34);
        assert!((t[1][0] - 0.3).abs() < 1e-6);
    }
}
