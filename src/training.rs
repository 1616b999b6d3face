//! Training (the official `model_cas.py`, `train.py` and `val.py`): the paper's loss and schedule
//! with [`Adam`] on named tensors,
//! exactly resumable checkpoints, validation with the official metrics plus the pair uncertainty as
//! an occlusion detector (AUROC), a CSV log and a PNG of the curves.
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
use std::collections::BTreeMap;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use tch::{nn, Device, Kind, Tensor};

use crate::data::{DatasetConfig, Loader, Mode, MvsDataset, Position};
use crate::io::Map;
use crate::metrics::ErrorPool;
use crate::model::loss::{loss, LossConfig, LossOutput};
use crate::model::{ModelConfig, StageSpec, VisMvsNet};
use crate::optim::{piecewise_lr, scalar, Adam, AdamConfig};
use crate::{Error, Result};

/// Where the network runs.
#[derive(Serialize, Deserialize, Clone, Copy, Debug, PartialEq, Eq, Default)]
#[serde(rename_all = "snake_case")]
pub enum DeviceChoice {
    /// The CPU (bitwise reproducible with a fixed thread count).
    #[default]
    Cpu,
    /// The first CUDA device; an error when there is none.
    Cuda,
    /// CUDA when available, else the CPU.
    Auto,
}

impl DeviceChoice {
    /// The libtorch device.
    pub fn resolve(self) -> Result<Device> {
        match self {
            DeviceChoice::Cpu => Ok(Device::Cpu),
            DeviceChoice::Cuda if tch::Cuda::is_available() => Ok(Device::Cuda(0)),
            DeviceChoice::Cuda => Err(Error::Msg(
                "train.device = cuda, but libtorch sees no CUDA device".into(),
            )),
            DeviceChoice::Auto => Ok(Device::cuda_if_available()),
        }
    }
}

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
    pub device: DeviceChoice,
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
            device: DeviceChoice::Cpu,
            workers: 2,
            checkpoint_every: 5000,
            keep_last: 3,
            validate_every: 5000,
            val_samples: 0,
            log_every: 100,
            init: None,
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
    /// Reads a YAML config.
    pub fn load(path: &Path) -> Result<Self> {
        let cfg: TrainConfig = crate::config::load(path)?;
        cfg.validate().map_err(|e| Error::Config {
            path: path.to_path_buf(),
            msg: e.to_string(),
        })?;
        Ok(cfg)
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

    fn loss_config(&self) -> LossConfig {
        LossConfig {
            stage_weights: self.train.stage_weights.clone(),
            max_d: self.data.max_d as i64,
        }
    }
}

/// What one step did.
#[derive(Debug, Clone, PartialEq)]
pub struct StepOutcome {
    /// The total loss (non-finite when skipped).
    pub loss: f64,
    /// Per stage (l1, less1, less3) of the batch, coarse to fine.
    pub stages: Vec<DepthStats>,
    /// True when the loss was not finite and no update was made.
    pub skipped: bool,
}

/// The official depth metrics (the official `val.py`), in units of the base interval Δ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthStats {
    /// Mean |depth − gt| / Δ.
    pub l1: f64,
    /// Share of pixels with an error under 1 Δ.
    pub less1: f64,
    /// Share of pixels with an error under 3 Δ.
    pub less3: f64,
}

/// A validation result: per-image means (images without a valid pixel left out), as val.py.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Validation {
    /// Per stage, coarse to fine.
    pub stages: Vec<DepthStats>,
    /// AUROC of the last stage's log-uncertainty S as a detector of occluded source pixels,
    /// pooled over every source and image with occlusion masks (valid GT pixels only).
    pub auroc: Option<f64>,
    /// The last stage's depth, pooled over the valid pixels that every source sees (by the
    /// occlusion masks; None without masks or without such pixels).
    #[serde(default)]
    pub visible: Option<DepthStats>,
    /// The same over the valid pixels that at least one source cannot see.
    #[serde(default)]
    pub occluded: Option<DepthStats>,
    /// Images evaluated.
    pub images: usize,
}

