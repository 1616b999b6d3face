//! MVSNet-layout depth maps -> a COLMAP dense workspace that `colmap stereo_fusion
//! --input_type geometric` fuses:
//!
//! ```text
//! WORKSPACE/images/%08d.jpg
//! WORKSPACE/sparse/{cameras,images,points3D}.txt
//! WORKSPACE/stereo/depth_maps/%08d.jpg.geometric.bin     [H, W, 1] float32, 0 = no depth
//! WORKSPACE/stereo/normal_maps/%08d.jpg.geometric.bin    [H, W, 3] unit normals, camera frame
//! WORKSPACE/stereo/{patch-match.cfg, fusion.cfg}
//! ```
//!
//! Two COLMAP facts shape it:
//! * stereo_fusion only tries to merge a pixel into the views that share sparse points with its
//!   view (`Model::GetMaxOverlappingImages`), so an empty points3D fuses nothing. The exported
//!   sparse model carries points back-projected from the depth maps on a pixel grid, with a track of
//!   every view whose depth map agrees with the point (1% relative depth).
//! * COLMAP's MVS code reads depth pixel (col, row) as the ray through image point (col, row),
//!   while our maps (and COLMAP's SfM) put pixel centres at +0.5. The exported cameras therefore
//!   carry `cx − 0.5, cy − 0.5`, so the fused points land where our depth maps put them.
use std::io::Write;
use std::path::{Path, PathBuf};

use ndarray::{aview1, Array3, Axis, Zip};
use rayon::prelude::*;

use super::model::{ColmapCamera, ColmapImage, ModelFormat, Point2D, Point3D, SparseModel};
use crate::camera::{Camera, Vec3};
use crate::io::colmap::{write_colmap_array, ColmapArray};
use crate::io::{atomic_write, Map};
use crate::{Error, Result};

/// One view of an MVSNet-layout folder.
#[derive(Debug, Clone, PartialEq)]
pub struct LayoutView {
    /// The view id (`%08d` in the file names).
    pub id: usize,
    /// Its cam file (intrinsics at the depth map's resolution).
    pub cam: PathBuf,
    /// Its depth map (PFM).
    pub depth: PathBuf,
    /// Its image.
    pub image: PathBuf,
}

/// The views of an MVSNet-layout folder with depth maps.
#[derive(Debug, Clone, PartialEq)]
pub struct MvsLayout {
    /// Which of [`LAYOUTS`] matched.
    pub name: &'static str,
    /// The views, by id.
    pub views: Vec<LayoutView>,
}

/// The layouts [`MvsLayout::detect`] knows: name and `{}`-templates (8-digit view id) for the
/// cam, depth and image files, relative to the folder; `{n}` is the stage count of an inference
/// output folder ([`crate::io::OutputNames`]).
pub const LAYOUTS: [(&str, &str, &str, &str); 3] = [
    (
        "BlendedMVS scene (ground truth)",
        "cams/{}_cam.txt",
        "rendered_depth_maps/{}.pfm",
        "blended_images/{}.jpg",
    ),
    (
        "inference output (test.py names)",
        "cam_{}_flow{n}.txt",
        "{}_flow{n}.pfm",
        "{}.jpg",
    ),
    (
        "general layout with depths",
        "cams/{}_cam.txt",
        "depths/{}.pfm",
        "images/{}.jpg",
    ),
];

impl MvsLayout {
    /// Finds the first of [`LAYOUTS`] whose depth maps exist in `dir` (view ids from the depth
    /// file names); every view must then have its cam and image.
    pub fn detect(dir: &Path) -> Result<MvsLayout> {
        for (name, cam, depth, image) in LAYOUTS {
            let (cam, depth) = if depth.contains("{n}") {
                let Ok(names) = crate::io::OutputNames::detect(dir) else {
                    continue;
                };
                let n = names.stages().to_string();
                (cam.replace("{n}", &n), depth.replace("{n}", &n))
            } else {
                (cam.to_string(), depth.to_string())
            };
            let (cam, depth) = (cam.as_str(), depth.as_str());
            let ids = ids_matching(dir, depth)?;
            if ids.is_empty() {
                continue;
            }
            let fill = |t: &str, id: usize| dir.join(t.replace("{}", &format!("{id:08}")));
            let views: Vec<LayoutView> = ids
                .into_iter()
                .map(|id| LayoutView {
                    id,
                    cam: fill(cam, id),
                    depth: fill(depth, id),
                    image: fill(image, id),
                })
                .collect();
            for v in &views {
                for f in [&v.cam, &v.image] {
                    if !f.is_file() {
                        return Err(Error::invalid(
                            f,
                            format!("missing: view {} of the {name} layout needs it", v.id),
                        ));
                    }
                }
            }
            return Ok(MvsLayout { name, views });
        }
        let known: Vec<String> = LAYOUTS
            .iter()
            .map(|(n, c, d, i)| format!("{n}: {d} + {c} + {i}"))
            .collect();
        Err(Error::invalid(
            dir,
            format!(
                "no depth maps found; known layouts ({{}} = 8-digit view id, {{n}} = stage count): {}",
                known.join("; ")
            ),
        ))
    }
}

