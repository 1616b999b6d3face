//! The flags of `vismvs-infer`: overrides of the `inference:` section of a config file.
use std::path::PathBuf;
use std::str::FromStr;

use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
use vismvsnet::cli::Legacy;
use vismvsnet::data::{Layout, Size};
use vismvsnet::inference::{InferConfig, Shard};
use vismvsnet::model::Precision;
use vismvsnet::runtime::DeviceKind;

/// One of the `(name, help)` values, read with the library's `FromStr` (clap lists them in
/// `--help`).
pub fn one_of<T>(values: &[(&'static str, &'static str)]) -> impl TypedValueParser<Value = T>
where
    T: FromStr + Clone + Send + Sync + 'static,
    T::Err: std::fmt::Display,
{
    let values = values
        .iter()
        .map(|&(name, help)| PossibleValue::new(name).help(help));
    PossibleValuesParser::new(values).map(|s| match s.parse() {
        Ok(v) => v,
        Err(e) => panic!("{s:?} is listed but does not parse: {e}"),
    })
}

const PRECISIONS: [(&str, &str); 2] = [
    ("fp32", "float32 everywhere (the official code)"),
    (
        "bf16",
        "bfloat16 convolutions, float32 geometry and read-outs",
    ),
];

/// The old spellings `vismvs-infer` still reads (docs/cli.md).
#[allow(dead_code)] // Compiled into the tests too, which do not use it.
pub const LEGACY: [vismvsnet::cli::Legacy; 4] = [
    Legacy::switch("--pad"),
    Legacy::switch("--write-uncertainty"),
    Legacy::switch("--previews"),
    Legacy::switch("--colmap"),
];

/// Command-line overrides of [`InferConfig`] (flag > config file > preset), for `vismvs-infer`.
#[derive(Debug, Clone, Default, clap::Args)]
pub struct InferArgs {
    /// YAML file with an `inference:` section (flags override its fields).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// The scene folder (general, blended, tnt) or the DTU root (with --scan).
    #[arg(long, required_unless_present = "config")]
    pub data: Option<PathBuf>,
    /// general, blended, dtu or tnt [default: general].
    #[arg(long)]
    pub layout: Option<Layout>,
    /// DTU scan number.
    #[arg(long)]
    pub scan: Option<u32>,
    /// Weights (.safetensors); the model config is read from the same name with .yaml.
    #[arg(long, required_unless_present = "config")]
    pub checkpoint: Option<PathBuf>,
    /// Output folder.
    #[arg(long, required_unless_present = "config")]
    pub out: Option<PathBuf>,
    /// Source views per reference view [default: the layout's: general 4, blended 4, tnt 7, dtu 5].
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
    /// Pad instead of crop with --max-dim [default: crop].
    #[arg(long, overrides_with = "no_pad")]
    pub pad: bool,
    /// Crop with --max-dim (the default).
    #[arg(long, hide = true, overrides_with = "pad")]
    pub no_pad: bool,
    /// Depth hypotheses per stage, e.g. 64,32,16 [default: 64,32,16 for the three-stage network,
    /// else the checkpoint's].
    #[arg(long, value_delimiter = ',')]
    pub depth_nums: Option<Vec<i64>>,
    /// Multiplies the cam files' depth interval [default: dtu 0.75, else 1].
    #[arg(long)]
    pub interval_scale: Option<f64>,
    /// Hypotheses of cam files that give no number [default: 256].
    #[arg(long)]
    pub max_d: Option<usize>,
    /// Reference view ids, e.g. 0,5,9 (default: all).
    #[arg(long, value_delimiter = ',')]
    pub views: Option<Vec<usize>>,
    /// I/N: every N-th view of the list from the I-th (0-based).
    #[arg(long)]
    pub shard: Option<Shard>,
    /// cpu, cuda (the first GPU), cuda:N (GPU N) or auto (the first GPU when there is one) [default: cpu].
    #[arg(long, value_parser = DeviceKind::from_str)]
    pub device: Option<DeviceKind>,
    /// libtorch threads on the CPU (0 = all cores) [default: 0].
    #[arg(long)]
    pub threads: Option<usize>,
    /// fp32 or bf16 (bfloat16 convolutions; fast only on GPUs and CPUs with AVX-512 BF16 or AMX)
    /// [default: fp32].
    #[arg(long, value_parser = one_of::<Precision>(&PRECISIONS))]
    pub precision: Option<Precision>,
    /// Write the pair uncertainty maps [default: on; off with --no-write-uncertainty].
    #[arg(long, overrides_with = "no_write_uncertainty")]
    pub write_uncertainty: bool,
    /// Do not write the pair uncertainty maps.
    #[arg(long, overrides_with = "write_uncertainty")]
    pub no_write_uncertainty: bool,
    /// Write the quick-look PNGs [default: on; off with --no-previews].
    #[arg(long, overrides_with = "no_previews")]
    pub previews: bool,
    /// Do not write the quick-look PNGs.
    #[arg(long, overrides_with = "previews")]
    pub no_previews: bool,
    /// Write COLMAP .geometric.bin depth maps [default: off].
    #[arg(long, overrides_with = "no_colmap")]
    pub colmap: bool,
    /// Do not write COLMAP depth maps (the default).
    #[arg(long, hide = true, overrides_with = "colmap")]
    pub no_colmap: bool,
    /// Remove the folder's earlier inference outputs and recompute every view (needed when
    /// they were made with other settings: another checkpoint, size, source count, ...).
    #[arg(long)]
    pub overwrite: bool,
}

impl InferArgs {
    /// The config file's section (or the defaults) with the given flags applied.
    pub fn resolve(self) -> vismvsnet::Result<InferConfig> {
        let mut c = match &self.config {
            Some(p) => InferConfig::load(p)?,
            None => InferConfig::default(),
        };
        vismvsnet::override_fields!(c, self;
            data, layout, checkpoint, out, device, threads, precision
        );
        // A plain flag and its --no- form: the one given last wins (clap's overrides_with).
        let switch = |on: bool, off: bool, v: &mut bool| {
            if on || off {
                *v = on;
            }
        };
        switch(self.pad, self.no_pad, &mut c.pad);
        switch(
            self.write_uncertainty,
            self.no_write_uncertainty,
            &mut c.write_uncertainty,
        );
        switch(self.previews, self.no_previews, &mut c.previews);
        switch(self.colmap, self.no_colmap, &mut c.colmap);
        vismvsnet::override_options!(c, self;
            scan, num_src, max_dim, depth_nums, interval_scale, max_d, views, shard
        );
        if let (Some(width), Some(height)) = (self.width, self.height) {
            c.size = Some(Size::new(width, height));
            c.max_dim = None;
        }
        if self.max_dim.is_some() {
            c.size = None;
        }
        c.overwrite = self.overwrite;
        Ok(c)
    }
}
