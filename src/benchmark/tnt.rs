//! The Tanks and Temples evaluation as the benchmark's Python toolbox computes it
//! (`python_toolbox/evaluation/` of the official TanksAndTemples repository: `run.py`,
//! `registration.py`, `evaluation.py`, `trajectory_io.py`, `plot.py`, `config.py`), with the
//! Open3D operations it calls written out the way Open3D implements them (docs/benchmarks.md,
//! "Tanks and Temples", lists each one and the few places where this code differs).
//!
//! The steps of `run_evaluation` in `run.py`, for a reconstruction `pcd` and the ground truth `gt`
//! of a scene with threshold τ:
//! 1. the initial alignment ([`align_trajectory`]): the reconstruction's camera centres
//!    registered to the GT COLMAP centres mapped by `<scene>_trans.txt` (a similarity, RANSAC over
//!    the correspondences camera `k` <-> camera `k`); without a trajectory, the identity;
//! 2. ICP refinement at three scales ([`refine`]): voxel τ with correspondences up to 80 τ, voxel
//!    τ/2 up to 20 τ, then the clouds themselves (uniformly thinned to at most 4 million points) up
//!    to 2 τ; each point-to-point with scaling, on the clouds cropped by `<scene>.json`;
//! 3. `EvaluateHisto` ([`evaluate_histo`]): both clouds cropped and voxel-down-sampled at τ/2;
//!    precision = share of reconstruction points closer than τ to the GT, recall = share of GT
//!    points closer than τ to the reconstruction, F = 2PR / (P + R), and the cumulative curves.
use std::path::{Path, PathBuf};

use kiddo::{ImmutableKdTree, SquaredEuclidean};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use rayon::prelude::*;
use serde::{Deserialize, Serialize};

use crate::colmap::align::{centroid, umeyama};
use crate::io::log::{read_log, LogEntry};
use crate::io::read_text;
use crate::linalg::{Mat4, Vec3};
use crate::{Error, Result};

/// A point in double precision (Open3D keeps clouds as doubles).
pub type Point = [f64; 3];

/// The official thresholds τ (metres) of the training scenes, from `scenes_tau_dict` in the
/// toolbox's `python_toolbox/evaluation/config.py`. The ground truth of the intermediate and
/// advanced scenes is not published (they are scored by the benchmark's server), so the toolbox
/// has no threshold for them.
pub const SCENE_TAU: [(&str, f64); 7] = [
    ("Barn", 0.01),
    ("Caterpillar", 0.005),
    ("Church", 0.025),
    ("Courthouse", 0.025),
    ("Ignatius", 0.003),
    ("Meetingroom", 0.01),
    ("Truck", 0.005),
];

/// The official τ of `scene` (names as the toolbox spells them, case-sensitive).
pub fn scene_tau(scene: &str) -> Option<f64> {
    SCENE_TAU.iter().find(|(s, _)| *s == scene).map(|(_, t)| *t)
}

/// The curves run from 0 to `PLOT_STRETCH * τ` (`plot_stretch` in `run.py`).
pub const PLOT_STRETCH: f64 = 5.0;
/// Above this many points, the last ICP stage thins the clouds uniformly (`MAX_POINT_NUMBER` in
/// `registration.py`).
pub const MAX_POINT_NUMBER: usize = 4_000_000;
/// A reconstruction trajectory longer than this holds every video frame; it is reduced to the
/// GT's frames with `<scene>_mapping_reference.txt` (`trajectory_alignment` in `registration.py`).
pub const SPARSE_TRAJECTORY_LIMIT: usize = 1600;

// ---------------------------------------------------------------------------------------------
// 4x4 transformations

/// The 4x4 identity.
pub fn identity4() -> Mat4 {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

/// `a b`.
pub fn mat4_mul(a: &Mat4, b: &Mat4) -> Mat4 {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        for (j, v) in row.iter_mut().enumerate() {
            *v = (0..4).map(|k| a[i][k] * b[k][j]).sum();
        }
    }
    m
}

/// Maps points by a 4x4 transformation, homogeneous coordinates divided by `w` (Open3D's
/// `TransformPoints`).
pub fn transform_points(m: &Mat4, points: &[Point]) -> Vec<Point> {
    points.par_iter().map(|p| transform_point(m, p)).collect()
}

fn transform_point(m: &Mat4, p: &Point) -> Point {
    let row = |r: &[f64; 4]| r[0] * p[0] + r[1] * p[1] + r[2] * p[2] + r[3];
    let w = row(&m[3]);
    [row(&m[0]) / w, row(&m[1]) / w, row(&m[2]) / w]
}

/// `x -> s R x + t` as a 4x4 matrix.
pub fn similarity_matrix(s: &crate::colmap::align::Similarity) -> Mat4 {
    let mut m = identity4();
    for (i, row) in m.iter_mut().take(3).enumerate() {
        for (j, v) in row.iter_mut().take(3).enumerate() {
            *v = s.scale * s.rotation[i][j];
        }
        row[3] = s.translation[i];
    }
    m
}

/// Reads a 4x4 matrix written as 4 lines of 4 numbers (`<scene>_trans.txt`, read with
/// `np.loadtxt` by the toolbox: blank lines and `#` comments are skipped).
pub fn read_matrix4(path: &Path) -> Result<Mat4> {
    let text = read_text(path)?;
    let rows: Vec<(usize, &str)> = text
        .lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.split('#').next().unwrap_or("").trim()))
        .filter(|(_, l)| !l.is_empty())
        .collect();
    if rows.len() != 4 {
        return Err(Error::parse(
            path,
            rows.last().map_or(1, |r| r.0),
            format!("a 4x4 matrix has 4 rows, found {}", rows.len()),
        ));
    }
    let mut m = [[0.0; 4]; 4];
    for ((line, text), row) in rows.into_iter().zip(m.iter_mut()) {
        let values: Vec<&str> = text.split_whitespace().collect();
        if values.len() != 4 {
            return Err(Error::parse(
                path,
                line,
                format!("a matrix row has 4 numbers, found {}", values.len()),
            ));
        }
        for (v, t) in row.iter_mut().zip(values) {
            *v = t
                .parse::<f64>()
                .ok()
                .filter(|x| x.is_finite())
                .ok_or_else(|| Error::parse(path, line, format!("{t:?} is not a finite number")))?;
        }
    }
    Ok(m)
}

