//! The official fusion reproduced (`vismvs-fuse --mode official`): `fusion.py` of the official
//! Vis-MVSNet code at commit a69f387, step by step, in its float32 arithmetic, on libtorch.
//!
//! docs/fusion.md ("--mode official") maps every function here to the official one and says
//! where this mode and the default fusion ([`super::fuse`]) differ. The functions carry the
//! official names. Tensor shapes follow the official comments: `n` reference views (1 here), `v`
//! sources, `N = n·v`, `h`, `w` the depth map's size, a trailing `31` or `41` a column vector.
//!
//! In short, per reference view and pass: every source pixel is back-projected with its depth
//! and projected into the reference (`x, y, z`, and `valid` = "the source has a depth there");
//! that 4-channel map is sampled bilinearly (zeros outside, `align_corners=False`) where the
//! reference pixel's 3D point projects into the source; a source agrees with the weight of the
//! sampled `valid` times "within 1 pixel" times "within 1 % in depth", and a pixel needs a sum of
//! at least `vthresh - 1.1`. The passes (median, average, check) run in that order over all views,
//! each from the previous pass's depths; the points are the surviving pixels, back-projected,
//! coloured from the image and given the normals of Open3D's `estimate_normals()` (30-neighbour
//! PCA over the merged cloud) turned towards their camera.
use std::collections::{BTreeSet, HashMap};
use std::num::NonZero;
use std::path::Path;

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rayon::prelude::*;
use tch::{Device, IndexOp, Kind, Tensor};

use super::{
    report_read, write_mask, FusedCloud, FusionConfig, FusionEvent, FusionSummary, Progress,
    ViewFiles, ViewSummary, PASS_STEPS,
};
use crate::io::pair::PairList;
use crate::io::ply::PointCloud;
use crate::io::{Map, OutputNames};
use crate::{Error, Result};

/// Neighbours of Open3D's `estimate_normals()` default search (`KDTreeSearchParamKNN`, 30).
pub const NORMAL_NEIGHBOURS: usize = 30;

const FLOAT_CPU: (Kind, Device) = (Kind::Float, Device::Cpu);

/// The official `get_pixel_grids`: pixel centres `(x + 0.5, y + 0.5, 1)`, `[h, w, 3, 1]`.
fn get_pixel_grids(h: i64, w: i64) -> Tensor {
    let x = (Tensor::arange(w, FLOAT_CPU) + 0.5).repeat([h, 1]);
    let y = (Tensor::arange(h, FLOAT_CPU) + 0.5).repeat([w, 1]).tr();
    let ones = x.ones_like();
    Tensor::stack(&[x, y, ones], -1).unsqueeze(-1)
}

/// The last entry of a stack of column vectors `[.., k, 1]`, kept as `[.., 1, 1]`.
fn last_row(t: &Tensor) -> Tensor {
    let k = t.size()[t.dim() - 2];
    t.narrow(-2, k - 1, 1)
}

/// The official `idx_img2cam`: homogeneous pixels `[.., h, w, 3, 1]` at `depth` `[n, 1, h, w]`
/// to homogeneous camera points `[n, h, w, 4, 1]` (`K⁻¹ x`, scaled to the depth).
fn idx_img2cam(idx_img_homo: &Tensor, depth: &Tensor, cam: &Tensor) -> Tensor {
    let k = cam.i((.., 1..2, ..3, ..3)).unsqueeze(1);
    let idx_cam = k.inverse().matmul(idx_img_homo);
    let idx_cam = &idx_cam / (last_row(&idx_cam) + 1e-9) * depth.permute([0, 2, 3, 1]).unsqueeze(4);
    let ones = last_row(&idx_cam).ones_like();
    Tensor::cat(&[idx_cam, ones], -2)
}

/// The official `idx_cam2world`: `[n, h, w, 4, 1]` camera points to world points (`E⁻¹ p`,
/// divided by the last entry plus 1e-9).
fn idx_cam2world(idx_cam_homo: &Tensor, cam: &Tensor) -> Tensor {
    let e = cam.i((.., 0..1)).unsqueeze(1);
    let p = e.inverse().matmul(idx_cam_homo);
    &p / (last_row(&p) + 1e-9)
}

/// The official `idx_world2cam`: `[n, h, w, 4, 1]` world points into the camera (`E p`, divided
/// by the last entry plus 1e-9).
fn idx_world2cam(idx_world_homo: &Tensor, cam: &Tensor) -> Tensor {
    let e = cam.i((.., 0..1)).unsqueeze(1);
    let p = e.matmul(idx_world_homo);
    &p / (last_row(&p) + 1e-9)
}

/// The official `idx_cam2img`: `[n, h, w, 4, 1]` camera points to homogeneous pixels
/// `[n, h, w, 3, 1]`, every division by `z + 1e-9` (a point behind the camera mirrors).
fn idx_cam2img(idx_cam_homo: &Tensor, cam: &Tensor) -> Tensor {
    let idx_cam = idx_cam_homo.narrow(-2, 0, 3) / (idx_cam_homo.narrow(-2, 3, 1) + 1e-9);
    let k = cam.i((.., 1..2, ..3, ..3)).unsqueeze(1);
    let p = k.matmul(&idx_cam);
    &p / (last_row(&p) + 1e-9)
}

