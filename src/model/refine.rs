//! The frozen Sobel filters of the official Gauss-Newton refinement (`GNRefine`, `Model.forward` in
//! the official `model_cas.py`).
//! The refinement is disabled in the official model (the final depth is stage 3's), so these
//! filters are never applied; they exist so that official checkpoints load strictly.
use tch::nn;
use tch::Tensor;

/// Input channels the official filters are built for (one x- and one y-kernel each).
const CHANNELS: i64 = 32;

/// `refine.sobel_conv.weight` `[64, 1, 3, 3]`, no gradient.
#[derive(Debug)]
pub struct SobelFilters {
    /// Alternating x- and y-kernels, one pair per input channel (groups = 32).
    pub weight: Tensor,
}

impl SobelFilters {
    /// At `p` (`p/sobel_conv/weight`), filled with the fixed kernels.
    pub fn new(p: &nn::Path) -> Self {
        let mut weight = (p / "sobel_conv").zeros_no_train("weight", &[2 * CHANNELS, 1, 3, 3]);
        let x = [-1f32, 0., 1., -2., 0., 2., -1., 0., 1.];
        let y = [-1f32, -2., -1., 0., 0., 0., 1., 2., 1.];
        let pair = Tensor::stack(
            &[
                Tensor::from_slice(&x).view([1, 3, 3]),
                Tensor::from_slice(&y).view([1, 3, 3]),
            ],
            0,
        ); // [2, 1, 3, 3]
        let kernels = pair.repeat([CHANNELS, 1, 1, 1]).to_device(weight.device());
        tch::no_grad(|| weight.copy_(&kernels));
        SobelFilters { weight }
    }
}