// ---------------------------------------------------------------------------------------------
// Crop volume

/// The axis a crop polygon is orthogonal to.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
pub enum Axis {
    /// The polygon lies in the y-z plane.
    X,
    /// The polygon lies in the x-z plane.
    Y,
    /// The polygon lies in the x-y plane.
    Z,
}

/// A crop volume (`<scene>.json`, Open3D's `SelectionPolygonVolume`): a polygon in the plane
/// orthogonal to an axis, extruded from `axis_min` to `axis_max` along it.
#[derive(Debug, Clone, PartialEq)]
pub struct CropVolume {
    /// The extrusion axis.
    pub orthogonal_axis: Axis,
    /// Lowest coordinate along the axis (inclusive).
    pub axis_min: f64,
    /// Highest coordinate along the axis (inclusive).
    pub axis_max: f64,
    /// The polygon's vertices in order (their coordinate along the axis is not used).
    pub bounding_polygon: Vec<Point>,
}

/// The JSON of a crop volume as Open3D writes it; fields Open3D does not read are ignored, as
/// Open3D ignores them.
#[derive(Deserialize)]
struct CropFile {
    class_name: String,
    #[serde(default = "one")]
    version_major: i64,
    #[serde(default)]
    version_minor: i64,
    orthogonal_axis: String,
    axis_min: f64,
    axis_max: f64,
    bounding_polygon: Vec<[f64; 3]>,
}

fn one() -> i64 {
    1
}

impl CropVolume {
    /// Reads `<scene>.json`.
    pub fn read(path: &Path) -> Result<Self> {
        Self::parse(&read_text(path)?, path)
    }

    /// [`CropVolume::read`] on text in memory; `origin` names it in errors. Open3D's reader
    /// (`SelectionPolygonVolume::ConvertFromJsonValue`) is followed, except that a missing or
    /// unknown `orthogonal_axis` and missing bounds are errors here (Open3D would crop everything
    /// away or crop at 0).
    pub fn parse(text: &str, origin: &Path) -> Result<Self> {
        let f: CropFile = serde_json::from_str(text)
            .map_err(|e| Error::parse(origin, e.line().max(1), e.to_string()))?;
        if f.class_name != "SelectionPolygonVolume" || f.version_major != 1 || f.version_minor != 0
        {
            return Err(Error::invalid(
                origin,
                format!(
                    "not a SelectionPolygonVolume 1.0 (class_name {:?}, version {}.{})",
                    f.class_name, f.version_major, f.version_minor
                ),
            ));
        }
        let orthogonal_axis = match f.orthogonal_axis.as_str() {
            "x" | "X" => Axis::X,
            "y" | "Y" => Axis::Y,
            "z" | "Z" => Axis::Z,
            other => {
                return Err(Error::invalid(
                    origin,
                    format!("orthogonal_axis is {other:?}, not one of x, y, z"),
                ))
            }
        };
        if f.bounding_polygon.len() < 3 {
            return Err(Error::invalid(
                origin,
                format!(
                    "bounding_polygon has {} vertices, a polygon needs 3",
                    f.bounding_polygon.len()
                ),
            ));
        }
        let finite = f.axis_min.is_finite()
            && f.axis_max.is_finite()
            && f.bounding_polygon.iter().flatten().all(|v| v.is_finite());
        if !finite {
            return Err(Error::invalid(origin, "a bound or vertex is not finite"));
        }
        Ok(CropVolume {
            orthogonal_axis,
            axis_min: f.axis_min,
            axis_max: f.axis_max,
            bounding_polygon: f.bounding_polygon,
        })
    }

    /// The in-plane axes `(u, v)` and the extrusion axis `w` (Open3D's `CropInPolygon`).
    fn axes(&self) -> (usize, usize, usize) {
        match self.orthogonal_axis {
            Axis::X => (1, 2, 0),
            Axis::Y => (0, 2, 1),
            Axis::Z => (0, 1, 2),
        }
    }

    /// Whether `p` is kept (Open3D's `CropInPolygon`): `axis_min <= p_w <= axis_max`, and an odd
    /// number of the polygon's edge crossings of the line `v = p_v` lie below `p_u`. An edge
    /// crosses when one end is below `p_v` and the other at or above it. So of a square's borders,
    /// the low `u` and low `v` sides are outside and the high sides inside. A non-finite point is
    /// outside.
    pub fn contains(&self, p: &Point) -> bool {
        if !p.iter().all(|x| x.is_finite()) {
            return false;
        }
        let (u, v, w) = self.axes();
        if p[w] < self.axis_min || p[w] > self.axis_max {
            return false;
        }
        let poly = &self.bounding_polygon;
        let mut below = 0usize;
        for i in 0..poly.len() {
            let (a, b) = (&poly[i], &poly[(i + 1) % poly.len()]);
            if (a[v] < p[v] && b[v] >= p[v]) || (b[v] < p[v] && a[v] >= p[v]) {
                let node = a[u] + (p[v] - a[v]) / (b[v] - a[v]) * (b[u] - a[u]);
                // `std::lower_bound` over the sorted nodes finds the first node >= p_u: its index
                // is the number of nodes below p_u.
                below += usize::from(node < p[u]);
            }
        }
        below % 2 == 1
    }

    /// The points inside, in their order (`crop_point_cloud`).
    pub fn crop(&self, points: &[Point]) -> Vec<Point> {
        points
            .par_iter()
            .filter(|p| self.contains(p))
            .copied()
            .collect()
    }
}

// ---------------------------------------------------------------------------------------------
// Down-sampling

