//! One call of [`super::train`]: the trainer, the data, the log and the run state, and the three
//! things a step may do (train, validate, checkpoint).
use std::path::PathBuf;
use std::sync::Arc;
use std::time::Instant;

use rand::RngCore;
use rand_chacha::ChaCha8Rng;
use tch::Device;

use super::log::{CsvLog, LogRow, Phase};
use super::run_dir::{self, rng_from_words, rng_words, Best, RunState};
use super::{validate, Event, StepDone, TrainConfig, TrainSummary, Trainer, Validation};
use crate::data::{Batch, Loader, MvsDataset};
use crate::optim::piecewise_lr;
use crate::{Error, Result};

/// Everything a training session holds between steps.
pub(super) struct Session<'a> {
    cfg: &'a TrainConfig,
    device: Device,
    trainer: Trainer,
    loader: Loader,
    /// The loader's skipped samples already reported.
    skips_reported: usize,
    val_set: Option<MvsDataset>,
    log: CsvLog,
    rows: Vec<LogRow>,
    /// What a checkpoint saves; `rng` and `elapsed_s` are brought up to date when it does.
    state: RunState,
    rng: ChaCha8Rng,
    /// Skipped training samples of the earlier sessions (the loader counts this one's).
    samples_skipped_before: usize,
    /// Wall time of the earlier sessions.
    elapsed_before: f64,
    session_start: Instant,
    start_step: usize,
    /// Seconds of this session's training steps alone.
    step_seconds: f64,
    /// Exponential moving average of steps per second.
    rate: Option<f64>,
    /// The last step's learning rate.
    lr: f64,
    last_validation: Option<Validation>,
    last_weights: PathBuf,
}

impl<'a> Session<'a> {
    /// Validates `cfg`, prepares the run folder and builds the network and the data, resumed
    /// from the latest checkpoint with `resume`.
    pub fn start(cfg: &'a TrainConfig, resume: bool) -> Result<Self> {
        cfg.validate()?;
        let t = &cfg.train;
        crate::runtime::set_threads(t.threads);
        let device = t.device.device()?;
        let dir = &t.run_dir;
        // The weights first: a bad train.init leaves no run folder behind.
        let mut trainer = Trainer::new(cfg, device)?;
        let latest = run_dir::prepare(dir, cfg, resume)?;
        let (mut loader, val_set) = open_data(cfg)?;
        let state = match latest {
            Some(step) => run_dir::resume(dir, step, &mut trainer, &mut loader)?,
            None => RunState::fresh(t.seed),
        };
        let stages = cfg.model.stages.len();
        let (log, rows) = CsvLog::open(&dir.join("log.csv"), stages, latest.map(|_| state.step))?;
        Ok(Session {
            cfg,
            device,
            trainer,
            loader,
            skips_reported: 0,
            val_set,
            log,
            rows,
            rng: rng_from_words(&state.rng),
            samples_skipped_before: state.samples_skipped,
            elapsed_before: state.elapsed_s,
            session_start: Instant::now(),
            start_step: state.step,
            step_seconds: 0.0,
            rate: None,
            lr: t.learning_rate,
            last_validation: None,
            last_weights: run_dir::checkpoint_paths(dir, state.step).0,
            state,
        })
    }

    /// Steps done (all sessions).
    pub fn step(&self) -> usize {
        self.state.step
    }

    fn is_last(&self) -> bool {
        self.state.step == self.cfg.train.steps
    }

    fn elapsed_s(&self) -> f64 {
        self.elapsed_before + self.session_start.elapsed().as_secs_f64()
    }

    /// The next batch; the samples the loader skipped meanwhile are reported first.
    fn next_batch(&mut self, progress: &mut dyn FnMut(Event)) -> Result<Batch> {
        let next = self.loader.next();
        for s in &self.loader.skipped_samples()[self.skips_reported..] {
            progress(Event::SampleSkipped(s));
        }
        self.skips_reported = self.loader.skipped();
        next.ok_or_else(|| Error::Msg("the training loader ended".into()))?
    }

    /// One optimiser step on the next batch, logged.
    pub fn train_step(&mut self, progress: &mut dyn FnMut(Event)) -> Result<()> {
        let cfg = self.cfg;
        let t = &cfg.train;
        let batch = self.next_batch(progress)?;
        let Some(gt) = &batch.gt else {
            return Err(Error::Msg(format!(
                "{} view {} has no ground-truth depth: training needs it",
                batch.ref_ids[0].0, batch.ref_ids[0].1
            )));
        };
        let lr = piecewise_lr(
            t.learning_rate,
            t.lr_factor,
            &t.lr_milestones,
            t.steps,
            self.state.step,
        );
        // Seeded per step from the run's stream, so a resumed run draws the same numbers.
        tch::manual_seed((self.rng.next_u64() >> 1) as i64);
        let started = Instant::now();
        let outcome = self.trainer.step(
            &batch.images.to_device(self.device),
            &batch.cams.to_device(self.device),
            &gt.to_device(self.device),
            lr,
        );
        let secs = started.elapsed().as_secs_f64();
        self.step_seconds += secs;
        self.lr = lr;
        let state = &mut self.state;
        state.step += 1;
        state.loader = self.loader.position();
        state.samples_skipped = self.samples_skipped_before + self.loader.skipped();
        if outcome.skipped {
            state.skipped += 1;
            progress(Event::StepSkipped {
                step: state.step,
                loss: outcome.loss,
                views: &batch.ref_ids,
                skipped: state.skipped,
            });
        }
        self.append(LogRow {
            step: self.state.step,
            phase: if outcome.skipped {
                Phase::Skipped
            } else {
                Phase::Train
            },
            lr,
            loss: outcome.loss,
            stages: outcome.stages,
            auroc: None,
            seconds: secs,
            samples_skipped: self.state.samples_skipped,
        })?;
        let r = 1.0 / secs.max(1e-9);
        let r = *self
            .rate
            .insert(self.rate.map_or(r, |old| 0.9 * old + 0.1 * r));
        progress(Event::StepDone(&StepDone {
            step: self.state.step,
            steps: t.steps,
            loss: outcome.loss,
            lr,
            steps_per_second: r,
            elapsed_s: self.elapsed_s(),
        }));
        Ok(())
    }

