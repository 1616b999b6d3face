//! The data section of a config: which dataset, which views, how images are resized
//! (the official `train.py`, `test.py` and data loaders). `Default` is the paper's BlendedMVS
//! training set-up.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::layout::{check_template, Layout, LayoutPaths};
use crate::{Error, Result};

/// What the samples are for: it decides augmentation, random sources, and whether GT is required.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Mode {
    /// Training: GT required; augmentation and random sources as configured.
    #[default]
    Train,
    /// Validation: GT required; no augmentation, the first sources.
    Val,
    /// Inference: GT read only where the file exists; `allow_fewer` may apply.
    Test,
}

/// A width and height in pixels.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Size {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
}

impl Size {
    /// `width x height`.
    pub const fn new(width: usize, height: usize) -> Self {
        Size { width, height }
    }
}

/// How images are brought to the network size (before the optional centre crop).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(tag = "kind", rename_all = "snake_case", deny_unknown_fields)]
pub enum Resize {
    /// Keep the file's size.
    Keep,
    /// Resize every image to exactly this size, bilinear (official `--resize`).
    Fixed {
        /// Columns after resizing.
        width: usize,
        /// Rows after resizing.
        height: usize,
    },
    /// For inference of arbitrary sizes: scale (aspect ratio kept, never enlarged) so that the
    /// longer side is at most `max_dim`, then centre-crop to a multiple of `multiple` (or, with
    /// `pad`, pad the right and bottom with zeros up to one). The [`super::Sample`] records which.
    FitMultiple {
        /// Longest side after scaling.
        max_dim: usize,
        /// The network needs multiples of 16 (the official `model_cas.py`).
        multiple: usize,
        /// Pad up instead of cropping down.
        #[serde(default)]
        pad: bool,
    },
}

/// The data part of a config. Unknown fields are errors; missing ones take the defaults
/// (the paper's BlendedMVS training: 3 sources, 128 depths, 768x576 resized and centre-cropped
/// to 640x512, augmentation on).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DatasetConfig {
    /// The dataset family; gives the default `paths`.
    pub layout: Layout,
    /// The dataset root folder.
    pub root: PathBuf,
    /// Overrides the layout's path templates.
    pub paths: Option<LayoutPaths>,
    /// The scenes to use; when empty, read from `scene_list`, else the layout's default.
    pub scenes: Vec<String>,
    /// A file with one scene per line (relative to `root` unless absolute).
    pub scene_list: Option<PathBuf>,
    /// DTU lighting indices (0-6) to use; ignored by layouts without `{light}`.
    pub lights: Vec<usize>,
    /// What the samples are for.
    pub mode: Mode,
    /// Source views per sample.
    pub num_src: usize,
    /// Depth hypotheses when the cam file gives no number (and the loss's range, as in the official
    /// `model_cas.py`).
    pub max_d: usize,
    /// Multiplies the cam file's depth interval (DTU training 1.5, DTU test 0.75).
    pub interval_scale: f64,
    /// For cams with 4 depth numbers, take `interval = (max - min) / (max_d - 1)` and `num = max_d`
    /// instead of the file's interval and number, ignoring `interval_scale` (only the official
    /// Tanks and Temples *training* loader, `data/tnt_training.py`, reads cams this way; no preset
    /// sets it).
    pub range_from_max: bool,
    /// How images are resized.
    pub resize: Resize,
    /// Centre crop after resizing (with `Fixed` or `Keep`).
    pub crop: Option<Size>,
    /// Training: draw `num_src` sources at random from the first `random_sources_from` of the pair
    /// list.
    pub random_sources: bool,
    /// The pool for `random_sources` (the pair list's top 10).
    pub random_sources_from: usize,
    /// Training with `random_sources`: draw the number of sources per sample uniformly from
    /// `num_src_min..=num_src` (so one run sees two-view stereo and many-view fusion alike);
    /// `None` = always `num_src`. Needs batch size 1 (a batch holds one source count).
    pub num_src_min: Option<usize>,
    /// Training: random contrast, brightness and motion blur per image (the official `train.py`).
    pub augment: bool,
    /// Inference: a view with fewer than `num_src` sources uses what it has.
    pub allow_fewer: bool,
    /// Loader: a bad sample (too few sources, depth start <= 0, a missing or broken file, ...) is
    /// skipped with a warning and counted, as the official trainer skips the samples it cannot
    /// use (`train.py`: `skip`); `false` is the strict mode, where it stops the run.
    pub skip_invalid: bool,
}

impl Default for DatasetConfig {
    fn default() -> Self {
        DatasetConfig {
            layout: Layout::Blended,
            root: PathBuf::from("data/BlendedMVS"),
            paths: None,
            scenes: Vec::new(),
            scene_list: Some(PathBuf::from("training_list.txt")),
            lights: Vec::new(),
            mode: Mode::Train,
            num_src: 3,
            max_d: 128,
            interval_scale: 1.0,
            range_from_max: false,
            resize: Resize::Fixed {
                width: 768,
                height: 576,
            },
            crop: Some(Size::new(640, 512)),
            random_sources: false,
            random_sources_from: 10,
            num_src_min: None,
            augment: true,
            allow_fewer: false,
            skip_invalid: true,
        }
    }
}