/// Open3D's `PointCloud::VoxelDownSample`: voxels of edge `voxel_size` whose grid starts at the
/// cloud's minimum bound less half a voxel; each voxel's point is the mean of its points, summed
/// in input order. The voxels come out in the order of their integer index (Open3D's come in the
/// order of its hash map, which changes no score). Points must be finite (a cropped cloud is).
pub fn voxel_down_sample(points: &[Point], voxel_size: f64) -> Result<Vec<Point>> {
    if !(voxel_size > 0.0 && voxel_size.is_finite()) {
        return Err(Error::Msg(format!(
            "voxel_down_sample: the voxel size {voxel_size} is not a positive number"
        )));
    }
    if points.is_empty() {
        return Ok(Vec::new());
    }
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in points {
        if !p.iter().all(|x| x.is_finite()) {
            return Err(Error::Msg(format!(
                "voxel_down_sample: the point {p:?} is not finite"
            )));
        }
        for k in 0..3 {
            lo[k] = lo[k].min(p[k]);
            hi[k] = hi[k].max(p[k]);
        }
    }
    let half = voxel_size * 0.5;
    let min_bound = lo.map(|v| v - half);
    let extent = (0..3)
        .map(|k| (hi[k] + half) - min_bound[k])
        .fold(0.0, f64::max);
    if voxel_size * (i32::MAX as f64) < extent {
        return Err(Error::Msg(format!(
            "voxel_down_sample: the voxel size {voxel_size} is too small for a cloud {extent} across"
        )));
    }
    let mut keyed: Vec<([i32; 3], usize)> = points
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            let key = [0, 1, 2].map(|k| ((p[k] - min_bound[k]) / voxel_size).floor() as i32);
            (key, i)
        })
        .collect();
    // Stable: within a voxel the points keep their input order, the order of Open3D's sums.
    keyed.par_sort_by_key(|e| e.0);
    let mut out = Vec::new();
    let mut i = 0;
    while i < keyed.len() {
        let key = keyed[i].0;
        let mut sum = [0.0; 3];
        let mut n = 0usize;
        while i < keyed.len() && keyed[i].0 == key {
            let p = &points[keyed[i].1];
            for k in 0..3 {
                sum[k] += p[k];
            }
            n += 1;
            i += 1;
        }
        out.push(sum.map(|s| s / n as f64));
    }
    Ok(out)
}

/// Open3D's `uniform_down_sample`: points `0, k, 2k, ...`.
pub fn uniform_down_sample(points: &[Point], every_k: usize) -> Vec<Point> {
    points.iter().step_by(every_k.max(1)).copied().collect()
}

/// The step of the uniform thinning of `n > MAX_POINT_NUMBER` points:
/// `int(round(n / MAX_POINT_NUMBER))`, Python's `round` taking halves to the even neighbour.
fn uniform_rate(n: usize) -> usize {
    (n as f64 / MAX_POINT_NUMBER as f64).round_ties_even() as usize
}

/// How `crop_and_downsample` (`registration.py`) thins a cropped cloud.
#[derive(Debug, Clone, Copy, PartialEq)]
enum DownSample {
    /// `voxel_down_sample` at this size.
    Voxel(f64),
    /// Every `round(n / MAX_POINT_NUMBER)`-th point when there are more than
    /// [`MAX_POINT_NUMBER`], else all.
    Uniform,
}

fn down_sample(points: Vec<Point>, how: DownSample) -> Result<Vec<Point>> {
    match how {
        DownSample::Voxel(size) => voxel_down_sample(&points, size),
        DownSample::Uniform if points.len() > MAX_POINT_NUMBER => {
            Ok(uniform_down_sample(&points, uniform_rate(points.len())))
        }
        DownSample::Uniform => Ok(points),
    }
}

// ---------------------------------------------------------------------------------------------
// Nearest neighbours

/// A kd-tree over a cloud, for nearest-neighbour queries (exact, as Open3D's `KDTreeFlann`).
struct Tree {
    tree: Option<ImmutableKdTree<f64, 3>>,
}

impl Tree {
    fn new(points: &[Point]) -> Self {
        Tree {
            tree: (!points.is_empty()).then(|| ImmutableKdTree::new_from_slice(points)),
        }
    }

    /// The index of the nearest point and the squared distance to it.
    fn nearest(&self, q: &Point) -> Option<(usize, f64)> {
        let t = self.tree.as_ref()?;
        let n = t.nearest_one::<SquaredEuclidean>(q);
        Some((n.item as usize, n.distance))
    }
}

/// Distance from each point of `from` to its nearest neighbour in `to`
/// (`compute_point_cloud_distance`; 0 when `to` is empty, as Open3D gives). Parallel.
pub fn nearest_distances(from: &[Point], to: &[Point]) -> Vec<f64> {
    let tree = Tree::new(to);
    from.par_iter()
        .map(|q| tree.nearest(q).map_or(0.0, |(_, d2)| d2.sqrt()))
        .collect()
}

// ---------------------------------------------------------------------------------------------
// ICP

/// When ICP stops (Open3D's `ICPConvergenceCriteria`): after `max_iteration` iterations, or when
/// an iteration changes the fitness by less than `relative_fitness` and the inlier RMSE by less
/// than `relative_rmse`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct IcpCriteria {
    /// Fitness change below which ICP may stop.
    pub relative_fitness: f64,
    /// Inlier RMSE change below which ICP may stop.
    pub relative_rmse: f64,
    /// Most iterations.
    pub max_iteration: usize,
}

impl IcpCriteria {
    /// What the toolbox asks for: `ICPConvergenceCriteria(1e-6, max_itr)` with `max_itr = 20`.
    /// Open3D's binding reads these positional arguments as `relative_fitness = 1e-6` and
    /// `relative_rmse = 20`, leaving `max_iteration` at its default of 30, so ICP runs until
    /// the fitness stops changing, at most 30 iterations.
    pub const TOOLBOX: IcpCriteria = IcpCriteria {
        relative_fitness: 1e-6,
        relative_rmse: 20.0,
        max_iteration: 30,
    };
}

/// The outcome of a registration.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Registration {
    /// Source to target, row-major.
    pub transformation: Mat4,
    /// Share of source points with a correspondence.
    pub fitness: f64,
    /// RMS distance of the correspondences.
    pub inlier_rmse: f64,
    /// Iterations run.
    pub iterations: usize,
}

