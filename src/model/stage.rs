//! One cascade stage (reference §1.4-1.10): per source view, warp its features onto the
//! reference's depth hypotheses, correlate in 8 groups, regularise to a latent volume, read the
//! pair depth and its log-uncertainty S; fuse the latent volumes; regularise the fused volume
//! and read the stage depth and its probability map.
use tch::nn;
use tch::Tensor;

use super::feature::FEATURE_CHANNELS;
use super::regularizer::{FusedRegularizer, PairRegularizer, PairScore, VOLUME_CHANNELS};
use super::uncertainty::UncertNet;
use super::{Fusion, PairOutput, StageOutput};
use crate::geometry;

/// Half-width, in bins, of the window of the probability map.
pub const PROB_WINDOW: f64 = 2.0;

/// Source views whose pair volumes go through `reg` together in eval mode. Batching two lifts the
/// 16-channel 3D convolutions over libtorch's oneDNN threshold (perf-anchors.md) while keeping
/// memory independent of the number of views. Training keeps one view per call: BatchNorm's batch
/// statistics are per pair there, as in the official code.
const EVAL_PAIR_BATCH: usize = 2;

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

/// Group-wise correlation: `[B, 32, 1|D, h, w]` x `[B, 32, D, h, w]` -> `[B, 8, D, h, w]`, the
/// products summed (not averaged) within each group of 4 channels.
fn group_correlation(reference: &Tensor, warped: &Tensor) -> Tensor {
    let s = warped.size();
    let per_group = FEATURE_CHANNELS / VOLUME_CHANNELS;
    (reference * warped)
        .view([s[0], VOLUME_CHANNELS, per_group, s[2], s[3], s[4]])
        .sum_dim_intlist(2, false, warped.kind())
}

/// The running fusion of latent volumes.
enum Accumulator {
    /// Σ w·latent and Σ w, w = exp(−S).
    Weighted(Option<(Tensor, Tensor)>),
    Sum(Option<Tensor>, i64),
    Max(Option<Tensor>),
    /// Σ x and Σ x² over views of the warped 32-channel features.
    Moments(Tensor, Tensor, i64),
}

fn add(acc: Option<Tensor>, x: Tensor) -> Option<Tensor> {
    Some(match acc {
        Some(a) => a + x,
        None => x,
    })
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

    /// `ref_feat` `[B, 32, h, w]`, `src_feats` one `[B, 32, h, w]` per source view.
    pub fn forward_t(
        &self,
        ref_feat: &Tensor,
        src_feats: &[Tensor],
        cams: &StageCameras,
        hyp: &Hypotheses,
        fusion: Fusion,
        train: bool,
    ) -> StageOutput {
        let s = ref_feat.size();
        let (b, h, w) = (s[0], s[2], s[3]);
        let depths = hyp.depths(b, h, w); // [B, D, h, w]
        let reference = ref_feat.unsqueeze(2); // [B, 32, 1, h, w]
        let n_src = src_feats.len() as i64;
        let mut acc = match fusion {
            Fusion::Visibility => Accumulator::Weighted(None),
            Fusion::Average => Accumulator::Sum(None, n_src),
            Fusion::MaxPool => Accumulator::Max(None),
            Fusion::Variance => {
                Accumulator::Moments(reference.shallow_clone(), reference.square(), 1)
            }
        };
        let warp_view = |v: usize| {
            let (k, e) = &cams.src[v];
            let grid = geometry::homography_grid(&cams.ref_k, &cams.ref_e, k, e, &depths);
            geometry::warp(&src_feats[v], &grid) // [B, 32, D, h, w]
        };
        let mut pairs = Vec::new();
        if let Accumulator::Moments(sum, sq, count) = &mut acc {
            for v in 0..src_feats.len() {
                let warped = warp_view(v);
                *sq = &*sq + warped.square();
                *sum = &*sum + warped;
                *count += 1;
            }
        } else {
            let chunk = if train { 1 } else { EVAL_PAIR_BATCH };
            let views: Vec<usize> = (0..src_feats.len()).collect();
            for group in views.chunks(chunk) {
                let c = group.len() as i64;
                let corr: Vec<Tensor> = group
                    .iter()
                    .map(|&v| group_correlation(&reference, &warp_view(v)))
                    .collect();
                let corr = Tensor::cat(&corr, 0); // [cB, 8, D, h, w]
                let latent = self.reg.forward_t(&corr, train);
                drop(corr);
                let (prob, expectation) = soft_argmax(&self.reg_pair.forward(&latent));
                let start = hyp.start.repeat([c, 1, 1, 1]);
                let interval = hyp.interval.repeat([c, 1, 1, 1]);
                let pair_depth = expectation * interval + start; // [cB, 1, h, w]
                let log_uncertainty = self.uncert_net.forward_t(&entropy(&prob), train);
                drop(prob);
                let latent = latent.chunk(c, 0);
                let pair_depth = pair_depth.chunk(c, 0);
                let log_uncertainty = log_uncertainty.chunk(c, 0);
                for ((latent, depth), s) in latent.into_iter().zip(pair_depth).zip(log_uncertainty)
                {
                    acc = match acc {
                        Accumulator::Weighted(sums) => {
                            let weight = (-&s).exp().unsqueeze(2); // [B, 1, 1, h, w]
                            let weighted = latent * &weight;
                            Accumulator::Weighted(Some(match sums {
                                Some((a, ws)) => (a + weighted, ws + weight),
                                None => (weighted, weight),
                            }))
                        }
                        Accumulator::Sum(sum, n) => Accumulator::Sum(add(sum, latent), n),
                        Accumulator::Max(m) => Accumulator::Max(Some(match m {
                            Some(m) => m.maximum(&latent),
                            None => latent,
                        })),
                        moments @ Accumulator::Moments(..) => moments,
                    };
                    pairs.push(PairOutput {
                        depth,
                        log_uncertainty: s,
                    });
                }
            }
        }
        drop(depths);
        let fused = match acc {
            Accumulator::Weighted(Some((sum, weights))) => sum / weights,
            Accumulator::Sum(Some(sum), n) => sum / n as f64,
            Accumulator::Max(Some(m)) => m,
            Accumulator::Moments(sum, sq, n) => {
                let n = n as f64;
                let mean = sum / n;
                let variance = sq / n - mean.square(); // [B, 32, D, h, w]
                let vs = variance.size();
                variance
                    .view([
                        b,
                        VOLUME_CHANNELS,
                        FEATURE_CHANNELS / VOLUME_CHANNELS,
                        vs[2],
                        h,
                        w,
                    ])
                    .mean_dim(2, false, variance.kind())
            }
            _ => panic!("a stage needs at least one source view"),
        }; // [B, 8, D, h, w]
        let score = self.reg_fuse.forward_t(&fused, train);
        drop(fused);
        let (prob, expectation) = soft_argmax(&score);
        let prob = prob_map(&prob, &expectation);
        StageOutput {
            depth: expectation * &hyp.interval + &hyp.start,
            prob,
            pairs,
        }
    }
}
