//! The run folder: checkpoints (weights, model config, optimiser state, run state), written so
//! that the JSON marks a complete one, found again on resume and pruned to the last few.
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, SafeTensors};
use serde::{Deserialize, Serialize};
use tch::{Kind, Tensor};

use super::{TrainConfig, Trainer};
use crate::data::{Loader, Position};
use crate::{Error, Result};

/// The best validation so far (lowest last-stage mean L1).
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq)]
pub struct Best {
    /// Step of the best checkpoint.
    pub step: usize,
    /// Its last-stage mean L1 (Δ).
    pub l1: f64,
}

/// `step_N.json`: everything besides tensors that a resumed run needs.
#[derive(Serialize, Deserialize, Clone, Debug, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct RunState {
    /// Steps done.
    pub step: usize,
    /// Where the training loader continues.
    pub loader: Position,
    /// The run's ChaCha8 stream: 4 key words, the stream id, and the word position (low, high).
    pub rng: [u64; 7],
    /// Steps skipped for a non-finite loss so far.
    pub skipped: usize,
    /// Training samples the loader left out so far (`data.skip_invalid`); absent in checkpoints
    /// of runs from before it was counted.
    #[serde(default)]
    pub samples_skipped: usize,
    /// The best validation so far.
    pub best: Option<Best>,
    /// Training wall time so far, seconds (validation and checkpoints included).
    pub elapsed_s: f64,
}

pub(super) fn rng_words(rng: &ChaCha8Rng) -> [u64; 7] {
    let seed = rng.get_seed();
    let mut w = [0u64; 7];
    for (i, chunk) in seed.chunks(8).enumerate() {
        w[i] = u64::from_le_bytes(chunk.try_into().expect("8 bytes"));
    }
    w[4] = rng.get_stream();
    let pos = rng.get_word_pos();
    w[5] = pos as u64;
    w[6] = (pos >> 64) as u64;
    w
}

pub(super) fn rng_from_words(w: &[u64; 7]) -> ChaCha8Rng {
    let mut seed = [0u8; 32];
    for i in 0..4 {
        seed[8 * i..8 * i + 8].copy_from_slice(&w[i].to_le_bytes());
    }
    let mut rng = ChaCha8Rng::from_seed(seed);
    rng.set_stream(w[4]);
    rng.set_word_pos(w[5] as u128 | ((w[6] as u128) << 64));
    rng
}

impl RunState {
    /// The state of a run that has not started: the ChaCha8 stream of `seed` at its start.
    pub(super) fn fresh(seed: u64) -> Self {
        RunState {
            step: 0,
            loader: Position::default(),
            rng: rng_words(&ChaCha8Rng::seed_from_u64(seed)),
            skipped: 0,
            samples_skipped: 0,
            best: None,
            elapsed_s: 0.0,
        }
    }
}

/// Creates the run folder and writes `config.yaml`. Returns the latest complete checkpoint's step
/// when `resume` finds one; without `resume`, checkpoints in the folder are an error (nothing is
/// overwritten by accident), and resuming needs the saved model config.
pub(super) fn prepare(dir: &Path, cfg: &TrainConfig, resume: bool) -> Result<Option<usize>> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let existing = checkpoint_steps(dir)?;
    if !resume && !existing.is_empty() {
        return Err(Error::Msg(format!(
            "{} already holds checkpoints (up to step {}): pass --resume, or choose another train.run_dir",
            dir.display(),
            existing.last().expect("not empty")
        )));
    }
    let config_path = dir.join("config.yaml");
    let latest = existing.last().copied().filter(|_| resume);
    if let Some(step) = latest {
        let saved: TrainConfig = crate::config::load(&config_path)?;
        if saved.model != cfg.model {
            return Err(Error::Config {
                path: config_path,
                msg: "the run was trained with another model config; resuming needs the same"
                    .into(),
            });
        }
        let (old, new) = (saved.schedule(), cfg.schedule());
        if old != new && !cfg.train.new_schedule {
            return Err(Error::Config {
                path: config_path,
                msg: format!(
                    "resuming at step {step}: the run's schedule is {old}, this config's {new} \
                     (train.steps, e.g. --steps, moves the milestones): pass --new-schedule to \
                     continue with the new one, or resume with the run's settings"
                ),
            });
        }
    }
    crate::config::save(&config_path, cfg)?;
    Ok(latest)
}

/// Loads checkpoint `step` of `dir` into `trainer` and `loader`; returns its run state.
pub(super) fn resume(
    dir: &Path,
    step: usize,
    trainer: &mut Trainer,
    loader: &mut Loader,
) -> Result<RunState> {
    let (w, st, js) = checkpoint_paths(dir, step);
    crate::checkpoint::load_weights(&mut trainer.vs, &w)?;
    trainer
        .adam
        .load_state(&load_tensors(&st)?)
        .map_err(|e| Error::Checkpoint {
            path: st.clone(),
            msg: e.to_string(),
        })?;
    let text = crate::io::read_text(&js)?;
    let state: RunState = serde_json::from_str(&text)
        .map_err(|e| Error::parse(&js, e.line(), format!("checkpoint state: {e}")))?;
    loader.resume_at(state.loader);
    Ok(state)
}