impl DatasetConfig {
    /// The official settings of one dataset and mode (the official `train.py`, `test.py` and
    /// `val.py`): BlendedMVS train/val, BlendedMVS test (4 sources, 256 depths, longer side 768,
    /// the low-res set's 768x576), DTU train (interval 1.5, 800x600 -> 640x512, all 7 lights) /
    /// val (light 3) / test (5 sources, 256 depths, interval 0.75, 1600x1200 -> 1600x1184),
    /// Tanks and Temples (7 sources, 256 depths, 1920x1080 -> 1920x1056), general (4 sources,
    /// 256 depths, 1280x720; at test longer side 1280, the README's quick test). The test
    /// presets are the defaults of [`crate::inference::InferConfig`]; there, a fixed resize with
    /// a crop becomes cover-and-crop to the crop (the same for the official image size) and a
    /// fit keeps the sides multiples of 16.
    pub fn preset(layout: Layout, mode: Mode, root: impl Into<PathBuf>) -> Self {
        let base = DatasetConfig {
            layout,
            root: root.into(),
            mode,
            augment: false,
            scene_list: None,
            ..DatasetConfig::default()
        };
        let fixed = |w, h| Resize::Fixed {
            width: w,
            height: h,
        };
        let fit = |max_dim| Resize::FitMultiple {
            max_dim,
            multiple: 16,
            pad: false,
        };
        match (layout, mode) {
            (Layout::Blended, Mode::Train) => DatasetConfig {
                augment: true,
                scene_list: Some("training_list.txt".into()),
                ..base
            },
            (Layout::Blended, Mode::Val) => DatasetConfig {
                scene_list: Some("validation_list.txt".into()),
                crop: None,
                ..base
            },
            // Inference takes any image size: the longer side is limited, the rest follows.
            (Layout::Blended, Mode::Test) => DatasetConfig {
                scene_list: Some("validation_list.txt".into()),
                num_src: 4,
                max_d: 256,
                resize: fit(768),
                crop: None,
                ..base
            },
            (Layout::Dtu, Mode::Train) => DatasetConfig {
                interval_scale: 1.5,
                resize: fixed(800, 600),
                lights: (0..7).collect(),
                ..base
            },
            (Layout::Dtu, Mode::Val) => DatasetConfig {
                interval_scale: 1.5,
                resize: fixed(800, 600),
                lights: vec![3],
                ..base
            },
            (Layout::Dtu, Mode::Test) => DatasetConfig {
                num_src: 5,
                max_d: 256,
                interval_scale: 0.75,
                resize: fixed(1600, 1200),
                crop: Some(Size::new(1600, 1184)),
                lights: vec![3],
                ..base
            },
            (Layout::Tnt, _) => DatasetConfig {
                num_src: 7,
                max_d: 256,
                resize: fixed(1920, 1080),
                crop: Some(Size::new(1920, 1056)),
                ..base
            },
            (Layout::General, Mode::Test) => DatasetConfig {
                num_src: 4,
                max_d: 256,
                resize: fit(1280),
                crop: None,
                ..base
            },
            (Layout::General, _) => DatasetConfig {
                num_src: 4,
                max_d: 256,
                resize: fixed(1280, 720),
                crop: None,
                ..base
            },
        }
    }

    /// The path templates in use: `paths` if given, else the layout's.
    pub fn layout_paths(&self) -> LayoutPaths {
        self.paths.clone().unwrap_or_else(|| self.layout.paths())
    }

    /// Reads a YAML file holding just this section, and validates it.
    pub fn load(path: &Path) -> Result<Self> {
        crate::config::load_checked(path, Self::validate)
    }

    /// Checks values that serde cannot: counts, sizes, templates.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Msg(format!("data config: {m}")));
        if self.num_src == 0 {
            return bad("num_src must be at least 1".into());
        }
        if self.max_d < 2 {
            return bad(format!("max_d must be at least 2, got {}", self.max_d));
        }
        if !(self.interval_scale.is_finite() && self.interval_scale > 0.0) {
            return bad(format!(
                "interval_scale must be > 0, got {}",
                self.interval_scale
            ));
        }
        if let Some(lo) = self.num_src_min {
            if lo == 0 || lo > self.num_src || !self.random_sources {
                return bad(format!(
                    "num_src_min = {lo} needs random_sources and 1 <= num_src_min <= num_src ({})",
                    self.num_src
                ));
            }
        }
        if self.random_sources && self.random_sources_from < self.num_src {
            return bad(format!(
                "random_sources_from ({}) is smaller than num_src ({})",
                self.random_sources_from, self.num_src
            ));
        }
        match self.resize {
            Resize::Keep => {}
            Resize::Fixed { width, height } => {
                if width == 0 || height == 0 {
                    return bad("resize: zero size".into());
                }
                if let Some(c) = self.crop {
                    if c.width > width || c.height > height {
                        return bad(format!(
                            "crop {}x{} is larger than resize {width}x{height}",
                            c.width, c.height
                        ));
                    }
                }
            }
            Resize::FitMultiple {
                max_dim, multiple, ..
            } => {
                if multiple == 0 || max_dim < multiple {
                    return bad(format!(
                        "fit_multiple: need max_dim >= multiple >= 1, got {max_dim} and {multiple}"
                    ));
                }
                if self.crop.is_some() {
                    return bad("fit_multiple chooses its own crop: remove `crop`".into());
                }
            }
        }
        if let Some(c) = self.crop {
            if c.width == 0 || c.height == 0 {
                return bad("crop: zero size".into());
            }
        }
        let p = self.layout_paths();
        for t in [&p.scene_dir, &p.image, &p.cam, &p.pair]
            .into_iter()
            .chain(p.depth.as_ref())
            .chain(p.occlusion.as_ref())
        {
            check_template(t)?;
        }
        Ok(())
    }
}