/// The official `project_img`: samples `src_img` `[N, c, h, w]` where the pixels of the
/// destination view (at `dst_depth` `[N, 1, h, w]`) project into the source. Returns the sampled
/// image `[N, c, h, w]` (bilinear, zeros outside, `align_corners=False`) and `in_range`
/// `[N, 1, h, w]` (1 where the projection, clamped to ±1.1 in grid units, lies in `[-1, 1]`).
fn project_img(
    src_img: &Tensor,
    dst_depth: &Tensor,
    src_cam: &Tensor,
    dst_cam: &Tensor,
) -> (Tensor, Tensor) {
    let size = src_img.size();
    let (height, width) = (size[2], size[3]);
    let dst_idx_img_homo = get_pixel_grids(height, width).unsqueeze(0);
    let dst_idx_cam_homo = idx_img2cam(&dst_idx_img_homo, dst_depth, dst_cam);
    let dst_idx_world_homo = idx_cam2world(&dst_idx_cam_homo, dst_cam);
    let dst2src_idx_cam_homo = idx_world2cam(&dst_idx_world_homo, src_cam);
    let dst2src_idx_img_homo = idx_cam2img(&dst2src_idx_cam_homo, src_cam);
    let x = dst2src_idx_img_homo.i((.., .., .., 0, 0)) / width as f64;
    let y = dst2src_idx_img_homo.i((.., .., .., 1, 0)) / height as f64;
    let warp_coord = (Tensor::stack(&[x, y], -1) * 2.0 - 1.0).clamp(-1.1, 1.1);
    let (x, y) = (warp_coord.i((.., .., .., 0)), warp_coord.i((.., .., .., 1)));
    let in_range = x
        .ge(-1.0)
        .logical_and(&x.le(1.0))
        .logical_and(&y.ge(-1.0))
        .logical_and(&y.le(1.0))
        .to_kind(src_img.kind())
        .unsqueeze(1);
    // mode 0 = bilinear, padding 0 = zeros (`F.grid_sample`'s enums).
    let warped_img = src_img.grid_sampler(&warp_coord, 0, 0, false);
    (warped_img, in_range)
}

/// The official `prob_filter`: `ref_probs` `[1, S, h, w]` against one strict lower bound per
/// stage; a pixel passes when all `S` do (their sum ≥ `S - 0.1`). `[1, 1, h, w]` bool.
fn prob_filter(ref_probs: &Tensor, pthresh: &[f32]) -> Tensor {
    let s = pthresh.len() as i64;
    let t = Tensor::from_slice(pthresh).view([1, s, 1, 1]);
    let masks = ref_probs.gt_tensor(&t).to_kind(ref_probs.kind());
    masks
        .sum_dim_intlist(1, true, None::<Kind>)
        .ge(s as f64 - 0.1)
}

/// The official `get_reproj` (the version that samples a 4-channel map): every source pixel is
/// back-projected and projected into the reference, and its `(x, y, z)` and `valid` (source
/// depth above 1e-9) are sampled with [`project_img`] at the reference pixels. `ref_depth`
/// `[1, 1, h, w]`, `srcs_depth` `[1, v, 1, h, w]`, `ref_cam` `[1, 2, 4, 4]`, `srcs_cam`
/// `[1, v, 2, 4, 4]`; returns `reproj_xyd` `[1, v, 3, h, w]` and `in_range` `[1, v, 1, h, w]`
/// (in range × sampled valid).
fn get_reproj(
    ref_depth: &Tensor,
    srcs_depth: &Tensor,
    ref_cam: &Tensor,
    srcs_cam: &Tensor,
) -> (Tensor, Tensor) {
    let size = srcs_depth.size();
    let (n, v, h, w) = (size[0], size[1], size[3], size[4]);
    let srcs_depth_f = srcs_depth.view([n * v, 1, h, w]);
    let srcs_valid_f = srcs_depth_f.gt(1e-9).to_kind(srcs_depth_f.kind());
    let srcs_cam_f = srcs_cam.view([n * v, 2, 4, 4]);
    let ref_depth_r = ref_depth
        .unsqueeze(1)
        .repeat([1, v, 1, 1, 1])
        .view([n * v, 1, h, w]);
    let ref_cam_r = ref_cam
        .unsqueeze(1)
        .repeat([1, v, 1, 1, 1])
        .view([n * v, 2, 4, 4]);
    let idx_img = get_pixel_grids(h, w).unsqueeze(0);

    let srcs_idx_cam = idx_img2cam(&idx_img, &srcs_depth_f, &srcs_cam_f);
    let srcs_idx_world = idx_cam2world(&srcs_idx_cam, &srcs_cam_f);
    let srcs2ref_idx_cam = idx_world2cam(&srcs_idx_world, &ref_cam_r);
    let srcs2ref_idx_img = idx_cam2img(&srcs2ref_idx_cam, &ref_cam_r);
    let srcs2ref_xydv = Tensor::cat(
        &[
            srcs2ref_idx_img.i((.., .., .., ..2, 0)),
            srcs2ref_idx_cam.i((.., .., .., 2..3, 0)),
            srcs_valid_f.permute([0, 2, 3, 1]),
        ],
        -1,
    )
    .permute([0, 3, 1, 2]);

    let (reproj_xydv_f, in_range_f) =
        project_img(&srcs2ref_xydv, &ref_depth_r, &srcs_cam_f, &ref_cam_r);
    let reproj_xyd = reproj_xydv_f.view([n, v, 4, h, w]).i((.., .., ..3));
    let in_range = (in_range_f * reproj_xydv_f.i((.., 3..))).view([n, v, 1, h, w]);
    (reproj_xyd, in_range)
}