impl Validation {
    /// A Markdown table: one row per stage, the last stage split by visibility, then the AUROC.
    pub fn markdown(&self) -> String {
        let row = |name: &str, st: &DepthStats| {
            format!(
                "| {name} | {:.3} | {:.1} % | {:.1} % |\n",
                st.l1,
                100.0 * st.less1,
                100.0 * st.less3
            )
        };
        let mut s = String::from("| stage | mean L1 (Δ) | < 1 Δ | < 3 Δ |\n|---|---|---|---|\n");
        for (k, st) in self.stages.iter().enumerate() {
            s += &row(&(k + 1).to_string(), st);
        }
        if let Some(v) = &self.visible {
            s += &row("last, pixels every source sees (pooled)", v);
        }
        if let Some(o) = &self.occluded {
            s += &row("last, pixels some source cannot see (pooled)", o);
        }
        let masks = self.visible.is_some() || self.occluded.is_some();
        s += &match (self.auroc, masks) {
            (Some(a), _) => format!(
                "\nOcclusion AUROC of the last stage's S: {a:.3} ({} images)\n",
                self.images
            ),
            (None, true) => format!(
                "\n({} images; no pair uncertainty, no AUROC)\n",
                self.images
            ),
            (None, false) => format!("\n({} images, no occlusion masks)\n", self.images),
        };
        s
    }
}

impl DepthStats {
    /// The pooled figures, None when the pool is empty.
    fn pooled(pool: &ErrorPool) -> Option<Self> {
        let m = pool.metrics();
        (m.valid_pixels > 0).then_some(DepthStats {
            l1: m.l1,
            less1: m.less1,
            less3: m.less3,
        })
    }
}

/// The network, its variables and the optimiser: one step at a time.
pub struct Trainer {
    /// The variables (weights and BatchNorm statistics).
    pub vs: nn::VarStore,
    /// The network.
    pub net: VisMvsNet,
    /// The optimiser over the trainable variables.
    pub adam: Adam,
    cfg: TrainConfig,
    loss_cfg: LossConfig,
}

impl Trainer {
    /// Builds the network on `device` from the seeded initialisation (Xavier-uniform convs, BN
    /// 1/0: the official `train.py`), or loads `train.init`.
    pub fn new(cfg: &TrainConfig, device: Device) -> Result<Self> {
        cfg.validate()?;
        tch::manual_seed(cfg.train.seed as i64);
        let mut vs = nn::VarStore::new(device);
        let net = VisMvsNet::new(&vs.root(), &cfg.model);
        if let Some(init) = &cfg.train.init {
            crate::checkpoint::load_weights(&mut vs, init)?;
        }
        let params: Vec<(String, Tensor)> = vs
            .variables()
            .into_iter()
            .filter(|(_, t)| t.requires_grad())
            .collect();
        let adam = Adam::new(
            params,
            AdamConfig {
                lr: cfg.train.learning_rate,
                beta1: cfg.train.betas[0],
                beta2: cfg.train.betas[1],
                eps: cfg.train.eps,
                weight_decay: cfg.train.weight_decay,
            },
        );
        Ok(Trainer {
            vs,
            net,
            adam,
            loss_cfg: cfg.loss_config(),
            cfg: cfg.clone(),
        })
    }

    /// The config.
    pub fn config(&self) -> &TrainConfig {
        &self.cfg
    }

    /// Forward (train mode), loss, backward and one Adam update at learning rate `lr`.
    /// images `[B, V+1, 3, H, W]`, cams `[B, V+1, 2, 4, 4]`, gt `[B, 1, H, W]`, on the trainer's
    /// device. A non-finite loss (e.g. no valid GT pixel) makes no update (`skipped`); BatchNorm's
    /// running statistics have still moved, as in the official code.
    pub fn step(&mut self, images: &Tensor, cams: &Tensor, gt: &Tensor, lr: f64) -> StepOutcome {
        let out = self
            .net
            .forward_t(images, cams, &self.cfg.model.stages, true);
        let l = loss(&out, gt, cams, &self.loss_cfg, self.cfg.model.fusion);
        let total = scalar(&l.total);
        let stages = stage_stats(&l);
        if !total.is_finite() {
            return StepOutcome {
                loss: total,
                stages,
                skipped: true,
            };
        }
        self.adam.cfg.lr = lr;
        self.adam.zero_grad();
        l.total.backward();
        self.adam.step();
        StepOutcome {
            loss: total,
            stages,
            skipped: false,
        }
    }
}

fn stage_stats(l: &LossOutput) -> Vec<DepthStats> {
    l.stages
        .iter()
        .map(|s| DepthStats {
            l1: scalar(&s.l1),
            less1: scalar(&s.less1),
            less3: scalar(&s.less3),
        })
        .collect()
}

