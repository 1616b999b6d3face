//! Building blocks shared by the 2D feature net and the 3D regularisers (the official
//! `nn_utils.py`): bias-free convolutions, BatchNorm, the ResNet BasicBlock, `_make_layer` and
//! the generic UNet.
//!
//! Every block works for 2D (NCHW) and 3D (NCDHW) inputs alike: [`Dim`] only decides the kernel
//! rank, libtorch's `convolution` and `batch_norm` handle both. Each forward pass takes the
//! network's [`Kernels`], which run the convolutions (libtorch's, or the crate's CPU kernels).
//!
//! Layout: in eval mode on the CPU the network keeps its activations channels-last (NHWC / NDHWC
//! strides, see [`EvalLayout`]); every op here preserves its input's layout (libtorch's CPU
//! convolutions run channels-last input without a reorder). Training stays NCDHW: libtorch's
//! channels-last batch-statistics BatchNorm is less accurate in float32.
use tch::nn::{self, Init};
use tch::{Device, Tensor};

use crate::kernels::{ConvGeometry, Epilogue, Kernels};

/// The memory layout of the activations in eval mode (training is always contiguous).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum EvalLayout {
    /// Channels-last on the CPU (module docs); contiguous on any other device, the official
    /// layout.
    #[default]
    Auto,
    /// Channels-last on every device.
    ChannelsLast,
    /// NCHW / NCDHW as in the official code.
    Contiguous,
}

impl EvalLayout {
    /// Whether eval-mode activations on `device` are channels-last.
    pub fn channels_last_on(self, device: Device) -> bool {
        match self {
            EvalLayout::Auto => device == Device::Cpu,
            EvalLayout::ChannelsLast => true,
            EvalLayout::Contiguous => false,
        }
    }
}

/// Spatial rank of a block: 2 (images) or 3 (cost volumes).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Dim {
    /// NCHW.
    Two,
    /// NCDHW.
    Three,
}

impl Dim {
    fn rank(self) -> usize {
        match self {
            Dim::Two => 2,
            Dim::Three => 3,
        }
    }
}

/// A bias-free convolution or transposed convolution with a square/cubic kernel.
///
/// Weight layout is PyTorch's: `[out, in, k..]`, transposed `[in, out, k..]`. Initialised
/// xavier-uniform as the official training script does (the official `train.py`).
#[derive(Debug)]
pub struct Conv {
    /// The weight tensor (a VarStore variable named `weight`).
    pub weight: Tensor,
    geometry: ConvGeometry,
}

/// Geometry of a [`Conv`].
#[derive(Clone, Copy, Debug)]
pub struct ConvSpec {
    /// Kernel size along every axis.
    pub kernel: i64,
    /// Stride along every axis.
    pub stride: i64,
    /// Zero padding along every axis.
    pub padding: i64,
    /// Transposed convolution with this output padding (None: ordinary convolution).
    pub transposed_output_padding: Option<i64>,
}

impl ConvSpec {
    /// `k`x`k` kernel, stride `s`, padding `pad`.
    pub const fn new(kernel: i64, stride: i64, padding: i64) -> Self {
        ConvSpec {
            kernel,
            stride,
            padding,
            transposed_output_padding: None,
        }
    }
    /// The 3x3 stride-2 upsampling deconvolution of the UNet decoders (exactly doubles the size).
    pub const fn deconv3x3() -> Self {
        ConvSpec {
            kernel: 3,
            stride: 2,
            padding: 1,
            transposed_output_padding: Some(1),
        }
    }
}

