//! One cascade stage (the official `model_cas.py` and `homography.py`): per source view, warp its
//! features onto the
//! reference's depth hypotheses, correlate in 8 groups, regularise to a latent volume, read the
//! pair depth and its log-uncertainty S; fuse the latent volumes; regularise the fused volume
//! and read the stage depth and its probability map.
use tch::nn;
use tch::{Kind, Tensor};

use super::blocks::{add, channels_last, empty, is_channels_last};
use super::correlate;
use super::regularizer::{FusedRegularizer, PairRegularizer, PairScore, VOLUME_CHANNELS};
use super::uncertainty::UncertNet;
use super::{PairOutput, StageOutput, VolumeFusion};
use crate::geometry;

/// Half-width, in bins, of the window of the probability map.
pub const PROB_WINDOW: f64 = 2.0;

/// Bytes of warped 32-channel features that one `grid_sampler` call produces at most in
/// [`warp_correlate`]: the product with the reference and the group sums then run on data still
/// in cache, and the full `[B, 32, D, h, w]` volume never exists (4x the correlation's size).
const WARP_CHUNK_BYTES: i64 = 16 << 20;

/// The cameras of one stage at its feature resolution.
pub struct StageCameras {
    /// Reference intrinsics `[B, 3, 3]`.
    pub ref_k: Tensor,
    /// Reference extrinsic `[B, 4, 4]`.
    pub ref_e: Tensor,
    /// Per source view: intrinsics `[B, 3, 3]` and extrinsic `[B, 4, 4]`.
    pub src: Vec<(Tensor, Tensor)>,
}

/// The depth hypotheses of one stage: `start + interval * k`, k < `num`.
pub struct Hypotheses {
    /// `[B, 1, 1, 1]` (first stage) or `[B, 1, h, w]` (refinement stages).
    pub start: Tensor,
    /// `[B, 1, 1, 1]`.
    pub interval: Tensor,
    /// Number of hypotheses D (even).
    pub num: i64,
}

impl Hypotheses {
    /// `[B, D, h, w]`.
    fn depths(&self, b: i64, h: i64, w: i64) -> Tensor {
        let k = Tensor::arange(self.num, (self.interval.kind(), self.interval.device()))
            .view([1, self.num, 1, 1]);
        (&self.start + &self.interval * k).expand([b, self.num, h, w], false)
    }
}

/// The modules of one stage, VarStore path `stage{k}`.
#[derive(Debug)]
pub struct Stage {
    reg: PairRegularizer,
    reg_fuse: FusedRegularizer,
    reg_pair: PairScore,
    uncert_net: UncertNet,
}

/// Softmax over D of a score volume `[N, D, h, w]` and its expected bin index `[N, 1, h, w]`.
fn soft_argmax(score: &Tensor) -> (Tensor, Tensor) {
    let d = score.size()[1];
    let prob = score.softmax(1, score.kind());
    let bins = Tensor::arange(d, (prob.kind(), prob.device())).view([1, d, 1, 1]);
    let expectation = (&prob * &bins).sum_dim_intlist(1, true, prob.kind());
    (prob, expectation)
}

/// Σ p over bins with |k − E| ≤ 2: `[N, 1, h, w]` (the mask carries no gradient).
fn prob_map(prob: &Tensor, expectation: &Tensor) -> Tensor {
    let d = prob.size()[1];
    let bins = Tensor::arange(d, (prob.kind(), prob.device())).view([1, d, 1, 1]);
    let window = (bins - expectation.detach())
        .abs()
        .le(PROB_WINDOW)
        .to_kind(prob.kind());
    (prob * window).sum_dim_intlist(1, true, prob.kind())
}

/// Unnormalised entropy −Σ p ln(clamp(p, 1e-9, 1)): `[N, 1, h, w]`.
fn entropy(prob: &Tensor) -> Tensor {
    -(prob * prob.clamp(1e-9, 1.0).log()).sum_dim_intlist(1, true, prob.kind())
}