/// `[1, 1, h, w]` (or `[h, w]`) float tensor → [`Map`].
fn to_map(t: &Tensor) -> Result<Map> {
    let s = t.size();
    let (h, w) = (s[s.len() - 2] as usize, s[s.len() - 1] as usize);
    let data = Vec::<f32>::try_from(
        t.to_device(Device::Cpu)
            .to_kind(Kind::Float)
            .contiguous()
            .view([-1]),
    )?;
    Ok(Map {
        width: w,
        height: h,
        data,
    })
}

/// Runs `net` (eval mode, no gradients) on `samples` of `set` (evenly spaced indices; 0 = all)
/// and computes the official metrics per stage with [`crate::metrics::depth_metrics`] (GT
/// bilinearly resized to each stage, as the loss does), and the occlusion AUROC of the last
/// stage's S ([`crate::metrics::auroc`]; occluded = mask 0, masks resized nearest).
pub fn validate(
    net: &VisMvsNet,
    stages: &[StageSpec],
    set: &MvsDataset,
    samples: usize,
    device: Device,
) -> Result<Validation> {
    let n = set.len();
    let take = if samples == 0 { n } else { samples.min(n) };
    let max_d = set.config().max_d as f64;
    let k = stages.len();
    let mut sums = vec![[0f64; 3]; k];
    let mut counts = vec![0usize; k];
    let (mut scores, mut occluded) = (Vec::new(), Vec::new());
    let (mut visible, mut occluded_pool) = (ErrorPool::default(), ErrorPool::default());
    for j in 0..take {
        let index = j * n / take;
        let sample = match set.get(index) {
            Ok(s) => s,
            // As in training: an unusable sample is left out with a warning (strict: an error).
            Err(e) if set.config().skip_invalid => {
                eprintln!("warning: validation: skipping sample {index}: {e}");
                continue;
            }
            Err(e) => return Err(e),
        };
        let Some(gt) = &sample.gt else {
            return Err(Error::Msg(format!(
                "validation: {} view {} has no ground-truth depth",
                sample.meta.scene, sample.meta.ref_id
            )));
        };
        let images = sample.images.unsqueeze(0).to_device(device);
        let cams = sample.cams.unsqueeze(0).to_device(device);
        let gt = gt.unsqueeze(0).to_device(device); // [1, 1, H, W]
        let d_min = sample.cams.double_value(&[0, 1, 3, 0]);
        let interval = sample.cams.double_value(&[0, 1, 3, 1]);
        let out = tch::no_grad(|| net.forward_t(&images, &cams, stages, false));
        for (s, stage) in out.stages.iter().enumerate() {
            let size = stage.depth.size();
            let gt_k = gt.upsample_bilinear2d([size[2], size[3]], false, None, None);
            let m = crate::metrics::depth_metrics(
                &to_map(&stage.depth)?,
                &to_map(&gt_k)?,
                d_min,
                interval,
                max_d,
            )?;
            if m.l1.is_finite() {
                sums[s][0] += m.l1;
                sums[s][1] += m.less1;
                sums[s][2] += m.less3;
                counts[s] += 1;
            }
        }
        let last = out.stages.last().expect("at least one stage");
        if let Some(occ) = &sample.occlusion {
            let size = last.depth.size();
            let gt_k = to_map(&gt.upsample_bilinear2d([size[2], size[3]], false, None, None))?;
            let d_max = d_min + (max_d - 2.0) * interval;
            let valid: Vec<bool> = gt_k
                .data
                .iter()
                .map(|&g| (g as f64) >= d_min && (g as f64) <= d_max)
                .collect();
            // [n_src, 1, h, w] at the stage size: 1 where the source sees the reference pixel.
            let masks = occ
                .to_kind(Kind::Float)
                .upsample_nearest2d([size[2], size[3]], None, None);
            let masks: Vec<Map> = (0..masks.size()[0])
                .map(|v| to_map(&masks.get(v)))
                .collect::<Result<_>>()?;
            let [vis, occ] = crate::metrics::visibility_split(
                &to_map(&last.depth)?,
                &gt_k,
                &masks,
                d_min,
                interval,
                max_d,
            )?;
            visible.merge(&vis);
            occluded_pool.merge(&occ);
            for (pair, mask) in last.pairs.iter().zip(&masks) {
                let s_map = to_map(&pair.log_uncertainty)?;
                for ((&ok, &vis), &s) in valid.iter().zip(&mask.data).zip(&s_map.data) {
                    if ok {
                        scores.push(s);
                        occluded.push(vis < 0.5);
                    }
                }
            }
        }
    }
    let stages = sums
        .iter()
        .zip(&counts)
        .map(|(s, &c)| {
            let c = c as f64;
            DepthStats {
                l1: s[0] / c,
                less1: s[1] / c,
                less3: s[2] / c,
            }
        })
        .collect();
    Ok(Validation {
        stages,
        auroc: crate::metrics::auroc(&scores, &occluded),
        visible: DepthStats::pooled(&visible),
        occluded: DepthStats::pooled(&occluded_pool),
        images: take,
    })
}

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

