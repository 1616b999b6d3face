//! Depth inference over one scene (the official `test.py`): per reference view, the official output
//! files
//! plus the final-stage pair uncertainties, quick-look PNGs and optional COLMAP depth maps.
//!
//! Per reference view `i` (with `n` = the number of stages, 3 for the paper's network) in `out`:
//! - `%08d.jpg`: the reference image at depth resolution; `cam_%08d_flown.txt`: its camera with
//!   the intrinsics scaled to that resolution (depth line unchanged);
//! - `%08d_flown.pfm`: the final depth; `%08d_flow{1..n}_prob.pfm`: every stage's probability map,
//!   upsampled to depth resolution;
//! - `%08d_flown_uncert_%08d.pfm` (reference id, source id): the last stage's log-uncertainty S of
//!   each pair (with `write_uncertainty`);
//! - `%08d_depth.png` (viridis over the view's depth range) and `%08d_conf.png` (magma over the
//!   final probability, 0..1) (with `previews`); `%08d.geometric.bin` (with `colmap`).
//!
//! Every file is written atomically and the depth map last, so a view whose files all exist is
//! complete and a re-run skips it. `summary.json` (`summary.shard-I-of-N.json` for a shard)
//! reports the run; `infer.yaml` holds the resolved settings and the model config.
//!
//! Memory: the network runs under no-grad in eval mode, features one view at a time and pair
//! volumes in fixed-size groups, so memory does not grow with the number of source views; nothing
//! of a view is kept once its files are written.
use std::collections::{BTreeSet, HashMap};
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;
use std::time::Instant;

use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use crate::data::{DatasetConfig, Layout, Mode, MvsDataset, Resize, Sample, Size};
use crate::io::{ColmapArray, Map, PairEntry, PairList};
use crate::model::{ModelConfig, Precision, StageSpec, VisMvsNet};
use crate::viz::{colorize, ColorMap};
use crate::{Error, Result};

/// The network needs image sides that are multiples of this (the official `model_cas.py`).
pub const SIZE_MULTIPLE: usize = 16;

/// Where the network runs.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum DeviceKind {
    /// The CPU (libtorch's threads: `threads`).
    #[default]
    Cpu,
    /// The first CUDA GPU; an error when none is available.
    Cuda,
}

impl DeviceKind {
    /// The libtorch device, or an error when CUDA was asked for and is not available.
    pub fn device(self) -> Result<Device> {
        match self {
            DeviceKind::Cpu => Ok(Device::Cpu),
            DeviceKind::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
            DeviceKind::Cuda => Err(Error::Msg(
                "device cuda: no CUDA device is available to libtorch (use --device cpu)".into(),
            )),
        }
    }
}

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
/// field takes the layout's preset (see [`LayoutPreset`]).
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

/// What a layout uses when the config leaves a field out (the official `test.py`).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LayoutPreset {
    /// Source views.
    pub num_src: usize,
    /// Input size.
    pub size: SizePlan,
    /// Interval scale.
    pub interval_scale: f64,
    /// Hypotheses of two-number cam files.
    pub max_d: usize,
}

impl LayoutPreset {
    /// general: 4 sources, longer side 1280 (1280x720 from 16:9); blended: 4 sources, longer side
    /// 768 (the low-res set's 768x576); tnt: 7 sources, 1920x1056; dtu: 5 sources, 1600x1184,
    /// interval scale 0.75. All with 256 hypotheses for cam files that give none.
    pub fn of(layout: Layout) -> Self {
        let fit = |max_dim| SizePlan::Fit {
            max_dim,
            pad: false,
        };
        let (num_src, size, interval_scale) = match layout {
            Layout::General => (4, fit(1280), 1.0),
            Layout::Blended => (4, fit(768), 1.0),
            Layout::Tnt => (7, SizePlan::Cover(Size::new(1920, 1056)), 1.0),
            Layout::Dtu => (5, SizePlan::Cover(Size::new(1600, 1184)), 0.75),
        };
        LayoutPreset {
            num_src,
            size,
            interval_scale,
            max_d: 256,
        }
    }
}

