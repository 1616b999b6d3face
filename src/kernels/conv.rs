//! Convolutions: libtorch's reference operation and the CPU fast paths that replace it where an
//! input qualifies ([`super::winograd`], the depth taps of the score heads, the row split).
use tch::{Device, Kind, Tensor};

use super::layout::is_channels_last;
use super::{winograd, Epilogue, Kernels};

/// Stride, padding and kind of a convolution (the kernel size comes with its weight).
#[derive(Clone, Debug)]
pub struct ConvGeometry {
    /// Stride per spatial axis.
    pub stride: Vec<i64>,
    /// Zero padding per spatial axis.
    pub padding: Vec<i64>,
    /// Output padding per spatial axis (transposed convolutions).
    pub output_padding: Vec<i64>,
    /// A transposed convolution (weight `[in, out, k..]` instead of `[out, in, k..]`).
    pub transposed: bool,
    /// Groups of channels.
    pub groups: i64,
}

impl ConvGeometry {
    /// libtorch's `convolution` of `x` with `weight` and `bias`: the reference operation.
    pub fn convolve(&self, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Tensor {
        self.convolve_padded(x, weight, bias, &self.padding)
    }

    fn convolve_padded(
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

    /// A 3x3x3 (or 3x3) stride-1 pad-1 ordinary convolution.
    fn is_3x3_same(&self, weight: &Tensor) -> bool {
        !self.transposed
            && self.groups == 1
            && weight.size()[2..].iter().all(|&k| k == 3)
            && self.stride.iter().all(|&s| s == 1)
            && self.padding.iter().all(|&p| p == 1)
    }
}

/// [`super::Kernels::FastCpu`]'s convolution: Winograd, the depth taps or the row split where
/// the input qualifies, libtorch's otherwise, then `then`.
pub(super) fn fast(
    geometry: &ConvGeometry,
    x: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    then: Epilogue,
) -> Tensor {
    if geometry.is_3x3_same(weight) && winograd::applies(x, weight, bias, then) {
        let threads = tch::get_num_threads().max(1) as usize;
        return winograd::conv3d(x, weight, bias, then, threads);
    }
    let out = if runs_as_depth_taps(geometry, x, weight) {
        depth_taps(x, weight, bias)
    } else if should_split(geometry, x, weight) {
        split(geometry, x, weight, bias)
    } else {
        geometry.convolve(x, weight, bias)
    };
    Kernels::FastCpu.epilogue(out, then)
}

/// Whether `x` goes through [`depth_taps`]: a 3x3x3 stride-1 pad-1 convolution to one channel
/// (the score heads) of a float32 channels-last batch-1 volume on the CPU. oneDNN vectorises
/// such a convolution over its output channels, so with one channel it uses one lane in eight and
/// costs as much as an 8-channel one.
fn runs_as_depth_taps(geometry: &ConvGeometry, x: &Tensor, weight: &Tensor) -> bool {
    let w = weight.size();
    w.len() == 5
        && w[0] == 1
        && geometry.is_3x3_same(weight)
        && x.device() == Device::Cpu
        && x.kind() == Kind::Float
        && x.size()[0] == 1
        && is_channels_last(x)
}

/// The most bytes of depth taps [`depth_taps`] computes at once.
const DEPTH_TAP_CHUNK_BYTES: i64 = 16 << 20;

/// The one-channel 3x3x3 convolution of `x` `[1, C, D, H, W]` (channels-last) as a 2D
/// convolution of its D slices to three channels, one per depth tap, whose outputs are added to
/// the neighbouring output slices: slice `s` gives `out[s + 1]` its tap 0, `out[s]` its tap 1 and
/// `out[s - 1]` its tap 2. The slices of a channels-last volume are already a channels-last 2D
/// batch `[D, C, H, W]` (a view), and three output channels fill three lanes in eight. The slices
/// go in chunks of at most [`DEPTH_TAP_CHUNK_BYTES`] of taps, so the only memory beyond the
/// output is one small chunk. The same products, summed in another order (float32 rounding
/// apart); autograd follows it. Returns `[1, 1, D, H, W]`, contiguous.
fn depth_taps(x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Tensor {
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
        let y = slices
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
            let _ = out
                .narrow(0, from - 1, n)
                .g_add_(&y.select(1, 2).narrow(0, from - first, n));
        }
    }
    if let Some(bias) = bias {
        let _ = out.g_add_(bias);
    }
    out.view([1, 1, d, h, w])
}

/// The largest N·C·D·H of a batch-1 3D (transposed) convolution that libtorch's CPU dispatch
/// (`use_mkldnn` in its `Convolution.cpp`) sends to its native kernel instead of oneDNN.
const NATIVE_CONV3D_LIMIT: i64 = 20480;

/// Whether `x` goes through [`split`]: a batch-1 3D convolution at or under
/// [`NATIVE_CONV3D_LIMIT`] on the CPU (the 16-channel half-resolution layers of the 3D UNets sit
/// just under it), whose output rows split into two equal halves.
fn should_split(geometry: &ConvGeometry, x: &Tensor, weight: &Tensor) -> bool {
    let s = x.size();
    if x.device() != Device::Cpu
        || s.len() != 5
        || s[0] != 1
        || s[1] * s[2] * s[3] > NATIVE_CONV3D_LIMIT
    {
        return false;
    }
    let k = weight.size()[2];
    if geometry.transposed {
        // Only the UNet's exact doubling deconvolution.
        k == 3
            && geometry.stride[1] == 2
            && geometry.padding[1] == 1
            && geometry.output_padding[1] == 1
            && s[3] % 2 == 0
            && s[3] >= 2
    } else {
        let out_h = (s[3] + 2 * geometry.padding[1] - k) / geometry.stride[1] + 1;
        out_h % 2 == 0 && out_h >= 2
    }
}

/// The convolution of `x` as a batch of its two halves along H (each with the input rows its
/// half of the output needs), the outputs joined again: the same arithmetic.
fn split(geometry: &ConvGeometry, x: &Tensor, weight: &Tensor, bias: Option<&Tensor>) -> Tensor {
    let h = x.size()[3];
    let mut padding = geometry.padding.clone();
    if geometry.transposed {
        // out[2m] and out[2m+1] need in[m] and in[m+1]: the top half of the output needs
        // input rows [0, h/2], the bottom half [h/2, h) plus the zero row past the end.
        let half = h / 2;
        let top = x.narrow(3, 0, half + 1);
        let bottom = x.narrow(3, half, half).constant_pad_nd([0, 0, 0, 1]);
        let halves = Tensor::cat(&[top, bottom], 0);
        let out = geometry.convolve_padded(&halves, weight, bias, &padding); // [2, C, D', h + 2, W']
        let out = out.narrow(3, 0, h);
        Tensor::cat(&[out.narrow(0, 0, 1), out.narrow(0, 1, 1)], 3)
    } else {
        let (k, stride, pad) = (weight.size()[2], geometry.stride[1], geometry.padding[1]);
        let out_h = (h + 2 * pad - k) / stride + 1;
        let half = out_h / 2;
        // Pad H explicitly; each half needs (half - 1)·stride + k padded rows.
        let xp = x.constant_pad_nd([0, 0, pad, pad]);
        let rows = (half - 1) * stride + k;
        let top = xp.narrow(3, 0, rows);
        let bottom = xp.narrow(3, half * stride, rows);
        padding[1] = 0;
        let halves = Tensor::cat(&[top, bottom], 0);
        let out = geometry.convolve_padded(&halves, weight, bias, &padding); // [2, C, D', half, W']
        Tensor::cat(&[out.narrow(0, 0, 1), out.narrow(0, 1, 1)], 3)
    }
}

#[cfg(test)]
mod tests {
    use super::super::layout::channels_last;
    use super::*;