/// The reference features `[B, 32, h, w]` as `[B, 8, 4, 1, h, w]`: the 8 correlation groups of
/// 4 channels, broadcast over hypotheses. Made once per stage for all source views, always
/// NCHW-contiguous: grid_sampler's warped features are, and a channels-last reference made their
/// product a strided, unvectorised loop (20 % of the time at 1920x1056 with 7 sources, perf;
/// docs/performance.md). The values are the same in either layout.
fn reference_groups(reference: &Tensor) -> Tensor {
    let s = reference.size();
    let groups = VOLUME_CHANNELS;
    reference
        .contiguous()
        .reshape([s[0], groups, s[1] / groups, 1, s[2], s[3]])
}

/// A stage's reference features as the two ways of correlating read them: as given
/// (`[B, 32, h, w]`, for [`correlate::correlate`]) and as [`reference_groups`], made on first
/// use (for libtorch's kernels).
struct ReferenceFeatures<'a> {
    features: &'a Tensor,
    groups: std::cell::OnceCell<Tensor>,
}

impl<'a> ReferenceFeatures<'a> {
    fn new(features: &'a Tensor) -> Self {
        ReferenceFeatures {
            features,
            groups: std::cell::OnceCell::new(),
        }
    }

    fn groups(&self) -> &Tensor {
        self.groups.get_or_init(|| reference_groups(self.features))
    }
}

/// The source features warped to every hypothesis and correlated with the reference in groups.
///
/// `reference`: `[B, 32, h, w]`; `src`: `[B, 32, h, w]` (channels-last in eval: a source pixel's
/// channels are then gathered at once); `grid`: `[B, D*h, w, 2]` from
/// [`geometry::homography_grid`]. Returns `[B, 8, D, h, w]` of `out_kind`, channels-last when
/// `channels_last_out`: per group of 4 channels the sum (not the mean) of reference x warped
/// source. The sampling, the products and the sums run in the kind of `src` (float32 also for
/// bfloat16 inference); only the sums are rounded to `out_kind`.
///
/// When `fused`, channels-last float32 on the CPU without gradient (eval) runs
/// [`correlate::correlate`], one pass with the same bits. Otherwise libtorch's kernels: the
/// hypotheses are warped a few at a time (at most `chunk_bytes` of warped features, but one
/// hypothesis at least); without gradient the group sums are written straight into the output,
/// with gradient the chunks are concatenated.
fn warp_correlate(
    reference: &ReferenceFeatures,
    src: &Tensor,
    grid: &Tensor,
    out_kind: Kind,
    channels_last_out: bool,
    fused: bool,
    chunk_bytes: i64,
) -> Tensor {
    let s = src.size();
    let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
    let d = grid.size()[1] / h;
    let groups = VOLUME_CHANNELS;
    let per_group = c / groups;
    let kind = src.kind();
    if fused && channels_last_out && correlate::applies(reference.features, src, grid) {
        let threads = tch::get_num_threads().max(1) as usize;
        let volume = correlate::correlate(reference.features, src, grid, threads);
        return volume.to_kind(out_kind);
    }
    let groups_of_reference = reference.groups();
    // grid_sampler's output is NCHW, so the group sums reduce over an outer axis (vectorised
    // along pixels).
    let chunk = hypotheses_per_chunk(src, d, chunk_bytes);
    let correlate = |d0: i64, out: Option<&Tensor>| {
        let k = chunk.min(d - d0);
        // interpolation 0 = bilinear, padding 0 = zeros, align_corners = false.
        let warped = src
            .grid_sampler(&grid.narrow(1, d0 * h, k * h), 0, 0, false) // [B, 32, k*h, w]
            .view([b, groups, per_group, k, h, w]);
        let product = warped * groups_of_reference;
        reduce_group_channels(&product, GroupReduction::Sum, out.map(|o| (o, d0)), kind)
    };
    let starts = (0..d).step_by(chunk as usize);
    let volume = if src.requires_grad() || reference.features.requires_grad() {
        Tensor::cat(&starts.map(|d0| correlate(d0, None)).collect::<Vec<_>>(), 2).to_kind(out_kind)
    } else {
        let out = Tensor::empty([b, groups, d, h, w], (out_kind, src.device()));
        for d0 in starts {
            let _ = correlate(d0, Some(&out));
        }
        out
    };
    if channels_last_out {
        channels_last(&volume)
    } else {
        volume
    }
}