/// Parses a layout name (`general`, `blended`, `dtu`, `tnt`).
pub fn parse_layout(s: &str) -> Result<Layout> {
    serde_json::from_value(serde_json::Value::String(s.to_string())).map_err(|_| {
        Error::Msg(format!(
            "layout {s:?}: expected one of general, blended, dtu, tnt"
        ))
    })
}

impl InferConfig {
    /// Reads the `inference:` section of the YAML file `path` (other sections belong to other
    /// tools and are ignored).
    pub fn load(path: &Path) -> Result<Self> {
        let value: serde_yaml_ng::Value = crate::config::load(path)?;
        let section = match value {
            serde_yaml_ng::Value::Null => serde_yaml_ng::Value::Null,
            serde_yaml_ng::Value::Mapping(mut m) => {
                m.remove("inference").unwrap_or(serde_yaml_ng::Value::Null)
            }
            _ => {
                return Err(Error::Config {
                    path: path.to_path_buf(),
                    msg: "expected a mapping with an `inference:` section".into(),
                })
            }
        };
        let text = serde_yaml_ng::to_string(&section).map_err(|e| Error::Config {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })?;
        let cfg: InferConfig = crate::config::from_str(&text, path).map_err(|e| match e {
            Error::Config { path, msg } => Error::Config {
                path,
                msg: format!("inference: {msg} (line numbers within the section)"),
            },
            e => e,
        })?;
        Ok(cfg)
    }

    /// The preset of the layout.
    pub fn preset(&self) -> LayoutPreset {
        LayoutPreset::of(self.layout)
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
            (None, None) => match self.preset().size {
                SizePlan::Fit { max_dim, .. } => SizePlan::Fit {
                    max_dim,
                    pad: self.pad,
                },
                cover => cover,
            },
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
        }
        Ok(())
    }

    /// The dataset config of one resize (the reference view's size matters only for `Cover`).
    fn dataset_config(&self, resize: Resize, crop: Option<Size>) -> DatasetConfig {
        let preset = self.preset();
        let (root, scenes) = match (self.layout, self.scan) {
            (Layout::Dtu, Some(scan)) => (self.data.clone(), vec![format!("scan{scan}")]),
            _ => (self.data.clone(), Vec::new()),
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
            ..DatasetConfig::preset(self.layout, Mode::Test, root)
        }
    }
}

/// The model config beside a checkpoint: `F` with extension `.yaml`, key `model:`.
/// Returns the config and where it came from.
pub fn model_config_for(checkpoint: &Path) -> Result<(ModelConfig, String)> {
    let path = checkpoint.with_extension("yaml");
    if !path.is_file() {
        return Ok((
            ModelConfig::default(),
            format!(
                "default (no {}; the paper's three-stage network)",
                path.display()
            ),
        ));
    }
    #[derive(Deserialize)]
    struct Beside {
        #[serde(default)]
        model: ModelConfig,
        #[serde(default, rename = "data")]
        _data: Option<serde_yaml_ng::Value>,
    }
    let b: Beside = crate::config::load(&path)?;
    b.model.validate().map_err(|e| Error::Config {
        path: path.clone(),
        msg: e.to_string(),
    })?;
    Ok((b.model, path.display().to_string()))
}

/// The stages run at test time: the model's, with `depth_nums` (default 64, 32, 16 for three
/// stages, otherwise the model's own).
pub fn test_stages(model: &ModelConfig, depth_nums: Option<&[i64]>) -> Result<Vec<StageSpec>> {
    let nums: Vec<i64> = match depth_nums {
        Some(d) => d.to_vec(),
        None if model.stages.len() == 3 => ModelConfig::test_cascade()
            .iter()
            .map(|s| s.depth_num)
            .collect(),
        None => model.stages.iter().map(|s| s.depth_num).collect(),
    };
    if nums.len() != model.stages.len() {
        return Err(Error::Msg(format!(
            "depth_nums {nums:?}: the network has {} stages",
            model.stages.len()
        )));
    }
    Ok(model
        .stages
        .iter()
        .zip(nums)
        .map(|(s, d)| StageSpec::new(s.feature_scale, d, s.interval_scale))
        .collect())
}