impl Conv {
    /// A conv `cin -> cout` at `p / "weight"`.
    pub fn new(p: &nn::Path, dim: Dim, cin: i64, cout: i64, spec: ConvSpec) -> Self {
        let r = dim.rank();
        let transposed = spec.transposed_output_padding.is_some();
        let mut shape = if transposed {
            vec![cin, cout]
        } else {
            vec![cout, cin]
        };
        shape.extend(std::iter::repeat_n(spec.kernel, r));
        let receptive = spec.kernel.pow(r as u32);
        // torch.nn.init.xavier_uniform_: bound = sqrt(6 / (fan_in + fan_out)).
        let bound = (6.0 / ((cin + cout) * receptive) as f64).sqrt();
        let weight = p.var(
            "weight",
            &shape,
            Init::Uniform {
                lo: -bound,
                up: bound,
            },
        );
        Conv {
            weight,
            geometry: ConvGeometry {
                stride: vec![spec.stride; r],
                padding: vec![spec.padding; r],
                output_padding: vec![spec.transposed_output_padding.unwrap_or(0); r],
                transposed,
                groups: 1,
            },
        }
    }

    /// Applies the convolution to `[N, C, (D,) H, W]`.
    pub fn forward(&self, x: &Tensor, kernels: Kernels) -> Tensor {
        self.apply(x, &self.weight, None, Epilogue::Nothing, kernels)
    }

    /// The convolution followed by `bn`: with batch statistics when `train`; in eval mode BN is
    /// an affine map per output channel, folded into the weights and a bias (one pass over the
    /// output instead of two).
    pub fn forward_bn(&self, x: &Tensor, bn: &BatchNorm, train: bool, kernels: Kernels) -> Tensor {
        self.forward_bn_then(x, bn, Epilogue::Nothing, train, kernels)
    }

    /// [`Conv::forward_bn`] then `then` (a ReLU, or the residual's add and a ReLU), in the
    /// convolution's own pass where the kernels can.
    pub fn forward_bn_then(
        &self,
        x: &Tensor,
        bn: &BatchNorm,
        then: Epilogue,
        train: bool,
        kernels: Kernels,
    ) -> Tensor {
        if train || self.geometry.transposed {
            let out = bn.forward_t(&self.forward(x, kernels), train);
            return kernels.epilogue(out, then);
        }
        let (scale, shift) = bn.eval_affine();
        let mut shape = vec![1i64; self.weight.dim()];
        shape[0] = -1;
        self.apply(
            x,
            &(&self.weight * scale.view(shape.as_slice())),
            Some(&shift),
            then,
            kernels,
        )
    }

    /// The weight and bias are cast to the kind of `x` (bfloat16 inference: the variables stay
    /// float32, the small cast per call is cheaper than keeping a second copy).
    fn apply(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        then: Epilogue,
        kernels: Kernels,
    ) -> Tensor {
        let kind = x.kind();
        let (cast_w, cast_b);
        let (weight, bias) = if weight.kind() == kind {
            (weight, bias)
        } else {
            cast_w = weight.to_dtype(kind, false, false);
            cast_b = bias.map(|b| b.to_dtype(kind, false, false));
            (&cast_w, cast_b.as_ref())
        };
        kernels.conv(&self.geometry, x, weight, bias, then)
    }
}

/// PyTorch's BatchNorm ε.
const BN_EPS: f64 = 1e-5;

/// `nn.BatchNorm2d/3d` with PyTorch's defaults (eps 1e-5, momentum 0.1, affine, running stats).
///
/// Variables: `weight`, `bias` (trainable), `running_mean`, `running_var` (buffers, no gradient).
/// PyTorch's `num_batches_tracked` is not kept: with a fixed momentum it changes nothing.
#[derive(Debug)]
pub struct BatchNorm {
    weight: Tensor,
    bias: Tensor,
    running_mean: Tensor,
    running_var: Tensor,
}

impl BatchNorm {
    /// A BatchNorm over `c` channels at `p`.
    pub fn new(p: &nn::Path, c: i64) -> Self {
        BatchNorm {
            weight: p.var("weight", &[c], Init::Const(1.0)),
            bias: p.var("bias", &[c], Init::Const(0.0)),
            running_mean: p.zeros_no_train("running_mean", &[c]),
            running_var: p.ones_no_train("running_var", &[c]),
        }
    }