/// How [`reduce_group_channels`] reduces a group's channels.
#[derive(Clone, Copy)]
enum GroupReduction {
    Sum,
    Mean,
}

/// Reduces `x` `[B, G, C/G, k, h, w]` over each group's channels in `kind`: into hypotheses
/// `d0..d0+k` of `out` `[B, G, D, h, w]` when given (directly when `out` has `kind`, else rounded
/// to its kind), or into a new `[B, G, k, h, w]` tensor.
fn reduce_group_channels(
    x: &Tensor,
    how: GroupReduction,
    out: Option<(&Tensor, i64)>,
    kind: Kind,
) -> Tensor {
    let reduce = |x: &Tensor| match how {
        GroupReduction::Sum => x.sum_dim_intlist(2, false, kind),
        GroupReduction::Mean => x.mean_dim(2, false, kind),
    };
    let Some((out, d0)) = out else {
        return reduce(x);
    };
    let mut slice = out.narrow(2, d0, x.size()[3]);
    if out.kind() == kind {
        match how {
            GroupReduction::Sum => x.sum_intlist_out(&slice, 2, false, kind),
            GroupReduction::Mean => x.mean_out(&slice, 2, false, kind),
        }
    } else {
        slice.copy_(&reduce(x));
        slice
    }
}

/// How many of `d` hypotheses of warped `[B, C, h, w]` features fit in `chunk_bytes` (at least 1).
fn hypotheses_per_chunk(features: &Tensor, d: i64, chunk_bytes: i64) -> i64 {
    let slice_bytes = features.numel() as i64 * features.kind().elt_size_in_bytes() as i64;
    (chunk_bytes / slice_bytes.max(1)).clamp(1, d)
}

/// MVSNet's variance cost volume: the per-channel variance over the reference and all warped
/// source features, averaged within the 8 groups of 4 channels.
///
/// `reference`: `[B, 32, h, w]`; `src_feats`: per source view `[B, 32, h, w]`; `grid(v, d0, k)`:
/// view `v`'s sampling grid `[B, k*h, w, 2]` for hypotheses `d0..d0+k` of `d`. Returns
/// `[B, 8, D, h, w]` of `out_kind` (the moments are summed in the features' kind), channels-last
/// when `channels_last_out`. The hypotheses go a few at a time (`chunk_bytes` of warped features
/// per view), so the 32-channel moments exist for one chunk only; without gradient each chunk's
/// variance is written straight into the output.
fn variance_volume(
    reference: &Tensor,
    src_feats: &[Tensor],
    grid: impl Fn(usize, i64, i64) -> Tensor,
    d: i64,
    out_kind: Kind,
    channels_last_out: bool,
    chunk_bytes: i64,
) -> Tensor {
    let s = reference.size();
    let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
    let groups = VOLUME_CHANNELS;
    let kind = reference.kind();
    let n = (src_feats.len() + 1) as f64;
    let chunk = hypotheses_per_chunk(reference, d, chunk_bytes);
    // NCHW like the warped features, so that the sums run vectorised (see reference_groups).
    let reference = reference.contiguous().unsqueeze(2); // [B, 32, 1, h, w]
    let ref_sq = reference.square();
    let grad = reference.requires_grad() || src_feats.iter().any(Tensor::requires_grad);
    let chunk_variance = |d0: i64, out: Option<&Tensor>| {
        let k = chunk.min(d - d0);
        // Σ x and Σ x² from the reference on, one view after the other (the order of the sums
        // does not depend on the chunking).
        let (mut sum, mut sq) = (None::<Tensor>, None::<Tensor>);
        for (v, src) in src_feats.iter().enumerate() {
            let warped = geometry::warp(src, &grid(v, d0, k)); // [B, 32, k, h, w]
            let warped_sq = warped.square();
            sq = Some(match sq {
                Some(sq) => add(sq, &warped_sq),
                None => &ref_sq + warped_sq,
            });
            sum = Some(match sum {
                Some(sum) => add(sum, &warped),
                None => &reference + warped,
            });
        }
        let (sum, sq) = (sum.expect("a source view"), sq.expect("a source view"));
        let mean = sum / n;
        let variance = (sq / n - mean.square()).view([b, groups, c / groups, k, h, w]);
        reduce_group_channels(&variance, GroupReduction::Mean, out.map(|o| (o, d0)), kind)
    };
    let starts = (0..d).step_by(chunk as usize);
    if grad {
        let volume = Tensor::cat(
            &starts
                .map(|d0| chunk_variance(d0, None))
                .collect::<Vec<_>>(),
            2,
        )
        .to_kind(out_kind);
        if channels_last_out {
            channels_last(&volume)
        } else {
            volume
        }
    } else {
        let out = empty(
            &[b, groups, d, h, w],
            channels_last_out,
            (out_kind, reference.device()),
        );
        for d0 in starts {
            let _ = chunk_variance(d0, Some(&out));
        }
        out
    }
}