pub use crate::io::OutputNames;

impl OutputNames {
    /// Every file the settings ask for, the depth map last (it is written last).
    pub fn required(&self, cfg: &InferConfig, v: usize, sources: &[usize]) -> Vec<PathBuf> {
        let mut files = vec![self.image(v), self.cam(v)];
        files.extend(self.probs(v));
        if cfg.write_uncertainty {
            files.extend(sources.iter().map(|&s| self.uncertainty(v, s)));
        }
        if cfg.previews {
            files.push(self.depth_preview(v));
            files.push(self.conf_preview(v));
        }
        if cfg.colmap {
            files.push(self.colmap(v));
        }
        files.push(self.depth(v));
        files
    }
}

/// A view that could not be processed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailedView {
    /// Reference view id.
    pub view: usize,
    /// Why, naming the file where one is at fault.
    pub reason: String,
}

/// A view computed in this run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DoneView {
    /// Reference view id.
    pub view: usize,
    /// Source view ids used.
    pub sources: Vec<usize>,
    /// Wall time: loading, network, writing.
    pub seconds: f64,
}

/// What a run did (written as `summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Reference views selected for this run (after `views` and `shard`).
    pub views_total: usize,
    /// Views computed in this run.
    pub views_done: usize,
    /// Views whose outputs already existed.
    pub views_skipped_existing: usize,
    /// Views that failed, with the reason.
    pub views_failed: Vec<FailedView>,
    /// Mean wall time of the views computed in this run (null when none).
    pub seconds_per_view: Option<f64>,
    /// Peak resident memory of the process.
    pub peak_rss_bytes: u64,
    /// How the reference images were resized and cropped or padded (one line per distinct plan).
    pub geometry: Vec<String>,
    /// The weights.
    pub checkpoint: PathBuf,
    /// Where the model config came from.
    pub model_config: String,
    /// The stages run (depth numbers and interval scales).
    pub stages: Vec<StageSpec>,
    /// `cpu` or `cuda`.
    pub device: String,
    /// libtorch threads.
    pub threads: usize,
    /// The network's precision.
    #[serde(default)]
    pub precision: Precision,
    /// The shard, if any.
    pub shard: Option<Shard>,
    /// Per computed view.
    pub views: Vec<DoneView>,
    /// Fewer sources than asked, dropped unreadable sources, non-finite outputs.
    pub warnings: Vec<String>,
}