fn rng_words(rng: &ChaCha8Rng) -> [u64; 7] {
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

fn rng_from_words(w: &[u64; 7]) -> ChaCha8Rng {
    let mut seed = [0u8; 32];
    for i in 0..4 {
        seed[8 * i..8 * i + 8].copy_from_slice(&w[i].to_le_bytes());
    }
    let mut rng = ChaCha8Rng::from_seed(seed);
    rng.set_stream(w[4]);
    rng.set_word_pos(w[5] as u128 | ((w[6] as u128) << 64));
    rng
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

fn save_tensors(path: &Path, tensors: &[(String, Tensor)]) -> Result<()> {
    let err = |msg: String| Error::Checkpoint {
        path: path.to_path_buf(),
        msg,
    };
    let mut data = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let t = t.to_device(Device::Cpu).contiguous();
        let (dtype, bytes): (Dtype, Vec<u8>) = match t.kind() {
            Kind::Int64 => (
                Dtype::I64,
                Vec::<i64>::try_from(t.view([-1]))?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            ),
            _ => (
                Dtype::F32,
                Vec::<f32>::try_from(t.to_kind(Kind::Float).view([-1]))?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            ),
        };
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        data.push((name.clone(), dtype, shape, bytes));
    }
    let views = data
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| err(format!("{name}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let encoded =
        safetensors::serialize(views, &None).map_err(|e| err(format!("serialising: {e}")))?;
    crate::io::atomic_write(path, |w| w.write_all(&encoded))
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

/// The per-step CSV log. Rows are appended and flushed as they come; a resumed run first
/// rewrites the file (atomically) without the rows after its checkpoint.
struct CsvLog {
    path: PathBuf,
    file: std::fs::File,
}

fn csv_header(stages: usize) -> String {
    let mut h = String::from("step,phase,lr,loss");
    for k in 1..=stages {
        h += &format!(",stage{k}_l1,stage{k}_less1,stage{k}_less3");
    }
    h + ",auroc,seconds,samples_skipped"
}

impl CsvLog {
    /// Opens `path` for appending, keeping rows with step <= `keep_until` (None = start afresh).
    fn open(path: &Path, stages: usize, keep_until: Option<usize>) -> Result<(Self, Vec<Row>)> {
        let header = csv_header(stages);
        let mut rows = Vec::new();
        let mut text = header.clone() + "\n";
        if let Some(until) = keep_until {
            if let Ok(old) = std::fs::read_to_string(path) {
                for line in old.lines().skip(1) {
                    // A line cut by a kill has too few fields: parse() leaves it out.
                    if let Some(row) = Row::parse(line, stages) {
                        if row.step <= until {
                            text += line;
                            text += "\n";
                            rows.push(row);
                        }
                    }
                }
            }
        }
        crate::io::atomic_write(path, |w| w.write_all(text.as_bytes()))?;
        let file = std::fs::OpenOptions::new()
            .append(true)
            .open(path)
            .map_err(|e| Error::io(path, e))?;
        Ok((
            CsvLog {
                path: path.to_path_buf(),
                file,
            },
            rows,
        ))
    }

    fn append(&mut self, row: &Row) -> Result<()> {
        let line = row.format() + "\n";
        self.file
            .write_all(line.as_bytes())
            .map_err(|e| Error::io(&self.path, e))
    }
}

/// One CSV row: a training step (`train` or `skipped`) or a validation (`val`).
#[derive(Debug, Clone, PartialEq)]
struct Row {
    step: usize,
    phase: String,
    lr: f64,
    loss: f64,
    stages: Vec<DepthStats>,
    auroc: Option<f64>,
    seconds: f64,
    /// Training samples left out by the loader so far (all sessions).
    samples_skipped: usize,
}

impl Row {
    fn format(&self) -> String {
        let mut s = format!("{},{},{:e},{}", self.step, self.phase, self.lr, self.loss);
        for st in &self.stages {
            s += &format!(",{},{},{}", st.l1, st.less1, st.less3);
        }
        s += &match self.auroc {
            Some(a) => format!(",{a}"),
            None => ",".into(),
        };
        s + &format!(",{:.3},{}", self.seconds, self.samples_skipped)
    }

    /// A row of this format, or of the one before `samples_skipped` (read as 0).
    fn parse(line: &str, stages: usize) -> Option<Row> {
        let f: Vec<&str> = line.split(',').collect();
        let base = 6 + 3 * stages;
        let samples_skipped = match f.len() {
            n if n == base => 0,
            n if n == base + 1 => f[base].parse().ok()?,
            _ => return None,
        };
        let num = |s: &str| s.parse::<f64>().ok();
        let stats = (0..stages)
            .map(|k| {
                Some(DepthStats {
                    l1: num(f[4 + 3 * k])?,
                    less1: num(f[5 + 3 * k])?,
                    less3: num(f[6 + 3 * k])?,
                })
            })
            .collect::<Option<Vec<_>>>()?;
        Some(Row {
            step: f[0].parse().ok()?,
            phase: f[1].to_string(),
            lr: num(f[2])?,
            loss: num(f[3])?,
            stages: stats,
            auroc: num(f[4 + 3 * stages]),
            seconds: num(f[5 + 3 * stages])?,
            samples_skipped,
        })
    }
}

/// Draws `curves.png`: training loss (raw and a 25-step running mean), validation mean L1 per
/// stage, and the last stage's < 1 / < 3 accuracy with the occlusion AUROC.
fn plot_curves(path: &Path, rows: &[Row]) -> Result<()> {
    use plotters::prelude::*;
    crate::viz::init_fonts();
    let plot_err = |e: String| Error::Msg(format!("{}: plotting: {e}", path.display()));
    let train: Vec<(f64, f64)> = rows
        .iter()
        .filter(|r| r.phase == "train" && r.loss.is_finite())
        .map(|r| (r.step as f64, r.loss))
        .collect();
    let val: Vec<&Row> = rows.iter().filter(|r| r.phase == "val").collect();
    let smooth: Vec<(f64, f64)> = (0..train.len())
        .map(|i| {
            let lo = i.saturating_sub(24);
            let w = &train[lo..=i];
            (
                train[i].0,
                w.iter().map(|p| p.1).sum::<f64>() / w.len() as f64,
            )
        })
        .collect();
    let x_max = rows.iter().map(|r| r.step).max().unwrap_or(1).max(1) as f64;
    let tmp = path.with_extension("tmp.png");
    {
        let root = BitMapBackend::new(&tmp, (1500, 450)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| plot_err(e.to_string()))?;
        let panels = root.split_evenly((1, 3));
        let range = |v: &mut dyn Iterator<Item = f64>| {
            let (lo, hi) = v
                .filter(|x| x.is_finite())
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
                    (a.min(x), b.max(x))
                });
            if lo.is_finite() && hi > lo {
                let pad = 0.05 * (hi - lo);
                (lo - pad, hi + pad)
            } else if lo.is_finite() {
                (lo - 1.0, lo + 1.0)
            } else {
                (0.0, 1.0)
            }
        };
        // Training loss. The first steps' loss can be 100x the rest (the uncertainty term with
        // an untrained S), so the y range is set by the later 90 % of the steps.
        let skip = train.len() / 10;
        let (lo, hi) = range(&mut train[skip..].iter().map(|p| p.1));
        let mut c = ChartBuilder::on(&panels[0])
            .caption("training loss", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0f64..x_max, lo..hi)
            .map_err(|e| plot_err(e.to_string()))?;
        c.configure_mesh()
            .x_desc("step")
            .draw()
            .map_err(|e| plot_err(e.to_string()))?;
        c.draw_series(LineSeries::new(
            train.iter().copied(),
            RGBColor(170, 200, 230),
        ))
        .map_err(|e| plot_err(e.to_string()))?
        .label("per step")
        .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], RGBColor(170, 200, 230)));
        c.draw_series(LineSeries::new(smooth, BLUE.stroke_width(2)))
            .map_err(|e| plot_err(e.to_string()))?
            .label("mean of 25")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 18, y)], BLUE));
        c.configure_series_labels()
            .border_style(BLACK)
            .background_style(WHITE.mix(0.8))
            .draw()
            .map_err(|e| plot_err(e.to_string()))?;
        // Validation L1 per stage.
        let stages = val.first().map_or(0, |r| r.stages.len());
        let (lo, hi) = range(&mut val.iter().flat_map(|r| r.stages.iter().map(|s| s.l1)));
        let mut c = ChartBuilder::on(&panels[1])
            .caption("validation mean L1 (intervals)", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0f64..x_max, lo.min(0.0)..hi)
            .map_err(|e| plot_err(e.to_string()))?;
        c.configure_mesh()
            .x_desc("step")
            .draw()
            .map_err(|e| plot_err(e.to_string()))?;
        for k in 0..stages {
            let color = Palette99::pick(k).to_rgba();
            c.draw_series(LineSeries::new(
                val.iter().map(|r| (r.step as f64, r.stages[k].l1)),
                color.stroke_width(2),
            ))
            .map_err(|e| plot_err(e.to_string()))?
            .label(format!("stage {}", k + 1))
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color));
        }
        if stages > 0 {
            c.configure_series_labels()
                .border_style(BLACK)
                .background_style(WHITE.mix(0.8))
                .draw()
                .map_err(|e| plot_err(e.to_string()))?;
        }
        // Accuracy and AUROC.
        let mut c = ChartBuilder::on(&panels[2])
            .caption("validation, last stage", ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(35)
            .y_label_area_size(55)
            .build_cartesian_2d(0f64..x_max, 0f64..1f64)
            .map_err(|e| plot_err(e.to_string()))?;
        c.configure_mesh()
            .x_desc("step")
            .draw()
            .map_err(|e| plot_err(e.to_string()))?;
        if stages > 0 {
            type Get = Box<dyn Fn(&Row) -> Option<f64>>;
            let series: [(&str, RGBColor, Get); 3] = [
                (
                    "< 1 interval",
                    RED,
                    Box::new(|r: &Row| r.stages.last().map(|s| s.less1)),
                ),
                (
                    "< 3 intervals",
                    GREEN,
                    Box::new(|r: &Row| r.stages.last().map(|s| s.less3)),
                ),
                ("occlusion AUROC", BLACK, Box::new(|r: &Row| r.auroc)),
            ];
            for (label, color, get) in series {
                let pts: Vec<(f64, f64)> = val
                    .iter()
                    .filter_map(|r| get(r).filter(|v| v.is_finite()).map(|v| (r.step as f64, v)))
                    .collect();
                if pts.is_empty() {
                    continue;
                }
                c.draw_series(LineSeries::new(pts, color.stroke_width(2)))
                    .map_err(|e| plot_err(e.to_string()))?
                    .label(label)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 18, y)], color));
            }
            c.configure_series_labels()
                .position(SeriesLabelPosition::LowerRight)
                .border_style(BLACK)
                .background_style(WHITE.mix(0.8))
                .draw()
                .map_err(|e| plot_err(e.to_string()))?;
        }
        root.present().map_err(|e| plot_err(e.to_string()))?;
    }
    std::fs::rename(&tmp, path).map_err(|e| Error::io(path, e))
}

