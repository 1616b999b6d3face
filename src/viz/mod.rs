//! Pictures for people: perceptual colour maps, colour bars with units, and panel grids
//! (the demo's `overview.png`, training curves). Text uses the bundled DejaVu Sans, so nothing
//! depends on the fonts of the machine.
use std::path::Path;
use std::sync::Once;

use image::{Rgb, RgbImage};
use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::io::Map;
use crate::{Error, Result};
use ndarray::{Array2, Zip};

mod curves;
mod pr;
pub use curves::plot_training_curves;
pub use pr::plot_precision_recall;

static FONT: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");
static FONT_INIT: Once = Once::new();

/// Registers the bundled font as plotters' "sans-serif" (idempotent). Call before drawing text.
pub fn init_fonts() {
    FONT_INIT.call_once(|| {
        // The bytes are a valid TrueType file shipped with the crate; failure is impossible here.
        let _ = plotters::style::register_font("sans-serif", FontStyle::Normal, FONT);
    });
}

/// A perceptual colour map.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ColorMap {
    /// Perceptually uniform, dark blue to yellow (depth).
    Viridis,
    /// Perceptually uniform, black to light yellow (error, uncertainty).
    Magma,
    /// Black to white.
    Gray,
}

impl ColorMap {
    /// The colour at `t` in [0, 1] (clamped).
    pub fn color(self, t: f64) -> [u8; 3] {
        let t = if t.is_finite() {
            t.clamp(0.0, 1.0)
        } else {
            0.0
        };
        // Polynomial fits of matplotlib's maps (Matt Zucker, CC0): max error under 1/255 per channel.
        let c: [[f64; 3]; 7] = match self {
            ColorMap::Viridis => [
                [0.277_727_3, 0.005_407_344, 0.334_099_8],
                [0.105_093_0, 1.404_613, 1.384_590],
                [-0.330_861_8, 0.214_847_6, 0.095_095_16],
                [-4.634_230, -5.799_101, -19.332_44],
                [6.228_270, 14.179_93, 56.690_55],
                [4.776_385, -13.745_14, -65.353_03],
                [-5.435_456, 4.645_852, 26.312_44],
            ],
            ColorMap::Magma => [
                [-0.002_136_485, -0.000_749_655_4, -0.005_386_127],
                [0.251_660_5, 0.677_523_2, 2.494_026],
                [8.353_717, -3.577_719, 0.314_467_9],
                [-27.668_73, 14.264_73, -13.649_21],
                [52.176_14, -27.943_6, 12.944_16],
                [-50.768_52, 29.046_58, 4.234_153],
                [18.655_70, -11.489_77, -5.601_962],
            ],
            ColorMap::Gray => {
                let g = (t * 255.0).round() as u8;
                return [g, g, g];
            }
        };
        let mut rgb = [0u8; 3];
        for (ch, out) in rgb.iter_mut().enumerate() {
            let mut v = c[6][ch];
            for k in (0..6).rev() {
                v = v * t + c[k][ch];
            }
            *out = (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        }
        rgb
    }
}

/// Colours a map with `cmap` over [lo, hi]; pixels where `valid` is false (or non-finite) get `invalid`.
pub fn colorize(
    map: &Map,
    lo: f64,
    hi: f64,
    cmap: ColorMap,
    valid: impl Fn(f32) -> bool,
    invalid: [u8; 3],
) -> RgbImage {
    let span = if hi > lo { hi - lo } else { 1.0 };
    RgbImage::from_fn(map.width() as u32, map.height() as u32, |x, y| {
        let v = map[[y as usize, x as usize]];
        if v.is_finite() && valid(v) {
            Rgb(cmap.color((v as f64 - lo) / span))
        } else {
            Rgb(invalid)
        }
    })
}

/// The `lo`-th and `hi`-th quantiles (0..1) of the finite values of `data` that pass `keep`.
pub fn quantiles(data: &[f32], keep: impl Fn(f32) -> bool, lo: f64, hi: f64) -> Option<(f64, f64)> {
    let mut v: Vec<f32> = data
        .iter()
        .copied()
        .filter(|x| x.is_finite() && keep(*x))
        .collect();
    if v.is_empty() {
        return None;
    }
    v.sort_by(f32::total_cmp);
    let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize] as f64;
    Some((at(lo), at(hi)))
}

