//! Traces the eval-mode network and saves TorchScript with one output tensor
//! `[1, 1 + n_stages, H/2, W/2]` = depth, prob1, prob2, prob3 (see `vismvsnet::export`).
use std::path::PathBuf;

use anyhow::{bail, Context, Result};
use clap::Parser;
use tch::{nn, Device};
use vismvsnet::checkpoint::load_weights;
use vismvsnet::export::{export_torchscript, ExportShape};
use vismvsnet::model::{ModelConfig, VisMvsNet};

/// Export a checkpoint to TorchScript for fixed input sizes.
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Weights (safetensors, as saved by training or converted from an official checkpoint).
    #[arg(long)]
    checkpoint: PathBuf,
    /// Output TorchScript file.
    #[arg(long)]
    out: PathBuf,
    /// Number of source views N (inputs have N+1 views).
    #[arg(long)]
    num_src: i64,
    /// Input height H (multiple of 16).
    #[arg(long)]
    height: i64,
    /// Input width W (multiple of 16).
    #[arg(long)]
    width: i64,
    /// Model config (YAML: a `model:` section or a bare model config). Default: the test cascade
    /// (8, 64, 4), (4, 32, 2), (2, 16, 1) with visibility fusion.
    #[arg(long)]
    config: Option<PathBuf>,
    /// Override the stages' depth numbers, e.g. `64,32,16`.
    #[arg(long, value_delimiter = ',')]
    depth_nums: Option<Vec<i64>>,
}

fn model_config(args: &Args) -> Result<ModelConfig> {
    let mut cfg = match &args.config {
        None => ModelConfig {
            stages: ModelConfig::test_cascade(),
            ..ModelConfig::default()
        },
        Some(path) => {
            let text =
                std::fs::read_to_string(path).with_context(|| format!("{}", path.display()))?;
            let value: serde_yaml_ng::Value = serde_yaml_ng::from_str(&text)
                .with_context(|| format!("config {}", path.display()))?;
            let model = value.get("model").cloned().unwrap_or(value);
            serde_yaml_ng::from_value(model)
                .with_context(|| format!("config {}: model", path.display()))?
        }
    };
    if let Some(nums) = &args.depth_nums {
        if nums.len() != cfg.stages.len() {
            bail!(
                "--depth-nums has {} values for {} stages",
                nums.len(),
                cfg.stages.len()
            );
        }
        for (s, &d) in cfg.stages.iter_mut().zip(nums) {
            s.depth_num = d;
        }
    }
    cfg.validate()?;
    Ok(cfg)
}

fn main() {
    for w in vismvsnet::runtime::keep_freed_memory() {
        eprintln!("warning: {w}");
    }
    if let Err(e) = run(Args::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(args: Args) -> Result<()> {
    let cfg = model_config(&args)?;
    let mut vs = nn::VarStore::new(Device::Cpu);
    let mut net = VisMvsNet::new(&vs.root(), &cfg);
    load_weights(&mut vs, &args.checkpoint)?;
    let shape = ExportShape {
        num_src: args.num_src,
        height: args.height,
        width: args.width,
    };
    export_torchscript(&mut vs, &mut net, &cfg.stages, &shape, &args.out)?;
    println!(
        "wrote {} (images [1, {}, 3, {}, {}], cams [1, {}, 2, 4, 4] -> [1, {}, h, w])",
        args.out.display(),
        args.num_src + 1,
        args.height,
        args.width,
        args.num_src + 1,
        cfg.stages.len() + 1
    );
    Ok(())
}
