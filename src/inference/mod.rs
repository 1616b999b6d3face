//! Depth inference over one scene (the official `test.py`): per reference view, the official output
//! files plus the final-stage pair uncertainties, quick-look PNGs and optional COLMAP depth maps.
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
//!
//! The parts: `config` (the settings), `network` (model config, stages, weights), `views` (which
//! views, which datasets), `view` (one view through the network), `outputs` (its files),
//! `summary` (what the run reports). [`run`] ties them together and reports progress as
//! [`Event`]s; it prints nothing.
use std::path::{Path, PathBuf};
use std::time::Instant;

use tch::Device;

use crate::model::Precision;
use crate::{Error, Result};

mod config;
mod network;
mod outputs;
mod summary;
mod view;
mod views;

pub use config::{InferConfig, Shard, SizePlan, SIZE_MULTIPLE};
pub use network::{model_config_for, test_stages, Network};
pub use outputs::OutputNames;
pub use summary::{summary_name, DoneView, FailedView, Summary};
pub use views::cover;

use summary::Outcome;
use views::{Datasets, Scene};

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

/// Runs inference as `cfg` says and writes the summary. Per-view problems (unreadable image,
/// missing cam, bad depth range, no sources) are reported in the summary and the other views
/// still run; errors that concern the whole run (config, checkpoint, pair file, output folder)
/// are returned.
pub fn run(cfg: &InferConfig, progress: &mut dyn FnMut(Event)) -> Result<Summary> {
    cfg.validate()?;
    let device = cfg.device.device()?;
    crate::runtime::set_threads(cfg.threads);
    let out = output_folder(&cfg.out)?;
    let net = Network::load(cfg, device)?;
    let names = OutputNames::new(&out, net.stages.len());
    let mut outcome = Outcome::default();
    for w in setup_warnings(cfg, &net, device) {
        warn(w, progress, &mut outcome);
    }

    let scene = Scene::open(cfg)?;
    let (selected, unlisted) = scene.select(cfg);
    for f in &unlisted {
        progress(Event::ViewFailed(f));
    }
    outcome.views_total = selected.len() + unlisted.len();
    outcome.failed = unlisted;
    let pairs = readable_pairs(&scene, &selected, &out, progress, &mut outcome)?;
    let mut datasets = Datasets::new(cfg, pairs)?;
    let (todo, complete) = datasets.to_compute(&selected, &scene.index_of, &names);
    outcome.skipped_existing = complete;
    progress(Event::Started {
        to_compute: todo.len(),
        skipped_existing: complete,
    });

    for (id, index) in todo {
        let t0 = Instant::now();
        let result = view::attempt(|| datasets.get(index), &net, device, &names, cfg);
        match result {
            Ok(view) => {
                if !outcome.geometry.contains(&view.geometry) {
                    outcome.geometry.push(view.geometry);
                }
                for w in view.warnings {
                    warn(format!("view {id}: {w}"), progress, &mut outcome);
                }
                let d = DoneView {
                    view: id,
                    sources: view.sources,
                    seconds: t0.elapsed().as_secs_f64(),
                };
                progress(Event::ViewDone(&d));
                outcome.done.push(d);
            }
            Err(e) => {
                let f = FailedView {
                    view: id,
                    reason: e.to_string(),
                };
                progress(Event::ViewFailed(&f));
                outcome.failed.push(f);
            }
        }
    }
    let summary = outcome.summary(cfg, &net, device);
    summary::write(&out, cfg, &net, &summary)?;
    Ok(summary)
}

/// The network inputs of reference view `view` as [`run`] builds them: images
/// `[1, V+1, 3, H, W]` and cams `[1, V+1, 2, 4, 4]`, on the CPU (every source taken as readable).
/// For parity checks of other runtimes, e.g. an exported TorchScript file, against [`run`].
pub fn view_inputs(cfg: &InferConfig, view: usize) -> Result<(tch::Tensor, tch::Tensor)> {
    cfg.validate()?;
    let scene = Scene::open(cfg)?;
    let index = *scene.index_of.get(&view).ok_or_else(|| {
        Error::Msg(format!(
            "view {view} is not a reference view of {}",
            cfg.data.display()
        ))
    })?;
    let sample = Datasets::new(cfg, None)?.get(index)?;
    Ok((sample.images.unsqueeze(0), sample.cams.unsqueeze(0)))
}

/// Creates the output folder; returns its absolute path.
fn output_folder(out: &Path) -> Result<PathBuf> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    std::path::absolute(out).map_err(|e| Error::io(out, e))
}

/// Reports `w` and keeps it for the summary.
fn warn(w: String, progress: &mut dyn FnMut(Event), outcome: &mut Outcome) {
    progress(Event::Warning(&w));
    outcome.warnings.push(w);
}

/// The warnings known before any view: the default model config, slow bfloat16.
fn setup_warnings(cfg: &InferConfig, net: &Network, device: Device) -> Vec<String> {
    let mut warnings = Vec::new();
    if !net.model_source.ends_with(".yaml") {
        warnings.push(format!("model config: {}", net.model_source));
    }
    if cfg.precision == Precision::Bf16
        && device == Device::Cpu
        && !crate::runtime::cpu_has_native_bf16()
    {
        warnings.push(
            "precision bf16: this CPU has no AVX-512 BF16, libtorch's bfloat16 convolutions \
             run many times slower than fp32 here (docs/performance.md)"
                .to_string(),
        );
    }
    warnings
}

/// Sources that cannot be read are dropped from every source list (so the next ones in the pair
/// list take their place) instead of failing every view that uses them: the pair file to read
/// instead of the scene's, if any source had to go.
fn readable_pairs(
    scene: &Scene,
    selected: &[usize],
    out: &Path,
    progress: &mut dyn FnMut(Event),
    outcome: &mut Outcome,
) -> Result<Option<PathBuf>> {
    let unreadable = scene.unreadable_views(selected);
    if unreadable.is_empty() {
        return Ok(None);
    }
    for (id, why) in &unreadable {
        let w = format!("view {id} is not used as a source: {why}");
        warn(w, progress, outcome);
    }
    scene.write_readable_pairs(out, &unreadable).map(Some)
}