/// Redraws `<run_dir>/curves.png` from `<run_dir>/log.csv` (a run with `stages` stages).
pub fn plot_log(run_dir: &Path, stages: usize) -> Result<PathBuf> {
    let csv = run_dir.join("log.csv");
    let text = crate::io::read_text(&csv)?;
    let rows: Vec<Row> = text
        .lines()
        .skip(1)
        .filter_map(|l| Row::parse(l, stages))
        .collect();
    let out = run_dir.join("curves.png");
    plot_curves(&out, &rows)?;
    Ok(out)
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
pub fn train(cfg: &TrainConfig, resume: bool) -> Result<TrainSummary> {
    cfg.validate()?;
    let t = &cfg.train;
    crate::runtime::set_threads(t.threads);
    let device = t.device.resolve()?;
    let dir = &t.run_dir;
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
    if let (true, Some(_)) = (resume, existing.last()) {
        let saved: TrainConfig = crate::config::load(&config_path)?;
        if saved.model != cfg.model {
            return Err(Error::Config {
                path: config_path,
                msg: "the run was trained with another model config; resuming needs the same"
                    .into(),
            });
        }
    }
    crate::config::save(&config_path, cfg)?;

    let mut trainer = Trainer::new(cfg, device)?;
    let train_set = Arc::new(MvsDataset::new(cfg.data.clone())?);
    if train_set.is_empty() {
        return Err(Error::Msg(format!(
            "the training set under {} has no samples",
            cfg.data.root.display()
        )));
    }
    let val_set = cfg.val.clone().map(MvsDataset::new).transpose()?;
    let mut loader =
        Loader::new(train_set, t.batch_size, true, t.seed, t.workers, true).epochs(None);
    if loader.batches_per_epoch() == 0 {
        return Err(Error::Msg(format!(
            "the training set has fewer samples than train.batch_size = {}",
            t.batch_size
        )));
    }
    let mut state = RunState {
        step: 0,
        loader: Position::default(),
        rng: rng_words(&ChaCha8Rng::seed_from_u64(t.seed)),
        skipped: 0,
        samples_skipped: 0,
        best: None,
        elapsed_s: 0.0,
    };
    if let (true, Some(&step)) = (resume, existing.last()) {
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
        state = serde_json::from_str(&text)
            .map_err(|e| Error::parse(&js, e.line(), format!("checkpoint state: {e}")))?;
        loader.resume_at(state.loader);
    }
    let stages_n = cfg.model.stages.len();
    let resumed = resume && !existing.is_empty();
    let (mut log, mut rows) = CsvLog::open(
        &dir.join("log.csv"),
        stages_n,
        resumed.then_some(state.step),
    )?;
    let mut rng = rng_from_words(&state.rng);
    // The loader counts this session's skips; the state carries the earlier sessions'.
    let samples_skipped_before = state.samples_skipped;

    let bar = indicatif::ProgressBar::new(t.steps as u64);
    bar.set_style(
        indicatif::ProgressStyle::with_template(
            "{elapsed_precise} [{bar:30}] {pos}/{len} {msg} (eta {eta})",
        )
        .expect("a valid template")
        .progress_chars("=> "),
    );
    bar.set_position(state.step as u64);
    let session_start = Instant::now();
    let elapsed_before = state.elapsed_s;
    let (mut step_seconds, start_step) = (0f64, state.step);
    let mut rate: Option<f64> = None;
    let mut last_validation = None;
    let mut last_weights = checkpoint_paths(dir, state.step).0;
    while state.step < t.steps {
        let batch = loader
            .next()
            .ok_or_else(|| Error::Msg("the training loader ended".into()))??;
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
            state.step,
        );
        tch::manual_seed((rng.next_u64() >> 1) as i64);
        let started = Instant::now();
        let outcome = trainer.step(
            &batch.images.to_device(device),
            &batch.cams.to_device(device),
            &gt.to_device(device),
            lr,
        );
        let secs = started.elapsed().as_secs_f64();
        step_seconds += secs;
        state.step += 1;
        state.loader = loader.position();
        state.samples_skipped = samples_skipped_before + loader.skipped();
        if outcome.skipped {
            state.skipped += 1;
            bar.println(format!(
                "step {}: non-finite loss ({}) on {:?}: step skipped ({} so far)",
                state.step, outcome.loss, batch.ref_ids, state.skipped
            ));
            if bar.is_hidden() {
                eprintln!(
                    "step {}: non-finite loss on {:?}: step skipped ({} so far)",
                    state.step, batch.ref_ids, state.skipped
                );
            }
        }
        let row = Row {
            step: state.step,
            phase: if outcome.skipped { "skipped" } else { "train" }.into(),
            lr,
            loss: outcome.loss,
            stages: outcome.stages,
            auroc: None,
            seconds: secs,
            samples_skipped: state.samples_skipped,
        };
        log.append(&row)?;
        rows.push(row);
        let r = 1.0 / secs.max(1e-9);
        let r = *rate.insert(rate.map_or(r, |old| 0.9 * old + 0.1 * r));
        let msg = format!("loss {:.3} lr {:.2e} {:.3} steps/s", outcome.loss, lr, r);
        bar.set_position(state.step as u64);
        bar.set_message(msg.clone());
        if bar.is_hidden() && t.log_every > 0 && state.step % t.log_every == 0 {
            eprintln!(
                "step {}/{} {msg} ({:.0} s)",
                state.step,
                t.steps,
                elapsed_before + session_start.elapsed().as_secs_f64()
            );
        }

        let last = state.step == t.steps;
        let do_val = val_set.is_some()
            && ((t.validate_every > 0 && state.step % t.validate_every == 0) || last);
        if do_val {
            let set = val_set.as_ref().expect("checked");
            let v = validate(&trainer.net, &cfg.model.stages, set, t.val_samples, device)?;
            let l1 = v.stages.last().map_or(f64::NAN, |s| s.l1);
            let line = format!(
                "validation at step {}: last-stage L1 {:.3}, <1 {:.1} %, <3 {:.1} %, AUROC {}",
                state.step,
                l1,
                100.0 * v.stages.last().map_or(f64::NAN, |s| s.less1),
                100.0 * v.stages.last().map_or(f64::NAN, |s| s.less3),
                v.auroc.map_or("-".into(), |a| format!("{a:.3}"))
            );
            bar.println(&line);
            if bar.is_hidden() {
                eprintln!("{line}");
            }
            let row = Row {
                step: state.step,
                phase: "val".into(),
                lr,
                loss: f64::NAN,
                stages: v.stages.clone(),
                auroc: v.auroc,
                seconds: 0.0,
                samples_skipped: state.samples_skipped,
            };
            log.append(&row)?;
            rows.push(row);
            if l1.is_finite() && state.best.is_none_or(|b| l1 < b.l1) {
                state.best = Some(Best {
                    step: state.step,
                    l1,
                });
                crate::checkpoint::save_weights(&trainer.vs, &dir.join("best.safetensors"))?;
                crate::config::save(&config_beside(&dir.join("best.safetensors")), cfg)?;
            }
            plot_curves(&dir.join("curves.png"), &rows)?;
            last_validation = Some(v);
        }
        if state.step % t.checkpoint_every == 0 || last {
            state.rng = rng_words(&rng);
            state.elapsed_s = elapsed_before + session_start.elapsed().as_secs_f64();
            let (w, st, js) = checkpoint_paths(dir, state.step);
            crate::checkpoint::save_weights(&trainer.vs, &w)?;
            crate::config::save(&config_beside(&w), cfg)?;
            save_tensors(&st, &trainer.adam.state())?;
            let text = serde_json::to_string_pretty(&state)
                .map_err(|e| Error::Msg(format!("{}: {e}", js.display())))?;
            crate::io::atomic_write(&js, |f| f.write_all(text.as_bytes()))?;
            last_weights = w;
            let steps = checkpoint_steps(dir)?;
            for &old in steps.iter().rev().skip(t.keep_last) {
                let (a, b, c) = checkpoint_paths(dir, old);
                // The JSON goes first: without it the others are not a checkpoint.
                for p in [c, config_beside(&a), a, b] {
                    let _ = std::fs::remove_file(p);
                }
            }
        }
    }
    if val_set.is_none() || rows.iter().all(|r| r.phase != "val") {
        plot_curves(&dir.join("curves.png"), &rows)?;
    }
    bar.finish();
    Ok(TrainSummary {
        steps: state.step,
        steps_this_session: state.step - start_step,
        skipped: state.skipped,
        samples_skipped: state.samples_skipped,
        step_seconds,
        elapsed_s: elapsed_before + session_start.elapsed().as_secs_f64(),
        last_weights,
        best: state.best,
        validation: last_validation,
    })
}

