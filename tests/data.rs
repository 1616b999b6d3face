//! The data module on tiny scenes built by hand: analytic cameras looking at a plane at depth 5,
//! a red Gaussian blob where a known 3D point projects, GT depth with a hole.
use std::path::{Path, PathBuf};
use std::sync::{Arc, Mutex};

use image::{GrayImage, Luma, Rgb, RgbImage};
use tch::{Kind, Tensor};
use vismvsnet::data::{
    Batch, DatasetConfig, Layout, Loader, Mode, MvsDataset, Position, Resize, Size,
};
use vismvsnet::io::pair::{PairEntry, PairList};
use vismvsnet::io::{write_cam, write_pair, write_pfm_map, write_rgb, Map};
use vismvsnet::{Camera, DepthRange};

use crate::common::tmpdir;

const W: usize = 128;
const H: usize = 96;
const VIEWS: usize = 6;
const PLANE_Z: f64 = 5.0;
/// The 3D point each image shows as a blob.
const POINT: [f64; 3] = [1.6, 1.0, PLANE_Z];
const BG: [u8; 3] = [10, 100, 200];
const SIGMA: f64 = 3.0;

/// View `i`: R = I, centre at x = -0.25 + 0.1 i, K with f = 100, principal point at the image
/// centre.
fn camera(i: usize) -> Camera {
    let cx = -0.25 + 0.1 * i as f64;
    Camera::from_rt(
        [[1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        [-cx, 0.0, 0.0],
        [[100.0, 0.0, 64.0], [0.0, 100.0, 48.0], [0.0, 0.0, 1.0]],
    )
}

fn range() -> DepthRange {
    DepthRange {
        start: 4.0,
        interval: 0.02,
        num: None,
        max: None,
    }
}

/// Background colour plus a red blob centred where `POINT` projects (pixel centres at +0.5).
fn blob_image(cam: &Camera, w: usize, h: usize) -> RgbImage {
    let (u, v, _) = cam.project(POINT);
    RgbImage::from_fn(w as u32, h as u32, |x, y| {
        let dx = x as f64 + 0.5 - u;
        let dy = y as f64 + 0.5 - v;
        let g = (-(dx * dx + dy * dy) / (2.0 * SIGMA * SIGMA)).exp();
        Rgb([(BG[0] as f64 + 200.0 * g).round() as u8, BG[1], BG[2]])
    })
}

/// The plane's depth with a hole of zeros at odd offsets (so a 2x downsample blends it).
fn gt_map() -> Map {
    let mut m = Map::filled(W, H, PLANE_Z as f32);
    for y in 41..45 {
        for x in 51..55 {
            m[[y, x]] = 0.0;
        }
    }
    m
}

/// View `i` lists every other view, nearest first (ties: lower id first).
fn pair_list(n: usize) -> PairList {
    PairList {
        entries: (0..n)
            .map(|i| {
                let mut others: Vec<usize> = (0..n).filter(|&j| j != i).collect();
                others.sort_by_key(|&j| (j as i64 - i as i64).abs());
                PairEntry {
                    ref_id: i,
                    sources: others
                        .into_iter()
                        .map(|j| (j, 10.0 - (j as f64 - i as f64).abs()))
                        .collect(),
                }
            })
            .collect(),
    }
}

/// A BlendedMVS-layout dataset root with one scene "s0" of `VIEWS` views, with masks.
fn blended_root(dir: &Path) -> PathBuf {
    let scene = dir.join("s0");
    for sub in ["blended_images", "cams", "rendered_depth_maps", "occlusion"] {
        std::fs::create_dir_all(scene.join(sub)).unwrap();
    }
    std::fs::write(dir.join("training_list.txt"), "s0\n").unwrap();
    for i in 0..VIEWS {
        let cam = camera(i);
        write_rgb(
            &scene.join(format!("blended_images/{i:08}.png")),
            &blob_image(&cam, W, H),
        )
        .unwrap();
        write_cam(&scene.join(format!("cams/{i:08}_cam.txt")), &cam, &range()).unwrap();
        write_pfm_map(
            &scene.join(format!("rendered_depth_maps/{i:08}.pfm")),
            &gt_map(),
        )
        .unwrap();
        for j in 0..VIEWS {
            // Left half visible.
            let m = GrayImage::from_fn(W as u32, H as u32, |x, _| {
                Luma([if (x as usize) < W / 2 { 255 } else { 0 }])
            });
            m.save(scene.join(format!("occlusion/{i:08}_{j:08}.png")))
                .unwrap();
        }
    }
    write_pair(&scene.join("cams/pair.txt"), &pair_list(VIEWS)).unwrap();
    dir.to_path_buf()
}

/// Training config: 128x96 -> 64x48 -> centre crop 48x32 (x0 = y0 = 8).
fn config(root: &Path) -> DatasetConfig {
    DatasetConfig {
        root: root.to_path_buf(),
        resize: Resize::Fixed {
            width: 64,
            height: 48,
        },
        crop: Some(Size::new(48, 32)),
        augment: false,
        ..DatasetConfig::default()
    }
}

fn values(t: &Tensor) -> Vec<f32> {
    Vec::<f32>::try_from(t.to_kind(Kind::Float).contiguous().view([-1])).unwrap()
}

/// The red-blob centroid `(u, v)` of a network image `[3, H, W]` (pixel centres at +0.5), over
/// its top-left `valid_h` rows (padding is not background).
fn blob_centroid(img: &Tensor, valid_h: usize) -> (f64, f64) {
    let s = img.size();
    let w = s[2] as usize;
    let h = valid_h.min(s[1] as usize);
    let red = Map::from_tensor(&img.get(2)).unwrap(); // BGR: channel 2 is red
    let (mut sw, mut su, mut sv) = (0.0, 0.0, 0.0);
    for y in 0..h {
        for x in 0..w {
            let r = (red[[y, x]] as f64 * (0.229 + 1e-8) + 0.485) * 255.0;
            let wgt = (r - BG[0] as f64).max(0.0);
            sw += wgt;
            su += wgt * (x as f64 + 0.5);
            sv += wgt * (y as f64 + 0.5);
        }
    }
    (su / sw, sv / sw)
}

#[test]
fn sample_has_model_shapes_bgr_normalisation_and_resolved_cameras() {
    let dir = tmpdir();
    let ds = MvsDataset::new(config(&blended_root(dir.path()))).unwrap();
    assert_eq!(ds.len(), VIEWS);
    let s = ds.get(2).unwrap();
    assert_eq!(s.images.size(), [4, 3, 32, 48]);
    assert_eq!(s.cams.size(), [4, 2, 4, 4]);
    assert_eq!(s.gt.as_ref().unwrap().size(), [1, 32, 48]);
    assert_eq!(s.occlusion.as_ref().unwrap().size(), [3, 1, 32, 48]);
    assert_eq!(s.ref_image().size(), [3, 32, 48]);
    assert_eq!(s.source_images().size(), [3, 3, 32, 48]);
    // A background pixel, in BGR order: B = 200, G = 100, R = 10.
    let px = values(&s.images.get(0).narrow(1, 0, 1).narrow(2, 0, 1));
    let expect = [
        (200.0 / 255.0 - 0.406) / (0.225 + 1e-8),
        (100.0 / 255.0 - 0.456) / (0.224 + 1e-8),
        (10.0 / 255.0 - 0.485) / (0.229 + 1e-8),
    ];
    for c in 0..3 {
        assert!(
            (px[c] as f64 - expect[c]).abs() < 1e-5,
            "channel {c}: {px:?}"
        );
    }
    // Depth range resolved: max_d 128 filled in, interval scale 1.
    let (_, r) = s.meta.cameras[0];
    assert_eq!(r, DepthRange::new(4.0, 0.02, 128.0, 4.0 + 0.02 * 127.0));
    let c = Camera::from_official_tensor(&s.cams.get(0));
    assert!((c.1.max.unwrap() - r.max.unwrap()).abs() < 1e-5);
    // Geometry recorded.
    let g = s.meta.geometry;
    assert_eq!(g.original, Size::new(W, H));
    assert_eq!(g.resized, Size::new(64, 48));
    assert_eq!((g.window.x0, g.window.y0), (8, 8));
    assert!(!g.padded);
    assert_eq!(s.meta.ref_id, 2);
}

#[test]
fn intrinsics_after_resize_and_crop_still_see_the_known_point() {
    let dir = tmpdir();
    let root = blended_root(dir.path());
    let mut configs = vec![config(&root)];
    // Inference of arbitrary sizes: 128x96 -> 80x60, crop to 80x48, or pad to 80x64.
    for pad in [false, true] {
        configs.push(DatasetConfig {
            resize: Resize::FitMultiple {
                max_dim: 80,
                multiple: 16,
                pad,
            },
            crop: None,
            mode: Mode::Test,
            ..config(&root)
        });
    }
    for cfg in configs {
        let ds = MvsDataset::new(cfg.clone()).unwrap();
        let s = ds.get(0).unwrap();
        for (v, (cam, _)) in s.meta.cameras.iter().enumerate() {
            let (u, vv, z) = cam.project(POINT);
            assert!((z - PLANE_Z).abs() < 1e-12);
            let (cu, cv) = blob_centroid(&s.images.get(v as i64), s.meta.geometry.resized.height);
            // The point is off-centre, where a half-pixel slip (align_corners = true, say) moves it
            // by 0.1-0.15 px.
            assert!(
                (cu - u).abs() < 0.05 && (cv - vv).abs() < 0.05,
                "{:?} view {v}: camera says ({u:.3}, {vv:.3}), image has ({cu:.3}, {cv:.3})",
                cfg.resize
            );
        }
        if let Resize::FitMultiple { pad, .. } = cfg.resize {
            let g = s.meta.geometry;
            assert_eq!(g.resized, Size::new(80, 60));
            assert_eq!(g.padded, pad);
            let expect = if pad { (0, 0, 80, 64) } else { (0, 6, 80, 48) };
            assert_eq!(
                (g.window.x0, g.window.y0, g.window.width, g.window.height),
                expect
            );
            assert_eq!(s.images.size()[2..], [expect.3 as i64, 80]);
            if pad {
                // Rows past the resized image are zero, GT there invalid.
                let last = s.images.narrow(2, 60, 4);
                assert_eq!(f64::try_from(last.abs().sum(Kind::Double)).unwrap(), 0.0);
            }
        }
    }
}

#[test]
fn gt_depth_is_resized_bilinearly_like_the_official_loader() {
    let dir = tmpdir();
    let ds = MvsDataset::new(config(&blended_root(dir.path()))).unwrap();
    let s = ds.get(0).unwrap();
    let gt = Map::from_tensor(s.gt.as_ref().unwrap()).unwrap();
    let src = gt_map();
    // A 2x bilinear shrink with half-pixel centres averages each 2x2 block; the crop starts at 8.
    let mut blended = 0;
    for y in 0..32 {
        for x in 0..48 {
            let (bx, by) = (2 * (x + 8), 2 * (y + 8));
            let avg =
                (src[[by, bx]] + src[[by, bx + 1]] + src[[by + 1, bx]] + src[[by + 1, bx + 1]])
                    / 4.0;
            assert!((gt[[y, x]] - avg).abs() < 1e-5, "({x}, {y})");
            if avg > 0.0 && avg < PLANE_Z as f32 {
                blended += 1;
            }
        }
    }
    assert!(blended > 0, "the hole's edges blend with the plane");
    // Masks: nearest, the left half visible: resized x < 32, cropped x < 24.
    let occ = s.occlusion.as_ref().unwrap();
    let row = values(&occ.get(0).get(0).get(5));
    assert!(row[..24].iter().all(|&m| m == 1.0) && row[24..].iter().all(|&m| m == 0.0));
}

#[test]
fn sources_are_the_first_of_the_pair_list_or_drawn_from_the_top() {
    let dir = tmpdir();
    let root = blended_root(dir.path());
    let ds = MvsDataset::new(config(&root)).unwrap();
    // View 2's list, nearest first: 1, 3, 0, 4, 5.
    assert_eq!(ds.get(2).unwrap().meta.source_ids, vec![1, 3, 0]);
    assert_eq!(ds.sources(2, None).unwrap().0, vec![1, 3, 0]);
    let ds = MvsDataset::new(DatasetConfig {
        random_sources: true,
        ..config(&root)
    })
    .unwrap();
    let pool = [1, 3, 0, 4, 5];
    let mut seen = std::collections::HashSet::new();
    for epoch in 0..8 {
        let a = ds.get_seeded(2, 11, epoch).unwrap().meta.source_ids;
        let b = ds.get_seeded(2, 11, epoch).unwrap().meta.source_ids;
        assert_eq!(a, b, "the same (seed, epoch, index) draws the same sources");
        assert_eq!(a.len(), 3);
        let pos: Vec<usize> = a
            .iter()
            .map(|s| pool.iter().position(|p| p == s).unwrap())
            .collect();
        assert!(
            pos.windows(2).all(|w| w[0] < w[1]),
            "kept in pair order: {a:?}"
        );
        seen.insert(a);
    }
    assert!(seen.len() > 1, "different epochs draw different sources");
    // num_src_min: the count is drawn from 1..=5 per sample, reproducibly, in pair order, and
    // the images follow it; validation without random sources is an error.
    let ds = MvsDataset::new(DatasetConfig {
        random_sources: true,
        num_src: 5,
        num_src_min: Some(1),
        ..config(&root)
    })
    .unwrap();
    let mut counts = std::collections::BTreeSet::new();
    for epoch in 0..40 {
        let s = ds.get_seeded(2, 11, epoch).unwrap();
        let again = ds.get_seeded(2, 11, epoch).unwrap().meta.source_ids;
        let ids = &s.meta.source_ids;
        assert_eq!(ids, &again);
        assert!((1..=5).contains(&ids.len()));
        assert_eq!(s.images.size()[0] as usize, ids.len() + 1);
        let pos: Vec<usize> = ids
            .iter()
            .map(|s| pool.iter().position(|p| p == s).unwrap())
            .collect();
        assert!(pos.windows(2).all(|w| w[0] < w[1]), "{ids:?}");
        counts.insert(ids.len());
    }
    assert_eq!(
        counts.len(),
        5,
        "every count 1..=5 is drawn in 40 epochs: {counts:?}"
    );
    assert_eq!(
        ds.get(2).unwrap().meta.source_ids.len(),
        5,
        "no rng: num_src"
    );
    for bad in [
        DatasetConfig {
            num_src_min: Some(2),
            ..config(&root)
        },
        DatasetConfig {
            random_sources: true,
            num_src_min: Some(4),
            ..config(&root)
        },
    ] {
        assert!(bad.validate().is_err());
    }
    // Too few sources: an error naming the pair file, or with allow_fewer in test mode, what there
    // is.
    let ds = MvsDataset::new(DatasetConfig {
        num_src: 6,
        ..config(&root)
    })
    .unwrap();
    let e = ds.get(0).unwrap_err().to_string();
    assert!(e.contains("pair.txt") && e.contains("num_src is 6"), "{e}");
    let ds = MvsDataset::new(DatasetConfig {
        num_src: 6,
        allow_fewer: true,
        mode: Mode::Test,
        ..config(&root)
    })
    .unwrap();
    let s = ds.get(0).unwrap();
    assert!(s.meta.fewer_sources);
    assert_eq!(s.images.size()[0], 6);
}

/// Per batch of a run: its (scene, view) ids, its image values, the loader position before it.
type Run = (Vec<Vec<(String, usize)>>, Vec<Vec<f32>>, Vec<Position>);

fn batch_values(b: &Batch) -> Vec<f32> {
    values(&b.images)
}

#[test]
fn loader_order_and_content_are_reproducible_and_resumable() {
    let dir = tmpdir();
    let root = blended_root(dir.path());
    let ds = Arc::new(
        MvsDataset::new(DatasetConfig {
            augment: true,
            ..config(&root)
        })
        .unwrap(),
    );
    let run = |workers, seed, epochs| -> Run {
        let mut l = Loader::new(ds.clone(), 2, true, seed, workers, true).epochs(Some(epochs));
        let (mut ids, mut vals, mut pos) = (vec![], vec![], vec![]);
        loop {
            pos.push(l.position());
            let Some(b) = l.next() else { break };
            let b = b.unwrap();
            assert_eq!(b.images.size(), [2, 4, 3, 32, 48]);
            assert_eq!(b.cams.size(), [2, 4, 2, 4, 4]);
            assert_eq!(b.gt.as_ref().unwrap().size(), [2, 1, 32, 48]);
            assert_eq!(b.occlusion.as_ref().unwrap().size(), [2, 3, 1, 32, 48]);
            assert_eq!(b.ref_image().size(), [2, 3, 32, 48]);
            assert_eq!(b.source_images().size(), [2, 3, 3, 32, 48]);
            ids.push(b.ref_ids.clone());
            vals.push(batch_values(&b));
        }
        (ids, vals, pos)
    };
    let (ids_a, vals_a, pos_a) = run(2, 7, 2);
    let (ids_b, vals_b, _) = run(0, 7, 2);
    assert_eq!(ids_a.len(), 6, "3 batches per epoch, 2 epochs");
    assert_eq!(ids_a, ids_b, "order independent of threads");
    assert_eq!(vals_a, vals_b, "augmentation independent of threads");
    assert_ne!(ids_a[..3], ids_a[3..], "epochs are shuffled differently");
    let (ids_c, _, _) = run(2, 8, 2);
    assert_ne!(ids_a, ids_c, "another seed, another order");
    // The augmentation really changes the pixels (contrast is never exactly 1).
    let plain = MvsDataset::new(config(&root)).unwrap();
    let first = &ids_a[0][0];
    let idx = plain
        .items()
        .iter()
        .position(|it| it.ref_id == first.1)
        .unwrap();
    assert_ne!(
        values(&plain.get(idx).unwrap().ref_image()),
        vals_a[0][..3 * 32 * 48].to_vec()
    );
    // Resume mid-epoch and across the epoch boundary.
    for k in [1, 3, 4] {
        let mut l = Loader::new(ds.clone(), 2, true, 7, 2, true).epochs(Some(2));
        l.resume_at(pos_a[k]);
        let b = l.next().unwrap().unwrap();
        assert_eq!(b.ref_ids, ids_a[k], "resume at {:?}", pos_a[k]);
        assert_eq!(batch_values(&b), vals_a[k]);
    }
    // Without drop_last the odd sample comes as a short batch.
    let l = Loader::new(ds.clone(), 4, false, 7, 1, false);
    let sizes: Vec<usize> = l.map(|b| b.unwrap().len()).collect();
    assert_eq!(sizes, vec![4, 2]);
}

/// Builds a scene, breaks it with `damage`, and returns the error of loading view 0.
fn error_after(damage: impl Fn(&Path)) -> String {
    let dir = tmpdir();
    let root = blended_root(dir.path());
    damage(&root.join("s0"));
    let ds = MvsDataset::new(config(&root)).unwrap();
    let idx = ds.items().iter().position(|it| it.ref_id == 0).unwrap();
    ds.get(idx).unwrap_err().to_string()
}

#[test]
fn bad_input_errors_name_the_file() {
    let e = error_after(|s| std::fs::remove_file(s.join("blended_images/00000000.png")).unwrap());
    assert!(
        e.contains("blended_images/00000000.jpg") && e.contains("00000000.png"),
        "{e}"
    );
    let e = error_after(|s| std::fs::remove_file(s.join("cams/00000000_cam.txt")).unwrap());
    assert!(e.contains("cams/00000000_cam.txt"), "{e}");
    let e =
        error_after(|s| std::fs::remove_file(s.join("rendered_depth_maps/00000000.pfm")).unwrap());
    assert!(e.contains("rendered_depth_maps/00000000.pfm"), "{e}");
    let e = error_after(|s| {
        write_pfm_map(
            &s.join("rendered_depth_maps/00000000.pfm"),
            &Map::filled(64, 48, 5.0),
        )
        .unwrap()
    });
    assert!(
        e.contains("00000000.pfm") && e.contains("64x48") && e.contains("128x96"),
        "{e}"
    );
    let e = error_after(|s| {
        let mut m = gt_map();
        m[[0, 7]] = f32::NAN;
        write_pfm_map(&s.join("rendered_depth_maps/00000000.pfm"), &m).unwrap()
    });
    assert!(
        e.contains("00000000.pfm") && e.contains("non-finite"),
        "{e}"
    );
    let e = error_after(|s| {
        let r = DepthRange {
            start: 0.0,
            ..range()
        };
        write_cam(&s.join("cams/00000000_cam.txt"), &camera(0), &r).unwrap()
    });
    assert!(
        e.contains("cams/00000000_cam.txt") && e.contains("> 0"),
        "{e}"
    );
    // The pair list names view 6, which has no files.
    let e = error_after(|s| {
        let mut p = pair_list(VIEWS + 1);
        p.entries[0].sources.retain(|s| s.0 != 6);
        p.entries[0].sources.insert(0, (6, 99.0));
        write_pair(&s.join("cams/pair.txt"), &p).unwrap()
    });
    assert!(e.contains("cams/pair.txt") && e.contains("view 6"), "{e}");
    let e =
        error_after(|s| std::fs::remove_file(s.join("occlusion/00000000_00000001.png")).unwrap());
    assert!(e.contains("occlusion/00000000_00000001.png"), "{e}");
}

#[test]
fn skip_invalid_skips_warns_and_counts() {
    let dir = tmpdir();
    let root = blended_root(dir.path());
    std::fs::remove_file(root.join("s0/cams/00000005_cam.txt")).unwrap();
    // Skipping is the default, as the official trainer skips what it cannot use.
    assert!(config(&root).skip_invalid);
    let ds = Arc::new(MvsDataset::new(config(&root)).unwrap());
    let warned = Arc::new(Mutex::new(Vec::new()));
    let w = warned.clone();
    let mut l = Loader::new(ds, 1, false, 0, 2, false)
        .on_skip(move |s| w.lock().unwrap().push(s.error.clone()));
    let ids: Vec<usize> = l.by_ref().map(|b| b.unwrap().ref_ids[0].1).collect();
    // View 5 is a sample of its own and a source of view 4 (top 3: 3, 5, 2).
    assert_eq!(ids, vec![0, 1, 2, 3]);
    assert_eq!(l.skipped(), 2);
    let w = warned.lock().unwrap();
    assert_eq!(w.len(), 2);
    assert!(w.iter().all(|e| e.contains("00000005_cam.txt")), "{w:?}");
    assert_eq!(l.skipped_samples()[0].ref_id, 4);

    // The strict mode stops at the first bad sample, naming the file.
    let strict = Arc::new(
        MvsDataset::new(DatasetConfig {
            skip_invalid: false,
            ..config(&root)
        })
        .unwrap(),
    );
    let mut l = Loader::new(strict, 1, false, 0, 2, false);
    let mut ok = 0;
    let e = loop {
        match l.next() {
            Some(Ok(_)) => ok += 1,
            Some(Err(e)) => break e.to_string(),
            None => panic!("the strict loader skipped the bad samples"),
        }
    };
    assert_eq!(ok, 4, "views 0-3, then view 4's error");
    assert!(e.contains("00000005_cam.txt"), "{e}");
    assert_eq!(l.skipped(), 0);
}

/// Writes `n` views of a small image, cam and (optionally) depth at the given paths.
fn write_views(
    n: usize,
    image: impl Fn(usize) -> PathBuf,
    cam: impl Fn(usize) -> PathBuf,
    depth: Option<&dyn Fn(usize) -> PathBuf>,
) {
    for i in 0..n {
        for p in [image(i), cam(i)] {
            std::fs::create_dir_all(p.parent().unwrap()).unwrap();
        }
        let c = camera(i);
        write_rgb(&image(i), &blob_image(&c, W, H)).unwrap();
        write_cam(&cam(i), &c, &range()).unwrap();
        if let Some(d) = depth {
            std::fs::create_dir_all(d(i).parent().unwrap()).unwrap();
            write_pfm_map(&d(i), &gt_map()).unwrap();
        }
    }
}

#[test]
fn dtu_tnt_and_general_files_are_found_where_the_official_loaders_look() {
    // DTU: Rectified/scanN/rect_{v+1:03}_{light}_r5000.png, shared Cameras/, Depths/scanN/.
    let dir = tmpdir();
    let r = dir.path();
    for light in [0, 3] {
        write_views(
            3,
            |i| {
                r.join(format!(
                    "Rectified/scan4/rect_{:03}_{light}_r5000.png",
                    i + 1
                ))
            },
            |i| r.join(format!("Cameras/{i:08}_cam.txt")),
            Some(&|i| r.join(format!("Depths/scan4/depth_map_{i:04}.pfm"))),
        );
    }
    write_pair(&r.join("Cameras/pair.txt"), &pair_list(3)).unwrap();
    let cfg = DatasetConfig {
        scenes: vec!["scan4".into()],
        resize: Resize::Keep,
        crop: None,
        num_src: 2,
        ..DatasetConfig::preset(Layout::Dtu, Mode::Test, r)
    };
    assert_eq!(cfg.lights, vec![3]);
    let ds = MvsDataset::new(cfg.clone()).unwrap();
    assert_eq!(ds.len(), 3);
    let f = ds.files(1).unwrap();
    assert_eq!(f.image, r.join("Rectified/scan4/rect_002_3_r5000.png"));
    assert_eq!(f.cam, r.join("Cameras/00000001_cam.txt"));
    assert_eq!(f.depth.unwrap(), r.join("Depths/scan4/depth_map_0001.pfm"));
    let s = ds.get(1).unwrap();
    assert_eq!(s.images.size(), [3, 3, H as i64, W as i64]);
    assert!(s.gt.is_some(), "DTU test reads GT where it exists");
    // The interval scale is applied (0.75 at DTU test).
    assert!((s.meta.cameras[0].1.interval - 0.015).abs() < 1e-12);
    let train = MvsDataset::new(DatasetConfig {
        lights: vec![0, 3],
        ..cfg
    })
    .unwrap();
    assert_eq!(train.len(), 6);
    assert_eq!(train.items()[0].light, Some(0));

    // Tanks and Temples: intermediate/<scene>/{images,cams_s|cams,pair.txt}, scenes discovered.
    let dir = tmpdir();
    let r = dir.path();
    let fam = r.join("intermediate/Family");
    write_views(
        3,
        |i| fam.join(format!("images/{i:08}.jpg")),
        |i| fam.join(format!("cams_s/{i:08}_cam.txt")),
        None,
    );
    let lh = r.join("intermediate/Lighthouse");
    write_views(
        3,
        |i| lh.join(format!("images/{i:08}.jpg")),
        |i| lh.join(format!("cams/{i:08}_cam.txt")),
        None,
    );
    write_pair(&fam.join("pair.txt"), &pair_list(3)).unwrap();
    write_pair(&lh.join("pair.txt"), &pair_list(3)).unwrap();
    let cfg = DatasetConfig {
        resize: Resize::Keep,
        crop: None,
        num_src: 2,
        ..DatasetConfig::preset(Layout::Tnt, Mode::Test, r)
    };
    let ds = MvsDataset::new(cfg).unwrap();
    let names: Vec<&str> = ds.scenes().iter().map(|s| s.name.as_str()).collect();
    assert_eq!(names, ["intermediate/Family", "intermediate/Lighthouse"]);
    assert_eq!(
        ds.files(0).unwrap().cam,
        fam.join("cams_s/00000000_cam.txt")
    );
    assert_eq!(ds.files(3).unwrap().cam, lh.join("cams/00000000_cam.txt"));
    let s = ds.get(4).unwrap();
    assert!(s.gt.is_none());
    assert_eq!(s.meta.scene, "intermediate/Lighthouse");

    // General (colmap2mvsnet): <root>/{images,cams,pair.txt}; the cam file's d_min, interval
    // (times interval_scale) and number, as data/general.py -> load_cam reads them.
    let dir = tmpdir();
    let r = dir.path();
    write_views(
        3,
        |i| r.join(format!("images/{i:08}.jpg")),
        |i| r.join(format!("cams/{i:08}_cam.txt")),
        None,
    );
    write_cam(
        &r.join("cams/00000000_cam.txt"),
        &camera(0),
        &DepthRange::new(2.0, 0.1, 192.0, 8.0),
    )
    .unwrap();
    write_pair(&r.join("pair.txt"), &pair_list(3)).unwrap();
    let ds = MvsDataset::new(DatasetConfig {
        resize: Resize::Keep,
        num_src: 2,
        ..DatasetConfig::preset(Layout::General, Mode::Test, r)
    })
    .unwrap();
    assert_eq!(ds.files(0).unwrap().image, r.join("images/00000000.jpg"));
    let s = ds.get(0).unwrap();
    assert_eq!(s.meta.cameras[0].1, DepthRange::new(2.0, 0.1, 192.0, 8.0));
    let general = |interval_scale, range_from_max| {
        let ds = MvsDataset::new(DatasetConfig {
            resize: Resize::Keep,
            num_src: 2,
            interval_scale,
            range_from_max,
            ..DatasetConfig::preset(Layout::General, Mode::Test, r)
        })
        .unwrap();
        ds.get(0).unwrap().meta.cameras[0].1
    };
    // The interval scale applies whatever the number of depth tokens; max stays the file's.
    let scaled = general(0.8, false);
    assert_eq!(
        (scaled.start, scaled.num, scaled.max),
        (2.0, Some(192.0), Some(8.0))
    );
    assert!((scaled.interval - 0.08).abs() < 1e-15, "{scaled:?}");
    // range_from_max (the official TnT training loader) recomputes the interval from max and
    // ignores interval_scale.
    assert_eq!(
        general(0.8, true),
        DepthRange::new(2.0, 6.0 / 255.0, 256.0, 8.0)
    );
}

#[test]
fn config_presets_and_unknown_fields() {
    let d = DatasetConfig::default();
    assert_eq!((d.num_src, d.max_d, d.interval_scale), (3, 128, 1.0));
    assert_eq!(
        d.resize,
        Resize::Fixed {
            width: 768,
            height: 576
        }
    );
    assert_eq!(d.crop, Some(Size::new(640, 512)));
    assert!(d.augment && d.mode == Mode::Train);
    let t = DatasetConfig::preset(Layout::Dtu, Mode::Test, "x");
    assert_eq!((t.num_src, t.max_d, t.interval_scale), (5, 256, 0.75));
    assert_eq!(t.crop, Some(Size::new(1600, 1184)));
    let t = DatasetConfig::preset(Layout::Dtu, Mode::Train, "x");
    assert_eq!((t.interval_scale, t.lights.len()), (1.5, 7));
    assert!(
        !t.augment,
        "no augmentation on DTU (the official `train.py`)"
    );
    let t = DatasetConfig::preset(Layout::Tnt, Mode::Test, "x");
    assert_eq!(
        (t.num_src, t.max_d, t.crop),
        (7, 256, Some(Size::new(1920, 1056)))
    );
    let dir = tmpdir();
    let p = dir.path().join("data.yaml");
    std::fs::write(&p, "layout: dtu\nnum_src: 4\nresize: {kind: fit_multiple, max_dim: 1600, multiple: 16}\ncrop: null\n").unwrap();
    let c = DatasetConfig::load(&p).unwrap();
    assert_eq!((c.layout, c.num_src), (Layout::Dtu, 4));
    std::fs::write(&p, "num_srcs: 4\n").unwrap();
    let e = DatasetConfig::load(&p).unwrap_err().to_string();
    assert!(e.contains("data.yaml") && e.contains("num_srcs"), "{e}");
    std::fs::write(&p, "paths: {scene_dir: '', image: 'a/{vue}.png', cam: c, depth: null, pair: p, occlusion: null}\n").unwrap();
    let e = DatasetConfig::load(&p).unwrap_err().to_string();
    assert!(e.contains("vue"), "{e}");
}
