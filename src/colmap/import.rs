//! COLMAP sparse model -> MVSNet "general" layout (the official `colmap2mvsnet.py`), with the
//! official depth-range and view-selection rules and these differences:
//!
//! * text and binary models; image ids need not be 1..N (the mapping is written to
//!   `image_ids.txt`);
//! * distorted camera models are refused instead of silently dropping their distortion terms;
//! * images missing on disk or observing no 3D point are left out and reported, not a crash;
//! * a view never lists itself and zero-score views are not listed as sources.
use std::collections::{BTreeMap, HashSet};
use std::io::Write;
use std::path::{Path, PathBuf};

use rayon::prelude::*;

use super::model::{ColmapImage, ModelFormat, SparseModel};
use crate::camera::{Camera, DepthRange, Vec3};
use crate::io::pair::{write_pair, PairEntry, PairList};
use crate::io::{atomic_write, cam::write_cam};
use crate::{Error, Result};

/// The importer's settings; `Default` holds colmap2mvsnet.py's defaults.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportOptions {
    /// Number of depth hypotheses written to the cams; 0 = the inverse-depth rule of the official
    /// `colmap2mvsnet.py`.
    pub max_d: usize,
    /// The depth interval is divided by this (colmap2mvsnet's `--interval_scale`).
    pub interval_scale: f64,
    /// View selection: the preferred triangulation angle θ0 in degrees.
    pub theta0: f64,
    /// View selection: σ for angles at or below θ0.
    pub sigma1: f64,
    /// View selection: σ for angles above θ0.
    pub sigma2: f64,
    /// View selection: how many source views to keep per reference view.
    pub top: usize,
}

impl Default for ImportOptions {
    fn default() -> Self {
        ImportOptions {
            max_d: 256,
            interval_scale: 1.0,
            theta0: 5.0,
            sigma1: 1.0,
            sigma2: 10.0,
            top: 10,
        }
    }
}

/// The `colmap:` section of a config file: what `vismvs-colmap` imports, where it writes, and
/// the [`ImportOptions`]. Every field has a flag of the same name; a flag replaces the field.
/// Unknown fields are errors; missing ones take colmap2mvsnet.py's defaults.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct ImportJob {
    /// The sparse model folder (`cameras`, `images`, `points3D` as `.bin` or `.txt`).
    pub sparse: PathBuf,
    /// The folder the model's image names are relative to.
    pub images: PathBuf,
    /// The MVSNet general-layout scene to write.
    pub out: PathBuf,
    /// [`ImportOptions::max_d`].
    pub max_d: usize,
    /// [`ImportOptions::interval_scale`].
    pub interval_scale: f64,
    /// [`ImportOptions::theta0`].
    pub theta0: f64,
    /// [`ImportOptions::sigma1`].
    pub sigma1: f64,
    /// [`ImportOptions::sigma2`].
    pub sigma2: f64,
    /// [`ImportOptions::top`].
    pub top: usize,
}

impl Default for ImportJob {
    fn default() -> Self {
        let o = ImportOptions::default();
        ImportJob {
            sparse: PathBuf::new(),
            images: PathBuf::new(),
            out: PathBuf::new(),
            max_d: o.max_d,
            interval_scale: o.interval_scale,
            theta0: o.theta0,
            sigma1: o.sigma1,
            sigma2: o.sigma2,
            top: o.top,
        }
    }
}

impl ImportJob {
    /// Reads the `colmap:` section of the YAML file `path` (other sections are not read); its
    /// relative paths are relative to the file's folder. A file without a `colmap:` section is
    /// an error naming its top-level keys.
    pub fn load(path: &Path) -> Result<Self> {
        let mut job: ImportJob = crate::config::load_section(path, "colmap")?;
        let base = path.parent().unwrap_or(Path::new(""));
        for p in [&mut job.sparse, &mut job.images, &mut job.out] {
            crate::config::relative_to(base, p);
        }
        Ok(job)
    }

