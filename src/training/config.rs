//! The training config file: `model:`, `data:`, `val:` and `train:` (optimiser, schedule, loss
//! weights and the run's bookkeeping).
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::{DatasetConfig, Mode};
use crate::model::loss::LossConfig;
use crate::model::ModelConfig;
use crate::runtime::DeviceKind;
use crate::{Error, Result};

/// The `train:` section: optimiser, schedule, loss weights and the run's bookkeeping.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct TrainOptions {
    /// Folder of checkpoints, log and plot.
    pub run_dir: PathBuf,
    /// Total optimiser steps (official: 160 000 samples / batch 2 = 80 000).
    pub steps: usize,
    /// Samples per step.
    pub batch_size: usize,
    /// Adam's initial step size.
    pub learning_rate: f64,
    /// Fractions of `steps` at which the learning rate is multiplied by `lr_factor`.
    pub lr_milestones: Vec<f64>,
    /// The factor applied at each milestone.
    pub lr_factor: f64,
    /// Adam's β1 and β2.
    pub betas: [f64; 2],
    /// Adam's ε.
    pub eps: f64,
    /// L2 weight decay added to the gradients (torch Adam's `weight_decay`).
    pub weight_decay: f64,
    /// Loss weight per stage, coarse to fine.
    pub stage_weights: Vec<f64>,
    /// Seeds the initialisation, the per-step libtorch RNG and the data order and augmentation.
    pub seed: u64,
    /// libtorch threads (0 = one per core).
    pub threads: usize,
    /// Where the network runs.
    pub device: DeviceKind,
    /// Data-loading threads (0 = load on the training thread).
    pub workers: usize,
    /// Steps between checkpoints (the last step is always saved).
    pub checkpoint_every: usize,
    /// Checkpoints kept besides `best` (older ones are deleted).
    pub keep_last: usize,
    /// Steps between validations (0 = never; the last step is validated when there is a
    /// validation set).
    pub validate_every: usize,
    /// Validation samples, evenly spaced over the validation set (0 = all).
    pub val_samples: usize,
    /// Lines written to stderr every this many steps when it is not a terminal (0 = never).
    pub log_every: usize,
    /// Start from these weights instead of the seeded initialisation.
    pub init: Option<PathBuf>,
    /// Resume even when `steps`, `learning_rate`, `lr_milestones` or `lr_factor` differ from the
    /// run's (`--new-schedule`; never read from a config file).
    #[serde(skip)]
    pub new_schedule: bool,
}

impl Default for TrainOptions {
    fn default() -> Self {
        TrainOptions {
            run_dir: PathBuf::from("runs/train"),
            steps: 80_000,
            batch_size: 2,
            learning_rate: 1e-3,
            lr_milestones: vec![0.625, 0.75, 0.875],
            lr_factor: 0.5,
            betas: [0.9, 0.999],
            eps: 1e-8,
            weight_decay: 0.0,
            stage_weights: vec![0.5, 1.0, 2.0],
            seed: 0,
            threads: 0,
            device: DeviceKind::Cpu,
            workers: 2,
            checkpoint_every: 5000,
            keep_last: 3,
            validate_every: 5000,
            val_samples: 0,
            log_every: 100,
            init: None,
            new_schedule: false,
        }
    }
}

/// A training config file: `model:`, `data:` (the training set), `val:` (the validation set,
/// optional) and `train:`. Missing fields take the paper's values.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq, Default)]
#[serde(deny_unknown_fields, default)]
pub struct TrainConfig {
    /// The network.
    pub model: ModelConfig,
    /// The training set.
    pub data: DatasetConfig,
    /// The validation set (mode `val`: no augmentation); none = no validation.
    pub val: Option<DatasetConfig>,
    /// Optimiser, schedule and bookkeeping.
    pub train: TrainOptions,
}

impl TrainConfig {
    /// Reads a YAML config. Its relative paths (`data.root`, `val.root`, `train.run_dir`,
    /// `train.init`) are relative to the file's folder, so a config works from any directory.
    pub fn load(path: &Path) -> Result<Self> {
        let mut cfg: TrainConfig = crate::config::load(path)?;
        cfg.resolve_paths(path.parent().unwrap_or(Path::new("")));
        cfg.validate().map_err(|e| Error::Config {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })?;
        Ok(cfg)
    }