/// A colour bar attached to a panel: the map, its range and the unit of the values.
#[derive(Debug, Clone)]
pub struct ColorBar {
    pub cmap: ColorMap,
    pub lo: f64,
    pub hi: f64,
    pub unit: String,
}

/// One picture in a grid, with a title and an optional colour bar below it.
#[derive(Debug, Clone)]
pub struct Panel {
    pub title: String,
    pub image: RgbImage,
    pub colorbar: Option<ColorBar>,
}

const TITLE_H: u32 = 22;
const BAR_H: u32 = 34;
const PAD: u32 = 6;

/// Draws rows of panels (each panel resized to `panel_w` wide, keeping its aspect) into one PNG.
pub fn save_panel_grid(
    path: &Path,
    rows: &[Vec<Panel>],
    panel_w: u32,
    heading: &str,
) -> Result<()> {
    init_fonts();
    let cols = rows.iter().map(Vec::len).max().unwrap_or(0).max(1) as u32;
    let panel_h = rows
        .iter()
        .flatten()
        .map(|p| {
            (p.image.height() as f64 * panel_w as f64 / p.image.width().max(1) as f64).round()
                as u32
        })
        .max()
        .unwrap_or(panel_w);
    let cell_h = TITLE_H + panel_h + BAR_H + PAD;
    let head_h = if heading.is_empty() { 0 } else { 28 };
    let width = cols * (panel_w + PAD) + PAD;
    let height = head_h + rows.len() as u32 * cell_h + PAD;
    let mut canvas = RgbImage::from_pixel(width, height, Rgb([255, 255, 255]));
    for (r, row) in rows.iter().enumerate() {
        for (c, panel) in row.iter().enumerate() {
            let x0 = PAD + c as u32 * (panel_w + PAD);
            let y0 = head_h + r as u32 * cell_h + TITLE_H;
            let h = (panel.image.height() as f64 * panel_w as f64
                / panel.image.width().max(1) as f64)
                .round()
                .max(1.0) as u32;
            let img = image::imageops::resize(
                &panel.image,
                panel_w,
                h,
                image::imageops::FilterType::Triangle,
            );
            image::imageops::overlay(&mut canvas, &img, x0 as i64, y0 as i64);
            if let Some(bar) = &panel.colorbar {
                let by = y0 + panel_h + 4;
                for x in 0..panel_w {
                    let color = bar.cmap.color(x as f64 / (panel_w - 1).max(1) as f64);
                    for y in by..by + 8 {
                        canvas.put_pixel(x0 + x, y, Rgb(color));
                    }
                }
            }
        }
    }
    let (w, h) = canvas.dimensions();
    let mut raw = canvas.into_raw();
    {
        let root = BitMapBackend::with_buffer(&mut raw, (w, h)).into_drawing_area();
        let draw_err = |e: DrawingAreaErrorKind<_>| Error::invalid(path, format!("drawing: {e}"));
        let title_font = ("sans-serif", 15).into_font().color(&BLACK);
        let small = ("sans-serif", 12).into_font().color(&BLACK);
        if !heading.is_empty() {
            root.draw(&Text::new(
                heading.to_owned(),
                (PAD as i32, 6),
                ("sans-serif", 18).into_font(),
            ))
            .map_err(draw_err)?;
        }
        for (r, row) in rows.iter().enumerate() {
            for (c, panel) in row.iter().enumerate() {
                let x0 = (PAD + c as u32 * (panel_w + PAD)) as i32;
                let y0 = (head_h + r as u32 * cell_h) as i32;
                root.draw(&Text::new(
                    panel.title.clone(),
                    (x0, y0 + 4),
                    title_font.clone(),
                ))
                .map_err(draw_err)?;
                if let Some(bar) = &panel.colorbar {
                    let by = y0 + TITLE_H as i32 + panel_h as i32 + 14;
                    let fmt = |v: f64| {
                        if v.abs() >= 100.0 {
                            format!("{v:.0}")
                        } else if v.abs() >= 1.0 {
                            format!("{v:.2}")
                        } else {
                            format!("{v:.3}")
                        }
                    };
                    root.draw(&Text::new(fmt(bar.lo), (x0, by), small.clone()))
                        .map_err(draw_err)?;
                    let hi = format!("{} {}", fmt(bar.hi), bar.unit);
                    let hi_w = (hi.len() as i32) * 7;
                    root.draw(&Text::new(
                        hi,
                        (x0 + panel_w as i32 - hi_w, by),
                        small.clone(),
                    ))
                    .map_err(draw_err)?;
                }
            }
        }
        root.present().map_err(draw_err)?;
    }
    let img = RgbImage::from_raw(w, h, raw)
        .ok_or_else(|| Error::invalid(path, "internal: canvas size mismatch"))?;
    crate::io::atomic_write(path, |f| {
        img.write_to(f, image::ImageFormat::Png)
            .map_err(std::io::Error::other)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colormaps_run_from_dark_to_light() {
        for cmap in [ColorMap::Viridis, ColorMap::Magma, ColorMap::Gray] {
            let lum = |c: [u8; 3]| 0.299 * c[0] as f64 + 0.587 * c[1] as f64 + 0.114 * c[2] as f64;
            let mut last = -1.0;
            for i in 0..=10 {
                let l = lum(cmap.color(i as f64 / 10.0));
                assert!(l > last - 1.0, "{cmap:?} luminance not increasing at {i}");
                last = l;
            }
        }
        // Known endpoints of viridis: #440154 and #fde725 (within the fit's error).
        let a = ColorMap::Viridis.color(0.0);
        let b = ColorMap::Viridis.color(1.0);
        assert!(
            (a[0] as i32 - 0x44).abs() <= 3 && (a[2] as i32 - 0x54).abs() <= 3,
            "{a:?}"
        );
        assert!(
            (b[0] as i32 - 0xfd).abs() <= 3 && (b[1] as i32 - 0xe7).abs() <= 3,
            "{b:?}"
        );
    }

    #[test]
    fn panel_grid_writes_a_png_of_the_expected_size() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("grid.png");
        let map = Map::from_vec(40, 20, (0..800).map(|i| i as f32).collect());
        let img = colorize(&map, 0.0, 800.0, ColorMap::Viridis, |_| true, [0, 0, 0]);
        let panel = Panel {
            title: "depth".into(),
            image: img,
            colorbar: Some(ColorBar {
                cmap: ColorMap::Viridis,
                lo: 0.0,
                hi: 800.0,
                unit: "m".into(),
            }),
        };
        save_panel_grid(&path, &[vec![panel.clone(), panel]], 80, "test").unwrap();
        let back = image::open(&path).unwrap();
        assert_eq!(back.width(), 2 * (80 + PAD) + PAD);
    }
}

/// What [`demo_overview`] draws: a scene in the BlendedMVS layout and an inference output folder.
#[derive(Debug, Clone)]
pub struct OverviewInputs<'a> {
    /// The scene folder (`blended_images/`, `cams/`, `rendered_depth_maps/`, `occlusion/`).
    pub scene: &'a Path,
    /// The `vismvs-infer` output folder ([`crate::io::OutputNames`]: official layout, plus the
    /// pair uncertainty maps).
    pub pred: &'a Path,
    /// Reference views, one row each.
    pub views: &'a [usize],
}

