//! `FeatExt` (the official `model_cas.py`): a 5x5/s2 stem, a 2D ResNet-UNet and three bias-free
//! 3x3 heads giving 32-channel features at 1/8, 1/4 and 1/2 of the input resolution.
use tch::nn;
use tch::Tensor;

use super::blocks::{BatchNorm, Conv, ConvSpec, Dim, UNet, UNetSpec};
use crate::kernels::{Epilogue, Kernels};

/// Channels of every output feature map.
pub const FEATURE_CHANNELS: i64 = 32;

/// The feature extractor, VarStore path `feat_ext`.
#[derive(Debug)]
pub struct FeatExt {
    init_conv: Conv,
    init_bn: BatchNorm,
    unet: UNet,
    final_conv_1: Conv,
    final_conv_2: Conv,
    final_conv_3: Conv,
}

impl FeatExt {
    /// Builds the module at `p` (`p/init_conv/{0,1}`, `p/unet/...`, `p/final_conv_{1,2,3}`).
    pub fn new(p: &nn::Path) -> Self {
        let init = p / "init_conv";
        let spec = UNetSpec {
            in_channels: 16,
            enc_blocks: 2,
            dec_blocks: 1,
            initial_scale: 2,
            filters: vec![32, 64, 128],
            prefix: "2d",
            dim: Dim::Two,
        };
        let head = |name: &str, cin| {
            Conv::new(
                &(p / name),
                Dim::Two,
                cin,
                FEATURE_CHANNELS,
                ConvSpec::new(3, 1, 1),
            )
        };
        FeatExt {
            init_conv: Conv::new(&(&init / 0), Dim::Two, 3, 16, ConvSpec::new(5, 2, 2)),
            init_bn: BatchNorm::new(&(&init / 1), 16),
            unet: UNet::new(&(p / "unet"), &spec),
            final_conv_1: head("final_conv_1", 128),
            final_conv_2: head("final_conv_2", 64),
            final_conv_3: head("final_conv_3", 32),
        }
    }

    /// `[N, 3, H, W]` (H, W multiples of 16) -> `[N, 32, H/8, W/8]`, `[N, 32, H/4, W/4]`,
    /// `[N, 32, H/2, W/2]`, in the layout of `images` (channels-last or contiguous).
    pub fn forward_t(&self, images: &Tensor, train: bool, kernels: Kernels) -> [Tensor; 3] {
        let x =
            self.init_conv
                .forward_bn_then(images, &self.init_bn, Epilogue::Relu, train, kernels); // [N, 16, H/2, W/2]
        let outs = self.unet.forward_t(x, train, kernels); // bottom H/8, dec H/4, dec H/2
        [
            self.final_conv_1.forward(&outs[0], kernels),
            self.final_conv_2.forward(&outs[1], kernels),
            self.final_conv_3.forward(&outs[2], kernels),
        ]
    }
}
