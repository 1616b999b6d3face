//! The flags of `vismvs-infer`: overrides of the `inference:` section of a config file.
use std::path::PathBuf;
use std::str::FromStr;

use clap::builder::{PossibleValue, PossibleValuesParser, TypedValueParser};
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
    #[arg(long)]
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
    /// cpu, cuda (the first GPU), cuda:N (GPU N) or auto (the first GPU when there is one).
    #[arg(long, value_parser = DeviceKind::from_str)]
    pub device: Option<DeviceKind>,
    /// libtorch threads on the CPU (0 = all cores).
    #[arg(long)]
    pub threads: Option<usize>,
    /// fp32 or bf16 (bfloat16 convolutions; fast only on GPUs and CPUs with AVX-512 BF16 or AMX).
    #[arg(long, value_parser = one_of::<Precision>(&PRECISIONS))]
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
    pub fn resolve(self) -> vismvsnet::Result<InferConfig> {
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
