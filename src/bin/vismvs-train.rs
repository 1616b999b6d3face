//! Trains Vis-MVSNet: `vismvs-train --config configs/train/blended.yaml [--resume]`.
//! `--evaluate WEIGHTS|init` only validates (the weights, or the seeded initialisation).
use std::io::Write;
use std::path::PathBuf;
use std::str::FromStr;

use anyhow::{Context, Result};
use clap::Parser;
use indicatif::{ProgressBar, ProgressStyle};
use vismvsnet::config::Override;
use vismvsnet::training::{self, Event, TrainConfig};

#[derive(Parser)]
#[command(
    version,
    about = "Train Vis-MVSNet (losses and schedule of the paper), resumably"
)]
struct Args {
    /// The training config (YAML: model, data, val, train).
    #[arg(long)]
    config: PathBuf,
    /// Continue from the latest checkpoint in train.run_dir.
    #[arg(long)]
    resume: bool,
    /// Overrides train.run_dir.
    #[arg(long)]
    run_dir: Option<PathBuf>,
    /// Overrides train.steps.
    #[arg(long)]
    steps: Option<usize>,
    /// Overrides train.batch_size.
    #[arg(long)]
    batch_size: Option<usize>,
    /// Overrides train.seed (initialisation, data order, source draws and augmentation).
    #[arg(long)]
    seed: Option<u64>,
    /// Overrides train.threads.
    #[arg(long)]
    threads: Option<usize>,
    /// Overrides data.root and val.root (the training and validation sets' dataset folder).
    #[arg(long)]
    data_root: Option<PathBuf>,
    /// Overrides any field: KEY is its dotted path in the config (train.lr_factor,
    /// data.num_src, val.crop.width, model.fusion), VALUE is YAML (5, [0.5,1,2], null,
    /// {kind: keep}); `data+val.FIELD` sets it in the training and the validation set alike.
    /// Repeatable, applied in order, before the flags above.
    #[arg(long = "set", value_name = "KEY=VALUE", value_parser = Override::from_str)]
    set: Vec<Override>,
    /// With --resume: continue even though train.steps or the learning-rate settings differ from
    /// the run's (the milestones move with train.steps).
    #[arg(long, requires = "resume")]
    new_schedule: bool,
    /// Overrides train.init: start a new run from these weights (a `.safetensors` of the same
    /// model) instead of the seeded initialisation.
    #[arg(long)]
    init: Option<PathBuf>,
    /// Overrides train.val_samples (0 = the whole validation set).
    #[arg(long)]
    val_samples: Option<usize>,
    /// Only redraw curves.png of train.run_dir from its log.csv.
    #[arg(long)]
    plot: bool,
    /// Only validate these weights (`init` = the untrained network) and print the table.
    #[arg(long)]
    evaluate: Option<String>,
    /// With --evaluate: also write the result as JSON to this file.
    #[arg(long, requires = "evaluate")]
    json: Option<PathBuf>,
    /// With --evaluate WEIGHTS: the network (model: section) from the `.yaml` beside the
    /// weights instead of the config, so one test config scores checkpoints of any variant.
    #[arg(long, requires = "evaluate")]
    model_from_weights: bool,
}

fn main() {
    for w in vismvsnet::runtime::keep_freed_memory() {
        eprintln!("warning: {w}");
    }
    vismvsnet::cli::finish(run(Args::parse()).map(|()| true))
}

