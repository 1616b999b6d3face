//! The `inference:` section of a config file: what to read, how to size it, where it runs, what to
//! write. Fields left out take the layout's test preset ([`DatasetConfig::preset`] with
//! [`Mode::Test`]).
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use serde::{Deserialize, Serialize};

use crate::data::{DatasetConfig, Layout, Mode, Resize, Size};
use crate::model::Precision;
use crate::runtime::DeviceKind;
use crate::{Error, Result};

/// The network needs image sides that are multiples of this (the official `model_cas.py`).
pub const SIZE_MULTIPLE: usize = 16;

/// One part of a scene split across machines: the reference views at positions
/// `index, index + count, index + 2 count, ...` of the view list.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Shard {
    /// 0-based part number, `< count`.
    pub index: usize,
    /// Number of parts.
    pub count: usize,
}

impl FromStr for Shard {
    type Err = Error;
    /// `I/N`, e.g. `0/4`.
    fn from_str(s: &str) -> Result<Self> {
        let bad = || {
            Error::Msg(format!(
                "shard {s:?}: expected I/N with 0 <= I < N, e.g. 0/4"
            ))
        };
        let (i, n) = s.split_once('/').ok_or_else(bad)?;
        let shard = Shard {
            index: i.trim().parse().map_err(|_| bad())?,
            count: n.trim().parse().map_err(|_| bad())?,
        };
        if shard.count == 0 || shard.index >= shard.count {
            return Err(bad());
        }
        Ok(shard)
    }
}

impl fmt::Display for Shard {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}/{}", self.index, self.count)
    }
}

/// The `inference:` section of a config file. Unknown fields are errors; a missing optional
/// field takes the layout's test preset ([`InferConfig::preset`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct InferConfig {
    /// The scene: its own folder (general, blended, tnt) or the DTU root (with `scan`).
    pub data: PathBuf,
    /// The folder layout.
    pub layout: Layout,
    /// DTU scan number (`scan{N}`); only for the dtu layout.
    pub scan: Option<u32>,
    /// The weights (`.safetensors`); the model config is read from the same path with `.yaml`.
    pub checkpoint: PathBuf,
    /// The output folder (created).
    pub out: PathBuf,
    /// Source views per reference view (preset: general 4, blended 4, tnt 7, dtu 5).
    pub num_src: Option<usize>,
    /// Network input size: resize keeping the aspect ratio to cover it, then centre-crop to it.
    /// Both sides multiples of 16. Excludes `max_dim`.
    pub size: Option<Size>,
    /// Scale (never up) so that the longer side is at most this, then crop (or pad) each side to
    /// a multiple of 16. Excludes `size`.
    pub max_dim: Option<usize>,
    /// With `max_dim`: pad right and bottom up to a multiple of 16 instead of cropping.
    pub pad: bool,
    /// Depth hypotheses per stage (default 64, 32, 16 for the three-stage network, else the
    /// checkpoint's own).
    pub depth_nums: Option<Vec<i64>>,
    /// Multiplies the cam files' depth interval (preset: dtu 0.75, else 1).
    pub interval_scale: Option<f64>,
    /// Hypotheses of cam files with no depth number (preset 256).
    pub max_d: Option<usize>,
    /// Reference view ids to process (default: every view of the pair file).
    pub views: Option<Vec<usize>>,
    /// Process only this part of the view list.
    pub shard: Option<Shard>,
    /// Where the network runs.
    pub device: DeviceKind,
    /// libtorch intra-op threads on the CPU (0 = libtorch's default, the core count).
    pub threads: usize,
    /// Arithmetic precision of the network (model::Precision; default fp32).
    pub precision: Precision,
    /// Write the last stage's pair log-uncertainty maps.
    pub write_uncertainty: bool,
    /// Write the colourised depth and confidence PNGs.
    pub previews: bool,
    /// Write COLMAP `.geometric.bin` depth maps.
    pub colmap: bool,
    /// Remove every inference output of the folder first and recompute every view, whatever
    /// settings made them (`--overwrite`; never read from a config file).
    #[serde(skip)]
    pub overwrite: bool,
}

impl Default for InferConfig {
    fn default() -> Self {
        InferConfig {
            data: PathBuf::new(),
            layout: Layout::General,
            scan: None,
            checkpoint: PathBuf::new(),
            out: PathBuf::new(),
            num_src: None,
            size: None,
            max_dim: None,
            pad: false,
            depth_nums: None,
            interval_scale: None,
            max_d: None,
            views: None,
            shard: None,
            device: DeviceKind::Cpu,
            threads: 0,
            precision: Precision::Fp32,
            write_uncertainty: true,
            previews: true,
            colmap: false,
            overwrite: false,
        }
    }
}

/// How images are brought to the network size.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum SizePlan {
    /// Resize keeping the aspect ratio so that the image covers `size`, then centre-crop to it
    /// (for the official sizes 1600x1200 -> 1600x1184 and 1920x1080 -> 1920x1056 this is the
    /// official resize + crop).
    Cover(Size),
    /// [`Resize::FitMultiple`] with `max_dim` and multiple 16.
    Fit {
        /// Longest side.
        max_dim: usize,
        /// Pad instead of crop.
        pad: bool,
    },
}