/// What [`run`] reports while it works.
#[derive(Debug)]
pub enum Event<'a> {
    /// Before the first view: how many will be computed.
    Started {
        /// Views to compute.
        to_compute: usize,
        /// Views already complete.
        skipped_existing: usize,
    },
    /// A view was written.
    ViewDone(&'a DoneView),
    /// A view failed (the run goes on).
    ViewFailed(&'a FailedView),
    /// Something the user should know.
    Warning(&'a str),
}

/// The summary file name of a run.
pub fn summary_name(shard: Option<Shard>) -> String {
    match shard {
        None => "summary.json".into(),
        Some(s) => format!("summary.shard-{}-of-{}.json", s.index, s.count),
    }
}

/// Runs inference as `cfg` says and writes the summary. Per-view problems (unreadable image,
/// missing cam, bad depth range, no sources) are reported in the summary and the other views
/// still run; errors that concern the whole run (config, checkpoint, pair file, output folder)
/// are returned.
pub fn run(cfg: &InferConfig, progress: &mut dyn FnMut(Event)) -> Result<Summary> {
    cfg.validate()?;
    let device = cfg.device.device()?;
    crate::runtime::set_threads(cfg.threads);
    std::fs::create_dir_all(&cfg.out).map_err(|e| Error::io(&cfg.out, e))?;
    let out = std::path::absolute(&cfg.out).map_err(|e| Error::io(&cfg.out, e))?;

    // The network: config beside the checkpoint, strict weights.
    let (model_cfg, model_source) = model_config_for(&cfg.checkpoint)?;
    let stages = test_stages(&model_cfg, cfg.depth_nums.as_deref())?;
    let mut vs = tch::nn::VarStore::new(device);
    let mut net = VisMvsNet::new(&vs.root(), &model_cfg);
    net.set_precision(cfg.precision);
    net.check_stages(&stages)?;
    crate::checkpoint::load_weights(&mut vs, &cfg.checkpoint).map_err(|e| match e {
        // Weights of another cascade are the usual cause: say which config was assumed.
        Error::Checkpoint { path, msg }
            if !model_source.ends_with(".yaml") && msg.starts_with("does not match") =>
        {
            Error::Checkpoint {
                path,
                msg: format!("{msg}; the model config is the {model_source}"),
            }
        }
        e => e,
    })?;
    let names = OutputNames::new(&out, stages.len());
    let depth_scale = stages.last().expect("validated").feature_scale;

    let mut warnings: Vec<String> = Vec::new();
    fn warn(w: String, progress: &mut dyn FnMut(Event), warnings: &mut Vec<String>) {
        progress(Event::Warning(&w));
        warnings.push(w);
    }
    if !model_source.ends_with(".yaml") {
        let w = format!("model config: {model_source}");
        warn(w, progress, &mut warnings);
    }
    if cfg.precision == Precision::Bf16
        && device == Device::Cpu
        && !crate::runtime::cpu_has_native_bf16()
    {
        let w = "precision bf16: this CPU has no AVX-512 BF16, libtorch's bfloat16 convolutions \
                 run many times slower than fp32 here (docs/performance.md)"
            .to_string();
        warn(w, progress, &mut warnings);
    }

    // The scene as listed, then the selected reference views.
    let probe = MvsDataset::new(cfg.dataset_config(Resize::Keep, None))?;
    let pair_path = probe.scenes()[0].pair_path.clone();
    let pairs = probe.scenes()[0].pairs.clone();
    let index_of: HashMap<usize, usize> = probe
        .items()
        .iter()
        .enumerate()
        .map(|(i, it)| (it.ref_id, i))
        .collect();
    let mut failed: Vec<FailedView> = Vec::new();
    let listed: Vec<usize> = match &cfg.views {
        Some(v) => {
            let mut seen = BTreeSet::new();
            v.iter().copied().filter(|id| seen.insert(*id)).collect()
        }
        None => probe.items().iter().map(|it| it.ref_id).collect(),
    };
    let mut selected: Vec<usize> = Vec::new();
    for (pos, &id) in listed.iter().enumerate() {
        if let Some(s) = cfg.shard {
            if pos % s.count != s.index {
                continue;
            }
        }
        if index_of.contains_key(&id) {
            selected.push(id);
        } else {
            failed.push(FailedView {
                view: id,
                reason: format!("view {id} has no record in {}", pair_path.display()),
            });
        }
    }
    let unlisted = failed.len();
    for f in &failed {
        progress(Event::ViewFailed(f));
    }

    // Sources that cannot be read are dropped from every source list (so the next ones in the
    // pair list take their place) instead of failing every view that uses them.
    let wanted: BTreeSet<usize> = selected
        .iter()
        .flat_map(|id| {
            let e = &pairs.entries[index_of[id]];
            std::iter::once(e.ref_id).chain(e.sources.iter().map(|s| s.0))
        })
        .collect();
    let unreadable = unreadable_views(&probe, &wanted);
    let dataset_pairs = if unreadable.is_empty() {
        None
    } else {
        for (id, why) in &unreadable {
            warn(
                format!("view {id} is not used as a source: {why}"),
                progress,
                &mut warnings,
            );
        }
        let filtered = PairList {
            entries: pairs
                .entries
                .iter()
                .map(|e| PairEntry {
                    ref_id: e.ref_id,
                    sources: e
                        .sources
                        .iter()
                        .copied()
                        .filter(|s| !unreadable.contains_key(&s.0))
                        .collect(),
                })
                .collect(),
        };
        let p = out.join(".pair.readable.txt");
        crate::io::pair::write_pair(&p, &filtered)?;
        Some(p)
    };
    let mut datasets = Datasets::new(cfg, dataset_pairs)?;

    // Complete views are skipped.
    let mut todo: Vec<(usize, usize)> = Vec::new();
    let mut skipped = 0;
    for &id in &selected {
        let index = index_of[&id];
        let complete = match datasets.base.sources(index, None) {
            Ok((srcs, _)) => names.required(cfg, id, &srcs).iter().all(|p| p.is_file()),
            Err(_) => false,
        };
        if complete {
            skipped += 1;
        } else {
            todo.push((id, index));
        }
    }
    progress(Event::Started {
        to_compute: todo.len(),
        skipped_existing: skipped,
    });

    let mut done: Vec<DoneView> = Vec::new();
    let mut geometry: Vec<String> = Vec::new();
    for (id, index) in todo {
        let t0 = Instant::now();
        let attempt = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
            let sample = datasets.get(index)?;
            infer_view(&net, &stages, &sample, device, depth_scale, &names, cfg)
        }));
        let result = match attempt {
            Ok(r) => r,
            Err(payload) => Err(Error::Msg(format!(
                "internal error: {}",
                panic_message(&*payload)
            ))),
        };
        match result {
            Ok(view) => {
                if !geometry.contains(&view.geometry) {
                    geometry.push(view.geometry.clone());
                }
                for w in view.warnings {
                    warn(format!("view {id}: {w}"), progress, &mut warnings);
                }
                let d = DoneView {
                    view: id,
                    sources: view.sources,
                    seconds: t0.elapsed().as_secs_f64(),
                };
                progress(Event::ViewDone(&d));
                done.push(d);
            }
            Err(e) => {
                let f = FailedView {
                    view: id,
                    reason: e.to_string(),
                };
                progress(Event::ViewFailed(&f));
                failed.push(f);
            }
        }
    }

    let seconds_per_view =
        (!done.is_empty()).then(|| done.iter().map(|d| d.seconds).sum::<f64>() / done.len() as f64);
    let summary = Summary {
        views_total: selected.len() + unlisted,
        views_done: done.len(),
        views_skipped_existing: skipped,
        views_failed: failed,
        seconds_per_view,
        peak_rss_bytes: crate::runtime::peak_rss_bytes(),
        geometry,
        checkpoint: cfg.checkpoint.clone(),
        model_config: model_source,
        stages: stages.clone(),
        device: match device {
            Device::Cpu => "cpu".into(),
            d => format!("{d:?}").to_lowercase(),
        },
        threads: tch::get_num_threads() as usize,
        precision: cfg.precision,
        shard: cfg.shard,
        views: done,
        warnings,
    };
    let resolved = Resolved {
        inference: cfg.clone(),
        model: model_cfg,
        stages,
    };
    let cfg_name = match cfg.shard {
        None => "infer.yaml".to_string(),
        Some(s) => format!("infer.shard-{}-of-{}.yaml", s.index, s.count),
    };
    crate::config::save(&out.join(cfg_name), &resolved)?;
    let json =
        serde_json::to_string_pretty(&summary).map_err(|e| Error::Msg(format!("summary: {e}")))?;
    crate::io::atomic_write(&out.join(summary_name(cfg.shard)), |w| {
        std::io::Write::write_all(w, json.as_bytes())
    })?;
    Ok(summary)
}

