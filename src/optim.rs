//! Adam on named tensors (torch.optim.Adam's update, the official `train.py`) and the
//! piecewise-constant learning-rate schedule. Written here rather than taken from tch because tch's
//! optimizer cannot export its moments, and an exactly resumable run needs them in the checkpoint.
use std::collections::BTreeMap;

use tch::{Kind, Tensor};

use crate::{Error, Result};

/// Adam's hyper-parameters (torch.optim.Adam's defaults; the paper uses lr 1e-3, no weight decay).
#[derive(Clone, Debug, PartialEq)]
pub struct AdamConfig {
    /// Step size.
    pub lr: f64,
    /// Decay of the first moment.
    pub beta1: f64,
    /// Decay of the second moment.
    pub beta2: f64,
    /// Added to the root of the second moment.
    pub eps: f64,
    /// L2 penalty added to the gradient (torch's `weight_decay`, not AdamW's).
    pub weight_decay: f64,
}

impl Default for AdamConfig {
    fn default() -> Self {
        AdamConfig {
            lr: 1e-3,
            beta1: 0.9,
            beta2: 0.999,
            eps: 1e-8,
            weight_decay: 0.0,
        }
    }
}

/// One parameter and its moments.
#[derive(Debug)]
struct Slot {
    param: Tensor,
    /// First moment, created at the parameter's first update (as torch does).
    m: Option<Tensor>,
    /// Second moment.
    v: Option<Tensor>,
    /// Updates this parameter has had (torch keeps a step per parameter).
    step: u64,
}

/// Adam over named parameters. A parameter whose gradient is undefined in a step is left alone,
/// like torch skips parameters whose `.grad` is None (the unused occlusion heads, for example).
#[derive(Debug)]
pub struct Adam {
    /// Hyper-parameters; `lr` may be changed between steps (the schedule does).
    pub cfg: AdamConfig,
    slots: BTreeMap<String, Slot>,
}

impl Adam {
    /// Adam over `params` (name → variable that requires grad); names key the saved state.
    pub fn new(params: impl IntoIterator<Item = (String, Tensor)>, cfg: AdamConfig) -> Self {
        let slots = params
            .into_iter()
            .map(|(name, param)| {
                (
                    name,
                    Slot {
                        param,
                        m: None,
                        v: None,
                        step: 0,
                    },
                )
            })
            .collect();
        Adam { cfg, slots }
    }

    /// Parameter names, sorted.
    pub fn names(&self) -> impl Iterator<Item = &str> {
        self.slots.keys().map(String::as_str)
    }

    /// Zeroes every defined gradient.
    pub fn zero_grad(&mut self) {
        for slot in self.slots.values_mut() {
            slot.param.zero_grad();
        }
    }

    /// One update from the current gradients (torch's single-tensor Adam, amsgrad off):
    /// m ← lerp(m, g, 1−β1); v ← β2 v + (1−β2) g²; p ← p − lr/(1−β1^t) · m / (√v/√(1−β2^t) + ε).
    pub fn step(&mut self) {
        let c = self.cfg.clone();
        tch::no_grad(|| {
            for slot in self.slots.values_mut() {
                let grad = slot.param.grad();
                if !grad.defined() {
                    continue;
                }
                let grad = if c.weight_decay != 0.0 {
                    &grad + &slot.param * c.weight_decay
                } else {
                    grad
                };
                let m = slot.m.get_or_insert_with(|| grad.zeros_like());
                let v = slot.v.get_or_insert_with(|| grad.zeros_like());
                slot.step += 1;
                let _ = m.lerp_(&grad, 1.0 - c.beta1);
                let _ = v.g_mul_scalar_(c.beta2);
                let _ = v.addcmul_(&grad, &(&grad * (1.0 - c.beta2)));
                let t = slot.step as f64;
                let bias1 = 1.0 - c.beta1.powf(t);
                let bias2_sqrt = (1.0 - c.beta2.powf(t)).sqrt();
                let denom = v.sqrt() / bias2_sqrt + c.eps;
                let _ = slot.param.addcdiv_(&(&*m * (-c.lr / bias1)), &denom);
            }
        });
    }