impl InferConfig {
    /// Reads the `inference:` section of the YAML file `path` (other sections belong to other
    /// tools and are ignored); its relative paths are relative to the file's folder.
    pub fn load(path: &Path) -> Result<Self> {
        /// The file: other sections belong to other tools and are skipped unread, so errors
        /// in this one keep their line numbers in the file.
        #[derive(Deserialize)]
        struct File {
            #[serde(default)]
            inference: Option<InferConfig>,
        }
        let file: File = crate::config::load(path)?;
        let mut cfg = file.inference.unwrap_or_default();
        // Relative paths of the file are relative to its folder (docs/config.md).
        let base = path.parent().unwrap_or(Path::new(""));
        for p in [&mut cfg.data, &mut cfg.checkpoint, &mut cfg.out] {
            crate::config::relative_to(base, p);
        }
        Ok(cfg)
    }

    /// The layout's test preset: source views, hypotheses, interval scale and size rule of the
    /// fields left out.
    pub fn preset(&self) -> DatasetConfig {
        DatasetConfig::preset(self.layout, Mode::Test, &self.data)
    }

    /// Source views used (config or preset).
    pub fn num_src(&self) -> usize {
        self.num_src.unwrap_or(self.preset().num_src)
    }

    /// The size rule used (config or preset).
    pub fn size_plan(&self) -> SizePlan {
        match (self.size, self.max_dim) {
            (Some(s), _) => SizePlan::Cover(s),
            (None, Some(max_dim)) => SizePlan::Fit {
                max_dim,
                pad: self.pad,
            },
            (None, None) => {
                let preset = self.preset();
                match (preset.resize, preset.crop) {
                    (Resize::FitMultiple { max_dim, .. }, _) => SizePlan::Fit {
                        max_dim,
                        pad: self.pad,
                    },
                    // The preset's fixed size is the official images' size: covering its crop is
                    // the same there and also takes images of any other size.
                    (_, Some(crop)) => SizePlan::Cover(crop),
                    (Resize::Fixed { width, height }, None) => {
                        SizePlan::Cover(Size::new(width, height))
                    }
                    // Keep the size: no scaling, each side cropped to a multiple of 16.
                    (Resize::Keep, None) => SizePlan::Fit {
                        max_dim: usize::MAX,
                        pad: self.pad,
                    },
                }
            }
        }
    }

    /// Checks what serde cannot; the error names the field.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Msg(format!("inference: {m}")));
        for (name, p, flag) in [
            ("data", &self.data, "--data"),
            ("checkpoint", &self.checkpoint, "--checkpoint"),
            ("out", &self.out, "--out"),
        ] {
            if p.as_os_str().is_empty() {
                return bad(format!("`{name}` is not set ({flag})"));
            }
        }
        match (self.layout, self.scan) {
            (Layout::Dtu, None) => return bad("the dtu layout needs `scan` (--scan N)".into()),
            (Layout::Dtu, _) | (_, None) => {}
            (l, Some(_)) => return bad(format!("`scan` is only for the dtu layout, not {l:?}")),
        }
        if self.num_src == Some(0) {
            return bad("num_src must be at least 1".into());
        }
        if self.size.is_some() && self.max_dim.is_some() {
            return bad("give either a size (--width/--height) or max_dim, not both".into());
        }
        if let Some(s) = self.size {
            if s.width == 0
                || s.height == 0
                || s.width % SIZE_MULTIPLE != 0
                || s.height % SIZE_MULTIPLE != 0
            {
                return bad(format!(
                    "size {}x{}: both sides must be positive multiples of {SIZE_MULTIPLE}",
                    s.width, s.height
                ));
            }
        }
        if let Some(m) = self.max_dim {
            if m < SIZE_MULTIPLE {
                return bad(format!("max_dim {m} is below {SIZE_MULTIPLE}"));
            }
        }
        if let Some(d) = &self.depth_nums {
            if d.is_empty() || d.iter().any(|&n| n < 2 || n % 2 != 0) {
                return bad(format!("depth_nums {d:?}: each must be even and >= 2"));
            }
        }
        if let Some(x) = self.interval_scale {
            if !(x.is_finite() && x > 0.0) {
                return bad(format!("interval_scale {x} must be > 0"));
            }
        }
        if let Some(m) = self.max_d {
            if m < 2 {
                return bad(format!("max_d {m} must be at least 2"));
            }
        }
        if let Some(s) = self.shard {
            if s.count == 0 || s.index >= s.count {
                return bad(format!("shard {s}: need 0 <= index < count"));
            }
            if self.overwrite {
                return bad(format!(
                    "--overwrite with --shard {s} would remove the other shards' outputs: \
                     clear the folder once (or choose another --out), then run the shards"
                ));
            }
        }
        Ok(())
    }

    /// The dataset config of one resize (the reference view's size matters only for `Cover`).
    pub(super) fn dataset_config(&self, resize: Resize, crop: Option<Size>) -> DatasetConfig {
        let preset = self.preset();
        let scenes = match (self.layout, self.scan) {
            (Layout::Dtu, Some(scan)) => vec![format!("scan{scan}")],
            _ => Vec::new(),
        };
        let mut paths = self.layout.paths();
        if self.layout != Layout::Dtu {
            // --data names the scene folder itself.
            paths.scene_dir = String::new();
        }
        DatasetConfig {
            paths: Some(paths),
            scenes,
            scene_list: None,
            num_src: self.num_src(),
            max_d: self.max_d.unwrap_or(preset.max_d),
            interval_scale: self.interval_scale.unwrap_or(preset.interval_scale),
            resize,
            crop,
            random_sources: false,
            augment: false,
            allow_fewer: true,
            skip_invalid: false,
            ..preset
        }
    }
}