/// The official `vis_filter`: per source the (fractional) agreement `in_range × [distance <
/// img_dist_thresh] × [|d_ref − z| < depth_thresh · max(d_ref, z)]` (`masks` `[1, v, 1, h, w]`)
/// and the pixels whose sum reaches `vthresh − 1.1` (`mask` `[1, 1, h, w]` bool).
fn vis_filter(
    ref_depth: &Tensor,
    reproj_xyd: &Tensor,
    in_range: &Tensor,
    img_dist_thresh: f64,
    depth_thresh: f64,
    vthresh: f64,
) -> (Tensor, Tensor) {
    let size = reproj_xyd.size();
    let (h, w) = (size[3], size[4]);
    let xy = get_pixel_grids(h, w)
        .permute([3, 2, 0, 1])
        .unsqueeze(1)
        .i((.., .., ..2));
    // `Tensor.norm(dim=2)` of the official code: libtorch's 2-norm over that dimension.
    let dist_masks = (reproj_xyd.i((.., .., ..2)) - xy)
        .norm_scalaropt_dim(2.0, [2i64], true)
        .lt(img_dist_thresh);
    let ref_d = ref_depth.unsqueeze(1);
    let z = reproj_xyd.i((.., .., 2..));
    let depth_masks = (&ref_d - &z)
        .abs()
        .lt_tensor(&(ref_d.maximum(&z) * depth_thresh));
    let kind = ref_depth.kind();
    let masks = in_range * dist_masks.to_kind(kind) * depth_masks.to_kind(kind);
    let mask = masks
        .sum_dim_intlist(1, false, None::<Kind>)
        .ge(vthresh - 1.1);
    (masks, mask)
}

/// The official `ave_fusion`: `(Σ z·mask + d_ref) / (Σ mask + 1)`, `[1, 1, h, w]`.
fn ave_fusion(ref_depth: &Tensor, reproj_xyd: &Tensor, masks: &Tensor) -> Tensor {
    let z = reproj_xyd.i((.., .., 2..));
    ((z * masks).sum_dim_intlist(1, false, None::<Kind>) + ref_depth)
        / (masks.sum_dim_intlist(1, false, None::<Kind>) + 1.0)
}

/// The official `med_fusion`: the `v + 1` values `z·mask` and `d_ref` sorted descending, the one
/// at index `⌊(Σ mask + 1) / 2⌋`, times `mask`. `[1, 1, h, w]`.
fn med_fusion(ref_depth: &Tensor, reproj_xyd: &Tensor, masks: &Tensor, mask: &Tensor) -> Tensor {
    let z = reproj_xyd.i((.., .., 2..));
    let all_d = Tensor::cat(&[z * masks, ref_depth.unsqueeze(1)], 1);
    let valid_num = masks.sum_dim_intlist(1, true, None::<Kind>) + 1.0;
    let gather_idx = valid_num.floor_divide_scalar(2).to_kind(Kind::Int64);
    let (sorted, _) = all_d.sort(1, true);
    let med = sorted.gather(1, &gather_idx, false).squeeze_dim(1);
    med * mask
}

/// Which of the three passes (the official order: median, average, check).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Pass {
    Median,
    Average,
    Check,
}

/// A view as the official script holds it.
struct View {
    id: usize,
    /// `[1, 2, 4, 4]`, the official camera layout.
    cam: Tensor,
    /// `[1, 1, h, w]`, the current depth (`depth × mask`).
    depth: Tensor,
    /// `[1, 1, h, w]` bool, the pixels still in.
    mask: Tensor,
    /// Pixels with a positive depth in the input.
    pixels: usize,
    /// Pixels passing the photometric filter.
    photometric: usize,
}

/// The consistency settings of the official script (`--vthresh` and its hard-coded 1 and 0.01).
struct Thresholds {
    img_dist: f64,
    depth: f64,
    vthresh: f64,
}

