//! The network, its variables and the optimiser: one training step at a time.
use tch::{nn, Device, Tensor};

use super::{DepthStats, TrainConfig};
use crate::model::loss::{loss, LossConfig, LossOutput};
use crate::model::VisMvsNet;
use crate::optim::{scalar, Adam, AdamConfig};
use crate::{Error, Result};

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
            crate::checkpoint::load_weights(&mut vs, init)
                .map_err(|e| Error::Msg(format!("train.init: {e}")))?;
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
