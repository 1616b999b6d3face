//! The 3D cost-volume regularisers of a stage (`Reg`, `RegPair` and `RegFuse` in the official
//! `model_cas.py`): `reg` (pair volume -> 8-channel latent), `reg_pair` (latent -> pair score)
//! and `reg_fuse` (fused volume -> score).
use tch::nn;
use tch::Tensor;

use super::blocks::{Conv, ConvSpec, Dim, UNet, UNetSpec};
use crate::kernels::Kernels;

/// Channels of the correlation and latent volumes (the 8 correlation groups).
pub const VOLUME_CHANNELS: i64 = 8;

fn unet_spec(prefix: &'static str) -> UNetSpec {
    UNetSpec {
        in_channels: VOLUME_CHANNELS,
        enc_blocks: 1,
        dec_blocks: 0,
        initial_scale: 4,
        filters: vec![8, 16],
        prefix,
        dim: Dim::Three,
    }
}

fn score_head(p: &nn::Path) -> Conv {
    Conv::new(
        &(p / "final_conv"),
        Dim::Three,
        VOLUME_CHANNELS,
        1,
        ConvSpec::new(3, 1, 1),
    )
}

/// `reg`: the small 3D UNet (BasicBlock 8->8, BasicBlock 8->16 /2, deconv, concat, conv 16->8).
#[derive(Debug)]
pub struct PairRegularizer {
    unet: UNet,
}

impl PairRegularizer {
    /// At `p` (`p/unet/enc_blocks/reg14_0`, ...).
    pub fn new(p: &nn::Path) -> Self {
        PairRegularizer {
            unet: UNet::new(&(p / "unet"), &unet_spec("reg1")),
        }
    }

    /// `[N, 8, D, h, w]` correlation -> `[N, 8, D, h, w]` latent volume (D, h, w even). Takes
    /// the volume by value: in eval it is freed once the first block has read it.
    pub fn forward_t(&self, volume: Tensor, train: bool, kernels: Kernels) -> Tensor {
        self.unet.forward_last(volume, train, kernels)
    }
}

/// `reg_pair`: one Conv3d 8->1 giving the pair score volume.
#[derive(Debug)]
pub struct PairScore {
    final_conv: Conv,
}

impl PairScore {
    /// At `p` (`p/final_conv`).
    pub fn new(p: &nn::Path) -> Self {
        PairScore {
            final_conv: score_head(p),
        }
    }

    /// `[N, 8, D, h, w]` latent -> `[N, D, h, w]` score (higher = more probable).
    pub fn forward(&self, latent: &Tensor, kernels: Kernels) -> Tensor {
        self.final_conv.forward(latent, kernels).squeeze_dim(1)
    }
}

/// `reg_fuse`: the same UNet shape with its own weights, then Conv3d 8->1.
#[derive(Debug)]
pub struct FusedRegularizer {
    unet: UNet,
    final_conv: Conv,
}

impl FusedRegularizer {
    /// At `p` (`p/unet/enc_blocks/reg24_0`, ..., `p/final_conv`).
    pub fn new(p: &nn::Path) -> Self {
        FusedRegularizer {
            unet: UNet::new(&(p / "unet"), &unet_spec("reg2")),
            final_conv: score_head(p),
        }
    }

    /// `[N, 8, D, h, w]` fused volume -> `[N, D, h, w]` score.
    pub fn forward_t(&self, fused: Tensor, train: bool, kernels: Kernels) -> Tensor {
        let x = self.unet.forward_last(fused, train, kernels);
        self.final_conv.forward(&x, kernels).squeeze_dim(1)
    }
}