/// Writes checkpoint `state.step` into `dir` (weights, their config, optimiser state, then the
/// JSON) and prunes the older ones ([`prune_checkpoints`]). Returns the weights' path.
pub(super) fn write_checkpoint(
    dir: &Path,
    cfg: &TrainConfig,
    trainer: &Trainer,
    state: &RunState,
    keep_last: usize,
    validated: impl Fn(usize) -> bool,
) -> Result<PathBuf> {
    let (w, st, js) = checkpoint_paths(dir, state.step);
    crate::checkpoint::save_weights(&trainer.vs, &w)?;
    crate::config::save(&config_beside(&w), cfg)?;
    crate::checkpoint::save_tensors(&st, &trainer.adam.state())?;
    let text = serde_json::to_string_pretty(state)
        .map_err(|e| Error::Msg(format!("{}: {e}", js.display())))?;
    crate::io::atomic_write(&js, |f| f.write_all(text.as_bytes()))?;
    prune_checkpoints(dir, keep_last, validated)?;
    Ok(w)
}

/// Deletes all checkpoints of `dir` but the last `keep_last`. Of an older one whose step was
/// `validated`, the weights and their config stay (`step_N.safetensors`, `step_N.yaml`): no
/// longer a checkpoint to resume from (the JSON and the optimiser state go), but the weights
/// its validation row describes, to be scored further or shipped.
pub(super) fn prune_checkpoints(
    dir: &Path,
    keep_last: usize,
    validated: impl Fn(usize) -> bool,
) -> Result<()> {
    let steps = checkpoint_steps(dir)?;
    for &old in steps.iter().rev().skip(keep_last) {
        let (a, b, c) = checkpoint_paths(dir, old);
        // The JSON goes first: without it the others are not a checkpoint.
        let doomed = if validated(old) {
            vec![c, b]
        } else {
            vec![c, config_beside(&a), a, b]
        };
        for p in doomed {
            let _ = std::fs::remove_file(p);
        }
    }
    Ok(())
}

/// Writes `best.safetensors` and `best.yaml` into `dir`.
pub(super) fn write_best(dir: &Path, cfg: &TrainConfig, trainer: &Trainer) -> Result<()> {
    let w = dir.join("best.safetensors");
    crate::checkpoint::save_weights(&trainer.vs, &w)?;
    crate::config::save(&config_beside(&w), cfg)
}

/// The model config beside the weights `weights` (`step_N.yaml` for `step_N.safetensors`), as
/// [`crate::inference::model_config_for`] looks for it.
pub fn config_beside(weights: &Path) -> PathBuf {
    weights.with_extension("yaml")
}

/// The paths of checkpoint `step` in `dir`: (weights, optimiser state, JSON). The weights' model
/// config is at [`config_beside`] of the weights.
pub fn checkpoint_paths(dir: &Path, step: usize) -> (PathBuf, PathBuf, PathBuf) {
    (
        dir.join(format!("step_{step:08}.safetensors")),
        dir.join(format!("step_{step:08}.state.safetensors")),
        dir.join(format!("step_{step:08}.json")),
    )
}

/// Steps of the complete checkpoints in `dir` (those with all three files), ascending.
pub fn checkpoint_steps(dir: &Path) -> Result<Vec<usize>> {
    let mut steps = Vec::new();
    let entries = match std::fs::read_dir(dir) {
        Ok(e) => e,
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => return Ok(steps),
        Err(e) => return Err(Error::io(dir, e)),
    };
    for entry in entries {
        let name = entry.map_err(|e| Error::io(dir, e))?.file_name();
        let name = name.to_string_lossy();
        if let Some(step) = name
            .strip_prefix("step_")
            .and_then(|s| s.strip_suffix(".json"))
            .and_then(|s| s.parse::<usize>().ok())
        {
            let (w, st, _) = checkpoint_paths(dir, step);
            if w.exists() && st.exists() {
                steps.push(step);
            }
        }
    }
    steps.sort_unstable();
    Ok(steps)
}

fn load_tensors(path: &Path) -> Result<BTreeMap<String, Tensor>> {
    let bytes = crate::io::read_bytes(path)?;
    let err = |msg: String| Error::Checkpoint {
        path: path.to_path_buf(),
        msg,
    };
    let file =
        SafeTensors::deserialize(&bytes).map_err(|e| err(format!("not safetensors: {e}")))?;
    let mut out = BTreeMap::new();
    for (name, view) in file.tensors() {
        let kind = match view.dtype() {
            Dtype::F32 => Kind::Float,
            Dtype::I64 => Kind::Int64,
            d => return Err(err(format!("{name}: unsupported dtype {d:?}"))),
        };
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        let t = Tensor::f_from_data_size(view.data(), &shape, kind)
            .map_err(|e| err(format!("{name}: {e}")))?;
        out.insert(name, t);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::RngCore;

    /// Pruning keeps the last checkpoints whole and, of the older ones, only the validated
    /// steps' weights and config.
    #[test]
    fn pruning_keeps_the_validated_weights() {
        let dir = tempfile::tempdir().unwrap();
        let files = |step: usize| {
            let (w, st, js) = checkpoint_paths(dir.path(), step);
            [js, config_beside(&w), w, st]
        };
        for step in [2, 4, 6, 8] {
            for p in files(step) {
                std::fs::write(p, b"x").unwrap();
            }
        }
        prune_checkpoints(dir.path(), 2, |s| s % 4 == 0).unwrap();
        assert_eq!(checkpoint_steps(dir.path()).unwrap(), vec![6, 8]);
        let exists = |step: usize| files(step).map(|p| p.exists());
        assert_eq!(exists(2), [false; 4]);
        assert_eq!(exists(4), [false, true, true, false]);
        assert_eq!(exists(6), [true; 4]);
        assert_eq!(exists(8), [true; 4]);
    }

    #[test]
    fn rng_words_round_trip() {
        let mut a = ChaCha8Rng::seed_from_u64(7);
        a.next_u64();
        a.next_u32();
        let mut b = rng_from_words(&rng_words(&a));
        assert_eq!(a.next_u64(), b.next_u64());
    }
}