/// The running fusion of the pair latent volumes `[B, 8, D, h, w]` (paper, Section 3.3).
enum Accumulator {
    /// Σ w·latent and Σ w, w = exp(−S) `[B, 1, 1, h, w]` (visibility fusion, Eq. 4).
    Weighted(Option<(Tensor, Tensor)>),
    /// Σ latent over the `n` sources.
    Sum(Option<Tensor>, i64),
    /// The element-wise maximum.
    Max(Option<Tensor>),
}

impl Accumulator {
    fn new(fusion: VolumeFusion, n_src: i64) -> Self {
        match fusion {
            VolumeFusion::Visibility => Accumulator::Weighted(None),
            VolumeFusion::Average => Accumulator::Sum(None, n_src),
            VolumeFusion::MaxPool => Accumulator::Max(None),
            VolumeFusion::Variance => unreachable!("variance fusion has no pair volumes"),
        }
    }

    /// Adds one pair's `latent`; `log_uncertainty` `[B, 1, h, w]` is its S. Sums are kept in
    /// `kind` (the features'), and updated in place when autograd does not need them.
    fn add(self, latent: Tensor, log_uncertainty: &Tensor, kind: Kind) -> Self {
        match self {
            Accumulator::Weighted(sums) => {
                let weight = (-log_uncertainty).exp().unsqueeze(2); // [B, 1, 1, h, w]
                Accumulator::Weighted(Some(match sums {
                    Some((a, ws)) if !a.requires_grad() && !latent.requires_grad() => {
                        let mut a = a;
                        let _ = a.addcmul_(&latent, &weight);
                        (a, ws + weight)
                    }
                    Some((a, ws)) => (a + latent * &weight, ws + weight),
                    // latent · weight is of the weight's (the features') kind.
                    None => (latent * &weight, weight),
                }))
            }
            Accumulator::Sum(sum, n) => Accumulator::Sum(
                Some(match sum {
                    Some(sum) => add(sum, &latent),
                    None => latent.to_kind(kind),
                }),
                n,
            ),
            Accumulator::Max(m) => Accumulator::Max(Some(match m {
                Some(m) => m.maximum(&latent),
                None => latent,
            })),
        }
    }