/// The settings a run used, saved beside its outputs.
#[derive(Serialize)]
struct Resolved {
    inference: InferConfig,
    model: ModelConfig,
    stages: Vec<StageSpec>,
}

/// Views among `ids` whose image does not decode or whose camera does not parse or is unusable.
fn unreadable_views(ds: &MvsDataset, ids: &BTreeSet<usize>) -> HashMap<usize, String> {
    let item = ds.items()[0];
    let ids: Vec<usize> = ids.iter().copied().collect();
    ids.par_iter()
        .filter_map(|&id| {
            let check = || -> Result<()> {
                let f = ds.view_files(item.scene, item.light, id)?;
                let (cam, _) = crate::io::cam::read_cam(&f.cam)?;
                let finite = cam.extrinsic.iter().flatten().all(|x| x.is_finite())
                    && cam.intrinsic.iter().flatten().all(|x| x.is_finite());
                if !finite || !cam.intrinsic_is_invertible() {
                    return Err(Error::invalid(
                        &f.cam,
                        "camera is not finite or not invertible",
                    ));
                }
                crate::io::image::read_rgb(&f.image)?;
                Ok(())
            };
            check().err().map(|e| (id, e.to_string()))
        })
        .collect()
}

/// One dataset per resize: `Cover` depends on each reference image's size.
struct Datasets<'a> {
    cfg: &'a InferConfig,
    pairs: Option<PathBuf>,
    /// The dataset of `Fit` (all views), or of `Keep` (for listing files and sources).
    base: MvsDataset,
    by_size: HashMap<(usize, usize), MvsDataset>,
}