/// Fuses the inference output in `data` the way the official `fusion.py` does, in memory.
///
/// `cfg` gives the official parameters: `prob_thresholds` (`--pthresh`), `min_consistent`
/// (`--vthresh` − 1), `sources` (`--view`, also the `min_views` of its `load_pair`),
/// `pixel_threshold` and `depth_threshold` (1 and 0.01 in its code), and `masks_dir`.
/// `cfg.voxel` is refused (Open3D's voxel grid is not reproduced); the cache and scratch
/// settings do not apply (all views stay in memory, as in the official script).
/// Views listed with fewer than `cfg.sources` sources are left out with their reason in
/// [`FusionSummary::skipped`], views whose files fail to load and views of another size than
/// the first in [`FusionSummary::failed`].
pub fn fuse_official(data: &Path, pairs: &PairList, cfg: &FusionConfig) -> Result<FusedCloud> {
    fuse_official_reporting(data, pairs, cfg, &mut |_| {})
}

/// [`fuse_official`], reporting to `progress` as it goes.
fn fuse_official_reporting(
    data: &Path,
    pairs: &PairList,
    cfg: &FusionConfig,
    progress: Progress,
) -> Result<FusedCloud> {
    let t0 = std::time::Instant::now();
    if cfg.voxel.is_some() {
        return Err(Error::Msg(
            "--voxel is not reproduced by --mode official (Open3D's voxel_down_sample anchors its \
             grid at the cloud's minimum bound, ours at the origin): drop it or use --mode ours"
                .to_string(),
        ));
    }
    let names = super::open_output(data, cfg)?;
    let _no_grad = tch::no_grad_guard();
    let mut summary = FusionSummary::default();

    // `load_pair(min_views=--view)`: a view with fewer sources is not fused at all.
    let mut listed = Vec::new();
    for e in &pairs.entries {
        if e.sources.len() < cfg.sources {
            summary.skipped.push((
                e.ref_id,
                format!(
                    "{} sources in the pair list, fewer than --sources {} (the official \
                     load_pair(min_views) leaves such views out)",
                    e.sources.len(),
                    cfg.sources
                ),
            ));
        } else {
            listed.push(e);
        }
    }
    let loaded: Vec<(usize, Result<View>)> = listed
        .par_iter()
        .map(|e| (e.ref_id, load_view(&names, e.ref_id, cfg)))
        .collect();
    let mut views: Vec<View> = Vec::new();
    let mut size: Option<(i64, i64)> = None;
    for (id, r) in loaded {
        match r {
            Ok(v) => {
                let s = v.depth.size();
                let hw = (s[2], s[3]);
                match size {
                    Some(first) if first != hw => summary.failed.push((
                        id,
                        format!(
                            "{}: the depth map is {}x{} but the first view's is {}x{} (the \
                             official script stacks the views and needs one size)",
                            ViewFiles::new(&names, id).depth.display(),
                            hw.1,
                            hw.0,
                            first.1,
                            first.0
                        ),
                    )),
                    _ => {
                        size = Some(hw);
                        views.push(v);
                    }
                }
            }
            Err(e) => summary.failed.push((id, format!("{e}"))),
        }
    }
    if views.is_empty() {
        return Err(super::no_view_loaded(data, &summary));
    }
    report_read(&summary, views.len(), t0, progress);
    let sources = source_lists(&views, pairs, cfg, &mut summary);
    let thresholds = Thresholds {
        img_dist: cfg.pixel_threshold,
        depth: cfg.depth_threshold,
        vthresh: cfg.min_consistent as f64 + 1.0,
    };

    // The three passes, each computed for every view from the current depths, then applied.
    let mut geometric = vec![0usize; views.len()];
    for (step, pass) in [Pass::Median, Pass::Average, Pass::Check]
        .into_iter()
        .enumerate()
    {
        let t_pass = std::time::Instant::now();
        let updates: Vec<(Option<Tensor>, Tensor)> = (0..views.len())
            .map(|k| run_pass(&views, k, &sources[k], &thresholds, pass))
            .collect();
        for (k, (depth, vis_mask)) in updates.into_iter().enumerate() {
            let v = &mut views[k];
            v.mask = v.mask.logical_and(&vis_mask);
            v.depth = match depth {
                Some(d) => d * &v.mask,
                None => &v.depth * &v.mask,
            };
            if pass == Pass::Median {
                geometric[k] = count(&v.mask);
                if let Some(dir) = &cfg.masks_dir {
                    write_mask(dir, v.id, "geo", &mask_map(&v.mask)?)?;
                }
            }
        }
        progress(FusionEvent::Step {
            name: PASS_STEPS[step],
            seconds: t_pass.elapsed().as_secs_f64(),
        });
    }

    // Back-projection of the masked pixels, in pair-list order.
    let mut cloud = PointCloud {
        points: Vec::new(),
        normals: Some(Vec::new()),
        colors: Some(Vec::new()),
    };
    let mut dirs: Vec<[f32; 3]> = Vec::new();
    for (k, v) in views.iter().enumerate() {
        if let Some(dir) = &cfg.masks_dir {
            write_mask(dir, v.id, "final", &mask_map(&v.mask)?)?;
        }
        let files = ViewFiles::new(&names, v.id);
        let (points, colors, view_dirs) = back_project(v, &files.image, &mut summary.warnings)?;
        summary.views.push(ViewSummary {
            view: v.id,
            pixels: v.pixels,
            photometric: v.photometric,
            geometric: geometric[k],
            points: points.len(),
            sources_used: sources[k].len(),
        });
        progress(FusionEvent::ViewFused(
            summary.views.last().expect("pushed"),
        ));
        cloud.points.extend(points);
        cloud.colors.as_mut().expect("colours").extend(colors);
        dirs.extend(view_dirs);
    }
    let t_normals = std::time::Instant::now();
    cloud.normals = Some(estimate_normals(&cloud.points, &dirs));
    progress(FusionEvent::Step {
        name: "normals (30-neighbour PCA of the merged cloud)",
        seconds: t_normals.elapsed().as_secs_f64(),
    });
    summary.points_before_voxel = cloud.points.len();
    summary.points = cloud.points.len();
    if summary.points == 0 {
        summary
            .warnings
            .push("no point survived the filters: the cloud is empty".to_string());
    }
    Ok(FusedCloud { cloud, summary })
}