/// Correspondences of `pcd` in `target`: per source point its nearest target point when closer
/// than `max_distance` (Open3D's `GetRegistrationResultAndCorrespondences`, whose hybrid search
/// keeps distances strictly below the radius), with the fitness and inlier RMSE.
fn correspondences(
    pcd: &[Point],
    tree: &Tree,
    max_distance: f64,
) -> (Vec<(usize, usize)>, f64, f64) {
    let max2 = max_distance * max_distance;
    let found: Vec<Option<(usize, usize, f64)>> = pcd
        .par_iter()
        .enumerate()
        .map(|(i, p)| {
            tree.nearest(p)
                .filter(|&(_, d2)| d2 < max2)
                .map(|(j, d2)| (i, j, d2))
        })
        .collect();
    let mut pairs = Vec::new();
    let mut error2 = 0.0;
    for (i, j, d2) in found.into_iter().flatten() {
        pairs.push((i, j));
        error2 += d2;
    }
    if pairs.is_empty() {
        return (pairs, 0.0, 0.0);
    }
    let n = pairs.len() as f64;
    (pairs, n / pcd.len() as f64, (error2 / n).sqrt())
}

/// Open3D's `TransformationEstimationPointToPoint`: the least-squares similarity (Umeyama's closed
/// form, as Eigen's `umeyama`) of the corresponding points, the scale fixed at 1 without
/// `with_scaling`. The identity when the pairs cannot fix one (none, coincident or collinear).
fn estimate_point_to_point(
    source: &[Point],
    target: &[Point],
    pairs: &[(usize, usize)],
    with_scaling: bool,
) -> Mat4 {
    let src: Vec<Vec3> = pairs.iter().map(|&(i, _)| source[i]).collect();
    let dst: Vec<Vec3> = pairs.iter().map(|&(_, j)| target[j]).collect();
    similarity_of(&src, &dst, with_scaling).unwrap_or_else(identity4)
}

/// The least-squares similarity mapping `src` onto `dst` (rigid when `with_scaling` is false),
/// or `None` when the points cannot fix one.
fn similarity_of(src: &[Vec3], dst: &[Vec3], with_scaling: bool) -> Option<Mat4> {
    let mut s = umeyama(src, dst).ok()?;
    if !with_scaling {
        // Eigen's umeyama without scaling: c = 1 and t = mean(dst) - R mean(src).
        let (ms, md) = (centroid(src), centroid(dst));
        s.scale = 1.0;
        s.translation = [0.0; 3];
        let r = s.apply(ms);
        s.translation = [md[0] - r[0], md[1] - r[1], md[2] - r[2]];
    }
    let m = similarity_matrix(&s);
    m.iter().flatten().all(|v| v.is_finite()).then_some(m)
}

/// Open3D's `registration_icp` with `TransformationEstimationPointToPoint(with_scaling)`: from
/// `init`, alternately pair each source point with its nearest target point closer than
/// `max_distance` and apply the similarity that best maps the pairs, until `criteria` stops it.
pub fn registration_icp(
    source: &[Point],
    target: &[Point],
    max_distance: f64,
    init: &Mat4,
    with_scaling: bool,
    criteria: &IcpCriteria,
) -> Result<Registration> {
    if !(max_distance > 0.0 && max_distance.is_finite()) {
        return Err(Error::Msg(format!(
            "ICP: the correspondence distance {max_distance} is not a positive number"
        )));
    }
    let tree = Tree::new(target);
    let mut transformation = *init;
    let mut pcd = if *init == identity4() {
        source.to_vec()
    } else {
        transform_points(init, source)
    };
    let (mut pairs, mut fitness, mut rmse) = correspondences(&pcd, &tree, max_distance);
    let mut iterations = 0;
    for _ in 0..criteria.max_iteration {
        let update = estimate_point_to_point(&pcd, target, &pairs, with_scaling);
        transformation = mat4_mul(&update, &transformation);
        pcd = transform_points(&update, &pcd);
        iterations += 1;
        let (p, f, r) = correspondences(&pcd, &tree, max_distance);
        let converged = (fitness - f).abs() < criteria.relative_fitness
            && (rmse - r).abs() < criteria.relative_rmse;
        (pairs, fitness, rmse) = (p, f, r);
        if converged {
            break;
        }
    }
    Ok(Registration {
        transformation,
        fitness,
        inlier_rmse: rmse,
        iterations,
    })
}

// ---------------------------------------------------------------------------------------------
// Trajectory alignment

/// The RANSAC of [`align_trajectory`]: the toolbox's settings
/// (`registration_ransac_based_on_correspondence(..., 0.2, TransformationEstimationPointToPoint(True),
/// 6, RANSACConvergenceCriteria)` with `max_iteration = 100000`) and Open3D's early exit at
/// `confidence`; the seed makes it repeatable.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RansacConfig {
    /// A camera pair is an inlier when the mapped centre lies closer than this to the GT centre
    /// (GT units, metres).
    pub max_correspondence_distance: f64,
    /// Correspondences per hypothesis.
    pub ransac_n: usize,
    /// Most hypotheses.
    pub max_iteration: usize,
    /// Stop after `log(1 - confidence) / log(1 - fitness^ransac_n)` hypotheses (Open3D's rule).
    pub confidence: f64,
    /// Seed of the sampling (ChaCha8).
    pub seed: u64,
}

impl Default for RansacConfig {
    fn default() -> Self {
        RansacConfig {
            max_correspondence_distance: 0.2,
            ransac_n: 6,
            max_iteration: 100_000,
            confidence: 0.999,
            seed: 0,
        }
    }
}

/// The similarity found by [`align_trajectory`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct TrajectoryAlignment {
    /// Reconstruction to GT, row-major.
    pub transformation: Mat4,
    /// Share of the camera pairs that are inliers.
    pub fitness: f64,
    /// RMS centre distance of the inliers (GT units).
    pub inlier_rmse: f64,
    /// Inlier camera pairs.
    pub inliers: usize,
    /// Camera pairs (the GT trajectory's length).
    pub cameras: usize,
    /// Hypotheses drawn.
    pub iterations: usize,
}