    /// The fused volume `[B, 8, D, h, w]`; divided in place when autograd does not need the
    /// sum (one volume less at the peak).
    fn finish(self) -> Tensor {
        match self {
            Accumulator::Weighted(Some((mut sum, weights))) if !sum.requires_grad() => {
                let _ = sum.g_div_(&weights);
                sum
            }
            Accumulator::Weighted(Some((sum, weights))) => sum / weights,
            Accumulator::Sum(Some(mut sum), n) if !sum.requires_grad() => {
                let _ = sum.g_div_scalar_(n as f64);
                sum
            }
            Accumulator::Sum(Some(sum), n) => sum / n as f64,
            Accumulator::Max(Some(m)) => m,
            _ => panic!("a stage needs at least one source view"),
        }
    }
}

/// How a stage builds its cost volumes: the kind they are regularised in (bfloat16 inference)
/// and whether they are channels-last (as the features are in eval on the CPU, blocks.rs).
#[derive(Clone, Copy)]
struct VolumeSpec {
    kind: Kind,
    channels_last: bool,
    /// Whether [`correlate::correlate`] may build the pair volumes (not while tracing).
    fused: bool,
}

impl Stage {
    /// At `p`: `reg`, `reg_fuse`, `reg_pair`, `uncert_net`.
    pub fn new(p: &nn::Path) -> Self {
        Stage {
            reg: PairRegularizer::new(&(p / "reg")),
            reg_fuse: FusedRegularizer::new(&(p / "reg_fuse")),
            reg_pair: PairScore::new(&(p / "reg_pair")),
            uncert_net: UncertNet::new(&(p / "uncert_net")),
        }
    }

    /// One stage in the order of the paper's Figure 2: per source, a pair cost volume, its latent
    /// volume, pair depth and uncertainty (`pair_step`); the latent volumes fused; the
    /// fused volume regularised into the depth and probability (`fused_step`).
    /// `ref_feat` `[B, 32, h, w]`, `src_feats` one `[B, 32, h, w]` per source view.
    /// `volume_kind`: the kind the cost volumes are regularised in (bfloat16 inference); the
    /// warping, the fused-volume sums and every read-out (depth, probability, uncertainty) stay in
    /// the features' kind. `fused_kernels`: whether the pair volumes may come from
    /// [`correlate::correlate`] where it applies (false while tracing).
    #[allow(clippy::too_many_arguments)]
    pub fn forward_t(
        &self,
        ref_feat: &Tensor,
        src_feats: &[Tensor],
        cams: &StageCameras,
        hyp: &Hypotheses,
        fusion: VolumeFusion,
        volume_kind: Kind,
        fused_kernels: bool,
        train: bool,
    ) -> StageOutput {
        let s = ref_feat.size();
        let depths = hyp.depths(s[0], s[2], s[3]); // [B, D, h, w]
        let grid = |v: usize, d0: i64, k: i64| {
            let (sk, se) = &cams.src[v];
            geometry::homography_grid(&cams.ref_k, &cams.ref_e, sk, se, &depths.narrow(1, d0, k))
        };
        let spec = VolumeSpec {
            kind: volume_kind,
            channels_last: is_channels_last(ref_feat),
            fused: fused_kernels,
        };
        let mut pairs = Vec::new();
        let fused = if fusion == VolumeFusion::Variance {
            variance_volume(
                ref_feat,
                src_feats,
                grid,
                hyp.num,
                spec.kind,
                spec.channels_last,
                WARP_CHUNK_BYTES,
            )
        } else {
            // One source view at a time: memory stays flat in the number of views, and in
            // training BatchNorm's batch statistics are per pair, as in the official code.
            let reference = ReferenceFeatures::new(ref_feat);
            let mut acc = Accumulator::new(fusion, src_feats.len() as i64);
            for (v, src) in src_feats.iter().enumerate() {
                let (latent, pair) =
                    self.pair_step(&reference, src, grid(v, 0, hyp.num), hyp, spec, train);
                acc = acc.add(latent, &pair.log_uncertainty, ref_feat.kind());
                pairs.push(pair);
            }
            acc.finish()
        }; // [B, 8, D, h, w]
        drop(depths);
        self.fused_step(fused, hyp, spec.kind, ref_feat.kind(), pairs, train)
    }