impl<'a> Datasets<'a> {
    fn new(cfg: &'a InferConfig, pairs: Option<PathBuf>) -> Result<Self> {
        let (resize, crop) = match cfg.size_plan() {
            SizePlan::Fit { max_dim, pad } => (
                Resize::FitMultiple {
                    max_dim,
                    multiple: SIZE_MULTIPLE,
                    pad,
                },
                None,
            ),
            SizePlan::Cover(_) => (Resize::Keep, None),
        };
        let base = Self::make(cfg, &pairs, resize, crop)?;
        Ok(Datasets {
            cfg,
            pairs,
            base,
            by_size: HashMap::new(),
        })
    }

    fn make(
        cfg: &InferConfig,
        pairs: &Option<PathBuf>,
        resize: Resize,
        crop: Option<Size>,
    ) -> Result<MvsDataset> {
        let mut d = cfg.dataset_config(resize, crop);
        if let (Some(p), Some(paths)) = (pairs, d.paths.as_mut()) {
            paths.pair = p.display().to_string();
        }
        MvsDataset::new(d)
    }

    fn get(&mut self, index: usize) -> Result<Sample> {
        let SizePlan::Cover(target) = self.cfg.size_plan() else {
            return self.base.get(index);
        };
        let image = self.base.files(index)?.image;
        let (w, h) = crate::io::image::dimensions(&image)?;
        let (w, h) = (w as usize, h as usize);
        let ds = match self.by_size.entry((w, h)) {
            std::collections::hash_map::Entry::Occupied(e) => e.into_mut(),
            std::collections::hash_map::Entry::Vacant(e) => {
                let resized = cover(Size::new(w, h), target);
                let resize = Resize::Fixed {
                    width: resized.width,
                    height: resized.height,
                };
                e.insert(Self::make(self.cfg, &self.pairs, resize, Some(target))?)
            }
        };
        ds.get(index)
    }
}

/// The smallest aspect-preserving size of `from` that covers `to`.
pub fn cover(from: Size, to: Size) -> Size {
    let s = (to.width as f64 / from.width as f64).max(to.height as f64 / from.height as f64);
    Size::new(
        ((from.width as f64 * s).round() as usize).max(to.width),
        ((from.height as f64 * s).round() as usize).max(to.height),
    )
}

/// What one view produced besides its files.
struct ViewResult {
    sources: Vec<usize>,
    geometry: String,
    warnings: Vec<String>,
}

/// `[.., h, w]` float tensor (any device) to a [`Map`].
fn to_map(t: &Tensor) -> Result<Map> {
    let s = t.size();
    let (h, w) = (s[s.len() - 2] as usize, s[s.len() - 1] as usize);
    let data = Vec::<f32>::try_from(
        t.f_to_device(Device::Cpu)?
            .f_to_kind(Kind::Float)?
            .f_contiguous()?
            .f_view([-1])?,
    )?;
    Ok(Map {
        width: w,
        height: h,
        data,
    })
}

