//! Building blocks shared by the 2D feature net and the 3D regularisers (the official
//! `nn_utils.py`):
//! bias-free convolutions, BatchNorm, the ResNet BasicBlock, `_make_layer` and the generic UNet.
//!
//! Every block works for 2D (NCHW) and 3D (NCDHW) inputs alike: [`Dim`] only decides the kernel
//! rank, libtorch's `convolution` and `batch_norm` handle both.
//!
//! Layout: in eval mode on the CPU the network keeps its activations channels-last (NHWC / NDHWC
//! strides, see [`channels_last`] and [`EvalLayout`]); every op here preserves its input's layout.
//! oneDNN runs the 8- and 16-channel 3D convolutions faster on channels-last input (it needs no
//! reorder to its blocked format; docs/performance.md has the figures). Training stays NCDHW:
//! libtorch's channels-last batch-statistics BatchNorm is less accurate in float32 (its weight
//! gradient further from float64 on a low-variance volume).
use tch::nn::{self, Init};
use tch::{Device, Kind, Tensor};

use super::winograd::{self, Epilogue};

/// The memory layout of the activations in eval mode (training is always contiguous).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum EvalLayout {
    /// Channels-last on the CPU, where it was measured faster (module docs); contiguous on any
    /// other device, the official layout.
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

/// Whether `x` (`[N, C, ...]`, C > 1) has channels-last strides (channels contiguous).
pub fn is_channels_last(x: &Tensor) -> bool {
    x.dim() >= 4 && x.size()[1] > 1 && x.stride()[1] == 1
}

/// `x` (`[N, C, H, W]` or `[N, C, D, H, W]`) with channels-last strides: the same shape and
/// values, channels contiguous in memory. Free when `x` already is.
pub fn channels_last(x: &Tensor) -> Tensor {
    match x.dim() {
        4 => x.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]),
        5 => x
            .permute([0, 2, 3, 4, 1])
            .contiguous()
            .permute([0, 4, 1, 2, 3]),
        _ => x.shallow_clone(),
    }
}

/// An uninitialised `[N, C, ...]` tensor, with channels-last strides when `channels_last`.
pub fn empty(size: &[i64], channels_last: bool, opts: (Kind, Device)) -> Tensor {
    let rank = size.len();
    if !channels_last || rank < 3 {
        return Tensor::empty(size, opts);
    }
    // Stored as [N, ..., C], viewed as [N, C, ...].
    let stored: Vec<i64> = [size[0]]
        .into_iter()
        .chain(size[2..].iter().copied())
        .chain([size[1]])
        .collect();
    let order: Vec<i64> = [0, rank as i64 - 1]
        .into_iter()
        .chain(1..rank as i64 - 1)
        .collect();
    Tensor::empty(stored, opts).permute(order)
}

/// ReLU, in place when `x` is a temporary that autograd does not need (eval mode, no gradient).
pub(super) fn relu(x: Tensor) -> Tensor {
    if x.requires_grad() {
        x.relu()
    } else {
        let mut x = x;
        let _ = x.relu_();
        x
    }
}

/// `a + b`, in place in `a` when autograd needs neither (eval mode, no gradient); `b` may
/// broadcast onto `a`.
pub(super) fn add(a: Tensor, b: &Tensor) -> Tensor {
    if a.requires_grad() || b.requires_grad() {
        a + b
    } else {
        let mut a = a;
        let _ = a.g_add_(b);
        a
    }
}

/// `relu(a + b)`, in place in `a` in one pass when autograd needs neither (eval mode, no
/// gradient) on float32 CPU tensors (libtorch's kernel has no bfloat16 variant):
/// libtorch's `_add_relu_` computes the same float32 sum and clamp (15 % less time
/// than the add and the ReLU as two passes over an 8-channel volume at 1/2 of 1920x1056). It
/// differs only on values that are not finite: it clamps +inf to the largest float.
pub(super) fn add_relu(a: Tensor, b: &Tensor) -> Tensor {
    let one_pass = a.kind() == Kind::Float
        && b.kind() == Kind::Float
        && a.device() == Device::Cpu
        && a.size() == b.size()
        && !(a.requires_grad() || b.requires_grad());
    if one_pass {
        let mut a = a;
        let _ = a.internal_add_relu_(b);
        a
    } else {
        relu(add(a, b))
    }
}

