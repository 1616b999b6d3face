//! Traces the eval-mode network of a checkpoint, as `vismvs-infer` builds it, and saves
//! TorchScript with one output tensor `[1, 1 + n_stages, H/2, W/2]` = depth, prob1, prob2, prob3
//! (see `vismvsnet::export`).
use std::path::PathBuf;
use std::str::FromStr;

use anyhow::Result;
use clap::Parser;
use vismvsnet::export::{export_checkpoint, ExportShape};
use vismvsnet::runtime::DeviceKind;

/// Export a checkpoint to TorchScript for fixed input sizes (the network vismvs-infer runs, on
/// libtorch's operations only: the file runs on the CPU and on CUDA).
#[derive(Parser)]
#[command(version)]
struct Args {
    /// Weights (.safetensors); the model config is read from the same name with .yaml, as
    /// vismvs-infer reads it.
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
    /// Hypotheses per stage, e.g. `64,32,16` [default: the test cascade 64,32,16 for three
    /// stages, the model's own otherwise, as vismvs-infer].
    #[arg(long, value_delimiter = ',')]
    depth_nums: Option<Vec<i64>>,
    /// The device to trace on: cpu, cuda, cuda:N or auto. The file runs on any device.
    #[arg(long, default_value = "cpu", value_parser = DeviceKind::from_str)]
    device: DeviceKind,
}

fn main() {
    for w in vismvsnet::runtime::keep_freed_memory() {
        eprintln!("warning: {w}");
    }
    vismvsnet::cli::finish(run(Args::parse()).map(|()| true))
}

fn run(args: Args) -> Result<()> {
    let shape = ExportShape {
        num_src: args.num_src,
        height: args.height,
        width: args.width,
    };
    let network = export_checkpoint(
        &args.checkpoint,
        args.depth_nums.as_deref(),
        args.device.device()?,
        &shape,
        &args.out,
    )?;
    let depths: Vec<String> = network
        .stages
        .iter()
        .map(|s| s.depth_num.to_string())
        .collect();
    println!(
        "wrote {} ({:?} fusion, {} hypotheses, model config: {}; images [1, {}, 3, {}, {}], \
         cams [1, {}, 2, 4, 4] -> [1, {}, h, w])",
        args.out.display(),
        network.model_cfg.fusion,
        depths.join("/"),
        network.model_source,
        args.num_src + 1,
        args.height,
        args.width,
        args.num_src + 1,
        network.stages.len() + 1
    );
    Ok(())
}