    /// The eval-mode map `x * scale + shift` per channel: scale = γ / sqrt(var + ε),
    /// shift = β − mean · scale, each `[C]`.
    pub fn eval_affine(&self) -> (Tensor, Tensor) {
        let scale = &self.weight * (&self.running_var + BN_EPS).rsqrt();
        let shift = &self.bias - &self.running_mean * &scale;
        (scale, shift)
    }

    /// Normalises `[N, C, ...]`: with batch statistics (and a running-stat update) when `train`,
    /// with the running statistics otherwise.
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        x.batch_norm(
            Some(&self.weight),
            Some(&self.bias),
            Some(&self.running_mean),
            Some(&self.running_var),
            train,
            0.1,
            BN_EPS,
            false,
        )
    }
}

/// The ResNet BasicBlock (`BasicBlock` and `_make_layer` in the official `nn_utils.py`):
/// conv3x3(stride) -> BN -> ReLU -> conv3x3 -> BN, plus the input (or its 1x1 `downsample`
/// projection), then ReLU.
#[derive(Debug)]
pub struct BasicBlock {
    conv1: Conv,
    bn1: BatchNorm,
    conv2: Conv,
    bn2: BatchNorm,
    downsample: Option<(Conv, BatchNorm)>,
}

impl BasicBlock {
    /// `cin -> cout` with `stride`; the projection exists iff `stride != 1 || cin != cout`.
    pub fn new(p: &nn::Path, dim: Dim, cin: i64, cout: i64, stride: i64) -> Self {
        let downsample = (stride != 1 || cin != cout).then(|| {
            let d = p / "downsample";
            (
                Conv::new(&(&d / 0), dim, cin, cout, ConvSpec::new(1, stride, 0)),
                BatchNorm::new(&(&d / 1), cout),
            )
        });
        BasicBlock {
            conv1: Conv::new(&(p / "conv1"), dim, cin, cout, ConvSpec::new(3, stride, 1)),
            bn1: BatchNorm::new(&(p / "bn1"), cout),
            conv2: Conv::new(&(p / "conv2"), dim, cout, cout, ConvSpec::new(3, 1, 1)),
            bn2: BatchNorm::new(&(p / "bn2"), cout),
            downsample,
        }
    }

    /// `[N, cin, ...] -> [N, cout, .../stride]`.
    pub fn forward_t(&self, x: &Tensor, train: bool, kernels: Kernels) -> Tensor {
        let mid = self
            .conv1
            .forward_bn_then(x, &self.bn1, Epilogue::Relu, train, kernels);
        // The residual is ready before the second convolution, whose pass adds it (a
        // projection's residual is at the block's output resolution: 1/8 of the input volume
        // for the strided block).
        let residual = match &self.downsample {
            Some((conv, bn)) => conv.forward_bn(x, bn, train, kernels),
            None => x.shallow_clone(),
        };
        self.conv2.forward_bn_then(
            &mid,
            &self.bn2,
            Epilogue::AddRelu(&residual),
            train,
            kernels,
        )
    }
}

/// `_make_layer`: `blocks` BasicBlocks named `0, 1, ...`; the first has the stride and projection.
#[derive(Debug)]
pub struct Layer {
    blocks: Vec<BasicBlock>,
}

impl Layer {
    /// `cin -> cout`, first block strided.
    pub fn new(p: &nn::Path, dim: Dim, cin: i64, cout: i64, blocks: usize, stride: i64) -> Self {
        let blocks = (0..blocks)
            .map(|i| {
                let (c, s) = if i == 0 { (cin, stride) } else { (cout, 1) };
                BasicBlock::new(&(p / i), dim, c, cout, s)
            })
            .collect();
        Layer { blocks }
    }