    /// The state as named tensors: `adam.m.<name>`, `adam.v.<name>` (only for parameters updated
    /// at least once) and `adam.step.<name>` (a one-element int64 tensor), all on the CPU.
    pub fn state(&self) -> Vec<(String, Tensor)> {
        let mut out = Vec::new();
        for (name, slot) in &self.slots {
            if let (Some(m), Some(v)) = (&slot.m, &slot.v) {
                out.push((format!("adam.m.{name}"), m.to_device(tch::Device::Cpu)));
                out.push((format!("adam.v.{name}"), v.to_device(tch::Device::Cpu)));
            }
            out.push((
                format!("adam.step.{name}"),
                Tensor::from_slice(&[slot.step as i64]),
            ));
        }
        out
    }

    /// Restores [`Adam::state`]. Every parameter needs its step entry; moments must match the
    /// parameter's shape. Unknown entries are errors (a checkpoint of another model).
    pub fn load_state(&mut self, state: &BTreeMap<String, Tensor>) -> Result<()> {
        let mut problems = Vec::new();
        for name in state.keys() {
            let known = ["adam.m.", "adam.v.", "adam.step."].iter().any(|p| {
                name.strip_prefix(p)
                    .is_some_and(|n| self.slots.contains_key(n))
            });
            if !known {
                problems.push(format!("unexpected tensor {name}"));
            }
        }
        for (name, slot) in self.slots.iter_mut() {
            let Some(step) = state.get(&format!("adam.step.{name}")) else {
                problems.push(format!("missing adam.step.{name}"));
                continue;
            };
            slot.step = step.int64_value(&[0]).max(0) as u64;
            let shape = slot.param.size();
            let mut moment = |key: String| -> Option<Tensor> {
                let t = state.get(&key)?;
                if t.size() != shape {
                    problems.push(format!("{key} has shape {:?}, not {:?}", t.size(), shape));
                    return None;
                }
                Some(t.to_kind(slot.param.kind()).to_device(slot.param.device()))
            };
            slot.m = moment(format!("adam.m.{name}"));
            slot.v = moment(format!("adam.v.{name}"));
            if slot.step > 0 && (slot.m.is_none() || slot.v.is_none()) {
                problems.push(format!("{name}: step {} but no moments", slot.step));
            }
        }
        if problems.is_empty() {
            Ok(())
        } else {
            Err(Error::Msg(format!(
                "optimizer state: {}",
                problems.join("; ")
            )))
        }
    }
}

/// Piecewise-constant learning rate: `base · factor^k`, k = the number of milestones
/// `floor(total · fraction)` that `step` (0-based) has reached (official train.py:121-138).
pub fn piecewise_lr(base: f64, factor: f64, milestones: &[f64], total: usize, step: usize) -> f64 {
    let passed = milestones
        .iter()
        .filter(|&&f| step >= (total as f64 * f).floor() as usize)
        .count();
    base * factor.powi(passed as i32)
}

/// A scalar tensor's value; NaN if it has none.
pub(crate) fn scalar(t: &Tensor) -> f64 {
    t.to_kind(Kind::Double).double_value(&[])
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn schedule_halves_at_the_paper_milestones() {
        let m = [0.625, 0.75, 0.875];
        let lr = |s| piecewise_lr(1e-3, 0.5, &m, 80_000, s);
        assert_eq!(lr(0), 1e-3);
        assert_eq!(lr(49_999), 1e-3);
        assert_eq!(lr(50_000), 5e-4);
        assert_eq!(lr(59_999), 5e-4);
        assert_eq!(lr(60_000), 2.5e-4);
        assert_eq!(lr(70_000), 1.25e-4);
        assert_eq!(lr(79_999), 1.25e-4);
    }

    #[test]
    fn state_round_trip_and_mismatch() {
        let p = Tensor::from_slice(&[1f32, -2.0]).set_requires_grad(true);
        let mut adam = Adam::new(
            [("w".to_string(), p.shallow_clone())],
            AdamConfig::default(),
        );
        (&p * &p).sum(Kind::Float).backward();
        adam.step();
        let state: BTreeMap<String, Tensor> = adam.state().into_iter().collect();
        assert_eq!(state.len(), 3);
        let mut other = Adam::new(
            [("w".to_string(), p.shallow_clone())],
            AdamConfig::default(),
        );
        other.load_state(&state).unwrap();
        assert_eq!(other.slots["w"].step, 1);
        let mut wrong = Adam::new([("x".to_string(), p)], AdamConfig::default());
        let e = wrong.load_state(&state).unwrap_err().to_string();
        assert!(
            e.contains("unexpected tensor adam.m.w") && e.contains("missing adam.step.x"),
            "{e}"
        );
    }
}