/// [`fuse_official`] written to the binary PLY `out` (atomically); `progress` hears what
/// happens as it happens ([`FusionEvent`]).
pub fn fuse_official_to_ply(
    data: &Path,
    pairs: &PairList,
    cfg: &FusionConfig,
    out: &Path,
    progress: Progress,
) -> Result<FusionSummary> {
    let fused = fuse_official_reporting(data, pairs, cfg, progress)?;
    crate::io::ply::write_ply(out, &fused.cloud)?;
    Ok(fused.summary)
}

/// Loads view `id` as the official script does (camera, depth, probability maps) and applies
/// the photometric filter (`prob_filter`, then `depth *= mask`).
fn load_view(names: &OutputNames, id: usize, cfg: &FusionConfig) -> Result<View> {
    let files = ViewFiles::new(names, id);
    let (camera, range) = super::read_camera(&files)?;
    let mut depth = crate::io::pfm::read_pfm_map(&files.depth)?;
    let mut pixels = 0;
    for d in depth.as_slice_mut() {
        if !d.is_finite() {
            // A NaN would survive `depth × 0`; no inference writes one.
            *d = 0.0;
        } else if *d > 0.0 {
            pixels += 1;
        }
    }
    let (w, h) = (depth.width() as i64, depth.height() as i64);
    let mut probs = Vec::with_capacity(files.probs.len());
    for path in &files.probs {
        let prob = crate::io::pfm::read_pfm_map(path)?;
        if prob.dim() != depth.dim() {
            return Err(Error::invalid(
                path,
                format!(
                    "probability map is {}x{} but the depth map {} is {}x{}",
                    prob.width(),
                    prob.height(),
                    files.depth.display(),
                    w,
                    h
                ),
            ));
        }
        probs.push(Tensor::from_slice(prob.as_slice()).view([h, w]));
    }
    let ref_probs = Tensor::stack(&probs, 0).unsqueeze(0);
    // The last N thresholds for N stages (checked in `fuse_official`).
    let pthresh = &cfg.prob_thresholds[cfg.prob_thresholds.len() - files.probs.len()..];
    let mask = prob_filter(&ref_probs, pthresh);
    let depth = Tensor::from_slice(depth.as_slice()).view([1, 1, h, w]) * &mask;
    let photometric = count(&mask);
    if let Some(dir) = &cfg.masks_dir {
        write_mask(dir, id, "photo", &mask_map(&mask)?)?;
    }
    Ok(View {
        id,
        cam: camera.to_official_tensor(&range).unsqueeze(0),
        depth,
        mask,
        pixels,
        photometric,
    })
}

/// The sources of each view (indices into `views`): the pair list's, best first, those that
/// were loaded (the view itself included, as the official script counts it), at most
/// `cfg.sources`. Sources that were left out get a warning in `summary`.
fn source_lists(
    views: &[View],
    pairs: &PairList,
    cfg: &FusionConfig,
    summary: &mut FusionSummary,
) -> Vec<Vec<usize>> {
    let index: HashMap<usize, usize> = views.iter().enumerate().map(|(k, v)| (v.id, k)).collect();
    views
        .iter()
        .map(|v| {
            let listed = pairs.sources_of(v.id).unwrap_or(&[]);
            let missing: BTreeSet<usize> = listed
                .iter()
                .map(|&(s, _)| s)
                .filter(|s| !index.contains_key(s))
                .collect();
            if !missing.is_empty() {
                let ids: Vec<String> = missing.iter().map(|s| s.to_string()).collect();
                summary.warnings.push(format!(
                    "view {}: sources {} are not fused (left out above) and not used",
                    v.id,
                    ids.join(", ")
                ));
            }
            listed
                .iter()
                .filter_map(|(s, _)| index.get(s).copied())
                .take(cfg.sources)
                .collect()
        })
        .collect()
}