    /// The importer's settings; an error naming the field when a path is not set or a number
    /// is out of range.
    pub fn options(&self) -> Result<ImportOptions> {
        for (name, p) in [
            ("sparse", &self.sparse),
            ("images", &self.images),
            ("out", &self.out),
        ] {
            if p.as_os_str().is_empty() {
                return Err(Error::Msg(format!(
                    "colmap: `{name}` is not set (--{name})"
                )));
            }
        }
        for (name, x) in [
            ("interval_scale", self.interval_scale),
            ("sigma1", self.sigma1),
            ("sigma2", self.sigma2),
        ] {
            if !(x.is_finite() && x > 0.0) {
                return Err(Error::Msg(format!("colmap: {name} {x} must be > 0")));
            }
        }
        Ok(ImportOptions {
            max_d: self.max_d,
            interval_scale: self.interval_scale,
            theta0: self.theta0,
            sigma1: self.sigma1,
            sigma2: self.sigma2,
            top: self.top,
        })
    }
}

/// One imported image.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportedView {
    /// The view index in the MVSNet layout (`%08d` in the file names).
    pub index: usize,
    /// COLMAP's image id.
    pub image_id: u32,
    /// The image's name in the COLMAP model.
    pub name: String,
    /// The camera written to `cams/%08d_cam.txt`.
    pub camera: Camera,
    /// The depth range written with it.
    pub depth: DepthRange,
    /// How many 3D points the image observes.
    pub num_points: usize,
    /// How many source views pair.txt lists for it.
    pub num_sources: usize,
}

/// An image of the model that was left out, and why.
#[derive(Debug, Clone, PartialEq)]
pub struct SkippedImage {
    /// COLMAP's image id.
    pub image_id: u32,
    /// The image's name in the COLMAP model.
    pub name: String,
    /// Why it was left out.
    pub reason: String,
}

/// What [`import_sparse`] did.
#[derive(Debug, Clone, PartialEq)]
pub struct ImportReport {
    /// Whether the model was text or binary.
    pub format: ModelFormat,
    /// The imported views, by index.
    pub views: Vec<ImportedView>,
    /// The images left out.
    pub skipped: Vec<SkippedImage>,
}

/// The number of hypotheses of colmap2mvsnet's `--max_d 0` rule: inverse-depth steps of one pixel
/// at `d_min`. The official code back-projects the principal point and its right neighbour at
/// `d_min` and takes their distance, which is exactly `d_min / fx` (any skew cancels), so
/// `d_num = (1/d_min − 1/d_max) / (1/d_min − 1/(d_min + d_min/fx))`. Not an integer.
pub fn inverse_depth_num(d_min: f64, d_max: f64, fx: f64) -> f64 {
    (1.0 / d_min - 1.0 / d_max) / (1.0 / d_min - 1.0 / (d_min + d_min / fx))
}

/// The depth range of a view from the depths of the sparse points it observes (the official
/// `colmap2mvsnet.py`):
/// `d_min`, `d_max` = the elements at `int(0.01 n)` and `int(0.99 n)` of the sorted depths,
/// `d_num` = `max_d` or [`inverse_depth_num`] when `max_d` is 0, and
/// `Δ = (d_max − d_min) / (d_num − 1) / interval_scale`. `Err` says why the range is unusable.
pub fn depth_range(
    depths: &mut [f64],
    fx: f64,
    opts: &ImportOptions,
) -> std::result::Result<DepthRange, String> {
    if depths.is_empty() {
        return Err("it observes no 3D point".into());
    }
    depths.sort_by(f64::total_cmp);
    let n = depths.len();
    let d_min = depths[(0.01 * n as f64) as usize];
    let d_max = depths[((0.99 * n as f64) as usize).min(n - 1)];
    if d_min <= 0.0 {
        return Err(format!(
            "its 1st-percentile point depth is {d_min} (points behind the camera)"
        ));
    }
    if d_max <= d_min {
        return Err(format!(
            "its depth range is empty ({d_min} to {d_max} over {n} points)"
        ));
    }
    let d_num = if opts.max_d == 0 {
        inverse_depth_num(d_min, d_max, fx)
    } else {
        opts.max_d as f64
    };
    if d_num <= 1.0 {
        return Err(format!("{d_num} depth hypotheses"));
    }
    let interval = (d_max - d_min) / (d_num - 1.0) / opts.interval_scale;
    Ok(DepthRange::new(d_min, interval, d_num, d_max))
}