    fn append(&mut self, row: LogRow) -> Result<()> {
        self.log.append(&row)?;
        self.rows.push(row);
        Ok(())
    }

    /// Whether this step is validated: every `validate_every` steps and at the last one, when
    /// there is a validation set.
    pub fn validation_due(&self) -> bool {
        self.validated_every(self.state.step) || (self.val_set.is_some() && self.is_last())
    }

    /// Whether `step` is one of the regular validation steps (every `validate_every`, with a
    /// validation set).
    fn validated_every(&self, step: usize) -> bool {
        let every = self.cfg.train.validate_every;
        self.val_set.is_some() && every > 0 && step % every == 0
    }

    /// Validates, logs the result, keeps the best weights and redraws the curves.
    pub fn validate(&mut self, progress: &mut dyn FnMut(Event)) -> Result<()> {
        let cfg = self.cfg;
        let dir = &cfg.train.run_dir;
        let set = self.val_set.as_ref().expect("validation_due");
        let v = validate(
            &self.trainer.net,
            &cfg.model.stages,
            set,
            cfg.train.val_samples,
            self.device,
            progress,
        )?;
        let l1 = v.stages.last().map_or(f64::NAN, |s| s.l1);
        let best = l1.is_finite() && self.state.best.is_none_or(|b| l1 < b.l1);
        progress(Event::Validated {
            step: self.state.step,
            validation: &v,
            best,
        });
        self.append(LogRow {
            step: self.state.step,
            phase: Phase::Val,
            lr: self.lr,
            loss: f64::NAN,
            stages: v.stages.clone(),
            auroc: v.auroc,
            seconds: 0.0,
            samples_skipped: self.state.samples_skipped,
        })?;
        if best {
            self.state.best = Some(Best {
                step: self.state.step,
                l1,
            });
            run_dir::write_best(dir, cfg, &self.trainer)?;
        }
        crate::viz::plot_training_curves(&dir.join("curves.png"), &self.rows)?;
        self.last_validation = Some(v);
        Ok(())
    }

    /// Whether this step is saved: every `checkpoint_every` steps and the last one.
    pub fn checkpoint_due(&self) -> bool {
        self.state.step % self.cfg.train.checkpoint_every == 0 || self.is_last()
    }

    /// Writes the checkpoint of this step and prunes the old ones.
    pub fn checkpoint(&mut self, progress: &mut dyn FnMut(Event)) -> Result<()> {
        self.state.rng = rng_words(&self.rng);
        self.state.elapsed_s = self.elapsed_s();
        let cfg = self.cfg;
        let t = &cfg.train;
        // The last step, validated too, is always among the kept checkpoints.
        let w = run_dir::write_checkpoint(
            &t.run_dir,
            cfg,
            &self.trainer,
            &self.state,
            t.keep_last,
            |step| self.validated_every(step),
        )?;
        progress(Event::CheckpointWritten {
            step: self.state.step,
            weights: &w,
        });
        self.last_weights = w;
        Ok(())
    }

    /// Draws the curves if no validation did, and reports the run.
    pub fn finish(self) -> Result<TrainSummary> {
        if self.val_set.is_none() || self.rows.iter().all(|r| r.phase != Phase::Val) {
            let png = self.cfg.train.run_dir.join("curves.png");
            crate::viz::plot_training_curves(&png, &self.rows)?;
        }
        Ok(TrainSummary {
            steps: self.state.step,
            steps_this_session: self.state.step - self.start_step,
            skipped: self.state.skipped,
            samples_skipped: self.state.samples_skipped,
            step_seconds: self.step_seconds,
            elapsed_s: self.elapsed_s(),
            last_weights: self.last_weights,
            best: self.state.best,
            validation: self.last_validation,
        })
    }
}

/// The training loader (shuffled, endless, seeded; skips are reported as events instead of
/// printed) and the validation set.
fn open_data(cfg: &TrainConfig) -> Result<(Loader, Option<MvsDataset>)> {
    let t = &cfg.train;
    let train_set = Arc::new(MvsDataset::new(cfg.data.clone())?);
    if train_set.is_empty() {
        return Err(Error::Msg(format!(
            "the training set under {} has no samples",
            cfg.data.root.display()
        )));
    }
    let val_set = cfg.val.clone().map(MvsDataset::new).transpose()?;
    let loader = Loader::new(train_set, t.batch_size, true, t.seed, t.workers, true)
        .epochs(None)
        .on_skip(|_| {});
    if loader.batches_per_epoch() == 0 {
        return Err(Error::Msg(format!(
            "the training set has fewer samples than train.batch_size = {}",
            t.batch_size
        )));
    }
    Ok((loader, val_set))
}