    fn geometry(stride: i64, padding: i64, transposed_output_padding: Option<i64>) -> ConvGeometry {
        ConvGeometry {
            stride: vec![stride; 3],
            padding: vec![padding; 3],
            output_padding: vec![transposed_output_padding.unwrap_or(0); 3],
            transposed: transposed_output_padding.is_some(),
            groups: 1,
        }
    }

    fn max_diff(a: &Tensor, b: &Tensor) -> f64 {
        f64::try_from((a - b).abs().max()).unwrap()
    }

    /// The score heads' one-channel convolution as depth taps gives libtorch's 3D convolution,
    /// with and without a bias, for one and several depths and chunks, and only channels-last
    /// float32 volumes on the CPU take that path.
    #[test]
    fn depth_taps_equal_the_one_channel_convolution() {
        tch::manual_seed(11);
        let opts = (Kind::Float, Device::Cpu);
        let g = geometry(1, 1, None);
        let weight = Tensor::randn([1, 8, 3, 3, 3], opts) * 0.2;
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
            let x = channels_last(&Tensor::randn(shape, opts));
            let bias = Tensor::randn([1], opts);
            assert!(runs_as_depth_taps(&g, &x, &weight), "case {i}");
            assert!(
                !runs_as_depth_taps(&g, &x.contiguous(), &weight),
                "case {i}"
            );
            assert!(
                !runs_as_depth_taps(&g, &x.to_kind(Kind::Double), &weight),
                "case {i}"
            );
            for b in [None, Some(&bias)] {
                let taps = depth_taps(&x, &weight, b);
                let plain = g.convolve(&x, &weight, b);
                assert_eq!(taps.size(), plain.size(), "case {i}");
                assert!(taps.is_contiguous(), "case {i}");
                let scale = f64::try_from(plain.abs().max()).unwrap();
                let d = max_diff(&taps, &plain);
                assert!(d < 1e-6 * scale.max(1.0), "case {i}: {d}");
            }
        }
        let wide = Tensor::randn([8, 8, 3, 3, 3], opts);
        let x = channels_last(&Tensor::randn([1, 8, 4, 6, 6], opts));
        assert!(!runs_as_depth_taps(&g, &x, &wide));
    }