    /// Joins the relative paths of the config (`data.root`, `val.root`, `train.run_dir`,
    /// `train.init`) to `base`, the config file's folder.
    pub fn resolve_paths(&mut self, base: &Path) {
        let fix = |p: &mut PathBuf| crate::config::relative_to(base, p);
        fix(&mut self.data.root);
        if let Some(v) = &mut self.val {
            fix(&mut v.root);
        }
        fix(&mut self.train.run_dir);
        if let Some(i) = &mut self.train.init {
            fix(i);
        }
    }

    /// The learning-rate schedule in words: the rate, and the steps where it is multiplied.
    pub fn schedule(&self) -> String {
        let t = &self.train;
        let at: Vec<String> = t
            .lr_milestones
            .iter()
            .map(|f| ((t.steps as f64 * f).floor() as usize).to_string())
            .collect();
        format!(
            "{} steps, learning rate {} times {} at steps {}",
            t.steps,
            t.learning_rate,
            t.lr_factor,
            if at.is_empty() {
                "none".into()
            } else {
                at.join(", ")
            }
        )
    }

    /// Checks values that serde cannot.
    pub fn validate(&self) -> Result<()> {
        self.model.validate()?;
        let t = &self.train;
        let bad = |field: &str, why: &str| Err(Error::Msg(format!("train.{field}: {why}")));
        if t.steps == 0 {
            return bad("steps", "must be at least 1");
        }
        if t.batch_size == 0 {
            return bad("batch_size", "must be at least 1");
        }
        if t.batch_size > 1 && self.data.num_src_min.is_some() {
            return bad(
                "batch_size",
                "must be 1 with data.num_src_min (a batch holds one source count)",
            );
        }
        if !(t.learning_rate > 0.0 && t.learning_rate.is_finite()) {
            return bad("learning_rate", "must be positive");
        }
        if t.lr_milestones.iter().any(|f| !(0.0..=1.0).contains(f)) {
            return bad("lr_milestones", "fractions of the steps must lie in [0, 1]");
        }
        if !t.betas.iter().all(|b| (0.0..1.0).contains(b)) {
            return bad("betas", "must lie in [0, 1)");
        }
        if t.stage_weights.len() != self.model.stages.len() {
            return bad(
                "stage_weights",
                &format!(
                    "{} weights for {} stages",
                    t.stage_weights.len(),
                    self.model.stages.len()
                ),
            );
        }
        if t.checkpoint_every == 0 {
            return bad("checkpoint_every", "must be at least 1");
        }
        if t.keep_last == 0 {
            return bad(
                "keep_last",
                "must be at least 1 (resuming needs the last checkpoint)",
            );
        }
        if self.data.mode != Mode::Train {
            return Err(Error::Msg(
                "data.mode: the training set needs mode train".into(),
            ));
        }
        if let Some(v) = &self.val {
            if v.mode == Mode::Test {
                return Err(Error::Msg("val.mode: validation needs GT: use val".into()));
            }
        }
        Ok(())
    }

    pub(super) fn loss_config(&self) -> LossConfig {
        LossConfig {
            stage_weights: self.train.stage_weights.clone(),
            max_d: self.data.max_d as i64,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn config_defaults_are_the_paper_values() {
        let c = TrainConfig::default();
        assert_eq!(c.train.steps, 80_000);
        assert_eq!(c.train.batch_size, 2);
        assert_eq!(c.train.learning_rate, 1e-3);
        assert_eq!(c.train.betas, [0.9, 0.999]);
        assert_eq!(c.train.stage_weights, vec![0.5, 1.0, 2.0]);
        assert_eq!(c.data.num_src, 3);
        c.validate().unwrap();
        let e = crate::config::from_str::<TrainConfig>(
            "train:\n  lerning_rate: 1\n",
            Path::new("x.yaml"),
        )
        .unwrap_err()
        .to_string();
        assert!(e.contains("lerning_rate") && e.contains("line 2"), "{e}");
    }
}