/// The view-selection score of a pair of views over their shared points (the official
/// `colmap2mvsnet.py`):
/// `Σ exp(−(θ − θ0)² / (2σ²))`, θ the angle in degrees at the point between the rays to the two
/// camera centres, σ = σ1 if θ ≤ θ0 else σ2.
pub fn view_score(
    shared_points: &[Vec3],
    center_a: Vec3,
    center_b: Vec3,
    opts: &ImportOptions,
) -> f64 {
    shared_points
        .iter()
        .map(|p| {
            let ra = [center_a[0] - p[0], center_a[1] - p[1], center_a[2] - p[2]];
            let rb = [center_b[0] - p[0], center_b[1] - p[1], center_b[2] - p[2]];
            let theta = crate::linalg::angle_deg(ra, rb);
            let sigma = if theta <= opts.theta0 {
                opts.sigma1
            } else {
                opts.sigma2
            };
            (-(theta - opts.theta0).powi(2) / (2.0 * sigma * sigma)).exp()
        })
        .filter(|s| s.is_finite())
        .sum()
}

/// For every view, its top `opts.top` sources by [`view_score`], descending (ties: lower index
/// first), without itself and without zero scores. `observed[i]` are the point ids view `i`
/// sees, `centers[i]` its camera centre.
pub fn select_views(
    observed: &[HashSet<u64>],
    centers: &[Vec3],
    points: &BTreeMap<u64, Vec3>,
    opts: &ImportOptions,
) -> Vec<Vec<(usize, f64)>> {
    let n = observed.len();
    // Scores are symmetric: compute the upper triangle once.
    let upper: Vec<Vec<f64>> = (0..n)
        .into_par_iter()
        .map(|i| {
            (i + 1..n)
                .map(|j| {
                    let (small, large) = if observed[i].len() <= observed[j].len() {
                        (&observed[i], &observed[j])
                    } else {
                        (&observed[j], &observed[i])
                    };
                    // In id order: a set's own order changes from run to run (its hasher is
                    // seeded per set), and with it the float sum's last digits.
                    let mut ids: Vec<u64> = small
                        .iter()
                        .filter(|id| large.contains(id))
                        .copied()
                        .collect();
                    ids.sort_unstable();
                    let shared: Vec<Vec3> = ids
                        .iter()
                        .filter_map(|id| points.get(id).copied())
                        .collect();
                    view_score(&shared, centers[i], centers[j], opts)
                })
                .collect()
        })
        .collect();
    let score = |i: usize, j: usize| {
        let (a, b) = if i < j { (i, j) } else { (j, i) };
        upper[a][b - a - 1]
    };
    (0..n)
        .map(|i| {
            let mut cands: Vec<(usize, f64)> = (0..n)
                .filter(|&j| j != i)
                .map(|j| (j, score(i, j)))
                .filter(|&(_, s)| s > 0.0)
                .collect();
            cands.sort_by(|a, b| b.1.total_cmp(&a.1).then(a.0.cmp(&b.0)));
            cands.truncate(opts.top);
            cands
        })
        .collect()
}

/// An image that will be imported: its model entry, camera, depth range, file and observed points.
/// An image that will be imported: its camera, depth range, file and observed 3D points.
struct KeptImage<'a> {
    image: &'a ColmapImage,
    camera: Camera,
    depth: DepthRange,
    file: PathBuf,
    observed: HashSet<u64>,
}