/// Registers camera centres `source[k]` to `target[k]` for `k < target.len()` with a similarity
/// (the toolbox's `trajectory_alignment`): RANSAC over minimal samples of `ransac_n` pairs, each
/// fitted with Umeyama's similarity and scored by its inliers (more inliers, then lower RMSE, as
/// Open3D's `IsBetterRANSACThan`). Unlike Open3D, the samples hold distinct pairs, the sampling is
/// seeded, and the best hypothesis is refitted on all its inliers (kept when it has at least as
/// many inliers), which makes the result repeatable and less dependent on the sample.
pub fn align_trajectory(
    source: &[Point],
    target: &[Point],
    cfg: &RansacConfig,
) -> Result<TrajectoryAlignment> {
    let n = target.len();
    if source.len() < n {
        return Err(Error::Msg(format!(
            "trajectory alignment: the reconstruction's trajectory has {} cameras, the GT's {n}: \
             camera k of one is paired with camera k of the other",
            source.len()
        )));
    }
    if cfg.ransac_n < 3 || n < cfg.ransac_n {
        return Err(Error::Msg(format!(
            "trajectory alignment: {n} cameras, fewer than the {} a hypothesis needs",
            cfg.ransac_n.max(3)
        )));
    }
    let max2 = cfg.max_correspondence_distance * cfg.max_correspondence_distance;
    let score = |m: &Mat4| -> (Vec<usize>, f64) {
        let mut inliers = Vec::new();
        let mut error2 = 0.0;
        for k in 0..n {
            let p = transform_point(m, &source[k]);
            let d2: f64 = (0..3).map(|i| (p[i] - target[k][i]).powi(2)).sum();
            if d2 < max2 {
                inliers.push(k);
                error2 += d2;
            }
        }
        let rmse = if inliers.is_empty() {
            0.0
        } else {
            (error2 / inliers.len() as f64).sqrt()
        };
        (inliers, rmse)
    };
    let better = |a: (usize, f64), b: Option<(usize, f64)>| match b {
        None => true,
        Some(b) => a.0 > b.0 || (a.0 == b.0 && a.1 < b.1),
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut best: Option<(Mat4, Vec<usize>, f64)> = None;
    let mut exit = cfg.max_iteration;
    let mut iterations = 0;
    while iterations < exit {
        iterations += 1;
        let sample = rand::seq::index::sample(&mut rng, n, cfg.ransac_n);
        let src: Vec<Vec3> = sample.iter().map(|k| source[k]).collect();
        let dst: Vec<Vec3> = sample.iter().map(|k| target[k]).collect();
        let Some(m) = similarity_of(&src, &dst, true) else {
            continue;
        };
        let (inliers, rmse) = score(&m);
        if inliers.is_empty()
            || !better(
                (inliers.len(), rmse),
                best.as_ref().map(|b| (b.1.len(), b.2)),
            )
        {
            continue;
        }
        let fitness = inliers.len() as f64 / n as f64;
        let k = (1.0 - cfg.confidence).ln() / (1.0 - fitness.powi(cfg.ransac_n as i32)).ln();
        if k < cfg.max_iteration as f64 {
            exit = k.ceil() as usize;
        }
        best = Some((m, inliers, rmse));
    }
    let Some((mut m, mut inliers, mut rmse)) = best else {
        return Err(Error::Msg(format!(
            "trajectory alignment: no similarity maps {} or more of the {n} camera centres within {} of the GT's",
            cfg.ransac_n, cfg.max_correspondence_distance
        )));
    };
    let src: Vec<Vec3> = inliers.iter().map(|&k| source[k]).collect();
    let dst: Vec<Vec3> = inliers.iter().map(|&k| target[k]).collect();
    if let Some(refit) = similarity_of(&src, &dst, true) {
        let (i2, r2) = score(&refit);
        if i2.len() >= inliers.len() {
            (m, inliers, rmse) = (refit, i2, r2);
        }
    }
    Ok(TrajectoryAlignment {
        transformation: m,
        fitness: inliers.len() as f64 / n as f64,
        inlier_rmse: rmse,
        inliers: inliers.len(),
        cameras: n,
        iterations,
    })
}

/// Reads `<scene>_mapping_reference.txt` (`read_mapping` in `registration.py`): the number of
/// sampled frames, the number of all frames, then per sampled frame two integers, the second the
/// 1-based frame number. Returns the 0-based frame of each sampled frame.
pub fn read_mapping(path: &Path) -> Result<Vec<usize>> {
    let text = read_text(path)?;
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim()));
    let mut int_line = |what: &str| -> Result<(usize, Vec<i64>)> {
        let (line, l) = lines
            .next()
            .ok_or_else(|| Error::parse(path, 1, format!("the file ends before {what}")))?;
        let v = l
            .split_whitespace()
            .map(|t| t.parse::<i64>())
            .collect::<std::result::Result<Vec<_>, _>>()
            .map_err(|_| Error::parse(path, line, format!("{what} is not integers: {l:?}")))?;
        Ok((line, v))
    };
    let (line, sampled) = int_line("the number of sampled frames")?;
    let [sampled] = sampled[..] else {
        return Err(Error::parse(path, line, "the first line holds one number"));
    };
    int_line("the number of frames")?;
    let mut frames = Vec::new();
    for _ in 0..sampled.max(0) {
        let (line, v) = int_line("a frame's mapping")?;
        match v[..] {
            [_, f] if f >= 1 => frames.push(f as usize - 1),
            _ => {
                return Err(Error::parse(
                    path,
                    line,
                    "a mapping line holds two integers, the second a 1-based frame number",
                ))
            }
        }
    }
    Ok(frames)
}

// ---------------------------------------------------------------------------------------------
// Refinement and scores

/// One ICP stage of [`refine`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct RefineStage {
    /// The voxel size of the down-sampling, or `None` for the uniform thinning of the last stage.
    pub voxel_size: Option<f64>,
    /// The largest correspondence distance.
    pub max_distance: f64,
    /// Points of the down-sampled reconstruction and GT.
    pub source_points: usize,
    /// Points of the down-sampled reconstruction and GT.
    pub target_points: usize,
    /// The ICP result; its transformation is the stage's ICP update times the stage's input.
    pub registration: Registration,
}