/// `out` followed by `then` as libtorch operations ([`relu`], [`add_relu`]).
fn finish(out: Tensor, then: Epilogue) -> Tensor {
    match then {
        Epilogue::Nothing => out,
        Epilogue::Relu => relu(out),
        Epilogue::AddRelu(residual) => add_relu(out, residual),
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
    stride: Vec<i64>,
    padding: Vec<i64>,
    output_padding: Vec<i64>,
    transposed: bool,
    groups: i64,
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
            stride: vec![spec.stride; r],
            padding: vec![spec.padding; r],
            output_padding: vec![spec.transposed_output_padding.unwrap_or(0); r],
            transposed,
            groups: 1,
        }
    }

    /// Applies the convolution to `[N, C, (D,) H, W]`.
    pub fn forward(&self, x: &Tensor) -> Tensor {
        self.apply(x, &self.weight, None, Epilogue::Nothing)
    }

    /// The convolution followed by `bn`: with batch statistics when `train`; in eval mode BN is
    /// an affine map per output channel, folded into the weights and a bias (one pass over the
    /// output instead of two).
    pub fn forward_bn(&self, x: &Tensor, bn: &BatchNorm, train: bool) -> Tensor {
        self.forward_bn_then(x, bn, Epilogue::Nothing, train)
    }

    /// [`Conv::forward_bn`] then `then` (a ReLU, or the residual's add and a ReLU): in the
    /// convolution's own pass where [`winograd::conv3d`] runs it, as libtorch operations after
    /// it otherwise.
    pub fn forward_bn_then(
        &self,
        x: &Tensor,
        bn: &BatchNorm,
        then: Epilogue,
        train: bool,
    ) -> Tensor {
        if train || self.transposed {
            return finish(bn.forward_t(&self.forward(x), train), then);
        }
        let (scale, shift) = bn.eval_affine();
        let mut shape = vec![1i64; self.weight.dim()];
        shape[0] = -1;
        self.apply(
            x,
            &(&self.weight * scale.view(shape.as_slice())),
            Some(&shift),
            then,
        )
    }

    /// The weight and bias are cast to the kind of `x` (bfloat16 inference: the variables stay
    /// float32, the small cast per call is cheaper than keeping a second copy).
    fn apply(&self, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>, then: Epilogue) -> Tensor {
        let kind = x.kind();
        let (cast_w, cast_b);
        let (weight, bias) = if weight.kind() == kind {
            (weight, bias)
        } else {
            cast_w = weight.to_kind(kind);
            cast_b = bias.map(|b| b.to_kind(kind));
            (&cast_w, cast_b.as_ref())
        };
        if self.runs_as_winograd(x, weight, bias, then) {
            let threads = tch::get_num_threads().max(1) as usize;
            return winograd::conv3d(x, weight, bias, then, threads);
        }
        let out = if self.runs_as_depth_taps(x) {
            self.forward_depth_taps(x, weight, bias)
        } else if self.should_split(x) {
            self.forward_split(x, weight, bias)
        } else {
            self.convolve(x, weight, bias, &self.padding)
        };
        finish(out, then)
    }

    /// Whether `x` goes through [`Conv::forward_depth_taps`]: a 3x3x3 stride-1 pad-1
    /// convolution to one channel (the score heads) of a float32 channels-last volume on the
    /// CPU. oneDNN vectorises such a convolution over its output channels, so with one channel it
    /// uses one lane in eight and costs as much as an 8-channel one (docs/performance.md).
    fn runs_as_depth_taps(&self, x: &Tensor) -> bool {
        let w = self.weight.size();
        !self.transposed
            && self.groups == 1
            && w.len() == 5
            && w[0] == 1
            && w[2..] == [3, 3, 3]
            && self.stride == [1, 1, 1]
            && self.padding == [1, 1, 1]
            && x.device() == Device::Cpu
            && x.kind() == Kind::Float
            && x.size()[0] == 1
            && is_channels_last(x)
    }

    /// Whether `x` goes through [`winograd::conv3d`]: a 3x3x3 stride-1 pad-1 convolution of the
    /// regularisers' 8- and 16-channel layers on a float32 channels-last volume on an AVX2 CPU,
    /// in eval without gradient (`winograd::applies`): 0.5-0.8x of oneDNN's time there.
    fn runs_as_winograd(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        then: Epilogue,
    ) -> bool {
        !self.transposed
            && self.groups == 1
            && self.stride.iter().all(|&s| s == 1)
            && self.padding.iter().all(|&p| p == 1)
            && winograd::applies(x, weight, bias, then)
    }

    /// The one-channel 3x3x3 convolution of `x` `[1, C, D, H, W]` (channels-last) as a 2D
    /// convolution of its D slices to three channels, one per depth tap, whose outputs are added
    /// to the neighbouring output slices: slice `s` gives `out[s + 1]` its tap 0, `out[s]` its
    /// tap 1 and `out[s - 1]` its tap 2. The slices of a channels-last volume are already a
    /// channels-last 2D batch `[D, C, H, W]` (a view), and three output channels fill three
    /// lanes in eight: 1.6-2x faster at the network's sizes. The slices go in chunks of at most
    /// [`DEPTH_TAP_CHUNK_BYTES`] of taps, so the only memory beyond the output is one small
    /// chunk. The same products, summed in another order (float32 rounding apart). Autograd
    /// follows it, but training's NCDHW volumes never take it. Returns `[1, 1, D, H, W]`,
    /// contiguous.
    fn forward_depth_taps(&self, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Tensor {
        let s = x.size();
        let (c, d, h, w) = (s[1], s[2], s[3], s[4]);
        let slices = x.permute([0, 2, 1, 3, 4]).reshape([d, c, h, w]);
        // [1, C, kd, kh, kw] -> [kd, C, kh, kw].
        let taps = weight.select(0, 0).permute([1, 0, 2, 3]).contiguous();
        let per_slice = 3 * h * w * x.kind().elt_size_in_bytes() as i64;
        let chunk = (DEPTH_TAP_CHUNK_BYTES / per_slice.max(1)).clamp(1, d.max(1));
        let mut out = Tensor::zeros([d, h, w], (x.kind(), x.device()));
        for first in (0..d).step_by(chunk as usize) {
            let k = chunk.min(d - first);
            let y =
                slices
                    .narrow(0, first, k)
                    .conv2d(&taps, None::<Tensor>, [1, 1], [1, 1], [1, 1], 1); // [k, 3, H, W]
            let _ = out.narrow(0, first, k).g_add_(&y.select(1, 1));
            // Tap 0 of slices first.. goes to first + 1.., except past the last slice.
            let n = k.min(d - 1 - first);
            if n > 0 {
                let _ = out
                    .narrow(0, first + 1, n)
                    .g_add_(&y.select(1, 0).narrow(0, 0, n));
            }
            // Tap 2 of slices max(first, 1).. goes to one slice earlier.
            let from = first.max(1);
            let n = first + k - from;
            if n > 0 {
                let _ =
                    out.narrow(0, from - 1, n)
                        .g_add_(&y.select(1, 2).narrow(0, from - first, n));
            }
        }
        if let Some(bias) = bias {
            let _ = out.g_add_(bias);
        }
        out.view([1, 1, d, h, w])
    }

    fn convolve(
        &self,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        padding: &[i64],
    ) -> Tensor {
        let dilation = vec![1i64; self.stride.len()];
        x.convolution(
            weight,
            bias,
            self.stride.as_slice(),
            padding,
            dilation.as_slice(),
            self.transposed,
            self.output_padding.as_slice(),
            self.groups,
        )
    }

    /// libtorch runs a batch-1 3D (transposed) convolution on the CPU on oneDNN only when
    /// N·C·D·H > 20480, otherwise on a much slower native path (docs/performance.md). The
    /// 16-channel half-resolution layers of the 3D UNets sit just under that line, so such inputs
    /// are cut into two halves along H (with the rows each half's outputs need) and run as a
    /// batch of 2: the same arithmetic, on the fast path.
    fn should_split(&self, x: &Tensor) -> bool {
        let s = x.size();
        if x.device() != Device::Cpu || s.len() != 5 || s[0] != 1 || s[1] * s[2] * s[3] > 20480 {
            return false;
        }
        let k = self.weight.size()[2];
        if self.transposed {
            // Only the UNet's exact doubling deconvolution.
            k == 3
                && self.stride[1] == 2
                && self.padding[1] == 1
                && self.output_padding[1] == 1
                && s[3] % 2 == 0
                && s[3] >= 2
        } else {
            let out_h = (s[3] + 2 * self.padding[1] - k) / self.stride[1] + 1;
            out_h % 2 == 0 && out_h >= 2
        }
    }

    fn forward_split(&self, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Tensor {
        let h = x.size()[3];
        let mut padding = self.padding.clone();
        if self.transposed {
            // out[2m] and out[2m+1] need in[m] and in[m+1]: the top half of the output needs
            // input rows [0, h/2], the bottom half [h/2, h) plus the zero row past the end.
            let half = h / 2;
            let top = x.narrow(3, 0, half + 1);
            let bottom = x.narrow(3, half, half).constant_pad_nd([0, 0, 0, 1]);
            let halves = Tensor::cat(&[top, bottom], 0);
            let out = self.convolve(&halves, weight, bias, &padding); // [2, C, D', h + 2, W']
            let out = out.narrow(3, 0, h);
            Tensor::cat(&[out.narrow(0, 0, 1), out.narrow(0, 1, 1)], 3)
        } else {
            let (k, stride, pad) = (self.weight.size()[2], self.stride[1], self.padding[1]);
            let out_h = (h + 2 * pad - k) / stride + 1;
            let half = out_h / 2;
            // Pad H explicitly; each half needs (half - 1)·stride + k padded rows.
            let xp = x.constant_pad_nd([0, 0, pad, pad]);
            let rows = (half - 1) * stride + k;
            let top = xp.narrow(3, 0, rows);
            let bottom = xp.narrow(3, half * stride, rows);
            padding[1] = 0;
            let halves = Tensor::cat(&[top, bottom], 0);
            let out = self.convolve(&halves, weight, bias, &padding); // [2, C, D', half, W']
            Tensor::cat(&[out.narrow(0, 0, 1), out.narrow(0, 1, 1)], 3)
        }
    }
}

/// The most bytes of depth taps [`Conv::forward_depth_taps`] computes at once.
const DEPTH_TAP_CHUNK_BYTES: i64 = 16 << 20;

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
/// conv3x3(stride) -> BN -> ReLU -> conv3x3 -> BN,
/// plus the input (or its 1x1 `downsample` projection), then ReLU.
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
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let mid = self
            .conv1
            .forward_bn_then(x, &self.bn1, Epilogue::Relu, train);
        // The residual is ready before the second convolution, whose pass adds it (a
        // projection's residual is at the block's output resolution: 1/8 of the input volume
        // for the strided block).
        let residual = match &self.downsample {
            Some((conv, bn)) => conv.forward_bn(x, bn, train),
            None => x.shallow_clone(),
        };
        self.conv2
            .forward_bn_then(&mid, &self.bn2, Epilogue::AddRelu(&residual), train)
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
    pub fn forward_t(&self, x: &Tensor, train: bool) -> Tensor {
        let mut x = x.shallow_clone();
        for b in &self.blocks {
            x = b.forward_t(&x, train);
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
/// names
/// `{prefix}{scale}_{index}` under `enc_blocks` and `dec_blocks`.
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
    pub fn forward_t(&self, x: Tensor, train: bool) -> Vec<Tensor> {
        self.run(x, train, true)
    }

    /// The finest output only (multi_scale = 1); drops the coarser ones as soon as possible.
    pub fn forward_last(&self, x: Tensor, train: bool) -> Tensor {
        self.run(x, train, false)
            .pop()
            .expect("a UNet has an output")
    }

    /// [`UNet::forward_t`]; without `keep_coarse` only the finest output is kept. Every
    /// intermediate is dropped as soon as it is used: in eval the peak of a full-resolution
    /// decoder level is then its concatenation and its output, not also the upsampled input, the
    /// skip and the network's input (in training autograd keeps them whatever is dropped here).
    ///
    /// In eval, for a skip of at least [`EARLY_CONCAT_BYTES`], the first (coarsest) decoder
    /// level's concatenation is built early: as soon as
    /// the bottom is computed its skip is copied into the second half of the concatenation
    /// buffer and freed, and the upsampled map is copied into the first half when it is ready.
    /// The buffer holds the same values with the same strides as `Tensor::cat` would give (the
    /// fuse convolution's input is the same to the bit) and the copies are the two that the
    /// concatenation makes, but the skip, the upsampled map and the buffer are never alive at
    /// once (for the 3D regularisers, whose only level this is, one full-resolution volume
    /// less: 260 MB at 1920x1056 with 16 hypotheses).
    fn run(&self, x: Tensor, train: bool, keep_coarse: bool) -> Vec<Tensor> {
        let mut skips = Vec::with_capacity(self.encoder.len());
        let mut x = x;
        for level in &self.encoder {
            x = level.forward_t(&x, train);
            skips.push(x.shallow_clone());
        }
        // The bottom is not a skip connection of any decoder level.
        skips.pop();
        // A convolution's output is contiguous or channels-last, the layouts `empty` makes.
        let early_fits = |s: &Tensor| {
            bytes(s) >= EARLY_CONCAT_BYTES && (s.is_contiguous() || is_channels_last(s))
        };
        let mut early = (!train && skips.last().is_some_and(early_fits))
            .then(|| EarlyConcat::new(skips.pop().expect("checked above")));
        let mut outputs = Vec::with_capacity(self.decoder.len() + 1);
        for level in &self.decoder {
            // The bottom, then each decoder output but the last (pushed below).
            if keep_coarse {
                outputs.push(x.shallow_clone());
            }
            let up = level.upsample.forward(&x);
            drop(x);
            let joined = match early.take() {
                Some(buffer) => buffer.join(up),
                None => {
                    let skip = skips.pop().expect("one skip per decoder level");
                    Tensor::cat(&[up, skip], 1)
                }
            };
            x = level.fuse.forward(&joined);
            drop(joined);
            if let Some(refine) = &level.refine {
                x = refine.forward_t(&x, train);
            }
        }
        outputs.push(x);
        outputs
    }
}

/// The skip size from which [`UNet::run`] builds its first concatenation early. For every skip
/// (the small ones included) it cost 1.04x the time at 640x512 with 4 sources (the two copies
/// into halves of the buffer against `Tensor::cat`'s one kernel); from 16 MiB the time there is
/// unchanged within noise and the peak RSS falls 0.89 -> 0.83 GiB, and at 1920x1056 with 7
/// sources 3.24 -> 2.82 GiB. From 32 MiB the latter stayed at 3.24 GiB: the feature net's
/// coarsest level (31 MiB per view there) matters to how jemalloc reuses the heap afterwards.
const EARLY_CONCAT_BYTES: i64 = 16 << 20;

/// The bytes of a tensor's elements.
fn bytes(t: &Tensor) -> i64 {
    t.numel() as i64 * t.kind().elt_size_in_bytes() as i64
}

/// A decoder level's concatenation `[up, skip]` along the channels, filled before `up` exists
/// (see [`UNet::run`]): the buffer, the skip already in its second half.
struct EarlyConcat(Tensor);

impl EarlyConcat {
    /// Moves `skip` `[N, C, ...]` (contiguous or channels-last) into a `[N, 2C, ...]` buffer
    /// laid out as the concatenation of two tensors of its layout would be (a decoder level's
    /// upsampled map has as many channels as its skip, and the skip's layout: the
    /// deconvolution keeps its input's).
    fn new(skip: Tensor) -> Self {
        let mut size = skip.size();
        let c = size[1];
        size[1] *= 2;
        let buffer = empty(&size, is_channels_last(&skip), (skip.kind(), skip.device()));
        buffer.narrow(1, c, c).copy_(&skip);
        EarlyConcat(buffer)
    }

    /// The concatenation `[up, skip]` (`Tensor::cat` where `up` does not match the buffer's
    /// first half in shape, kind or layout).
    fn join(self, up: Tensor) -> Tensor {
        let buffer = self.0;
        let c = buffer.size()[1] / 2;
        let mut first = buffer.narrow(1, 0, c);
        let cl = is_channels_last(&buffer);
        let same_layout = if cl {
            is_channels_last(&up)
        } else {
            up.is_contiguous() && !is_channels_last(&up)
        };
        if up.size() == first.size() && up.kind() == buffer.kind() && same_layout {
            first.copy_(&up);
            buffer
        } else {
            Tensor::cat(&[up, buffer.narrow(1, c, c)], 1)
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::{Device, Kind};

    /// The early concatenation equals `Tensor::cat` in values and strides, for contiguous and
    /// channels-last maps and volumes, and where the upsampled map's layout differs.
    #[test]
    fn early_concat_equals_cat() {
        tch::manual_seed(3);
        let opts = (Kind::Float, Device::Cpu);
        for size in [vec![1, 8, 6, 10], vec![2, 8, 4, 6, 10]] {
            for cl in [false, true] {
                let make = || {
                    let t = Tensor::randn(&size, opts);
                    if cl {
                        channels_last(&t)
                    } else {
                        t
                    }
                };
                let (up, skip) = (make(), make());
                let want = Tensor::cat(&[up.shallow_clone(), skip.shallow_clone()], 1);
                let got = EarlyConcat::new(skip).join(up);
                assert_eq!(got.size(), want.size());
                assert_eq!(got.stride(), want.stride(), "{size:?}, channels-last {cl}");
                assert!(got.equal(&want));
                // An upsampled map of the other layout falls back to the concatenation.
                let skip = make();
                let other = if cl {
                    Tensor::randn(&size, opts)
                } else {
                    channels_last(&Tensor::randn(&size, opts))
                };
                let want = Tensor::cat(&[other.shallow_clone(), skip.shallow_clone()], 1);
                let got = EarlyConcat::new(skip).join(other);
                assert_eq!(
                    got.stride(),
                    want.stride(),
                    "{size:?}, mixed, channels-last {cl}"
                );
                assert!(got.equal(&want));
            }
        }
    }

    /// `empty` has the requested shape, with the strides `channels_last` gives (or contiguous).
    #[test]
    fn empty_has_the_shape_and_layout_asked_for() {
        let opts = (Kind::Float, Device::Cpu);
        for size in [vec![2, 8, 3, 4], vec![2, 8, 3, 4, 5]] {
            let cl = empty(&size, true, opts);
            assert_eq!(cl.size(), size);
            assert!(is_channels_last(&cl));
            assert_eq!(
                cl.stride(),
                channels_last(&Tensor::zeros(&size, opts)).stride()
            );
            let plain = empty(&size, false, opts);
            assert_eq!(plain.size(), size);
            assert!(plain.is_contiguous() && !is_channels_last(&plain));
        }
    }

    /// In eval mode the BN-folded convolution equals convolution then BatchNorm with random
    /// running statistics, in 2D and 3D, on the plain and on the H-split path.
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
            assert_eq!(conv.should_split(&x), i == 1, "case {i}");
            let folded = conv.forward_bn(&x, &bn, false);
            let plain = bn.forward_t(&conv.forward(&x), false);
            let d = f64::try_from((folded - plain).abs().max()).unwrap();
            assert!(d < 1e-5, "case {i}: {d}");
        }
    }

    /// The score heads' one-channel convolution as depth taps gives the 3D convolution, with and
    /// without a bias, for one and several depths, and only channels-last float32 volumes on
    /// the CPU take that path.
    #[test]
    fn depth_taps_equal_the_one_channel_convolution() {
        tch::manual_seed(11);
        let vs = nn::VarStore::new(Device::Cpu);
        let conv = Conv::new(&vs.root(), Dim::Three, 8, 1, ConvSpec::new(3, 1, 1));
        for (i, shape) in [
            [1, 8, 1, 6, 7],
            [1, 8, 2, 5, 9],
            [1, 8, 16, 12, 20],
            // 1.5 MiB of taps per slice: chunks of 10 slices, the last one of 3.
            [1, 8, 23, 512, 256],
        ]
        .into_iter()
        .enumerate()
        {
            let x = channels_last(&Tensor::randn(shape, (Kind::Float, Device::Cpu)));
            let bias = Tensor::randn([1], (Kind::Float, Device::Cpu));
            assert!(conv.runs_as_depth_taps(&x), "case {i}");
            assert!(!conv.runs_as_depth_taps(&x.contiguous()), "case {i}");
            assert!(
                !conv.runs_as_depth_taps(&x.to_kind(Kind::Double)),
                "case {i}"
            );
            for b in [None, Some(&bias)] {
                let taps = conv.forward_depth_taps(&x, &conv.weight, b);
                let plain = conv.convolve(&x, &conv.weight, b, &conv.padding);
                assert_eq!(taps.size(), plain.size(), "case {i}");
                assert!(taps.is_contiguous(), "case {i}");
                let scale = f64::try_from(plain.abs().max()).unwrap();
                let d = f64::try_from((&taps - &plain).abs().max()).unwrap();
                assert!(d < 1e-6 * scale.max(1.0), "case {i}: {d}");
            }
        }
        let wide = Conv::new(
            &(vs.root() / "wide"),
            Dim::Three,
            8,
            8,
            ConvSpec::new(3, 1, 1),
        );
        let x = channels_last(&Tensor::randn([1, 8, 4, 6, 6], (Kind::Float, Device::Cpu)));
        assert!(!wide.runs_as_depth_taps(&x));
    }

    /// The one-pass `add_relu` gives the add and the ReLU bit for bit on finite values, and
    /// works in place only without autograd.
    #[test]
    fn add_relu_equals_add_then_relu() {
        tch::manual_seed(2);
        let opts = (Kind::Float, Device::Cpu);
        let a = channels_last(&Tensor::randn([1, 8, 3, 5, 7], opts));
        let b = Tensor::randn([1, 8, 3, 5, 7], opts);
        let expected = (&a + &b).relu();
        assert!(add_relu(a.copy(), &b).equal(&expected));
        let leaf = a.copy().set_requires_grad(true);
        let out = add_relu(leaf.shallow_clone(), &b);
        assert!(out.requires_grad());
        out.sum(Kind::Float).backward();
        let grad = leaf.grad();
        assert!(grad.equal(&(&a + &b).gt(0.0).to_kind(Kind::Float)));
    }

    /// The H-split of small batch-1 3D convolutions gives the unsplit result.
    #[test]
    fn split_convolutions_equal_the_plain_ones() {
        tch::manual_seed(3);
        let vs = nn::VarStore::new(Device::Cpu);
        let cases = [
            (16, 16, ConvSpec::new(3, 1, 1), [1, 16, 8, 16, 20]),
            (8, 16, ConvSpec::new(3, 2, 1), [1, 8, 8, 16, 20]),
            (8, 16, ConvSpec::new(1, 2, 0), [1, 8, 8, 16, 20]),
            (16, 8, ConvSpec::deconv3x3(), [1, 16, 4, 8, 10]),
        ];
        for (i, (cin, cout, spec, shape)) in cases.into_iter().enumerate() {
            let conv = Conv::new(&(vs.root() / i), Dim::Three, cin, cout, spec);
            let x = Tensor::randn(shape, (Kind::Float, Device::Cpu));
            assert!(conv.should_split(&x), "case {i}");
            let split = conv.forward(&x);
            let plain = conv.convolve(&x, &conv.weight, None, &conv.padding);
            assert_eq!(split.size(), plain.size(), "case {i}");
            let d = f64::try_from((split - plain).abs().max()).unwrap();
            assert!(d < 1e-5, "case {i}: {d}");
        }
    }
}