    /// One source view: the group-wise correlation volume against the reference (`grid` the
    /// homography sampling grid of every hypothesis), the pair regulariser's latent volume
    /// `[B, 8, D, h, w]` (returned for the fusion), the pair depth by soft-argmax and the
    /// log-uncertainty S from the entropy of the pair probability.
    fn pair_step(
        &self,
        reference: &ReferenceFeatures,
        src: &Tensor,
        grid: Tensor,
        hyp: &Hypotheses,
        spec: VolumeSpec,
        train: bool,
    ) -> (Tensor, PairOutput) {
        let kind = reference.features.kind();
        let volume = warp_correlate(
            reference,
            src,
            &grid,
            spec.kind,
            spec.channels_last,
            spec.fused,
            WARP_CHUNK_BYTES,
        );
        drop(grid);
        let latent = self.reg.forward_t(volume, train);
        let (prob, expectation) = soft_argmax(&self.reg_pair.forward(&latent).to_kind(kind));
        let depth = expectation * &hyp.interval + &hyp.start; // [B, 1, h, w]
        let log_uncertainty = self.uncert_net.forward_t(&entropy(&prob), train);
        (
            latent,
            PairOutput {
                depth,
                log_uncertainty,
            },
        )
    }

    /// The fused volume (regularised in `volume_kind`) to the stage's depth and probability map
    /// (in `kind`).
    fn fused_step(
        &self,
        fused: Tensor,
        hyp: &Hypotheses,
        volume_kind: Kind,
        kind: Kind,
        pairs: Vec<PairOutput>,
        train: bool,
    ) -> StageOutput {
        // `to_kind` to the same kind shares the storage: `fused` goes too, so that the
        // regulariser can free its input.
        let input = fused.to_kind(volume_kind);
        drop(fused);
        let score = self.reg_fuse.forward_t(input, train).to_kind(kind);
        let (prob, expectation) = soft_argmax(&score);
        let prob = prob_map(&prob, &expectation);
        StageOutput {
            depth: expectation * &hyp.interval + &hyp.start,
            prob,
            pairs,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::super::feature::FEATURE_CHANNELS;
    use super::*;
    use tch::{Device, Kind};

    /// `got` is bfloat16 and equals the float32 `want` rounded once: within half a bfloat16 ulp
    /// (8 significant bits: at most 2^-8 of the value, at the bottom of a binade) plus the float32
    /// noise of the sums (2e-5 of the largest
    /// value). Had the sampling or
    /// the products run in bfloat16, sums with cancellation would be off by many ulps.
    fn assert_rounded_once(got: &Tensor, want: &Tensor, what: &str) {
        assert_eq!(got.kind(), Kind::BFloat16, "{what}");
        let err = (got.to_kind(Kind::Float) - want).abs();
        let noise = 2e-5 * f64::try_from(want.abs().max()).unwrap();
        let bound = want.abs() * 2f64.powi(-8) + noise;
        let worst = f64::try_from((&err - &bound).max()).unwrap();
        assert!(worst <= 0.0, "{what}: {worst} past half an ulp");
        // Not float32 in disguise: some values did round.
        assert!(
            f64::try_from(err.max()).unwrap() > 1e-4,
            "{what}: nothing rounded"
        );
    }

    /// Chunk sizes for the tests: one chunk, and 2 hypotheses per chunk (5 = 2 + 2 + 1).
    fn chunkings(features: &Tensor) -> [i64; 2] {
        let slice = features.numel() as i64 * 4;
        [WARP_CHUNK_BYTES, 2 * slice + 1]
    }

    /// The chunked warp-and-correlate equals warping the whole volume, multiplying and summing
    /// each group of 4 channels, for a batch of 2, with and without gradient, in both layouts
    /// (the channels-last one by the fused pass), in one chunk and in three, and so are its
    /// gradients with respect to both feature maps.
    #[test]
    fn warp_correlate_equals_the_plain_formula() {
        tch::manual_seed(11);
        let (b, c, h, w, d) = (2, FEATURE_CHANNELS, 6, 10, 5);
        let opts = (Kind::Float, Device::Cpu);
        let reference = Tensor::randn([b, c, h, w], opts);
        let src = Tensor::randn([b, c, h, w], opts);
        let grid = Tensor::rand([b, d * h, w, 2], opts) * 2.2 - 1.1;
        let plain = {
            let warped = geometry::warp(&src, &grid); // [B, 32, D, h, w]
            (reference.unsqueeze(2) * warped)
                .view([b, VOLUME_CHANNELS, c / VOLUME_CHANNELS, d, h, w])
                .sum_dim_intlist(2, false, Kind::Float)
        };
        let chunks = chunkings(&src);
        assert_eq!(hypotheses_per_chunk(&src, d, chunks[1]), 2);
        for chunk_bytes in chunks {
            for (cl, fused) in [(false, true), (true, false), (true, true)] {
                // Channels-last without gradient and `fused` is correlate::correlate's one pass;
                // the others libtorch's kernels.
                let reference_cl = if cl {
                    channels_last(&reference)
                } else {
                    reference.shallow_clone()
                };
                let got = tch::no_grad(|| {
                    warp_correlate(
                        &ReferenceFeatures::new(&reference_cl),
                        &channels_last(&src),
                        &grid,
                        Kind::Float,
                        cl,
                        fused,
                        chunk_bytes,
                    )
                });
                assert_eq!(got.size(), [b, VOLUME_CHANNELS, d, h, w]);
                assert_eq!(got.is_contiguous(), !cl);
                let diff = f64::try_from((&got - &plain).abs().max()).unwrap();
                assert!(
                    diff < 1e-5,
                    "no grad, channels-last {cl}, fused {fused}, {chunk_bytes} B: {diff}"
                );
                let got = tch::no_grad(|| {
                    warp_correlate(
                        &ReferenceFeatures::new(&reference_cl),
                        &channels_last(&src),
                        &grid,
                        Kind::BFloat16,
                        cl,
                        fused,
                        chunk_bytes,
                    )
                });
                assert_eq!(got.is_contiguous(), !cl);
                assert_rounded_once(&got, &plain, &format!("{cl}, {chunk_bytes} B"));
            }
        }
        let r = reference.set_requires_grad(true);
        let s = src.set_requires_grad(true);
        let got = warp_correlate(
            &ReferenceFeatures::new(&r),
            &s,
            &grid,
            Kind::Float,
            false,
            true,
            chunks[1],
        );
        let diff = f64::try_from((&got - &plain).abs().max()).unwrap();
        assert!(diff < 1e-5, "with grad: {diff}");
        let weights = Tensor::randn([b, VOLUME_CHANNELS, d, h, w], opts);
        (&got * &weights).sum(Kind::Float).backward();
        // The same gradient through the plain formula, from fresh leaves.
        let r0 = reference.detach().set_requires_grad(true);
        let s0 = src.detach().set_requires_grad(true);
        let plain = (r0.unsqueeze(2) * geometry::warp(&s0, &grid))
            .view([b, VOLUME_CHANNELS, c / VOLUME_CHANNELS, d, h, w])
            .sum_dim_intlist(2, false, Kind::Float);
        (plain * &weights).sum(Kind::Float).backward();
        for (name, t, t0) in [("reference", &r, &r0), ("src", &s, &s0)] {
            let scale = f64::try_from(t0.grad().abs().max()).unwrap();
            let diff = f64::try_from((t.grad() - t0.grad()).abs().max()).unwrap();
            assert!(
                scale > 0.0 && diff < 1e-5 * scale.max(1.0),
                "{name}: {diff} of {scale}"
            );
        }
    }

    /// The chunked variance volume equals MVSNet's formula on whole volumes (biased variance
    /// over the reference and the warped sources, then the mean within each group of 4 channels),
    /// with and without gradient, in both layouts, in one chunk and in three, and so are its
    /// gradients with respect to every feature map.
    #[test]
    fn variance_volume_equals_the_plain_formula() {
        tch::manual_seed(12);
        let (b, c, h, w, d, views) = (2, FEATURE_CHANNELS, 6, 10, 5, 3);
        let opts = (Kind::Float, Device::Cpu);
        let reference = Tensor::randn([b, c, h, w], opts);
        let srcs: Vec<Tensor> = (0..views)
            .map(|_| Tensor::randn([b, c, h, w], opts))
            .collect();
        let grids: Vec<Tensor> = (0..views)
            .map(|_| Tensor::rand([b, d * h, w, 2], opts) * 2.2 - 1.1)
            .collect();
        let grid = |v: usize, d0: i64, k: i64| grids[v].narrow(1, d0 * h, k * h);
        let plain = |reference: &Tensor, srcs: &[Tensor]| {
            let mut all = vec![reference.unsqueeze(2).expand([b, c, d, h, w], false)];
            all.extend(srcs.iter().zip(&grids).map(|(s, g)| geometry::warp(s, g)));
            Tensor::stack(&all, 0)
                .var_correction(Some([0].as_slice()), 0, false) // [B, 32, D, h, w]
                .view([b, VOLUME_CHANNELS, c / VOLUME_CHANNELS, d, h, w])
                .mean_dim(2, false, Kind::Float)
        };
        let want = plain(&reference, &srcs);
        let scale = f64::try_from(want.abs().max()).unwrap();
        let chunks = chunkings(&reference);
        for chunk_bytes in chunks {
            for cl in [false, true] {
                let srcs_cl: Vec<Tensor> = srcs.iter().map(channels_last).collect();
                let run = |kind| {
                    tch::no_grad(|| {
                        variance_volume(
                            &channels_last(&reference),
                            &srcs_cl,
                            grid,
                            d,
                            kind,
                            cl,
                            chunk_bytes,
                        )
                    })
                };
                let got = run(Kind::Float);
                assert_eq!(got.size(), [b, VOLUME_CHANNELS, d, h, w]);
                assert_eq!(got.is_contiguous(), !cl);
                let diff = f64::try_from((&got - &want).abs().max()).unwrap();
                assert!(
                    diff < 1e-5 * scale,
                    "no grad, channels-last {cl}, {chunk_bytes} B: {diff} of {scale}"
                );
                let got = run(Kind::BFloat16);
                assert_eq!(got.is_contiguous(), !cl);
                assert_rounded_once(&got, &want, &format!("variance, {cl}, {chunk_bytes} B"));
            }
        }
        let leaves = |t: &Tensor| t.detach().set_requires_grad(true);
        let (r, ss): (Tensor, Vec<Tensor>) =
            (leaves(&reference), srcs.iter().map(leaves).collect());
        let got = variance_volume(&r, &ss, grid, d, Kind::Float, false, chunks[1]);
        let diff = f64::try_from((&got - &want).abs().max()).unwrap();
        assert!(diff < 1e-5 * scale, "with grad: {diff} of {scale}");
        let weights = Tensor::randn([b, VOLUME_CHANNELS, d, h, w], opts);
        (&got * &weights).sum(Kind::Float).backward();
        let (r0, ss0): (Tensor, Vec<Tensor>) =
            (leaves(&reference), srcs.iter().map(leaves).collect());
        (plain(&r0, &ss0) * &weights).sum(Kind::Float).backward();
        for (i, (t, t0)) in std::iter::once((&r, &r0))
            .chain(ss.iter().zip(&ss0))
            .enumerate()
        {
            let scale = f64::try_from(t0.grad().abs().max()).unwrap();
            let diff = f64::try_from((t.grad() - t0.grad()).abs().max()).unwrap();
            assert!(
                scale > 0.0 && diff < 1e-5 * scale.max(1.0),
                "feature map {i}: {diff} of {scale}"
            );
        }
    }
}