    /// Runs the blocks in order.
    pub fn forward_t(&self, x: &Tensor, train: bool, kernels: Kernels) -> Tensor {
        let mut x = x.shallow_clone();
        for b in &self.blocks {
            x = b.forward_t(&x, train, kernels);
        }
        x
    }
}

/// One decoder level: deconv (x2) -> concat with the skip -> conv -> optional res blocks.
/// No BN or activation after the deconv or the post-concat conv (`UNet` in the official
/// `nn_utils.py`).
#[derive(Debug)]
struct DecoderLevel {
    upsample: Conv,
    fuse: Conv,
    refine: Option<Layer>,
}

/// The generic UNet of the official code (`UNet` in the official `nn_utils.py`), with its module
/// names `{prefix}{scale}_{index}` under `enc_blocks` and `dec_blocks`.
#[derive(Debug)]
pub struct UNet {
    encoder: Vec<Layer>,
    decoder: Vec<DecoderLevel>,
}

/// Shape of a [`UNet`].
#[derive(Clone, Debug)]
pub struct UNetSpec {
    /// Input channels.
    pub in_channels: i64,
    /// BasicBlocks per encoder level.
    pub enc_blocks: usize,
    /// BasicBlocks per decoder level (0: none).
    pub dec_blocks: usize,
    /// The scale label of the first level (names only).
    pub initial_scale: i64,
    /// Channels per encoder level, finest first.
    pub filters: Vec<i64>,
    /// Name prefix (`2d`, `reg1`, `reg2`).
    pub prefix: &'static str,
    /// 2D or 3D.
    pub dim: Dim,
}

impl UNet {
    /// Builds the UNet at `p` (`p/enc_blocks/...`, `p/dec_blocks/...`).
    pub fn new(p: &nn::Path, spec: &UNetSpec) -> Self {
        let enc = p / "enc_blocks";
        let dec = p / "dec_blocks";
        let mut scale = spec.initial_scale;
        let mut index = 0;
        let mut prev = spec.in_channels;
        let mut encoder = Vec::new();
        for (i, &f) in spec.filters.iter().enumerate() {
            let name = format!("{}{}_{}", spec.prefix, scale, index);
            let stride = if i == 0 { 1 } else { 2 };
            encoder.push(Layer::new(
                &(&enc / name.as_str()),
                spec.dim,
                prev,
                f,
                spec.enc_blocks,
                stride,
            ));
            prev = f;
            scale *= 2;
            index += 1;
        }
        let mut decoder = Vec::new();
        for &f in spec.filters.iter().rev().skip(1) {
            let name = format!("{}{}_{}", spec.prefix, scale, index);
            let d = &dec / name.as_str();
            decoder.push(DecoderLevel {
                upsample: Conv::new(&(&d / 0), spec.dim, prev, f, ConvSpec::deconv3x3()),
                fuse: Conv::new(&(&d / 1), spec.dim, 2 * f, f, ConvSpec::new(3, 1, 1)),
                refine: (spec.dec_blocks > 0)
                    .then(|| Layer::new(&(&d / 2), spec.dim, f, f, spec.dec_blocks, 1)),
            });
            prev = f;
            scale /= 2;
            index += 1;
        }
        UNet { encoder, decoder }
    }

    /// Returns the bottom (coarsest encoder output) followed by every decoder output,
    /// coarse to fine: `[bottom, dec_0, dec_1, ...]`. Takes `x` by value so that, in eval, the
    /// input is freed once the first level has read it.
    pub fn forward_t(&self, x: Tensor, train: bool, kernels: Kernels) -> Vec<Tensor> {
        self.run(x, train, kernels, true)
    }

    /// The finest output only (multi_scale = 1); drops the coarser ones as soon as possible.
    pub fn forward_last(&self, x: Tensor, train: bool, kernels: Kernels) -> Tensor {
        self.run(x, train, kernels, false)
            .pop()
            .expect("a UNet has an output")
    }