/// One pass of view `k`: the depth update (`None` for the check pass) and the `vis_filter` mask.
fn run_pass(
    views: &[View],
    k: usize,
    sources: &[usize],
    t: &Thresholds,
    pass: Pass,
) -> (Option<Tensor>, Tensor) {
    let v = &views[k];
    let ref_depth = &v.depth;
    if sources.is_empty() {
        // No source: every sum is 0 (the official script would fail to stack no views).
        let mask = ref_depth.zeros_like().ge(t.vthresh - 1.1);
        let depth = match pass {
            Pass::Median => Some(ref_depth * &mask),
            Pass::Average => Some(ref_depth.shallow_clone()),
            Pass::Check => None,
        };
        return (depth, mask);
    }
    let srcs_depth = Tensor::stack(
        &sources
            .iter()
            .map(|&s| views[s].depth.shallow_clone())
            .collect::<Vec<_>>(),
        1,
    );
    let srcs_cam = Tensor::stack(
        &sources
            .iter()
            .map(|&s| views[s].cam.shallow_clone())
            .collect::<Vec<_>>(),
        1,
    );
    let (reproj_xyd, in_range) = get_reproj(ref_depth, &srcs_depth, &v.cam, &srcs_cam);
    let (vis_masks, vis_mask) = vis_filter(
        ref_depth,
        &reproj_xyd,
        &in_range,
        t.img_dist,
        t.depth,
        t.vthresh,
    );
    let depth = match pass {
        Pass::Median => Some(med_fusion(ref_depth, &reproj_xyd, &vis_masks, &vis_mask)),
        Pass::Average => Some(ave_fusion(ref_depth, &reproj_xyd, &vis_masks)),
        Pass::Check => None,
    };
    (depth, vis_mask)
}

/// The points of a view, their colours and the direction from each point to the camera centre.
type ViewPoints = (Vec<[f32; 3]>, Vec<[u8; 3]>, Vec<[f32; 3]>);

/// The points of view `v` (its masked pixels, back-projected with `idx_img2cam` and
/// `idx_cam2world`, row by row), their colours from `image` and the direction from each point
/// to the camera centre (for the normals' orientation).
fn back_project(v: &View, image: &Path, warnings: &mut Vec<String>) -> Result<ViewPoints> {
    let size = v.depth.size();
    let (h, w) = (size[2], size[3]);
    let idx_img = get_pixel_grids(h, w).unsqueeze(0);
    let idx_cam = idx_img2cam(&idx_img, &v.depth, &v.cam);
    let points = idx_cam2world(&idx_cam, &v.cam).i((.., .., .., ..3, 0));
    let r = v.cam.i((.., 0, ..3, ..3));
    let t = v.cam.i((.., 0, ..3, 3..));
    let cam_center = (-r.transpose(-2, -1)).matmul(&t).i((.., .., 0));
    let dir_vec = cam_center.reshape([-1, 1, 1, 3]) - &points;
    let points = Vec::<f32>::try_from(points.contiguous().view([-1]))?;
    let dir_vec = Vec::<f32>::try_from(dir_vec.contiguous().view([-1]))?;
    let mask = Vec::<u8>::try_from(v.mask.to_kind(Kind::Uint8).contiguous().view([-1]))?;
    let rgb = match crate::io::image::read_rgb(image) {
        Ok(img) if img.width() as i64 == w && img.height() as i64 == h => Some(img),
        Ok(img) => {
            warnings.push(format!(
                "view {}: {} is {}x{}, not the depth map's {w}x{h}; points are grey",
                v.id,
                image.display(),
                img.width(),
                img.height()
            ));
            None
        }
        Err(e) => {
            warnings.push(format!("view {}: no colours ({e}); points are grey", v.id));
            None
        }
    };
    let mut out_p = Vec::new();
    let mut out_c = Vec::new();
    let mut out_d = Vec::new();
    for (i, _) in mask.iter().enumerate().filter(|(_, &m)| m != 0) {
        out_p.push([points[3 * i], points[3 * i + 1], points[3 * i + 2]]);
        out_d.push([dir_vec[3 * i], dir_vec[3 * i + 1], dir_vec[3 * i + 2]]);
        out_c.push(match &rgb {
            Some(img) => {
                let p = img
                    .get_pixel((i as i64 % w) as u32, (i as i64 / w) as u32)
                    .0;
                p.map(official_color)
            }
            None => [128, 128, 128],
        });
    }
    Ok((out_p, out_c, out_d))
}

/// An 8-bit channel through the official path: `/ 255` in float32, into Open3D's double
/// colours, written as `uchar` by its PLY writer (`× 255`, clamped, truncated). Gives `v` back
/// for all 256 values (a unit test checks it); kept so the path is the official one.
fn official_color(v: u8) -> u8 {
    let c = (v as f32 / 255.0) as f64;
    (c * 255.0).clamp(0.0, 255.0) as u8
}