/// `registration_vol_ds` / `registration_unif` (`registration.py`): the reconstruction mapped by
/// `init` and cropped, the cropped GT, both down-sampled, then ICP from the identity; the result
/// composed with `init`.
fn icp_stage(
    pred: &[Point],
    gt_cropped: &[Point],
    init: &Mat4,
    volume: &CropVolume,
    how: DownSample,
    max_distance: f64,
) -> Result<RefineStage> {
    let s = down_sample(volume.crop(&transform_points(init, pred)), how)?;
    let t = down_sample(gt_cropped.to_vec(), how)?;
    let mut reg = registration_icp(
        &s,
        &t,
        max_distance,
        &identity4(),
        true,
        &IcpCriteria::TOOLBOX,
    )?;
    reg.transformation = mat4_mul(&reg.transformation, init);
    Ok(RefineStage {
        voxel_size: match how {
            DownSample::Voxel(v) => Some(v),
            DownSample::Uniform => None,
        },
        max_distance,
        source_points: s.len(),
        target_points: t.len(),
        registration: reg,
    })
}

/// The three ICP stages of `run.py` from `init`: voxel τ with correspondences up to 80 τ, voxel
/// τ/2 up to 20 τ, then the uniformly thinned clouds up to 2 τ. `gt_cropped` is the GT already
/// cropped by `volume` (cropping is idempotent, so this is the toolbox's result).
pub fn refine(
    pred: &[Point],
    gt_cropped: &[Point],
    init: &Mat4,
    volume: &CropVolume,
    tau: f64,
) -> Result<Vec<RefineStage>> {
    let r2 = icp_stage(
        pred,
        gt_cropped,
        init,
        volume,
        DownSample::Voxel(tau),
        tau * 80.0,
    )?;
    let r3 = icp_stage(
        pred,
        gt_cropped,
        &r2.registration.transformation,
        volume,
        DownSample::Voxel(tau / 2.0),
        tau * 20.0,
    )?;
    let r = icp_stage(
        pred,
        gt_cropped,
        &r3.registration.transformation,
        volume,
        DownSample::Uniform,
        2.0 * tau,
    )?;
    Ok(vec![r2, r3, r])
}

/// The cumulative curves of `get_f1_score_histo2` (`evaluation.py`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Curves {
    /// Distances: the upper bin edges, `τ/100, 2τ/100, ...` below `PLOT_STRETCH * τ`
    /// (`edges[1:]` of `np.arange(0, τ * 5, τ / 100)`).
    pub distance: Vec<f64>,
    /// Share of the reconstruction points within each distance of the GT.
    pub precision: Vec<f64>,
    /// Share of the GT points within each distance of the reconstruction.
    pub recall: Vec<f64>,
}

/// The scores of `EvaluateHisto` (`evaluation.py`).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct Histo {
    /// Share of the evaluated reconstruction points closer than τ to the evaluated GT.
    pub precision: f64,
    /// Share of the evaluated GT points closer than τ to the evaluated reconstruction.
    pub recall: f64,
    /// `2 P R / (P + R)`, 0 when both are 0.
    pub fscore: f64,
    /// Reconstruction points after crop and down-sampling.
    pub pred_evaluated: usize,
    /// GT points after crop and down-sampling.
    pub gt_evaluated: usize,
    /// The cumulative curves.
    pub curves: Curves,
}

/// `np.arange(0, stop, step)`: `ceil(stop / step)` values `i * step`.
fn arange(stop: f64, step: f64) -> Vec<f64> {
    let n = (stop / step).ceil();
    if n.is_nan() || n <= 0.0 {
        return Vec::new();
    }
    (0..n as usize).map(|i| i as f64 * step).collect()
}

/// `np.cumsum(np.histogram(d, edges)[0]) / len(d)`: per upper edge `e`, the share of `d` below
/// `e` (at or below it for the last edge, numpy's last bin being closed). `sorted` is `d` sorted.
fn cumulative(sorted: &[f64], edges: &[f64]) -> Vec<f64> {
    let n = sorted.len() as f64;
    let last = edges.len().saturating_sub(1);
    (1..edges.len())
        .map(|k| {
            let e = edges[k];
            let count = if k == last {
                sorted.partition_point(|&d| d <= e)
            } else {
                sorted.partition_point(|&d| d < e)
            };
            count as f64 / n
        })
        .collect()
}

/// `EvaluateHisto` (`evaluation.py`): the reconstruction mapped by `trans`, cropped and
/// voxel-down-sampled at `voxel_size`; the GT cropped and down-sampled the same; then the
/// precision, recall and F-score at `threshold` and the curves up to `PLOT_STRETCH * threshold`.
/// When either cloud is empty after cropping, everything is 0 (as the toolbox gives).
pub fn evaluate_histo(
    pred: &[Point],
    gt: &[Point],
    trans: &Mat4,
    volume: &CropVolume,
    voxel_size: f64,
    threshold: f64,
) -> Result<Histo> {
    let s = voxel_down_sample(&volume.crop(&transform_points(trans, pred)), voxel_size)?;
    let t = voxel_down_sample(&volume.crop(gt), voxel_size)?;
    let (pred_evaluated, gt_evaluated) = (s.len(), t.len());
    if s.is_empty() || t.is_empty() {
        return Ok(Histo {
            precision: 0.0,
            recall: 0.0,
            fscore: 0.0,
            pred_evaluated,
            gt_evaluated,
            curves: Curves {
                distance: Vec::new(),
                precision: Vec::new(),
                recall: Vec::new(),
            },
        });
    }
    let mut d1 = nearest_distances(&s, &t);
    let mut d2 = nearest_distances(&t, &s);
    let share = |d: &[f64]| d.iter().filter(|&&x| x < threshold).count() as f64 / d.len() as f64;
    let (precision, recall) = (share(&d1), share(&d2));
    let fscore = if precision + recall > 0.0 {
        2.0 * recall * precision / (recall + precision)
    } else {
        0.0
    };
    d1.par_sort_unstable_by(f64::total_cmp);
    d2.par_sort_unstable_by(f64::total_cmp);
    let edges = arange(threshold * PLOT_STRETCH, threshold / 100.0);
    Ok(Histo {
        precision,
        recall,
        fscore,
        pred_evaluated,
        gt_evaluated,
        curves: Curves {
            distance: edges.iter().skip(1).copied().collect(),
            precision: cumulative(&d1, &edges),
            recall: cumulative(&d2, &edges),
        },
    })
}