/// Imports the sparse model in `sparse` (text or binary; see [`SparseModel::read`]) with its
/// images in `images` into the general layout under `out`: `images/%08d.jpg`,
/// `cams/%08d_cam.txt` (31-token form: d_min Δ d_num d_max), `pair.txt` and `image_ids.txt`
/// (view index, COLMAP image id, name). Images are taken in COLMAP image-id order.
pub fn import_sparse(
    sparse: &Path,
    images: &Path,
    out: &Path,
    opts: &ImportOptions,
) -> Result<ImportReport> {
    let positive = |v: f64| v.is_finite() && v > 0.0;
    if !positive(opts.interval_scale) || !positive(opts.sigma1) || !positive(opts.sigma2) {
        return Err(Error::Msg(format!(
            "interval scale and sigmas must be positive, got {} / {} / {}",
            opts.interval_scale, opts.sigma1, opts.sigma2
        )));
    }
    let (model, format) = SparseModel::read(sparse)?;
    model.validate(sparse)?;
    let (kept, skipped) = usable_images(&model, format, sparse, images, opts)?;
    let observed: Vec<HashSet<u64>> = kept.iter().map(|v| v.observed.clone()).collect();
    let centers: Vec<Vec3> = kept.iter().map(|v| v.camera.center()).collect();
    let points: BTreeMap<u64, Vec3> = model.points.iter().map(|(id, p)| (*id, p.xyz)).collect();
    let sources = select_views(&observed, &centers, &points, opts);

    for sub in ["images", "cams"] {
        let d = out.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    kept.par_iter()
        .enumerate()
        .try_for_each(|(index, v)| -> Result<()> {
            write_cam(
                &out.join(format!("cams/{index:08}_cam.txt")),
                &v.camera,
                &v.depth,
            )?;
            copy_as_jpeg(&v.file, &out.join(format!("images/{index:08}.jpg")))
        })?;
    let pairs = PairList {
        entries: sources
            .iter()
            .enumerate()
            .map(|(i, s)| PairEntry {
                ref_id: i,
                sources: s.clone(),
            })
            .collect(),
    };
    write_pair(&out.join("pair.txt"), &pairs)?;
    atomic_write(&out.join("image_ids.txt"), |w| {
        writeln!(w, "# VIEW_INDEX COLMAP_IMAGE_ID NAME")?;
        for (index, v) in kept.iter().enumerate() {
            writeln!(w, "{index} {} {}", v.image.id, v.image.name)?;
        }
        Ok(())
    })?;

    let views = kept
        .iter()
        .zip(&sources)
        .enumerate()
        .map(|(index, (v, src))| ImportedView {
            index,
            image_id: v.image.id,
            name: v.image.name.clone(),
            camera: v.camera,
            depth: v.depth,
            num_points: v.observed.len(),
            num_sources: src.len(),
        })
        .collect();
    Ok(ImportReport {
        format,
        views,
        skipped,
    })
}

/// The images of `model` that can be imported, each with its camera, depth range, file and the
/// ids of the points it observes; the others with the reason they were left out. Errors when the
/// image folder or an image file does not fit the model, or when no image is left.
fn usable_images<'m>(
    model: &'m SparseModel,
    format: ModelFormat,
    sparse: &Path,
    images: &Path,
    opts: &ImportOptions,
) -> Result<(Vec<KeptImage<'m>>, Vec<SkippedImage>)> {
    let cameras_file = sparse.join(match format {
        ModelFormat::Text => "cameras.txt",
        ModelFormat::Binary => "cameras.bin",
    });
    for camera in model.cameras.values() {
        camera
            .intrinsic()
            .map_err(|msg| Error::invalid(&cameras_file, msg))?;
    }
    if !images.is_dir() {
        return Err(Error::invalid(images, "the image folder does not exist"));
    }

    let mut kept: Vec<KeptImage> = Vec::new();
    let mut skipped = Vec::new();
    for image in model.images.values() {
        let camera = &model.cameras[&image.camera_id];
        let k = camera.intrinsic().expect("checked above");
        let skip = |reason: String| SkippedImage {
            image_id: image.id,
            name: image.name.clone(),
            reason,
        };
        let file = images.join(&image.name);
        if !file.is_file() {
            skipped.push(skip(format!("{} is missing", file.display())));
            continue;
        }
        let (w, h) = image_size(&file)?;
        if (w as u64, h as u64) != (camera.width, camera.height) {
            return Err(Error::invalid(
                &file,
                format!(
                    "the image is {w}x{h} but camera {} is {}x{}: the intrinsics would not fit",
                    camera.id, camera.width, camera.height
                ),
            ));
        }
        let cam = image.camera(k);
        let observed: HashSet<u64> = image.observed_point_ids().into_iter().collect();
        let mut depths: Vec<f64> = observed
            .iter()
            .map(|id| cam.world_to_camera(model.points[id].xyz)[2])
            .collect();
        match depth_range(&mut depths, k[0][0], opts) {
            Ok(depth) => kept.push(KeptImage {
                image,
                camera: cam,
                depth,
                file,
                observed,
            }),
            Err(reason) => skipped.push(skip(reason)),
        }
    }
    if kept.is_empty() {
        return Err(Error::invalid(
            sparse,
            format!(
                "no image could be imported ({} left out; first: {})",
                skipped.len(),
                skipped
                    .first()
                    .map(|s| format!("{}: {}", s.name, s.reason))
                    .unwrap_or_else(|| "the model has no images".into())
            ),
        ));
    }

    Ok((kept, skipped))
}

