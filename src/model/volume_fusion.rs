//! The fusion of a stage's pair latent volumes into one cost volume (the paper's Section 3.3,
//! Eq. 4, and the ablation rows of its Table 2).
use tch::{Kind, Tensor};

use super::VolumeFusion;
use crate::kernels::add;

/// The running fusion of the pair latent volumes `[B, 8, D, h, w]` (paper, Section 3.3).
pub enum Accumulator {
    /// Σ w·latent and Σ w, w = exp(−S) `[B, 1, 1, h, w]` (visibility fusion, Eq. 4).
    Weighted(Option<(Tensor, Tensor)>),
    /// Σ latent over the `n` sources.
    Sum(Option<Tensor>, i64),
    /// The element-wise maximum.
    Max(Option<Tensor>),
}

impl Accumulator {
    /// An empty fusion of `n_src` pair volumes.
    pub fn new(fusion: VolumeFusion, n_src: i64) -> Self {
        match fusion {
            VolumeFusion::Visibility => Accumulator::Weighted(None),
            VolumeFusion::Average => Accumulator::Sum(None, n_src),
            VolumeFusion::MaxPool => Accumulator::Max(None),
            VolumeFusion::Variance => unreachable!("variance fusion has no pair volumes"),
        }
    }

    /// Adds one pair's `latent`; `log_uncertainty` `[B, 1, h, w]` is its S. Sums are kept in
    /// `kind` (the features'), and updated in place when autograd does not need them.
    pub fn add(self, latent: Tensor, log_uncertainty: &Tensor, kind: Kind) -> Self {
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
                    None => latent.to_dtype(kind, false, false),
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
    pub fn finish(self) -> Tensor {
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