/// A line saying how the reference image was brought to the network size.
fn describe(g: &crate::data::Geometry) -> String {
    let w = &g.window;
    let how = if g.padded {
        "padded with zeros"
    } else if (w.width, w.height) == (g.resized.width, g.resized.height) {
        "no crop"
    } else {
        "centre-cropped"
    };
    format!(
        "{}x{} resized to {}x{}, window {}x{} at ({}, {}): {how}",
        g.original.width,
        g.original.height,
        g.resized.width,
        g.resized.height,
        w.width,
        w.height,
        w.x0,
        w.y0
    )
}

/// Runs the network on one sample and writes its files (the depth map last).
fn infer_view(
    net: &VisMvsNet,
    stages: &[StageSpec],
    sample: &Sample,
    device: Device,
    depth_scale: i64,
    names: &OutputNames,
    cfg: &InferConfig,
) -> Result<ViewResult> {
    let meta = &sample.meta;
    let id = meta.ref_id;
    let mut warnings = Vec::new();
    if meta.fewer_sources {
        warnings.push(format!(
            "{} source view(s) instead of {}",
            meta.source_ids.len(),
            cfg.num_src()
        ));
    }
    let size = meta.geometry.size();
    if size.width % SIZE_MULTIPLE != 0 || size.height % SIZE_MULTIPLE != 0 {
        return Err(Error::invalid(
            &meta.image_path,
            format!(
                "network input {}x{} is not a multiple of {SIZE_MULTIPLE}",
                size.width, size.height
            ),
        ));
    }
    let output = tch::no_grad(|| {
        let images = sample.images.unsqueeze(0).to_device(device); // [1, V+1, 3, H, W]
        let cams = sample.cams.unsqueeze(0).to_device(device); // [1, V+1, 2, 4, 4]
        net.forward_t(&images, &cams, stages, false)
    });
    let depth = to_map(&output.depth)?;
    let probs: Vec<Map> = output.probs.iter().map(to_map).collect::<Result<_>>()?;
    let uncertainties: Vec<Map> = match output.stages.last() {
        Some(last) if cfg.write_uncertainty => last
            .pairs
            .iter()
            .map(|p| to_map(&p.log_uncertainty))
            .collect::<Result<_>>()?,
        _ => Vec::new(),
    };
    drop(output);
    let bad = crate::io::count_non_finite(&depth.data);
    if bad > 0 {
        warnings.push(format!("{bad} non-finite depth value(s)"));
    }
    let depth_size = Size::new(depth.width, depth.height);

    // The reference image at depth resolution, its camera scaled alike.
    let ref_small = crate::data::transform::resize_bilinear(&sample.ref_image(), depth_size);
    crate::io::write_rgb(&names.image(id), &crate::io::network_to_rgb(&ref_small)?)?;
    let (cam, range) = &meta.cameras[0];
    let s = 1.0 / depth_scale as f64;
    crate::io::write_cam(&names.cam(id), &cam.scaled(s, s), range)?;
    for (k, p) in probs.iter().enumerate() {
        crate::io::write_pfm_map(&names.prob(id, k + 1), p)?;
    }
    for (u, &src) in uncertainties.iter().zip(&meta.source_ids) {
        crate::io::write_pfm_map(&names.uncertainty(id, src), u)?;
    }
    if cfg.previews {
        let lo = range.start;
        let hi = range
            .max
            .unwrap_or(range.start + range.interval * (range.num_or(256) - 1.0));
        let img = colorize(&depth, lo, hi, ColorMap::Viridis, |v| v > 0.0, [0, 0, 0]);
        crate::io::write_rgb(&names.depth_preview(id), &img)?;
        let conf = probs.last().expect("at least one stage");
        let img = colorize(conf, 0.0, 1.0, ColorMap::Magma, |_| true, [0, 0, 0]);
        crate::io::write_rgb(&names.conf_preview(id), &img)?;
    }
    if cfg.colmap {
        crate::io::write_colmap_array(&names.colmap(id), &ColmapArray::from_map(&depth))?;
    }
    crate::io::write_pfm_map(&names.depth(id), &depth)?;
    Ok(ViewResult {
        sources: meta.source_ids.clone(),
        geometry: describe(&meta.geometry),
        warnings,
    })
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic".into()
    }
}