// ---------------------------------------------------------------------------------------------
// A scene

/// The files of a scene in the toolbox's dataset folder (`run.py`).
#[derive(Debug, Clone, PartialEq)]
pub struct SceneFiles {
    /// `<scene>.ply`: the ground truth.
    pub gt: PathBuf,
    /// `<scene>.json`: the crop volume.
    pub crop: PathBuf,
    /// `<scene>_trans.txt`: the GT COLMAP frame to the GT frame.
    pub alignment: PathBuf,
    /// `<scene>_COLMAP_SfM.log`: the GT COLMAP trajectory.
    pub colmap_log: PathBuf,
    /// `<scene>_mapping_reference.txt`: video frames to the GT's frames (long trajectories only).
    pub mapping: PathBuf,
}

impl SceneFiles {
    /// The files of `scene` in `dataset_dir`.
    pub fn new(dataset_dir: &Path, scene: &str) -> Self {
        let f = |suffix: &str| dataset_dir.join(format!("{scene}{suffix}"));
        SceneFiles {
            gt: f(".ply"),
            crop: f(".json"),
            alignment: f("_trans.txt"),
            colmap_log: f("_COLMAP_SfM.log"),
            mapping: f("_mapping_reference.txt"),
        }
    }
}

/// Settings of [`evaluate_scene`].
#[derive(Debug, Clone, PartialEq, Default)]
pub struct TntConfig {
    /// The threshold τ [default: the scene's official one].
    pub tau: Option<f64>,
    /// The reconstruction's camera trajectory (`.log`); without it the reconstruction is taken as
    /// already in the GT frame (the initial alignment is the identity).
    pub log: Option<PathBuf>,
    /// Skip the ICP refinement (score the initial alignment as it is).
    pub no_refine: bool,
    /// The RANSAC of the trajectory alignment.
    pub ransac: RansacConfig,
}

/// What [`evaluate_scene`] found.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct TntReport {
    /// The scene.
    pub scene: String,
    /// The threshold used.
    pub tau: f64,
    /// The scene's official threshold, if it has one.
    pub official_tau: Option<f64>,
    /// Precision at τ.
    pub precision: f64,
    /// Recall at τ.
    pub recall: f64,
    /// F-score at τ.
    pub fscore: f64,
    /// Points of the reconstruction file.
    pub pred_points: usize,
    /// Points of the GT file.
    pub gt_points: usize,
    /// Reconstruction points scored (after crop and down-sampling at τ/2).
    pub pred_evaluated: usize,
    /// GT points scored (after crop and down-sampling at τ/2).
    pub gt_evaluated: usize,
    /// The reconstruction-to-GT transformation scored, row-major.
    pub transformation: Mat4,
    /// The trajectory alignment (with a `.log`).
    pub trajectory: Option<TrajectoryAlignment>,
    /// The ICP stages (none with `no_refine`).
    pub refinement: Vec<RefineStage>,
    /// The cumulative precision and recall curves.
    pub curves: Curves,
}

fn read_points(path: &Path) -> Result<Vec<Point>> {
    let cloud = crate::io::ply::read_ply(path)?;
    Ok(cloud.points.iter().map(|p| p.map(|v| v as f64)).collect())
}

/// The initial alignment from the reconstruction's trajectory (`trajectory_alignment`).
fn initial_alignment(
    log: &Path,
    files: &SceneFiles,
    ransac: &RansacConfig,
) -> Result<TrajectoryAlignment> {
    let pred_traj = read_log(log)?;
    let gt_traj = read_log(&files.colmap_log)?;
    let gt_trans = read_matrix4(&files.alignment)?;
    let source: Vec<Point> = if pred_traj.len() > SPARSE_TRAJECTORY_LIMIT {
        let frames = read_mapping(&files.mapping)?;
        frames
            .iter()
            .map(|&f| {
                pred_traj.get(f).map(LogEntry::center).ok_or_else(|| {
                    Error::invalid(
                        &files.mapping,
                        format!(
                            "frame {} is past the {} of {}",
                            f + 1,
                            pred_traj.len(),
                            log.display()
                        ),
                    )
                })
            })
            .collect::<Result<_>>()?
    } else {
        pred_traj.iter().map(LogEntry::center).collect()
    };
    let target: Vec<Point> = gt_traj
        .iter()
        .map(|e| transform_point(&gt_trans, &e.center()))
        .collect();
    align_trajectory(&source, &target, ransac)
        .map_err(|e| Error::Msg(format!("{}: {e}", log.display())))
}

/// The whole evaluation of `run.py` for the reconstruction `pred` (a PLY) of `scene`, with the
/// scene's files in `dataset_dir` ([`SceneFiles`]).
pub fn evaluate_scene(
    pred: &Path,
    dataset_dir: &Path,
    scene: &str,
    cfg: &TntConfig,
) -> Result<TntReport> {
    evaluate_scene_reporting(pred, dataset_dir, scene, cfg, &mut |_, _| {})
}