/// Validates the network of `cfg` on `cfg.val` with the weights at `weights`, or (None) the
/// seeded initialisation: the "untrained" row of a results table.
pub fn evaluate(cfg: &TrainConfig, weights: Option<&Path>) -> Result<Validation> {
    cfg.validate()?;
    crate::runtime::set_threads(cfg.train.threads);
    let device = cfg.train.device.resolve()?;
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
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_words_round_trip() {
        let mut a = ChaCha8Rng::seed_from_u64(7);
        a.next_u64();
        a.next_u32();
        let mut b = rng_from_words(&rng_words(&a));
        assert_eq!(a.next_u64(), b.next_u64());
    }

    #[test]
    fn csv_rows_round_trip() {
        let row = Row {
            step: 12,
            phase: "val".into(),
            lr: 5e-4,
            loss: f64::NAN,
            stages: vec![
                DepthStats {
                    l1: 1.5,
                    less1: 0.25,
                    less3: 0.75
                };
                3
            ],
            auroc: Some(0.8),
            seconds: 0.0,
            samples_skipped: 4,
        };
        let line = row.format();
        let back = Row::parse(&line, 3).unwrap();
        assert_eq!(back.step, 12);
        assert_eq!(back.stages, row.stages);
        assert_eq!(back.auroc, Some(0.8));
        assert_eq!(back.samples_skipped, 4);
        assert_eq!(line.split(',').count(), csv_header(3).split(',').count());
        // A log written before the samples_skipped column still resumes.
        let old = line.rsplit_once(',').unwrap().0;
        assert_eq!(Row::parse(old, 3).unwrap().samples_skipped, 0);
        assert!(Row::parse("12,train,1e-3", 3).is_none());
    }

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