/// The size of an image file, from its header (the format is taken from the content).
fn image_size(path: &Path) -> Result<(u32, u32)> {
    let bad = |e: &dyn std::fmt::Display| {
        Error::invalid(path, format!("cannot read the image size: {e}"))
    };
    image::ImageReader::open(path)
        .map_err(|e| Error::io(path, e))?
        .with_guessed_format()
        .map_err(|e| Error::io(path, e))?
        .into_dimensions()
        .map_err(|e| bad(&e))
}

/// Copies a JPEG file as is (no re-encoding loss) and re-encodes anything else as JPEG.
pub(crate) fn copy_as_jpeg(src: &Path, dst: &Path) -> Result<()> {
    let bytes = crate::io::read_bytes(src)?;
    if bytes.starts_with(&[0xFF, 0xD8, 0xFF]) {
        atomic_write(dst, |w| w.write_all(&bytes))
    } else {
        let img = crate::io::image::decode_rgb_bytes(&bytes, src)?;
        crate::io::image::write_rgb(dst, &img)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_depth_rule_matches_the_back_projection() {
        // colmap2mvsnet: P1, P2 = back-projections at d_min of the principal point and the pixel
        // to its right, through a rotated camera with skew.
        let k = [[400.0, 3.0, 160.0], [0.0, 420.0, 120.0], [0.0, 0.0, 1.0]];
        let r = super::super::model::quaternion_to_rotation([0.9, 0.1, -0.3, 0.2]);
        let cam = Camera::from_rt(r, [0.3, -1.0, 2.0], k);
        let (d_min, d_max) = (2.0, 7.5);
        let p1 = cam.unproject(k[0][2], k[1][2], d_min);
        let p2 = cam.unproject(k[0][2] + 1.0, k[1][2], d_min);
        let dist =
            ((p2[0] - p1[0]).powi(2) + (p2[1] - p1[1]).powi(2) + (p2[2] - p1[2]).powi(2)).sqrt();
        let official = (1.0 / d_min - 1.0 / d_max) / (1.0 / d_min - 1.0 / (d_min + dist));
        let ours = inverse_depth_num(d_min, d_max, k[0][0]);
        assert!(
            (ours - official).abs() < 1e-9 * official,
            "{ours} vs {official}"
        );
        // 1/d from 1/2 to 1/7.5 in steps of 1/2 − 1/(2 · 401/400) = 1/802: (11/30) · 802.
        assert!((ours - 11.0 / 30.0 * 802.0).abs() < 1e-9, "{ours}");
    }

    #[test]
    fn depth_range_uses_the_official_percentile_indices() {
        let opts = ImportOptions::default();
        // 200 depths 1.0, 1.1, ... : index int(0.01*200)=2 -> 1.2, int(0.99*200)=198 -> 20.8.
        let mut zs: Vec<f64> = (0..200).rev().map(|i| 1.0 + 0.1 * i as f64).collect();
        let r = depth_range(&mut zs, 500.0, &opts).unwrap();
        assert!((r.start - 1.2).abs() < 1e-12 && (r.max.unwrap() - 20.8).abs() < 1e-12);
        assert_eq!(r.num, Some(256.0));
        assert!((r.interval - 19.6 / 255.0).abs() < 1e-12);
        let scaled = ImportOptions {
            interval_scale: 2.0,
            max_d: 0,
            ..opts.clone()
        };
        let r = depth_range(&mut zs, 500.0, &scaled).unwrap();
        let num = inverse_depth_num(1.2, 20.8, 500.0);
        assert_eq!(r.num, Some(num));
        assert!((r.interval - 19.6 / (num - 1.0) / 2.0).abs() < 1e-12);
        assert!(depth_range(&mut [], 500.0, &opts)
            .unwrap_err()
            .contains("no 3D point"));
        assert!(depth_range(&mut [-1.0, 2.0], 500.0, &opts)
            .unwrap_err()
            .contains("behind"));
    }

    #[test]
    fn view_scores_on_a_known_geometry() {
        let opts = ImportOptions::default();
        let p = [0.0, 0.0, 10.0];
        // Centres at ±x seen from p at a half-angle a: θ = 2a.
        let at = |theta_deg: f64| {
            let h = 10.0 * (theta_deg.to_radians() / 2.0).tan();
            view_score(&[p], [-h, 0.0, 0.0], [h, 0.0, 0.0], &opts)
        };
        assert!((at(5.0) - 1.0).abs() < 1e-9);
        assert!((at(4.0) - (-0.5f64).exp()).abs() < 1e-9, "σ1 = 1 below θ0");
        assert!(
            (at(15.0) - (-0.5f64).exp()).abs() < 1e-9,
            "σ2 = 10 above θ0"
        );
        assert!((at(25.0) - (-2.0f64).exp()).abs() < 1e-9);

        // Four views on a line looking at the same points: view 0's best source has the angle
        // closest
        // to 5 degrees; the view without shared points is not listed.
        let pts: BTreeMap<u64, Vec3> = [(1, p), (2, [0.5, 0.0, 10.0])].into();
        let h = |t: f64| 10.0 * t.to_radians().tan();
        let centers = vec![
            [0.0; 3],
            [h(5.0), 0.0, 0.0],
            [h(20.0), 0.0, 0.0],
            [h(1.0), 0.0, 0.0],
        ];
        let all: HashSet<u64> = [1, 2].into();
        let observed = vec![all.clone(), all.clone(), all, HashSet::new()];
        let sel = select_views(&observed, &centers, &pts, &opts);
        let order: Vec<usize> = sel[0].iter().map(|s| s.0).collect();
        assert_eq!(order, [1, 2]);
        assert!(sel[3].is_empty());
        assert!(sel
            .iter()
            .enumerate()
            .all(|(i, s)| s.iter().all(|(j, _)| *j != i)));

        // The scores do not depend on the sets' iteration order: sets built afresh (each with
        // its own hasher seed) give the same bits.
        let many: BTreeMap<u64, Vec3> = (0..500u64)
            .map(|k| {
                (
                    k,
                    [
                        (k % 17) as f64 * 0.37,
                        (k % 11) as f64 * 0.19,
                        8.0 + (k % 7) as f64,
                    ],
                )
            })
            .collect();
        let fresh =
            || -> Vec<HashSet<u64>> { (0..3).map(|_| many.keys().copied().collect()).collect() };
        let first = select_views(&fresh(), &centers[..3], &many, &opts);
        for _ in 0..8 {
            assert_eq!(select_views(&fresh(), &centers[..3], &many, &opts), first);
        }
    }

    /// A model with ids 5, 9, 20, 21 (image 20 sees no point, image 21 is not on disk), two
    /// cameras, and points on a plane at depth 4..6 in front of the cameras.
    fn scene(dir: &Path) -> (std::path::PathBuf, std::path::PathBuf) {
        use crate::colmap::model::{CameraModel, ColmapCamera, Point2D, Point3D};
        let mut m = SparseModel::default();
        m.cameras.insert(
            3,
            ColmapCamera {
                id: 3,
                model: CameraModel::Pinhole,
                width: 64,
                height: 48,
                params: vec![60.0, 60.0, 32.0, 24.0],
            },
        );
        m.cameras.insert(
            8,
            ColmapCamera {
                id: 8,
                model: CameraModel::SimplePinhole,
                width: 64,
                height: 48,
                params: vec![60.0, 32.0, 24.0],
            },
        );
        let names = [
            (5u32, 3u32, "a.png", 0.0),
            (9, 8, "b.jpg", 0.4),
            (20, 3, "c.png", 0.8),
            (21, 3, "gone.jpg", 1.2),
        ];
        for (id, camera_id, name, x) in names {
            m.images.insert(
                id,
                ColmapImage {
                    id,
                    qvec: [1.0, 0.0, 0.0, 0.0],
                    tvec: [-x, 0.0, 0.0],
                    camera_id,
                    name: name.into(),
                    points2d: vec![],
                },
            );
        }
        for k in 0..50u64 {
            let xyz = [
                (k % 10) as f64 * 0.1,
                (k / 10) as f64 * 0.1,
                4.0 + 0.04 * k as f64,
            ];
            let mut track = Vec::new();
            for id in [5u32, 9, 21] {
                let image = m.images.get_mut(&id).unwrap();
                track.push((id, image.points2d.len() as u32));
                image.points2d.push(Point2D {
                    xy: [0.0, 0.0],
                    point3d_id: Some(k),
                });
            }
            m.points.insert(
                k,
                Point3D {
                    id: k,
                    xyz,
                    rgb: [0; 3],
                    error: 0.0,
                    track,
                },
            );
        }
        let sparse = dir.join("sparse");
        m.write(&sparse, ModelFormat::Binary).unwrap();
        let images = dir.join("images");
        std::fs::create_dir_all(&images).unwrap();
        let img =
            image::RgbImage::from_fn(64, 48, |x, y| image::Rgb([x as u8 * 4, y as u8 * 5, 7]));
        for name in ["a.png", "b.jpg", "c.png"] {
            crate::io::image::write_rgb(&images.join(name), &img).unwrap();
        }
        (sparse, images)
    }

    #[test]
    fn imports_non_contiguous_ids_and_reports_what_it_left_out() {
        let dir = tempfile::tempdir().unwrap();
        let (sparse, images) = scene(dir.path());
        let out = dir.path().join("out");
        let r = import_sparse(&sparse, &images, &out, &ImportOptions::default()).unwrap();
        assert_eq!(r.format, ModelFormat::Binary);
        let ids: Vec<(usize, u32)> = r.views.iter().map(|v| (v.index, v.image_id)).collect();
        assert_eq!(ids, [(0, 5), (1, 9)]);
        let skipped: Vec<(u32, bool)> = r
            .skipped
            .iter()
            .map(|s| (s.image_id, s.reason.contains("no 3D point")))
            .collect();
        assert_eq!(skipped, [(20, true), (21, false)]);
        assert!(
            r.skipped[1].reason.contains("gone.jpg") && r.skipped[1].reason.contains("missing")
        );
        // Depths 4.0 .. 5.96: indices int(0.5) = 0 and int(49.5) = 49.
        let d = r.views[0].depth;
        assert!(
            (d.start - 4.0).abs() < 1e-12 && (d.max.unwrap() - 5.96).abs() < 1e-12,
            "{d:?}"
        );
        let ids_txt = std::fs::read_to_string(out.join("image_ids.txt")).unwrap();
        assert!(ids_txt.contains("0 5 a.png\n1 9 b.jpg\n"), "{ids_txt}");
        let pairs = crate::io::pair::read_pair(&out.join("pair.txt")).unwrap();
        assert_eq!(pairs.entries.len(), 2);
        assert_eq!(
            pairs.entries[0]
                .sources
                .iter()
                .map(|s| s.0)
                .collect::<Vec<_>>(),
            [1]
        );
        let (cam, range) = crate::io::cam::read_cam(&out.join("cams/00000001_cam.txt")).unwrap();
        assert_eq!(cam.intrinsic[0], [60.0, 0.0, 32.0]);
        assert!((cam.center()[0] - 0.4).abs() < 1e-12);
        assert_eq!(range.num, Some(256.0));
        // The PNG became a JPEG; the JPEG was copied byte for byte.
        let a = std::fs::read(out.join("images/00000000.jpg")).unwrap();
        assert_eq!(&a[..3], &[0xFF, 0xD8, 0xFF]);
        assert_eq!(
            std::fs::read(out.join("images/00000001.jpg")).unwrap(),
            std::fs::read(images.join("b.jpg")).unwrap()
        );
    }

    #[test]
    fn bad_models_are_errors_that_say_what_to_do() {
        let dir = tempfile::tempdir().unwrap();
        let (sparse, images) = scene(dir.path());
        let (mut m, _) = SparseModel::read(&sparse).unwrap();
        let out = dir.path().join("out");
        // A distorted camera: refused, with the undistorter hint.
        m.cameras.get_mut(&8).unwrap().model = crate::colmap::CameraModel::SimpleRadial;
        m.cameras.get_mut(&8).unwrap().params.push(0.01);
        m.write(&sparse, ModelFormat::Binary).unwrap();
        let e = import_sparse(&sparse, &images, &out, &ImportOptions::default())
            .unwrap_err()
            .to_string();
        assert!(
            e.contains("cameras.bin") && e.contains("image_undistorter"),
            "{e}"
        );
        // An image whose camera is not in the model.
        m.cameras.remove(&8);
        m.write(&sparse, ModelFormat::Binary).unwrap();
        let e = import_sparse(&sparse, &images, &out, &ImportOptions::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("image 9 (b.jpg) refers to camera 8"), "{e}");
        // A wrong image folder.
        let (sparse, _) = scene(&dir.path().join("again"));
        let e = import_sparse(
            &sparse,
            &dir.path().join("nowhere"),
            &out,
            &ImportOptions::default(),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("nowhere"), "{e}");
    }
}