/// Normals as Open3D's `estimate_normals()` computes them (the eigenvector of the smallest
/// eigenvalue of the covariance of each point's 30 nearest neighbours, itself included; fewer
/// than 3 points give `(0, 0, 1)`), then turned as the official script turns them: kept where
/// their dot product with `dirs` (point to camera centre) is positive, negated elsewhere.
/// `points`, `dirs`: one per point.
pub fn estimate_normals(points: &[[f32; 3]], dirs: &[[f32; 3]]) -> Vec<[f32; 3]> {
    let pts: Vec<[f64; 3]> = points.iter().map(|p| p.map(|c| c as f64)).collect();
    let raw: Vec<[f64; 3]> = if pts.len() < 3 {
        vec![[0.0, 0.0, 1.0]; pts.len()]
    } else {
        let tree: ImmutableKdTree<f64, 3> = ImmutableKdTree::new_from_slice(&pts);
        let k = NonZero::new(NORMAL_NEIGHBOURS.min(pts.len())).expect("at least 3 points");
        pts.par_iter()
            .map(|q| {
                let nn = tree.nearest_n::<SquaredEuclidean>(q, k);
                let nb: Vec<[f64; 3]> = nn.iter().map(|n| pts[n.item as usize]).collect();
                pca_normal(&nb)
            })
            .collect()
    };
    raw.iter()
        .zip(dirs)
        .map(|(n, d)| {
            let dot: f64 = (0..3).map(|i| n[i] * d[i] as f64).sum();
            let s = if dot > 0.0 { 1.0 } else { -1.0 };
            n.map(|c| (c * s) as f32)
        })
        .collect()
}

/// The unit eigenvector of the smallest eigenvalue of the covariance of `nb` (`(0, 0, 1)` when
/// the covariance is zero, as Open3D).
fn pca_normal(nb: &[[f64; 3]]) -> [f64; 3] {
    let n = nb.len() as f64;
    let mut mean = [0.0; 3];
    for p in nb {
        for (m, x) in mean.iter_mut().zip(p) {
            *m += x / n;
        }
    }
    let mut c = [[0.0; 3]; 3];
    for p in nb {
        let d = [p[0] - mean[0], p[1] - mean[1], p[2] - mean[2]];
        for (row, di) in c.iter_mut().zip(d) {
            for (cij, dj) in row.iter_mut().zip(d) {
                *cij += di * dj / n;
            }
        }
    }
    if c.iter().flatten().all(|&x| x == 0.0) {
        return [0.0, 0.0, 1.0];
    }
    smallest_eigenvector(c)
}

/// The unit eigenvector of the smallest eigenvalue of the symmetric 3x3 `a` (cyclic Jacobi
/// rotations to convergence).
fn smallest_eigenvector(mut a: [[f64; 3]; 3]) -> [f64; 3] {
    let mut v = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    for _sweep in 0..64 {
        let off = a[0][1] * a[0][1] + a[0][2] * a[0][2] + a[1][2] * a[1][2];
        let diag = a[0][0] * a[0][0] + a[1][1] * a[1][1] + a[2][2] * a[2][2];
        if off <= 1e-30 * diag || off == 0.0 {
            break;
        }
        for (p, q) in [(0, 1), (0, 2), (1, 2)] {
            if a[p][q] == 0.0 {
                continue;
            }
            let theta = (a[q][q] - a[p][p]) / (2.0 * a[p][q]);
            let t = theta.signum() / (theta.abs() + (theta * theta + 1.0).sqrt());
            let c = 1.0 / (t * t + 1.0).sqrt();
            let s = t * c;
            for row in a.iter_mut() {
                let (x, y) = (row[p], row[q]);
                row[p] = c * x - s * y;
                row[q] = s * x + c * y;
            }
            let (rp, rq) = (a[p], a[q]);
            a[p] = std::array::from_fn(|k| c * rp[k] - s * rq[k]);
            a[q] = std::array::from_fn(|k| s * rp[k] + c * rq[k]);
            for row in v.iter_mut() {
                let (x, y) = (row[p], row[q]);
                row[p] = c * x - s * y;
                row[q] = s * x + c * y;
            }
        }
    }
    let i = (0..3)
        .min_by(|&i, &j| a[i][i].total_cmp(&a[j][j]))
        .expect("three eigenvalues");
    let e = [v[0][i], v[1][i], v[2][i]];
    let len = (e[0] * e[0] + e[1] * e[1] + e[2] * e[2]).sqrt();
    e.map(|x| x / len)
}

/// Pixels set in a bool mask tensor.
fn count(mask: &Tensor) -> usize {
    i64::try_from(mask.sum(Kind::Int64)).unwrap_or(0) as usize
}