fn run(args: Args) -> Result<()> {
    let mut cfg = vismvsnet::config::apply_overrides(TrainConfig::load(&args.config)?, &args.set)?;
    let t = &mut cfg.train;
    t.run_dir = args.run_dir.unwrap_or(t.run_dir.clone());
    t.steps = args.steps.unwrap_or(t.steps);
    t.batch_size = args.batch_size.unwrap_or(t.batch_size);
    t.threads = args.threads.unwrap_or(t.threads);
    t.seed = args.seed.unwrap_or(t.seed);
    t.val_samples = args.val_samples.unwrap_or(t.val_samples);
    if let Some(init) = args.init {
        t.init = Some(init);
    }
    t.new_schedule = args.new_schedule;
    if let Some(root) = args.data_root {
        if let Some(v) = &mut cfg.val {
            v.root = root.clone();
        }
        cfg.data.root = root;
    }
    cfg.validate()
        .context("the config with the command line's overrides")?;
    if args.plot {
        let png = training::plot_log(&cfg.train.run_dir, cfg.model.stages.len())?;
        println!("wrote {}", png.display());
        return Ok(());
    }
    if let Some(w) = args.evaluate {
        let weights = (w != "init").then(|| PathBuf::from(&w));
        if args.model_from_weights {
            let Some(w) = &weights else {
                anyhow::bail!("--model-from-weights needs --evaluate WEIGHTS, not init");
            };
            let yaml = w.with_extension("yaml");
            anyhow::ensure!(
                yaml.is_file(),
                "--model-from-weights: no {}",
                yaml.display()
            );
            cfg.model = vismvsnet::inference::model_config_for(w)?.0;
            // One loss weight per stage for a valid config; evaluation computes no loss.
            let n = cfg.model.stages.len();
            if cfg.train.stage_weights.len() != n {
                cfg.train.stage_weights = vec![1.0; n];
            }
        }
        let v = training::evaluate(&cfg, weights.as_deref(), &mut |e| {
            if let Event::ValidationSampleSkipped { index, reason } = e {
                eprintln!("warning: validation: skipping sample {index}: {reason}");
            }
        })
        .context("evaluating")?;
        print!("{}", v.markdown());
        if let Some(path) = args.json {
            let text = serde_json::to_string_pretty(&v)?;
            vismvsnet::io::atomic_write(&path, |f| f.write_all(text.as_bytes()))
                .with_context(|| format!("writing {}", path.display()))?;
        }
        return Ok(());
    }
    let bar = ProgressBar::new(cfg.train.steps as u64);
    bar.set_style(
        ProgressStyle::with_template("{elapsed_precise} [{bar:30}] {pos}/{len} {msg} (eta {eta})")
            .expect("a valid template")
            .progress_chars("=> "),
    );
    let log_every = cfg.train.log_every;
    let schedule = cfg.schedule();
    let s = training::train(&cfg, args.resume, &mut |e| {
        if let Event::Started { step, .. } = e {
            if step > 0 {
                bar.suspend(|| eprintln!("resuming at step {step}; schedule: {schedule}"));
            }
        }
        show(&bar, log_every, e)
    })
    .context("training")?;
    bar.finish();
    println!(
        "{} steps ({} this session, {} skipped), {} unusable samples skipped, {:.2} s/step, {:.0} s in all; last weights {}",
        s.steps,
        s.steps_this_session,
        s.skipped,
        s.samples_skipped,
        s.step_seconds / s.steps_this_session.max(1) as f64,
        s.elapsed_s,
        s.last_weights.display()
    );
    if let Some(b) = s.best {
        println!(
            "best validation: step {} (last-stage L1 {:.3})",
            b.step, b.l1
        );
    }
    if let Some(v) = s.validation {
        print!("{}", v.markdown());
    }
    Ok(())
}

/// Draws the bar, and prints what it cannot show: on stderr when it is hidden (not a terminal),
/// with a line every `log_every` steps.
fn show(bar: &ProgressBar, log_every: usize, e: Event) {
    // Printed above the bar, or on stderr when there is no bar.
    let say = |line: &str| {
        bar.println(line);
        if bar.is_hidden() {
            eprintln!("{line}");
        }
    };
    match e {
        Event::Started { step, .. } => bar.set_position(step as u64),
        Event::SampleSkipped(s) => bar.suspend(|| {
            eprintln!(
                "warning: skipping {} view {}: {}",
                if s.scene.is_empty() { "." } else { &s.scene },
                s.ref_id,
                s.error
            )
        }),
        Event::StepSkipped {
            step,
            loss,
            views,
            skipped,
        } => {
            bar.println(format!(
                "step {step}: non-finite loss ({loss}) on {views:?}: step skipped ({skipped} so far)"
            ));
            if bar.is_hidden() {
                eprintln!(
                    "step {step}: non-finite loss on {views:?}: step skipped ({skipped} so far)"
                );
            }
        }
        Event::StepDone(d) => {
            let msg = format!(
                "loss {:.3} lr {:.2e} {:.3} steps/s",
                d.loss, d.lr, d.steps_per_second
            );
            bar.set_position(d.step as u64);
            bar.set_message(msg.clone());
            if bar.is_hidden() && log_every > 0 && d.step % log_every == 0 {
                eprintln!("step {}/{} {msg} ({:.0} s)", d.step, d.steps, d.elapsed_s);
            }
        }
        Event::ValidationSampleSkipped { index, reason } => {
            bar.suspend(|| eprintln!("warning: validation: skipping sample {index}: {reason}"))
        }
        Event::Validated {
            step, validation, ..
        } => {
            let last = validation.stages.last();
            say(&format!(
                "validation at step {step}: last-stage L1 {:.3}, <1 {:.1} %, <3 {:.1} %, AUROC {}",
                last.map_or(f64::NAN, |s| s.l1),
                100.0 * last.map_or(f64::NAN, |s| s.less1),
                100.0 * last.map_or(f64::NAN, |s| s.less3),
                validation.auroc.map_or("-".into(), |a| format!("{a:.3}"))
            ))
        }
        Event::CheckpointWritten { .. } => {}
    }
}