fn find_image(dir: &Path, id: usize) -> Option<std::path::PathBuf> {
    ["jpg", "png"]
        .iter()
        .map(|ext| dir.join(format!("{id:08}.{ext}")))
        .find(|p| p.exists())
}

/// Nearest-neighbour resampling of `map` to `width` x `height` (for display only).
fn resample_nearest(map: &Map, width: usize, height: usize) -> Map {
    let (h, w) = map.dim();
    let src = |i: usize, n_out: usize, n_in: usize| {
        (((i as f64 + 0.5) * n_in as f64 / n_out as f64) as usize).min(n_in - 1)
    };
    Map::from(Array2::from_shape_fn((height, width), |(y, x)| {
        map[[src(y, height, h), src(x, width, w)]]
    }))
}

/// The demo's `overview.png`: per reference view a row of reference image | GT depth | predicted
/// depth | error (in depth intervals) | confidence (last-stage prob) | pair uncertainty S of the
/// first source | the GT occlusion mask of that source (white = visible).
pub fn demo_overview(inputs: &OverviewInputs, out: &Path, heading: &str) -> Result<()> {
    use crate::io::{cam::read_cam, image::read_rgb, pfm::read_pfm_map};
    let names = crate::io::OutputNames::detect(inputs.pred)?;
    let mut rows = Vec::new();
    for &view in inputs.views {
        let img_path = find_image(&inputs.scene.join("blended_images"), view).ok_or_else(|| {
            Error::invalid(
                inputs.scene,
                format!("no image for view {view} in blended_images/"),
            )
        })?;
        let image = read_rgb(&img_path)?;
        let (_, range) = read_cam(&inputs.scene.join(format!("cams/{view:08}_cam.txt")))?;
        let gt_full = read_pfm_map(
            &inputs
                .scene
                .join(format!("rendered_depth_maps/{view:08}.pfm")),
        )?;
        let pred = read_pfm_map(&names.depth(view))?;
        let prob = read_pfm_map(&names.prob(view, names.stages()))?;
        let gt = resample_nearest(&gt_full, pred.width(), pred.height());
        let (lo, hi) = quantiles(gt.as_slice(), |d| d > 0.0, 0.02, 0.98).unwrap_or((0.0, 1.0));
        let depth_bar = |title: &str, m: &Map| Panel {
            title: title.to_owned(),
            image: colorize(m, lo, hi, ColorMap::Viridis, |d| d > 0.0, [0, 0, 0]),
            colorbar: Some(ColorBar {
                cmap: ColorMap::Viridis,
                lo,
                hi,
                unit: "depth".into(),
            }),
        };
        let err = Map::from(Zip::from(pred.view()).and(gt.view()).map_collect(|p, g| {
            if *g > 0.0 {
                (p - g).abs() / range.interval as f32
            } else {
                f32::NAN
            }
        }));
        let mut row = vec![
            Panel {
                title: format!("view {view}"),
                image,
                colorbar: None,
            },
            depth_bar("GT depth", &gt),
            depth_bar("predicted depth", &pred),
            Panel {
                title: "|error|".into(),
                image: colorize(&err, 0.0, 10.0, ColorMap::Magma, |_| true, [0, 0, 0]),
                colorbar: Some(ColorBar {
                    cmap: ColorMap::Magma,
                    lo: 0.0,
                    hi: 10.0,
                    unit: "intervals".into(),
                }),
            },
            Panel {
                title: "confidence (prob 3)".into(),
                image: colorize(&prob, 0.0, 1.0, ColorMap::Magma, |_| true, [0, 0, 0]),
                colorbar: Some(ColorBar {
                    cmap: ColorMap::Magma,
                    lo: 0.0,
                    hi: 1.0,
                    unit: "".into(),
                }),
            },
        ];
        // The first source that has both an uncertainty map and a GT occlusion mask.
        let pair = crate::io::pair::read_pair(&inputs.scene.join("cams/pair.txt"))?;
        let sources = pair.sources_of(view).unwrap_or(&[]);
        if let Some((src, uncert, mask)) = sources.iter().find_map(|&(src, _)| {
            let u = names.uncertainty(view, src);
            let m = inputs
                .scene
                .join(format!("occlusion/{view:08}_{src:08}.png"));
            (u.exists() && m.exists()).then_some((src, u, m))
        }) {
            let s = read_pfm_map(&uncert)?;
            let (slo, shi) = quantiles(s.as_slice(), |_| true, 0.02, 0.98).unwrap_or((0.0, 1.0));
            row.push(Panel {
                title: format!("uncertainty S, src {src}"),
                image: colorize(&s, slo, shi, ColorMap::Magma, |_| true, [0, 0, 0]),
                colorbar: Some(ColorBar {
                    cmap: ColorMap::Magma,
                    lo: slo,
                    hi: shi,
                    unit: "log σ".into(),
                }),
            });
            let m = read_rgb(&mask)?;
            row.push(Panel {
                title: format!("GT visible in src {src}"),
                image: m,
                colorbar: None,
            });
        }
        rows.push(row);
    }
    save_panel_grid(out, &rows, 240, heading)
}