    /// The H-split of small batch-1 3D convolutions gives the unsplit result, for ordinary,
    /// strided, 1x1 and transposed convolutions; larger inputs are not split.
    #[test]
    fn split_convolutions_equal_the_plain_ones() {
        tch::manual_seed(3);
        let opts = (Kind::Float, Device::Cpu);
        let cases = [
            (16, 16, 3, geometry(1, 1, None), [1, 16, 8, 16, 20]),
            (8, 16, 3, geometry(2, 1, None), [1, 8, 8, 16, 20]),
            (8, 16, 1, geometry(2, 0, None), [1, 8, 8, 16, 20]),
            (16, 8, 3, geometry(2, 1, Some(1)), [1, 16, 4, 8, 10]),
        ];
        for (i, (cin, cout, k, g, shape)) in cases.into_iter().enumerate() {
            let w = if g.transposed {
                [cin, cout, k, k, k]
            } else {
                [cout, cin, k, k, k]
            };
            let weight = Tensor::randn(w, opts) * 0.2;
            let x = Tensor::randn(shape, opts);
            assert!(should_split(&g, &x, &weight), "case {i}");
            let split = fast(&g, &x, &weight, None, Epilogue::Nothing);
            let plain = g.convolve(&x, &weight, None);
            assert_eq!(split.size(), plain.size(), "case {i}");
            let scale = f64::try_from(plain.abs().max()).unwrap();
            let d = max_diff(&split, &plain);
            assert!(d < 1e-6 * scale.max(1.0), "case {i}: {d} of {scale}");
        }
        let big = Tensor::randn([1, 16, 16, 100, 20], opts);
        let weight = Tensor::randn([16, 16, 3, 3, 3], opts);
        assert!(!should_split(&geometry(1, 1, None), &big, &weight));
    }

    /// Both kernels give libtorch's convolution with each epilogue, on inputs that take each fast
    /// path (Winograd where the CPU has AVX2, depth taps, split) and on one that takes none.
    #[test]
    fn fast_and_reference_convolutions_agree() {
        tch::manual_seed(7);
        let opts = (Kind::Float, Device::Cpu);
        let _guard = tch::no_grad_guard();
        let cases = [
            // Winograd (8 -> 8), depth taps (8 -> 1), split (16 -> 16, small), plain 2D.
            ([8, 8, 3, 3, 3], vec![1, 8, 4, 12, 18], true),
            ([1, 8, 3, 3, 3], vec![1, 8, 4, 12, 18], true),
            ([16, 16, 3, 3, 3], vec![1, 16, 8, 16, 20], false),
            ([8, 8, 3, 3, 0], vec![2, 8, 12, 18], false),
        ];
        for (i, (w, shape, cl)) in cases.into_iter().enumerate() {
            let w: Vec<i64> = w.into_iter().filter(|&k| k > 0).collect();
            let weight = Tensor::randn(w.as_slice(), opts) * 0.2;
            let g = ConvGeometry {
                stride: vec![1; w.len() - 2],
                padding: vec![1; w.len() - 2],
                output_padding: vec![0; w.len() - 2],
                transposed: false,
                groups: 1,
            };
            let x = Tensor::randn(shape.as_slice(), opts);
            let x = if cl { channels_last(&x) } else { x };
            let bias = Tensor::randn([w[0]], opts);
            let plain = g.convolve(&x, &weight, Some(&bias));
            let residual = Tensor::randn(plain.size().as_slice(), opts);
            let residual = if cl {
                channels_last(&residual)
            } else {
                residual
            };
            let scale = f64::try_from(plain.abs().max()).unwrap();
            for (name, then, want) in [
                ("nothing", Epilogue::Nothing, plain.copy()),
                ("relu", Epilogue::Relu, plain.relu()),
                (
                    "add-relu",
                    Epilogue::AddRelu(&residual),
                    (&plain + &residual).relu(),
                ),
            ] {
                for kernels in [Kernels::Reference, Kernels::FastCpu] {
                    let got = kernels.conv(&g, &x, &weight, Some(&bias), then);
                    let d = max_diff(&got, &want);
                    assert!(
                        d < 2e-6 * scale.max(1.0),
                        "case {i} {name} {kernels:?}: {d}"
                    );
                }
            }
        }
    }
}
