//! `UncertNet` (the official `model_cas.py`): from the entropy of a pair's depth distribution to
//! its log-uncertainty S (head 0) and the unused occlusion logit (head 1).
use tch::nn;
use tch::Tensor;

use super::blocks::{BatchNorm, Conv, ConvSpec, Dim};
use crate::kernels::{Epilogue, Kernels};

const CHANNELS: i64 = 8;

/// The uncertainty net, VarStore path `uncert_net`.
#[derive(Debug)]
pub struct UncertNet {
    conv1: Conv,
    bn1: BatchNorm,
    conv2: Conv,
    bn2: BatchNorm,
    /// Head 0: S = log-uncertainty.
    log_uncertainty_head: Conv,
    /// Head 1: the occlusion logit of the deprecated `occ_guide` loss. Never evaluated; it exists
    /// so that official checkpoints load strictly.
    _occlusion_head: Conv,
}

impl UncertNet {
    /// At `p` (`p/conv1/{0,1}`, `p/conv2/{0,1}`, `p/head_convs/{0,1}`).
    pub fn new(p: &nn::Path) -> Self {
        let c3 = ConvSpec::new(3, 1, 1);
        let heads = p / "head_convs";
        UncertNet {
            conv1: Conv::new(&(p / "conv1" / 0), Dim::Two, 1, CHANNELS, c3),
            bn1: BatchNorm::new(&(p / "conv1" / 1), CHANNELS),
            conv2: Conv::new(&(p / "conv2" / 0), Dim::Two, CHANNELS, CHANNELS, c3),
            bn2: BatchNorm::new(&(p / "conv2" / 1), CHANNELS),
            log_uncertainty_head: Conv::new(&(&heads / 0), Dim::Two, CHANNELS, 1, c3),
            _occlusion_head: Conv::new(&(&heads / 1), Dim::Two, CHANNELS, 1, c3),
        }
    }

    /// `[N, 1, h, w]` entropy -> `[N, 1, h, w]` S.
    pub fn forward_t(&self, entropy: &Tensor, train: bool, kernels: Kernels) -> Tensor {
        let x = self
            .conv1
            .forward_bn_then(entropy, &self.bn1, Epilogue::Relu, train, kernels);
        let x = self
            .conv2
            .forward_bn_then(&x, &self.bn2, Epilogue::Relu, train, kernels);
        // The official `out += x` (in place on a ReLU output) written out of place; the
        // entropy is broadcast onto all 8 channels.
        self.log_uncertainty_head.forward(&(x + entropy), kernels)
    }
}
