//! Times the network (eval forward under no_grad, or a training step: forward + loss + backward)
//! on inputs and weights written by scripts/bench_model.sh, and prints one JSON line like
//! tests/parity/bench_ref.py: median_s, runs_s, peak_rss_gib and the settings.
//!
//!     cargo run --release --example bench_model -- --inputs I.safetensors --weights W.safetensors \
//!         --depth-nums 64,32,16 [--train] [--fusion variance] [--precision bf16] [--threads 2] \
//!         [--repeats 3] [--device cuda]
//!
//! On CUDA the weights and inputs are moved to the GPU before the warm-up, each timed run ends
//! with a device synchronisation (`peak_rss_gib` is then the host's memory only).
use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use clap::Parser;
use tch::{nn, Device, Tensor};
use vismvsnet::checkpoint::load_weights;
use vismvsnet::model::loss::{loss, LossConfig};
use vismvsnet::model::{ModelConfig, Precision, StageSpec, VisMvsNet, VolumeFusion};

#[derive(Parser)]
struct Args {
    /// safetensors with `images` [1, V+1, 3, H, W], `cams` [1, V+1, 2, 4, 4], `gt` [1, 1, H, W].
    #[arg(long)]
    inputs: PathBuf,
    /// Weights (official keys without `module.`).
    #[arg(long)]
    weights: PathBuf,
    /// Depth numbers of the three stages.
    #[arg(long, value_delimiter = ',', default_value = "64,32,16")]
    depth_nums: Vec<i64>,
    /// Time forward + loss + backward in training mode.
    #[arg(long)]
    train: bool,
    /// Fusion mode, as in the model config: visibility, average, max_pool or variance.
    #[arg(long, default_value = "visibility", value_parser = parse_fusion)]
    fusion: VolumeFusion,
    /// Eval precision: fp32 or bf16.
    #[arg(long, default_value = "fp32")]
    precision: Precision,
    #[arg(long, default_value_t = 2)]
    threads: usize,
    #[arg(long, default_value_t = 3)]
    repeats: usize,
    /// CPU tensors of at least this many MiB come from the large-block pool, as in vismvs-infer
    /// (0 = libtorch's allocator, as in vismvs-train).
    #[arg(long, default_value_t = vismvsnet::runtime::DEFAULT_BLOCK_POOL_MIB)]
    block_pool_mib: f64,
    /// After the timed runs, write one more eval forward's output `[1, 1 + stages, H/2, W/2]`
    /// (depth, then the stage prob maps: the TorchScript export's layout) to this safetensors
    /// file as `output`.
    #[arg(long, conflicts_with = "train")]
    write_output: Option<PathBuf>,
    /// Where the network runs, as vismvs-infer's `--device`: cpu, cuda, cuda:N or auto.
    #[arg(long, default_value = "cpu", value_parser = <vismvsnet::runtime::DeviceKind as std::str::FromStr>::from_str)]
    device: vismvsnet::runtime::DeviceKind,
}

fn parse_fusion(s: &str) -> Result<VolumeFusion, String> {
    serde_json::from_value(serde_json::Value::String(s.into())).map_err(|e| e.to_string())
}

fn main() -> Result<()> {
    for w in vismvsnet::runtime::keep_freed_memory() {
        eprintln!("warning: {w}");
    }
    let args = Args::parse();
    vismvsnet::runtime::set_threads(args.threads);
    vismvsnet::runtime::use_block_pool(args.block_pool_mib).map_err(anyhow::Error::msg)?;
    let device = args.device.device()?;
    let load = || -> Result<std::collections::HashMap<String, Tensor>> {
        Ok(Tensor::read_safetensors(&args.inputs)
            .with_context(|| args.inputs.display().to_string())?
            .into_iter()
            .map(|(k, t)| (k, t.to_device(device)))
            .collect())
    };
    // Kernels are queued on CUDA: a run is over when the device has finished them.
    let sync = || {
        if let Device::Cuda(i) = device {
            tch::Cuda::synchronize(i as i64);
        }
    };
    // The images are read again for every run and handed to the network, which frees them after
    // the feature net, as vismvs-infer does: no copy of them is held during the cost volumes.
    let take_images = |t: &mut std::collections::HashMap<String, Tensor>| {
        t.remove("images").context("inputs without `images`")
    };
    let mut tensors = load()?;
    let first = take_images(&mut tensors)?;
    let (cams, gt) = (&tensors["cams"], &tensors["gt"]);
    let size = first.size();
    let stages: Vec<StageSpec> = [(8, 4.0), (4, 2.0), (2, 1.0)]
        .iter()
        .zip(&args.depth_nums)
        .map(|(&(s, i), &d)| StageSpec::new(s, d, i))
        .collect();
    let cfg = ModelConfig {
        stages: stages.clone(),
        fusion: args.fusion,
    };
    let mut vs = nn::VarStore::new(device);
    let mut net = VisMvsNet::new(&vs.root(), &cfg);
    net.set_precision(args.precision);
    load_weights(&mut vs, &args.weights)?;
    let max_d = stages[0].depth_num * stages[0].interval_scale as i64;
    let lcfg = LossConfig {
        max_d,
        ..LossConfig::default()
    };
    let step = |images: Tensor| {
        if args.train {
            for mut v in vs.trainable_variables() {
                v.zero_grad();
            }
            let out = net.forward_owned_t(images, cams, &stages, true);
            let l = loss(&out, gt, cams, &lcfg, cfg.fusion);
            l.total.backward();
        } else {
            drop(tch::no_grad(|| {
                net.forward_owned_t(images, cams, &stages, false)
            }));
            // As vismvs-infer after each view (and inside the timing, as there).
            vismvsnet::runtime::large_blocks::release_kept();
        }
    };
    step(first); // warm-up
    sync();
    let mut runs = Vec::new();
    for _ in 0..args.repeats {
        let images = take_images(&mut load()?)?;
        sync();
        let t = Instant::now();
        step(images);
        sync();
        runs.push(t.elapsed().as_secs_f64());
    }
    if let Some(path) = &args.write_output {
        let images = take_images(&mut load()?)?;
        let out = tch::no_grad(|| net.forward_owned_t(images, cams, &stages, false));
        let output = vismvsnet::export::stack_outputs(&out).to_device(Device::Cpu);
        Tensor::write_safetensors(&[("output", &output)], path)
            .with_context(|| path.display().to_string())?;
    }
    let mut sorted = runs.clone();
    sorted.sort_by(f64::total_cmp);
    let s = size;
    if let Some(line) = vismvsnet::runtime::block_pool_report() {
        eprintln!("{line}");
    }
    println!(
        "{}",
        serde_json::json!({
            // None with --repeats 0 (the warm-up only, e.g. under a heap profiler).
            "median_s": sorted.get(sorted.len() / 2).map(|m| (m * 1000.0).round() / 1000.0),
            "runs_s": runs.iter().map(|r| (r * 1000.0).round() / 1000.0).collect::<Vec<_>>(),
            "peak_rss_gib": (vismvsnet::runtime::peak_rss_bytes() as f64 / (1u64 << 30) as f64 * 1000.0).round() / 1000.0,
            "mode": if args.train { "train" } else { "eval" },
            "height": s[3], "width": s[4], "num_src": s[1] - 1,
            "stages": stages.iter().map(|s| (s.feature_scale, s.depth_num, s.interval_scale)).collect::<Vec<_>>(),
            "threads": args.threads,
            "fusion": args.fusion,
            "precision": args.precision,
            "device": format!("{device:?}").to_lowercase(),
        })
    );
    Ok(())
}
