//! Training (the official `model_cas.py`, `train.py` and `val.py`): the paper's loss and schedule
//! with [`Adam`](crate::optim::Adam) on named tensors, exactly resumable checkpoints, validation
//! with the official metrics plus the pair uncertainty as an occlusion detector (AUROC), a CSV
//! log and a PNG of the curves.
//!
//! A run folder holds, per checkpoint step N, `step_N.safetensors` (the weights, our VarStore
//! names), `step_N.yaml` (the resolved config, so `vismvs-infer --checkpoint step_N.safetensors`
//! builds the right network), `step_N.state.safetensors` (`adam.m.<name>`, `adam.v.<name>`,
//! `adam.step.<name>`) and `step_N.json` (step, loader position, RNG words, skipped count, best
//! metric), written in that order and each atomically, so the JSON marks a complete checkpoint.
//! Beside them: `config.yaml` (the resolved config), `best.safetensors` + `best.yaml`, `log.csv`
//! (with the running count of skipped training samples) and `curves.png`.
//!
//! Determinism: libtorch is seeded before the network is built and again before every step from
//! the run's ChaCha8 stream, the loader's order and augmentation come from (seed, epoch, index),
//! and the thread count is fixed; so on the CPU a run killed at any moment and resumed ends with
//! the same weights, bit for bit, as one that was never interrupted.
//!
//! The parts: `config` (the config file), `trainer` (one optimiser step), `validation`,
//! `run_dir` (checkpoints and resuming), `log` (`log.csv`) and `session` (what one call of
//! [`train`] holds between steps). [`train`] reports progress as [`Event`]s; it prints nothing.
use std::path::{Path, PathBuf};

use crate::data::{MvsDataset, Skipped};
use crate::{Error, Result};

mod config;
mod log;
mod run_dir;
mod session;
mod trainer;
mod validation;

pub use config::{TrainConfig, TrainOptions};
pub use log::{plot_log, LogRow, Phase};
pub use run_dir::{checkpoint_paths, checkpoint_steps, config_beside, Best, RunState};
pub use trainer::{StepOutcome, Trainer};
pub use validation::{validate, DepthStats, Validation};

use session::Session;

/// A training step done.
#[derive(Debug, Clone, PartialEq)]
pub struct StepDone {
    /// Steps done (all sessions).
    pub step: usize,
    /// Steps of the whole run.
    pub steps: usize,
    /// The step's loss (not finite when the step was skipped).
    pub loss: f64,
    /// The step's learning rate.
    pub lr: f64,
    /// Moving average of the training speed (steps of this session, validation left out).
    pub steps_per_second: f64,
    /// Wall seconds of all sessions so far.
    pub elapsed_s: f64,
}

/// What [`train`], [`evaluate`] and [`validate`] report while they work.
#[derive(Debug)]
pub enum Event<'a> {
    /// Before the first step of this session.
    Started {
        /// Steps already done (by earlier sessions).
        step: usize,
        /// Steps of the whole run.
        steps: usize,
    },
    /// The loader left out an unusable training sample (`data.skip_invalid`).
    SampleSkipped(&'a Skipped),
    /// A step's loss was not finite: no update was made.
    StepSkipped {
        /// The step.
        step: usize,
        /// Its loss.
        loss: f64,
        /// The batch's (scene, reference view).
        views: &'a [(String, usize)],
        /// Steps skipped so far (all sessions).
        skipped: usize,
    },
    /// A training step is done.
    StepDone(&'a StepDone),
    /// A validation sample could not be loaded and is left out.
    ValidationSampleSkipped {
        /// Its index in the validation set.
        index: usize,
        /// Why.
        reason: &'a str,
    },
    /// A validation is done.
    Validated {
        /// After this step.
        step: usize,
        /// The result.
        validation: &'a Validation,
        /// The best so far: its weights become `best.safetensors`.
        best: bool,
    },
    /// A checkpoint was written.
    CheckpointWritten {
        /// Its step.
        step: usize,
        /// Its weights.
        weights: &'a Path,
    },
}

/// What a finished run reports.
#[derive(Debug, Clone)]
pub struct TrainSummary {
    /// Steps done in total (including those of earlier, resumed sessions).
    pub steps: usize,
    /// Steps run by this call.
    pub steps_this_session: usize,
    /// Steps skipped for a non-finite loss (all sessions).
    pub skipped: usize,
    /// Training samples the loader left out as unusable (all sessions).
    pub samples_skipped: usize,
    /// Wall seconds of this call's training steps alone (no validation or checkpoints).
    pub step_seconds: f64,
    /// Wall seconds of all sessions, validation and checkpoints included.
    pub elapsed_s: f64,
    /// The last checkpoint's weights.
    pub last_weights: PathBuf,
    /// The best validation, if any.
    pub best: Option<Best>,
    /// The last validation, if any.
    pub validation: Option<Validation>,
}

/// Trains as `cfg` says. With `resume`, continues from the latest complete checkpoint in
/// `train.run_dir` (starting afresh when there is none); without it, a run folder that already
/// holds checkpoints is an error, so that nothing is overwritten by accident.
pub fn train(
    cfg: &TrainConfig,
    resume: bool,
    progress: &mut dyn FnMut(Event),
) -> Result<TrainSummary> {
    let mut session = Session::start(cfg, resume)?;
    progress(Event::Started {
        step: session.step(),
        steps: cfg.train.steps,
    });
    while session.step() < cfg.train.steps {
        session.train_step(progress)?;
        if session.validation_due() {
            session.validate(progress)?;
        }
        if session.checkpoint_due() {
            session.checkpoint(progress)?;
        }
    }
    session.finish()
}

/// Validates the network of `cfg` on `cfg.val` with the weights at `weights`, or (None) the
/// seeded initialisation: the "untrained" row of a results table.
pub fn evaluate(
    cfg: &TrainConfig,
    weights: Option<&Path>,
    progress: &mut dyn FnMut(Event),
) -> Result<Validation> {
    cfg.validate()?;
    crate::runtime::set_threads(cfg.train.threads);
    let device = cfg.train.device.device()?;
    let val_cfg = cfg
        .val
        .clone()
        .ok_or_else(|| Error::Msg("the config has no val: section to evaluate on".into()))?;
    let set = MvsDataset::new(val_cfg)?;
    let mut trainer = Trainer::new(cfg, device)?;
    if let Some(w) = weights {
        crate::checkpoint::load_weights(&mut trainer.vs, w)?;
    }
    validate(
        &trainer.net,
        &cfg.model.stages,
        &set,
        cfg.train.val_samples,
        device,
        progress,
    )
}
