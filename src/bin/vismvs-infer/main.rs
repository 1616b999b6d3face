//! Depth maps for every reference view of one scene (the official `test.py`, docs/inference.md).
use std::io::IsTerminal;

use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use vismvsnet::inference::{run, summary_name, Event};

mod args;
use args::InferArgs;

/// Infer depth, probability and pair-uncertainty maps in the official output layout.
/// Re-running skips complete views; --shard I/N splits a scene across jobs.
#[derive(Parser)]
#[command(version)]
struct Args {
    #[command(flatten)]
    infer: InferArgs,
    /// CPU tensors of at least this many MiB (the cost volumes of large images) come from a pool
    /// of resident pages: within a view none faults in twice, and the pool holds no more than
    /// their live peak (docs/performance.md). 0 = libtorch's allocator.
    #[arg(long, default_value_t = vismvsnet::runtime::DEFAULT_BLOCK_POOL_MIB)]
    block_pool_mib: f64,
    /// Also print diagnostics: the large-block pool's use at the end.
    #[arg(long)]
    verbose: bool,
}

fn main() {
    for w in vismvsnet::runtime::keep_freed_memory() {
        eprintln!("warning: {w}");
    }
    let args = Args::parse_from(vismvsnet::cli::args(&args::LEGACY));
    if let Err(e) = vismvsnet::runtime::use_block_pool(args.block_pool_mib) {
        eprintln!("error: --block-pool-mib: {e}");
        std::process::exit(2);
    }
    vismvsnet::cli::finish(main_inner(args))
}

/// Ok(false) when some view failed.
fn main_inner(a: Args) -> anyhow::Result<bool> {
    let cfg = a.infer.resolve()?;
    // Not a terminal (a batch job's log file): no bar, one plain line per view instead.
    let plain = !std::io::stderr().is_terminal();
    let bar = if plain {
        ProgressBar::hidden()
    } else {
        ProgressBar::new(0).with_style(
            ProgressStyle::with_template("{bar:30} {pos}/{len} views  {msg}  ETA {eta}")
                .expect("valid template"),
        )
    };
    // Above the bar, or on stderr when there is none (a hidden bar prints nothing).
    let line = |bar: &ProgressBar, text: String| {
        if plain {
            eprintln!("{text}");
        } else {
            bar.println(text);
        }
    };
    let mut seconds = 0.0;
    let mut to_do = 0;
    let summary = run(&cfg, &mut |e| match e {
        Event::Started {
            to_compute,
            skipped_existing,
        } => {
            to_do = to_compute;
            bar.set_length(to_compute as u64);
            if plain {
                eprintln!("{to_compute} view(s) to compute, {skipped_existing} already complete");
            } else if skipped_existing > 0 {
                bar.println(format!(
                    "{skipped_existing} view(s) already complete, skipped"
                ));
            }
        }
        Event::ViewSkipped(id) => {
            if plain {
                eprintln!("view {id:08} skipped: complete");
            }
        }
        Event::ViewDone(d) => {
            seconds += d.seconds;
            bar.inc(1);
            let n = bar.position();
            bar.set_message(format!("{:.2} s/view", seconds / n as f64));
            line(
                &bar,
                format!(
                    "view {:08} done: {:.2} s ({} sources) [{n}/{to_do}]",
                    d.view,
                    d.seconds,
                    d.sources.len()
                ),
            );
        }
        // On stderr whether or not the bar is drawn (a hidden bar prints nothing).
        Event::ViewFailed(f) => {
            bar.inc(u64::from(bar.position() < bar.length().unwrap_or(0)));
            bar.suspend(|| eprintln!("view {:08} FAILED: {}", f.view, f.reason));
        }
        Event::Warning(w) => bar.suspend(|| eprintln!("warning: {w}")),
    })?;
    bar.finish_and_clear();
    let spv = summary
        .seconds_per_view
        .map_or("-".to_string(), |s| format!("{s:.2}"));
    if !summary.views_failed.is_empty() {
        eprintln!(
            "{} view(s) failed: {}",
            summary.views_failed.len(),
            summary
                .views_failed
                .iter()
                .map(|f| format!("{:08}", f.view))
                .collect::<Vec<_>>()
                .join(", ")
        );
    }
    println!(
        "{} of {} views done, {} skipped (complete), {} failed; {spv} s/view; peak RSS {:.2} GiB; {}",
        summary.views_done,
        summary.views_total,
        summary.views_skipped_existing,
        summary.views_failed.len(),
        summary.peak_rss_bytes as f64 / (1u64 << 30) as f64,
        cfg.out.join(summary_name(cfg.shard)).display()
    );
    if a.verbose {
        if let Some(line) = vismvsnet::runtime::block_pool_report() {
            eprintln!("{line}");
        }
    }
    Ok(summary.views_failed.is_empty())
}