/// View ids of the files in `dir` matching `template` (`{}` = exactly 8 digits).
fn ids_matching(dir: &Path, template: &str) -> Result<Vec<usize>> {
    let (sub, file) = match template.rsplit_once('/') {
        Some((s, f)) => (dir.join(s), f),
        None => (dir.to_path_buf(), template),
    };
    let (prefix, suffix) = file.split_once("{}").expect("templates have {}");
    let Ok(entries) = std::fs::read_dir(&sub) else {
        return Ok(Vec::new());
    };
    let mut ids = Vec::new();
    for entry in entries {
        let entry = entry.map_err(|e| Error::io(&sub, e))?;
        let name = entry.file_name();
        let Some(name) = name.to_str() else { continue };
        if let Some(digits) = name
            .strip_prefix(prefix)
            .and_then(|r| r.strip_suffix(suffix))
        {
            if digits.len() == 8 && digits.bytes().all(|b| b.is_ascii_digit()) {
                ids.push(digits.parse().expect("8 digits"));
            }
        }
    }
    ids.sort_unstable();
    Ok(ids)
}

/// Export settings.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportOptions {
    /// Grid step in pixels of the sparse points seeded from each depth map.
    pub point_stride: usize,
    /// Source views per reference view in `stereo/patch-match.cfg` (`__auto__, N`).
    pub patch_match_sources: usize,
}

impl Default for ExportOptions {
    fn default() -> Self {
        ExportOptions {
            point_stride: 8,
            patch_match_sources: 20,
        }
    }
}

/// What [`export_workspace`] wrote.
#[derive(Debug, Clone, PartialEq)]
pub struct ExportReport {
    /// Views written.
    pub views: usize,
    /// Pixels with a depth, over all views.
    pub valid_pixels: usize,
    /// Sparse points written (each seen by at least two views).
    pub points: usize,
}

/// Relative depth agreement for a seeded point to enter another view's track (COLMAP's
/// `max_depth_error` default).
const TRACK_DEPTH_TOLERANCE: f64 = 0.01;

/// Writes the views of `layout` as a COLMAP dense workspace in `out` (see the module docs).
/// Depths `<= 0` or non-finite are written as 0 (COLMAP's "no depth").
pub fn export_workspace(
    layout: &MvsLayout,
    out: &Path,
    opts: &ExportOptions,
) -> Result<ExportReport> {
    if opts.point_stride == 0 {
        return Err(Error::Msg("point stride must be at least 1".into()));
    }
    // Read every view: camera, depth (invalid -> 0) and image at the depth map's size.
    let views: Vec<(Camera, Map, image::RgbImage)> = layout
        .views
        .par_iter()
        .map(|v| -> Result<_> {
            let (camera, _) = crate::io::cam::read_cam(&v.cam)?;
            if camera.intrinsic[0][1] != 0.0 {
                return Err(Error::invalid(
                    &v.cam,
                    "the intrinsic has a skew, which COLMAP's PINHOLE model cannot hold",
                ));
            }
            let mut depth = crate::io::pfm::read_pfm_map(&v.depth)?;
            for d in depth.as_slice_mut() {
                if d.is_nan() || *d <= 0.0 || d.is_infinite() {
                    *d = 0.0;
                }
            }
            let mut img = crate::io::image::read_rgb(&v.image)?;
            if (img.width() as usize, img.height() as usize) != (depth.width(), depth.height()) {
                img = image::imageops::resize(
                    &img,
                    depth.width() as u32,
                    depth.height() as u32,
                    image::imageops::FilterType::Triangle,
                );
            }
            Ok((camera, depth, img))
        })
        .collect::<Result<_>>()?;

    for sub in [
        "images",
        "sparse",
        "stereo/depth_maps",
        "stereo/normal_maps",
    ] {
        let d = out.join(sub);
        std::fs::create_dir_all(&d).map_err(|e| Error::io(&d, e))?;
    }
    let names: Vec<String> = layout
        .views
        .iter()
        .map(|v| format!("{:08}.jpg", v.id))
        .collect();

    views
        .par_iter()
        .zip(&names)
        .try_for_each(|((camera, depth, img), name)| -> Result<()> {
            crate::io::image::write_rgb(&out.join("images").join(name), img)?;
            let stereo = out.join("stereo");
            write_colmap_array(
                &stereo.join(format!("depth_maps/{name}.geometric.bin")),
                &ColmapArray::from_map(depth),
            )?;
            write_colmap_array(
                &stereo.join(format!("normal_maps/{name}.geometric.bin")),
                &normal_map(camera, depth),
            )
        })?;

    let model = workspace_model(&views, &names, opts.point_stride);
    model.write(&out.join("sparse"), ModelFormat::Text)?;
    atomic_write(&out.join("stereo/fusion.cfg"), |w| {
        for name in &names {
            writeln!(w, "{name}")?;
        }
        Ok(())
    })?;
    atomic_write(&out.join("stereo/patch-match.cfg"), |w| {
        for name in &names {
            writeln!(w, "{name}\n__auto__, {}", opts.patch_match_sources)?;
        }
        Ok(())
    })?;
    Ok(ExportReport {
        views: views.len(),
        valid_pixels: views
            .iter()
            .map(|v| v.1.iter().filter(|d| **d > 0.0).count())
            .sum(),
        points: model.points.len(),
    })
}

