//! The training loss (the loss of the official `model_cas.py`): per stage, the L1 of the stage
//! depth plus, where the fusion has a pair branch, the mean pair L1 and (visibility fusion) the
//! mean pair uncertainty loss |err|·exp(−S) + S. All are in units of the base interval Δ, over
//! pixels whose bilinearly downsampled GT lies in [d_min, d_min + (max_d − 2)Δ]; stages are
//! weighted 0.5 / 1 / 2.
use tch::Tensor;

use super::{ModelOutput, VolumeFusion};
use crate::geometry;

/// Loss hyper-parameters.
#[derive(Clone, Debug, PartialEq)]
pub struct LossConfig {
    /// One weight per stage, coarse to fine (default 0.5, 1, 2).
    pub stage_weights: Vec<f64>,
    /// The depth number that bounds the valid GT range (`--max_d`, default 128).
    pub max_d: i64,
}

impl Default for LossConfig {
    fn default() -> Self {
        LossConfig {
            stage_weights: vec![0.5, 1.0, 2.0],
            max_d: 128,
        }
    }
}

/// One stage's terms (each a scalar tensor).
#[derive(Debug)]
pub struct StageLoss {
    /// Mean |depth − gt| / Δ over valid pixels.
    pub l1: Tensor,
    /// Mean over sources of the pair-depth L1 (absent for variance fusion).
    pub pair_l1: Option<Tensor>,
    /// Mean over sources of mean(|err|·exp(−S) + S) (visibility fusion only).
    pub pair_uncert: Option<Tensor>,
    /// Share of valid pixels with error < 1 Δ (no gradient).
    pub less1: Tensor,
    /// Share of valid pixels with error < 3 Δ (no gradient).
    pub less3: Tensor,
}

impl StageLoss {
    /// l1 + pair_l1 + pair_uncert (the terms present).
    pub fn total(&self) -> Tensor {
        let mut t = self.l1.shallow_clone();
        for term in [&self.pair_l1, &self.pair_uncert].into_iter().flatten() {
            t = &t + term; // not `+=`: that is in place on the shared l1 tensor
        }
        t
    }
}

/// The total and per-stage terms.
#[derive(Debug)]
pub struct LossOutput {
    /// Σ_k weight_k · stage_k total (scalar). NaN when a stage has no valid pixel.
    pub total: Tensor,
    /// Per stage, coarse to fine.
    pub stages: Vec<StageLoss>,
}

fn masked_mean(x: &Tensor, mask: &Tensor) -> Tensor {
    x.masked_select(mask).mean(x.kind())
}

/// `gt` `[B, 1, H, W]` at input resolution (0 = unknown), `cams` `[B, V+1, 2, 4, 4]` (the
/// reference's d_min and Δ are used). Panics if `cfg.stage_weights` has not one weight per stage.
pub fn loss(
    out: &ModelOutput,
    gt: &Tensor,
    cams: &Tensor,
    cfg: &LossConfig,
    fusion: VolumeFusion,
) -> LossOutput {
    assert_eq!(
        cfg.stage_weights.len(),
        out.stages.len(),
        "loss: one stage weight per stage is needed"
    );
    let (d0, interval) = geometry::depth_start_interval(&cams.select(1, 0)); // [B, 1, 1, 1]
    let depth_end = &d0 + &interval * (cfg.max_d - 2) as f64;
    let mut total: Option<Tensor> = None;
    let mut stages = Vec::with_capacity(out.stages.len());
    for (stage, &weight) in out.stages.iter().zip(&cfg.stage_weights) {
        let size = stage.depth.size();
        let gt_k = gt.upsample_bilinear2d([size[2], size[3]], false, None, None);
        let valid = gt_k.ge_tensor(&d0).logical_and(&gt_k.le_tensor(&depth_end));
        let err = (&stage.depth - &gt_k).abs() / &interval;
        let l1 = masked_mean(&err, &valid);
        let (less1, less3) = tch::no_grad(|| {
            let e = err.masked_select(&valid);
            (
                e.lt(1.0).to_dtype(e.kind(), false, false).mean(e.kind()),
                e.lt(3.0).to_dtype(e.kind(), false, false).mean(e.kind()),
            )
        });
        let (mut pair_l1, mut pair_uncert) = (None, None);
        if fusion.has_pairs() && !stage.pairs.is_empty() {
            let errs: Vec<Tensor> = stage
                .pairs
                .iter()
                .map(|p| (&p.depth - &gt_k).abs() / &interval)
                .collect();
            let l1s: Vec<Tensor> = errs.iter().map(|e| masked_mean(e, &valid)).collect();
            pair_l1 = Some(Tensor::stack(&l1s, 0).mean(l1.kind()));
            if fusion.has_uncertainty_loss() {
                let terms: Vec<Tensor> = errs
                    .iter()
                    .zip(&stage.pairs)
                    .map(|(e, p)| {
                        let s = &p.log_uncertainty;
                        masked_mean(&(e * (-s).exp() + s), &valid)
                    })
                    .collect();
                pair_uncert = Some(Tensor::stack(&terms, 0).mean(l1.kind()));
            }
        }
        let stage_loss = StageLoss {
            l1,
            pair_l1,
            pair_uncert,
            less1,
            less3,
        };
        let weighted = stage_loss.total() * weight;
        total = Some(match total {
            Some(t) => t + weighted,
            None => weighted,
        });
        stages.push(stage_loss);
    }
    LossOutput {
        total: total.expect("at least one stage"),
        stages,
    }
}