/// [`evaluate_scene`], telling `progress` each step's name and seconds as it finishes (the
/// trajectory alignment, reading the clouds, each ICP scale, the scores).
pub fn evaluate_scene_reporting(
    pred: &Path,
    dataset_dir: &Path,
    scene: &str,
    cfg: &TntConfig,
    progress: &mut dyn FnMut(&str, f64),
) -> Result<TntReport> {
    let mut t0 = std::time::Instant::now();
    let mut step = |name: &str| {
        progress(name, t0.elapsed().as_secs_f64());
        t0 = std::time::Instant::now();
    };
    let official_tau = scene_tau(scene);
    let tau = cfg.tau.or(official_tau).ok_or_else(|| {
        let known: Vec<&str> = SCENE_TAU.iter().map(|s| s.0).collect();
        Error::Msg(format!(
            "scene {scene:?} has no official threshold (the toolbox has one for {}): give --tau",
            known.join(", ")
        ))
    })?;
    if !(tau > 0.0 && tau.is_finite()) {
        return Err(Error::Msg(format!("tau {tau} is not a positive number")));
    }
    let files = SceneFiles::new(dataset_dir, scene);
    let volume = CropVolume::read(&files.crop)?;
    let (trajectory, init) = match &cfg.log {
        Some(log) => {
            let a = initial_alignment(log, &files, &cfg.ransac)?;
            step("trajectory alignment");
            (Some(a), a.transformation)
        }
        None => (None, identity4()),
    };
    let pred_points = read_points(pred)?;
    let gt_points = read_points(&files.gt)?;
    if gt_points.is_empty() {
        return Err(Error::invalid(
            &files.gt,
            "the ground-truth cloud has no points",
        ));
    }
    let (n_pred, n_gt) = (pred_points.len(), gt_points.len());
    let gt_cropped = volume.crop(&gt_points);
    drop(gt_points);
    step("reading and cropping the clouds");
    let refinement = if cfg.no_refine {
        Vec::new()
    } else {
        let r = refine(&pred_points, &gt_cropped, &init, &volume, tau)?;
        step("ICP refinement at three scales");
        r
    };
    let transformation = refinement
        .last()
        .map_or(init, |r| r.registration.transformation);
    let h = evaluate_histo(
        &pred_points,
        &gt_cropped,
        &transformation,
        &volume,
        tau / 2.0,
        tau,
    )?;
    step("precision and recall");
    Ok(TntReport {
        scene: scene.to_string(),
        tau,
        official_tau,
        precision: h.precision,
        recall: h.recall,
        fscore: h.fscore,
        pred_points: n_pred,
        gt_points: n_gt,
        pred_evaluated: h.pred_evaluated,
        gt_evaluated: h.gt_evaluated,
        transformation,
        trajectory,
        refinement,
        curves: h.curves,
    })
}

/// The toolbox's name of the curves' picture: `PR_<scene>_@d_th_0_<τ·10⁴ as 4 digits>.png`
/// (`plot.py`).
pub fn plot_name(scene: &str, tau: f64) -> String {
    format!("PR_{scene}_@d_th_0_{:04}.png", (tau * 10000.0) as i64)
}

/// Draws the precision and recall curves of `report` (`plot_graph` in `plot.py`).
pub fn plot_curves(path: &Path, report: &TntReport) -> Result<()> {
    crate::viz::plot_precision_recall(
        path,
        &format!(
            "Precision and Recall: {}, {:.2} f-score",
            report.scene,
            report.fscore * 100.0
        ),
        report.tau,
        report.tau * PLOT_STRETCH,
        &report.curves.distance,
        &report.curves.precision,
        &report.curves.recall,
    )
}

/// The cameras of a folder as a trajectory for the evaluation: the inference output's
/// `cam_%08d_flowN.txt` files, or a scene's `%08d_cam.txt` files (in `dir` or `dir/cams`), entry
/// `k` being view `k`, with at least `count` entries ([`crate::io::log::trajectory_from_cameras`]).
pub fn trajectory_of_folder(dir: &Path, count: Option<usize>) -> Result<Vec<LogEntry>> {
    let parse = |name: &str| -> Option<usize> {
        let digits = |t: &str| t.len() == 8 && t.bytes().all(|b| b.is_ascii_digit());
        if let Some(rest) = name
            .strip_prefix("cam_")
            .and_then(|r| r.strip_suffix(".txt"))
        {
            let (id, n) = rest.split_once("_flow")?;
            (digits(id) && !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()))
                .then(|| id.parse().ok())?
        } else {
            let id = name.strip_suffix("_cam.txt")?;
            digits(id).then(|| id.parse().ok())?
        }
    };
    for d in [dir.to_path_buf(), dir.join("cams")] {
        let Ok(entries) = std::fs::read_dir(&d) else {
            continue;
        };
        let mut found: Vec<(usize, PathBuf)> = Vec::new();
        for e in entries {
            let e = e.map_err(|err| Error::io(&d, err))?;
            let name = e.file_name();
            if let Some(id) = name.to_str().and_then(parse) {
                found.push((id, e.path()));
            }
        }
        if found.is_empty() {
            continue;
        }
        found.sort();
        if let Some(w) = found.windows(2).find(|w| w[0].0 == w[1].0) {
            return Err(Error::invalid(
                &d,
                format!(
                    "two camera files for view {}: {} and {}",
                    w[0].0,
                    w[0].1.display(),
                    w[1].1.display()
                ),
            ));
        }
        let cams = found
            .iter()
            .map(|(id, p)| Ok((*id, crate::io::cam::read_cam(p)?.0)))
            .collect::<Result<Vec<_>>>()?;
        return Ok(crate::io::log::trajectory_from_cameras(&cams, count));
    }
    Err(Error::invalid(
        dir,
        "no camera files: neither cam_%08d_flowN.txt (an inference output) nor %08d_cam.txt here or in cams/",
    ))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn arange_and_cumulative_follow_numpy() {
        // numpy: np.arange(0, tau * 5, tau / 100).size is 500 for each official tau (for 0.003
        // the quotient is 499.99999999999994).
        for (_, tau) in SCENE_TAU {
            assert_eq!(arange(tau * PLOT_STRETCH, tau / 100.0).len(), 500, "{tau}");
        }
        let e = arange(1.0, 0.25);
        assert_eq!(e, vec![0.0, 0.25, 0.5, 0.75]);
        // np.cumsum(np.histogram([0, 0.25, 0.5, 0.75, 2], e)[0]) / 5 = [1, 2, 4] / 5: the last bin
        // [0.5, 0.75] is closed.
        assert_eq!(
            cumulative(&[0.0, 0.25, 0.5, 0.75, 2.0], &e),
            vec![0.2, 0.4, 0.8]
        );
    }

    #[test]
    fn uniform_thinning_as_the_toolbox() {
        let pts: Vec<Point> = (0..10).map(|i| [i as f64, 0.0, 0.0]).collect();
        let kept = uniform_down_sample(&pts, 3);
        assert_eq!(kept, vec![pts[0], pts[3], pts[6], pts[9]]);
        // round(2.5) = 2 and round(3.5) = 4 in Python.
        assert_eq!(uniform_rate(10_000_000), 2);
        assert_eq!(uniform_rate(14_000_000), 4);
        assert_eq!(uniform_rate(10_000_001), 3);
        assert_eq!(down_sample(pts.clone(), DownSample::Uniform).unwrap(), pts);
    }
}