/// One row of panels per rendered synthetic scene (`SCENE/` as `vismvs-synth` writes it): the
/// reference view 0, its first source, the reference's GT depth and its occlusion mask against
/// that source (white = visible), titled with the scene's layout and how many objects are photo-textured or glossy.
pub fn synth_scene_row(
    scene_dir: &Path,
    summary: &crate::synth::SceneSummary,
) -> Result<Vec<Panel>> {
    let image = |i: usize| -> Result<RgbImage> {
        let dir = scene_dir.join("blended_images");
        let jpg = dir.join(format!("{i:08}.jpg"));
        let path = if jpg.exists() {
            jpg
        } else {
            dir.join(format!("{i:08}.png"))
        };
        crate::io::image::read_rgb(&path)
    };
    let pairs = crate::io::pair::read_pair(&scene_dir.join("cams/pair.txt"))?;
    let src = pairs
        .sources_of(0)
        .and_then(|s| s.first().map(|&(j, _)| j))
        .ok_or_else(|| Error::Msg(format!("{}: view 0 has no source", scene_dir.display())))?;
    let depth = crate::io::pfm::read_pfm_map(&scene_dir.join("rendered_depth_maps/00000000.pfm"))?;
    let (lo, hi) = quantiles(depth.as_slice(), |d| d > 0.0, 0.0, 1.0).unwrap_or((0.0, 1.0));
    let mask =
        crate::io::image::read_rgb(&scene_dir.join(format!("occlusion/00000000_{src:08}.png")))?;
    let photos = summary
        .primitives
        .iter()
        .filter(|p| p.material.starts_with("photo:"))
        .count();
    let glossy = summary.primitives.iter().filter(|p| p.glossy).count();
    let layout = format!("{:?}", summary.layout).to_lowercase();
    Ok(vec![
        Panel {
            title: format!("{layout}: view 0 ({} photo)", photos),
            image: image(0)?,
            colorbar: None,
        },
        Panel {
            title: format!("its first source, view {src}"),
            image: image(src)?,
            colorbar: None,
        },
        Panel {
            title: format!("GT depth {lo:.2}-{hi:.2} ({:.1}x)", hi / lo.max(1e-9)),
            image: colorize(&depth, lo, hi, ColorMap::Viridis, |d| d > 0.0, [0, 0, 0]),
            colorbar: Some(ColorBar {
                cmap: ColorMap::Viridis,
                lo,
                hi,
                unit: "depth".into(),
            }),
        },
        Panel {
            title: format!("visible in {src} ({glossy} glossy objects)"),
            image: mask,
            colorbar: None,
        },
    ])
}