/// The normal map COLMAP reads ([`crate::camera::surface_normals`], camera frame, facing the
/// camera; 0 where there is no depth): `[3, H, W]` planar data.
pub fn normal_map(camera: &Camera, depth: &Map) -> ColmapArray {
    let (h, w) = depth.dim();
    let mut chw = Array3::<f32>::zeros((3, h, w));
    Zip::from(chw.lanes_mut(Axis(0)))
        .and(&crate::camera::surface_normals(camera, depth))
        .for_each(|mut normal, n| {
            if let Some(n) = n {
                normal.assign(&aview1(&n.map(|v| v as f32)));
            }
        });
    ColmapArray {
        width: w,
        height: h,
        channels: 3,
        data: chw.into_raw_vec_and_offset().0,
    }
}

/// The exported sparse model: one PINHOLE camera per view (principal point shifted by −0.5, see
/// the module docs), the poses, and points seeded every `stride` pixels of each depth map with the
/// track of every view whose depth agrees within [`TRACK_DEPTH_TOLERANCE`].
fn workspace_model(
    views: &[(Camera, Map, image::RgbImage)],
    names: &[String],
    stride: usize,
) -> SparseModel {
    let mut model = SparseModel::default();
    let shifted: Vec<Camera> = views.iter().map(|(c, ..)| c.cropped(0.5, 0.5)).collect();
    for (i, ((camera, depth, _), name)) in views.iter().zip(names).enumerate() {
        let id = i as u32 + 1;
        model.cameras.insert(
            id,
            ColmapCamera::pinhole(
                id,
                depth.width() as u64,
                depth.height() as u64,
                &shifted[i].intrinsic,
            ),
        );
        model.images.insert(
            id,
            ColmapImage {
                id,
                qvec: super::model::rotation_to_quaternion(&camera.rotation()),
                tvec: camera.translation(),
                camera_id: id,
                name: name.clone(),
                points2d: Vec::new(),
            },
        );
    }
    // Seeds per view, in parallel: (world point, colour, [(view, continuous pixel)]).
    type Seed = (Vec3, [u8; 3], Vec<(usize, [f64; 2])>);
    let seeds: Vec<Vec<Seed>> = views
        .par_iter()
        .enumerate()
        .map(|(i, (camera, depth, img))| {
            let mut out = Vec::new();
            for y in (stride / 2..depth.height()).step_by(stride) {
                for x in (stride / 2..depth.width()).step_by(stride) {
                    let d = depth[[y, x]] as f64;
                    if d <= 0.0 {
                        continue;
                    }
                    let p = camera.unproject(x as f64 + 0.5, y as f64 + 0.5, d);
                    let mut track = vec![(i, [x as f64 + 0.5, y as f64 + 0.5])];
                    for (j, (other, other_depth, _)) in views.iter().enumerate() {
                        if j == i {
                            continue;
                        }
                        let (u, v, z) = other.project(p);
                        if z.is_nan() || z <= 0.0 || u.is_nan() || u < 0.0 || v.is_nan() || v < 0.0
                        {
                            continue;
                        }
                        let (px, py) = (u as usize, v as usize);
                        let Some(&dj) = other_depth.get([py, px]) else {
                            continue;
                        };
                        let dj = dj as f64;
                        if dj > 0.0 && (dj - z).abs() <= TRACK_DEPTH_TOLERANCE * dj {
                            track.push((j, [u, v]));
                        }
                    }
                    if track.len() >= 2 {
                        out.push((p, img.get_pixel(x as u32, y as u32).0, track));
                    }
                }
            }
            out
        })
        .collect();
    for (next_id, (p, rgb, track)) in (1u64..).zip(seeds.into_iter().flatten()) {
        let mut colmap_track = Vec::with_capacity(track.len());
        for (view, [u, v]) in track {
            let image = model
                .images
                .get_mut(&(view as u32 + 1))
                .expect("one image per view");
            colmap_track.push((image.id, image.points2d.len() as u32));
            // Keypoints in the exported (shifted) cameras' coordinates.
            image.points2d.push(Point2D {
                xy: [u - 0.5, v - 0.5],
                point3d_id: Some(next_id),
            });
        }
        model.points.insert(
            next_id,
            Point3D {
                id: next_id,
                xyz: p,
                rgb,
                error: 0.0,
                track: colmap_track,
            },
        );
    }
    model
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn normals_of_a_tilted_plane() {
        // Plane z = 4 + 0.5 x (camera frame), seen by a 40x30 pinhole: normal ∝ (0.5, 0, -1).
        let k = [[50.0, 0.0, 20.0], [0.0, 50.0, 15.0], [0.0, 0.0, 1.0]];
        let camera = Camera::from_rt(
            [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
            [0.0; 3],
            k,
        );
        let mut depth = Map::from(ndarray::Array2::from_shape_fn((30, 40), |(_, x)| {
            // Ray (a, b, 1): z = 4 + 0.5 a z  ->  z = 4 / (1 - 0.5 a).
            let a = (x as f64 + 0.5 - 20.0) / 50.0;
            (4.0 / (1.0 - 0.5 * a)) as f32
        }));
        depth[[5, 7]] = 0.0; // a hole: its neighbours fall back to one-sided differences
        let n = normal_map(&camera, &depth);
        let n = n.view();
        let expect = {
            let l = (1.25f64).sqrt();
            [0.5 / l, 0.0, -1.0 / l]
        };
        for (x, y) in [(0, 0), (20, 15), (39, 29), (8, 5), (7, 6)] {
            for (k, e) in expect.iter().enumerate() {
                let v = n[[k, y, x]] as f64;
                assert!((v - e).abs() < 1e-4, "({x},{y})[{k}] = {v}");
            }
        }
        assert_eq!(n[[0, 5, 7]], 0.0, "no depth, no normal");
    }

    #[test]
    fn detects_layouts_and_names_missing_files() {
        let dir = tempfile::tempdir().unwrap();
        let e = MvsLayout::detect(dir.path()).unwrap_err().to_string();
        assert!(e.contains("rendered_depth_maps/{}.pfm"), "{e}");
        std::fs::create_dir_all(dir.path().join("rendered_depth_maps")).unwrap();
        std::fs::create_dir_all(dir.path().join("cams")).unwrap();
        std::fs::create_dir_all(dir.path().join("blended_images")).unwrap();
        for id in [3, 12] {
            std::fs::write(
                dir.path().join(format!("rendered_depth_maps/{id:08}.pfm")),
                "",
            )
            .unwrap();
            std::fs::write(dir.path().join(format!("cams/{id:08}_cam.txt")), "").unwrap();
        }
        std::fs::write(dir.path().join("rendered_depth_maps/notes.pfm"), "").unwrap();
        std::fs::write(dir.path().join("blended_images/00000003.jpg"), "").unwrap();
        let e = MvsLayout::detect(dir.path()).unwrap_err().to_string();
        assert!(e.contains("00000012.jpg") && e.contains("view 12"), "{e}");
        std::fs::write(dir.path().join("blended_images/00000012.jpg"), "").unwrap();
        let layout = MvsLayout::detect(dir.path()).unwrap();
        assert_eq!(
            layout.views.iter().map(|v| v.id).collect::<Vec<_>>(),
            [3, 12]
        );
        assert!(layout.name.starts_with("BlendedMVS"));

        // The inference output of a one-stage network: flow1 names.
        let out = tempfile::tempdir().unwrap();
        for f in [
            "cam_00000005_flow1.txt",
            "00000005_flow1.pfm",
            "00000005.jpg",
        ] {
            std::fs::write(out.path().join(f), "").unwrap();
        }
        let layout = MvsLayout::detect(out.path()).unwrap();
        assert!(layout.name.starts_with("inference output"));
        assert_eq!(layout.views.len(), 1);
        assert_eq!(layout.views[0].depth, out.path().join("00000005_flow1.pfm"));
        assert_eq!(
            layout.views[0].cam,
            out.path().join("cam_00000005_flow1.txt")
        );
    }

    #[test]
    fn exports_a_workspace_with_tracks_between_views() {
        // Two cameras 0.5 apart looking at the plane z = 5, images 40x30.
        let dir = tempfile::tempdir().unwrap();
        let scene = dir.path().join("scene");
        for sub in ["cams", "rendered_depth_maps", "blended_images"] {
            std::fs::create_dir_all(scene.join(sub)).unwrap();
        }
        let k = [[40.0, 0.0, 20.0], [0.0, 40.0, 15.0], [0.0, 0.0, 1.0]];
        let eye = [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
        for (id, x) in [(4usize, 0.0), (6, 0.5)] {
            let cam = Camera::from_rt(eye, [-x, 0.0, 0.0], k);
            let range = crate::camera::DepthRange::new(4.0, 0.1, 20.0, 6.0);
            crate::io::cam::write_cam(&scene.join(format!("cams/{id:08}_cam.txt")), &cam, &range)
                .unwrap();
            let mut depth = Map::filled(40, 30, 5.0);
            depth[[0, 0]] = f32::NAN;
            crate::io::pfm::write_pfm_map(
                &scene.join(format!("rendered_depth_maps/{id:08}.pfm")),
                &depth,
            )
            .unwrap();
            // Images at twice the depth resolution: resized on export.
            let img = image::RgbImage::from_pixel(80, 60, image::Rgb([9, 99, 199]));
            crate::io::image::write_rgb(&scene.join(format!("blended_images/{id:08}.jpg")), &img)
                .unwrap();
        }
        let ws = dir.path().join("ws");
        let layout = MvsLayout::detect(&scene).unwrap();
        let r = export_workspace(
            &layout,
            &ws,
            &ExportOptions {
                point_stride: 4,
                ..Default::default()
            },
        )
        .unwrap();
        assert_eq!((r.views, r.valid_pixels), (2, 2 * (1200 - 1)));
        assert!(r.points > 20, "{r:?}");
        let depth = crate::io::colmap::read_colmap_array(
            &ws.join("stereo/depth_maps/00000004.jpg.geometric.bin"),
        )
        .unwrap();
        assert_eq!((depth.width, depth.height, depth.channels), (40, 30, 1));
        assert_eq!(depth.data[0], 0.0, "NaN -> no depth");
        assert!(depth.data[1..].iter().all(|d| *d == 5.0));
        let normals = crate::io::colmap::read_colmap_array(
            &ws.join("stereo/normal_maps/00000006.jpg.geometric.bin"),
        )
        .unwrap();
        assert_eq!(normals.channels, 3);
        assert!(
            (normals.view()[[2, 15, 0]] + 1.0).abs() < 1e-6,
            "fronto-parallel plane: n = (0, 0, -1)"
        );
        let img = crate::io::image::read_rgb(&ws.join("images/00000006.jpg")).unwrap();
        assert_eq!(img.dimensions(), (40, 30));
        let (model, format) = SparseModel::read(&ws.join("sparse")).unwrap();
        assert_eq!(format, ModelFormat::Text);
        model.validate(&ws.join("sparse")).unwrap();
        assert_eq!(model.cameras[&1].params, [40.0, 40.0, 19.5, 14.5]);
        assert_eq!(model.images[&2].name, "00000006.jpg");
        assert!((model.images[&2].tvec[0] + 0.5).abs() < 1e-12);
        // Every point is on the plane and seen by both views, where its keypoints say.
        for p in model.points.values() {
            assert!((p.xyz[2] - 5.0).abs() < 1e-9 && p.track.len() == 2);
            for &(image_id, idx) in &p.track {
                let kp = model.images[&image_id].points2d[idx as usize];
                let cam =
                    model.images[&image_id].camera(model.cameras[&image_id].intrinsic().unwrap());
                let (u, v, _) = cam.project(p.xyz);
                assert!((u - kp.xy[0]).abs() < 1e-9 && (v - kp.xy[1]).abs() < 1e-9);
            }
        }
        let cfg = std::fs::read_to_string(ws.join("stereo/fusion.cfg")).unwrap();
        assert_eq!(cfg, "00000004.jpg\n00000006.jpg\n");
    }
}
