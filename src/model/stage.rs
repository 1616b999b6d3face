//! One cascade stage (the official `model_cas.py`, the paper's Figure 2): per source view, warp
//! its features onto the reference's depth hypotheses, correlate in 8 groups, regularise to a
//! latent volume, read the pair depth and its log-uncertainty S; fuse the latent volumes;
//! regularise the fused volume and read the stage depth and its probability map.
use tch::nn;
use tch::{Kind, Tensor};

use super::cost_volume::{variance_volume, warp_correlate, ReferenceFeatures, WARP_CHUNK_BYTES};
use super::regularizer::{FusedRegularizer, PairRegularizer, PairScore};
use super::uncertainty::UncertNet;
use super::volume_fusion::Accumulator;
use super::{PairOutput, StageOutput, VolumeFusion};
use crate::geometry;
use crate::kernels::layout::is_channels_last;
use crate::kernels::Kernels;
use crate::traceable::arange_like;

/// Half-width, in bins, of the window of the probability map.
pub const PROB_WINDOW: f64 = 2.0;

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
        let k = arange_like(&self.interval, self.num).view([1, self.num, 1, 1]);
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
    let bins = arange_like(&prob, d).view([1, d, 1, 1]);
    let expectation = (&prob * &bins).sum_dim_intlist(1, true, prob.kind());
    (prob, expectation)
}

/// Σ p over bins with |k − E| ≤ 2: `[N, 1, h, w]` (the mask carries no gradient).
fn prob_map(prob: &Tensor, expectation: &Tensor) -> Tensor {
    let d = prob.size()[1];
    let bins = arange_like(prob, d).view([1, d, 1, 1]);
    let window = (bins - expectation.detach())
        .abs()
        .le(PROB_WINDOW)
        .to_dtype(prob.kind(), false, false);
    (prob * window).sum_dim_intlist(1, true, prob.kind())
}

/// Unnormalised entropy −Σ p ln(clamp(p, 1e-9, 1)): `[N, 1, h, w]`.
fn entropy(prob: &Tensor) -> Tensor {
    -(prob * prob.clamp(1e-9, 1.0).log()).sum_dim_intlist(1, true, prob.kind())
}

/// How a stage builds its cost volumes: the kind they are regularised in (bfloat16 inference),
/// whether they are channels-last (as the features are in eval on the CPU) and the kernels
/// that compute them.
#[derive(Clone, Copy)]
struct VolumeSpec {
    kind: Kind,
    channels_last: bool,
    kernels: Kernels,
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
    /// the features' kind.
    #[allow(clippy::too_many_arguments)]
    pub fn forward_t(
        &self,
        ref_feat: &Tensor,
        src_feats: &[Tensor],
        cams: &StageCameras,
        hyp: &Hypotheses,
        fusion: VolumeFusion,
        volume_kind: Kind,
        train: bool,
        kernels: Kernels,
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
            kernels,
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
        self.fused_step(fused, hyp, spec, ref_feat.kind(), pairs, train)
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
        let kind = reference.features().kind();
        let volume = warp_correlate(
            reference,
            src,
            &grid,
            spec.kind,
            spec.channels_last,
            spec.kernels,
            WARP_CHUNK_BYTES,
        );
        drop(grid);
        let latent = self.reg.forward_t(volume, train, spec.kernels);
        let score = self.reg_pair.forward(&latent, spec.kernels);
        let (prob, expectation) = soft_argmax(&score.to_dtype(kind, false, false));
        let depth = expectation * &hyp.interval + &hyp.start; // [B, 1, h, w]
        let log_uncertainty = self
            .uncert_net
            .forward_t(&entropy(&prob), train, spec.kernels);
        (
            latent,
            PairOutput {
                depth,
                log_uncertainty,
            },
        )
    }

    /// The fused volume (regularised in `spec.kind`) to the stage's depth and probability map
    /// (in `kind`).
    fn fused_step(
        &self,
        fused: Tensor,
        hyp: &Hypotheses,
        spec: VolumeSpec,
        kind: Kind,
        pairs: Vec<PairOutput>,
        train: bool,
    ) -> StageOutput {
        // `to_dtype` to the same kind shares the storage: `fused` goes too, so that the
        // regulariser can free its input.
        let input = fused.to_dtype(spec.kind, false, false);
        drop(fused);
        let score = self
            .reg_fuse
            .forward_t(input, train, spec.kernels)
            .to_dtype(kind, false, false);
        let (prob, expectation) = soft_argmax(&score);
        let prob = prob_map(&prob, &expectation);
        StageOutput {
            depth: expectation * &hyp.interval + &hyp.start,
            prob,
            pairs,
        }
    }
}