/// A bool mask `[1, 1, h, w]` as a map (1 where set), for [`write_mask`].
fn mask_map(mask: &Tensor) -> Result<Map> {
    Map::from_tensor(&mask.to_kind(Kind::Float))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn official_colors_are_the_8_bit_values() {
        for v in 0..=255u8 {
            assert_eq!(official_color(v), v);
        }
    }

    /// Points on a tilted plane: the normal is the plane's, turned towards the camera.
    #[test]
    fn normals_are_the_plane_normal_facing_the_camera() {
        let n = [1.0f64, 2.0, 2.0].map(|c| c / 3.0);
        // Two directions in the plane.
        let a = [2.0f64, -1.0, 0.0].map(|c| c / 5f64.sqrt());
        let b = [
            n[1] * a[2] - n[2] * a[1],
            n[2] * a[0] - n[0] * a[2],
            n[0] * a[1] - n[1] * a[0],
        ];
        let mut points = Vec::new();
        for i in 0..12 {
            for j in 0..9 {
                let (s, t) = (i as f64 * 0.1 + 0.013 * j as f64, j as f64 * 0.07);
                points.push([0, 1, 2].map(|k| (0.5 + s * a[k] + t * b[k]) as f32));
            }
        }
        // Half the points see a camera on the +n side, half on the -n side.
        let dirs: Vec<[f32; 3]> = (0..points.len())
            .map(|i| {
                let s = if i % 2 == 0 { 1.0 } else { -1.0 };
                [0, 1, 2].map(|k| (s * (n[k] + 0.3 * a[k])) as f32)
            })
            .collect();
        let normals = estimate_normals(&points, &dirs);
        for (i, m) in normals.iter().enumerate() {
            let s = if i % 2 == 0 { 1.0 } else { -1.0 };
            for (mk, nk) in m.iter().zip(n) {
                assert!((*mk as f64 - s * nk).abs() < 1e-5, "{i}: {m:?}");
            }
        }
    }

    #[test]
    fn jacobi_finds_the_smallest_eigenvector() {
        // Q diag(3, 1, 0.25) Qᵀ with Q a rotation: the eigenvector of 0.25 is Q's third column.
        let (c, s) = (0.6f64, 0.8f64);
        let q = [
            [c, -s, 0.0],
            [s * 0.5, c * 0.5, -(0.75f64.sqrt())],
            [0.0, 0.0, 0.0],
        ];
        let q2 = [
            q[0],
            q[1],
            [
                q[0][1] * q[1][2] - q[0][2] * q[1][1],
                q[0][2] * q[1][0] - q[0][0] * q[1][2],
                q[0][0] * q[1][1] - q[0][1] * q[1][0],
            ],
        ];
        // Rows of q2 are orthonormal: A = q2ᵀ diag q2, eigenvectors are the rows.
        let l = [3.0, 1.0, 0.25];
        let mut a = [[0.0; 3]; 3];
        for i in 0..3 {
            for j in 0..3 {
                a[i][j] = (0..3).map(|k| q2[k][i] * l[k] * q2[k][j]).sum();
            }
        }
        let e = smallest_eigenvector(a);
        let dot: f64 = (0..3).map(|k| e[k] * q2[2][k]).sum();
        assert!((dot.abs() - 1.0).abs() < 1e-12, "{e:?} vs {:?}", q2[2]);
    }

    /// A fronto-parallel plane seen by two cameras that differ by a sideways shift: the
    /// re-projected coordinates are an affine function of the source pixel, so the bilinear
    /// sample is exact and every pixel whose 4 source neighbours are inside agrees with weight 1.
    #[test]
    fn get_reproj_is_exact_on_a_shifted_plane() {
        let _g = tch::no_grad_guard();
        let (h, w) = (12i64, 16i64);
        let cam = |tx: f32| {
            let mut v = [0f32; 32];
            for i in 0..4 {
                v[i * 4 + i] = 1.0;
            }
            v[3] = tx;
            v[16] = 20.0;
            v[16 + 2] = 8.0;
            v[16 + 5] = 20.0;
            v[16 + 6] = 6.0;
            v[16 + 10] = 1.0;
            Tensor::from_slice(&v).view([1, 2, 4, 4])
        };
        let depth = Tensor::full([1, 1, h, w], 2.0, FLOAT_CPU);
        // The source's translation +0.2 along x: 2 pixels of disparity at depth 2.
        let (reproj, in_range) = get_reproj(
            &depth,
            &depth.unsqueeze(1),
            &cam(0.0),
            &cam(0.2).unsqueeze(1),
        );
        let (masks, _) = vis_filter(&depth, &reproj, &in_range, 1.0, 0.01, 2.0);
        let m = Vec::<f32>::try_from(masks.contiguous().view([-1])).unwrap();
        let z = Vec::<f32>::try_from(reproj.i((0, 0, 2)).contiguous().view([-1])).unwrap();
        for y in 0..h as usize {
            for x in 0..w as usize {
                let i = y * w as usize + x;
                // The reference pixel x lands on source pixel x + 2 (its centre); its
                // neighbours are all inside while x + 2 < w.
                if x + 2 < w as usize {
                    assert!((m[i] - 1.0).abs() < 1e-6, "({x}, {y}): {}", m[i]);
                    assert!((z[i] - 2.0).abs() < 1e-5, "({x}, {y}): {}", z[i]);
                } else {
                    assert!(m[i] < 1.0, "({x}, {y}): {}", m[i]);
                }
            }
        }
    }
}