/// Command-line overrides of [`InferConfig`] (flag > config file > preset), for `vismvs-infer`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct InferArgs {
    /// YAML file with an `inference:` section (flags override its fields).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The scene folder (general, blended, tnt) or the DTU root (with --scan).
    #[arg(long)]
    pub data: Option<PathBuf>,
    /// general, blended, dtu or tnt.
    #[arg(long, value_parser = parse_layout)]
    pub layout: Option<Layout>,
    /// DTU scan number.
    #[arg(long)]
    pub scan: Option<u32>,
    /// Weights (.safetensors); the model config is read from the same name with .yaml.
    #[arg(long)]
    pub checkpoint: Option<PathBuf>,
    /// Output folder.
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// Source views per reference view.
    #[arg(long)]
    pub num_src: Option<usize>,
    /// Network input width (with --height): resize to cover, centre-crop; a multiple of 16.
    #[arg(long, requires = "height")]
    pub width: Option<usize>,
    /// Network input height (with --width).
    #[arg(long, requires = "width")]
    pub height: Option<usize>,
    /// Longest side; each side then cropped (or with --pad padded) to a multiple of 16.
    #[arg(long, conflicts_with_all = ["width", "height"])]
    pub max_dim: Option<usize>,
    /// Pad instead of crop with --max-dim.
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub pad: Option<bool>,
    /// Depth hypotheses per stage, e.g. 64,32,16.
    #[arg(long, value_delimiter = ',')]
    pub depth_nums: Option<Vec<i64>>,
    /// Multiplies the cam files' depth interval.
    #[arg(long)]
    pub interval_scale: Option<f64>,
    /// Hypotheses of cam files that give no number.
    #[arg(long)]
    pub max_d: Option<usize>,
    /// Reference view ids, e.g. 0,5,9 (default: all).
    #[arg(long, value_delimiter = ',')]
    pub views: Option<Vec<usize>>,
    /// I/N: every N-th view of the list from the I-th (0-based).
    #[arg(long)]
    pub shard: Option<Shard>,
    /// cpu or cuda.
    #[arg(long)]
    pub device: Option<DeviceKind>,
    /// libtorch threads on the CPU (0 = all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// fp32 or bf16 (bfloat16 convolutions; fast only on GPUs and CPUs with AVX-512 BF16 or AMX).
    #[arg(long)]
    pub precision: Option<Precision>,
    /// Write the pair uncertainty maps (default true).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub write_uncertainty: Option<bool>,
    /// Write the quick-look PNGs (default true).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub previews: Option<bool>,
    /// Write COLMAP .geometric.bin depth maps (default false).
    #[arg(long, num_args = 0..=1, default_missing_value = "true")]
    pub colmap: Option<bool>,
}

impl InferArgs {
    /// The config file's section (or the defaults) with the given flags applied.
    pub fn resolve(self) -> Result<InferConfig> {
        let mut c = match &self.config {
            Some(p) => InferConfig::load(p)?,
            None => InferConfig::default(),
        };
        macro_rules! set {
            ($($f:ident),*) => { $( if let Some(v) = self.$f { c.$f = v; } )* };
        }
        set!(
            data,
            layout,
            checkpoint,
            out,
            pad,
            device,
            threads,
            precision,
            write_uncertainty,
            previews,
            colmap
        );
        macro_rules! set_opt {
            ($($f:ident),*) => { $( if self.$f.is_some() { c.$f = self.$f; } )* };
        }
        set_opt!(
            scan,
            num_src,
            max_dim,
            depth_nums,
            interval_scale,
            max_d,
            views,
            shard
        );
        if let (Some(width), Some(height)) = (self.width, self.height) {
            c.size = Some(Size::new(width, height));
            c.max_dim = None;
        }
        if self.max_dim.is_some() {
            c.size = None;
        }
        Ok(c)
    }
}