    /// [`UNet::forward_t`]; without `keep_coarse` only the finest output is kept. Every
    /// intermediate is dropped as soon as it is used: in eval the peak of a full-resolution
    /// decoder level is then its concatenation and its output, not also the upsampled input, the
    /// skip and the network's input (in training autograd keeps them whatever is dropped here).
    fn run(&self, x: Tensor, train: bool, kernels: Kernels, keep_coarse: bool) -> Vec<Tensor> {
        let mut skips = Vec::with_capacity(self.encoder.len());
        let mut x = x;
        for level in &self.encoder {
            x = level.forward_t(&x, train, kernels);
            skips.push(x.shallow_clone());
        }
        // The bottom is not a skip connection of any decoder level.
        skips.pop();
        // The first decoder level's skip, which the kernels may move into its concatenation now.
        let mut first_join = skips.pop().map(|skip| kernels.decoder_join(skip, train));
        let mut outputs = Vec::with_capacity(self.decoder.len() + 1);
        for level in &self.decoder {
            // The bottom, then each decoder output but the last (pushed below).
            if keep_coarse {
                outputs.push(x.shallow_clone());
            }
            let up = level.upsample.forward(&x, kernels);
            drop(x);
            let joined = match first_join.take() {
                Some(join) => join.join(up),
                None => {
                    let skip = skips.pop().expect("one skip per decoder level");
                    Tensor::cat(&[up, skip], 1)
                }
            };
            x = level.fuse.forward(&joined, kernels);
            drop(joined);
            if let Some(refine) = &level.refine {
                x = refine.forward_t(&x, train, kernels);
            }
        }
        outputs.push(x);
        outputs
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// In eval mode the BN-folded convolution equals convolution then BatchNorm with random
    /// running statistics, in 2D and 3D, with libtorch's and the fast kernels (case 1 takes the
    /// row split).
    #[test]
    fn folded_batch_norm_equals_conv_then_bn() {
        tch::manual_seed(5);
        let vs = nn::VarStore::new(Device::Cpu);
        let cases = [
            (Dim::Two, 3, 16, ConvSpec::new(5, 2, 2), vec![2, 3, 20, 24]),
            (
                Dim::Three,
                8,
                16,
                ConvSpec::new(3, 2, 1),
                vec![1, 8, 8, 16, 20],
            ),
            (
                Dim::Three,
                8,
                8,
                ConvSpec::new(3, 1, 1),
                vec![1, 8, 8, 400, 8],
            ),
        ];
        for (i, (dim, cin, cout, spec, shape)) in cases.into_iter().enumerate() {
            let p = vs.root() / i;
            let conv = Conv::new(&(&p / "conv"), dim, cin, cout, spec);
            let bn = BatchNorm::new(&(&p / "bn"), cout);
            tch::no_grad(|| {
                let r = |lo: f64, hi: f64| {
                    Tensor::rand([cout], (Kind::Float, Device::Cpu)) * (hi - lo) + lo
                };
                for (t, v) in [
                    (&bn.weight, r(0.5, 1.5)),
                    (&bn.bias, r(-0.5, 0.5)),
                    (&bn.running_mean, r(-0.2, 0.2)),
                    (&bn.running_var, r(0.5, 2.0)),
                ] {
                    let mut t = t.shallow_clone();
                    t.copy_(&v);
                }
            });
            let x = Tensor::randn(shape.as_slice(), (Kind::Float, Device::Cpu));
            for kernels in [Kernels::Reference, Kernels::FastCpu] {
                let folded = conv.forward_bn(&x, &bn, false, kernels);
                let plain = bn.forward_t(&conv.forward(&x, Kernels::Reference), false);
                let d = f64::try_from((folded - plain).abs().max()).unwrap();
                assert!(d < 1e-5, "case {i}, {kernels:?}: {d}");
            }
        }
    }
}
