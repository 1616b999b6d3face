//! The network's fast CPU paths, behind one seam: [`Kernels`].
//!
//! `src/model/` states the network as the paper and the official `model_cas.py` do, in libtorch
//! operations. Every place where this crate computes the same thing faster on a CPU asks a
//! [`Kernels`] value, chosen once when the network is built
//! ([`crate::model::VisMvsNet::with_kernels`]):
//!
//! - [`Kernels::Reference`]: libtorch's own operations only, what the official code runs. A
//!   TorchScript trace, CUDA and any other device use it; its graph holds no CPU-only operator.
//! - [`Kernels::FastCpu`]: where an input qualifies (float32 on the CPU, the layouts and shapes each
//!   kernel was written for, and for most of them no gradient to record), the crate's own kernels;
//!   everything else falls back to the reference operation. They are:
//!   - [`winograd`]: the regularisers' 3x3x3 convolutions by Winograd's F(2x2, 3x3), with the
//!     BatchNorm shift, the ReLU and the BasicBlock's residual in the same pass;
//!   - [`correlate`]: the warp, the product with the reference and the group sums of a pair cost
//!     volume in one pass, bit-identical to libtorch's three kernels;
//!   - depth taps: the one-channel score heads' 3x3x3 convolution as a 2D convolution to three
//!     channels, one per depth tap;
//!   - row split: a small batch-1 3D convolution cut into two halves along H and run as a batch of
//!     2, which libtorch's CPU dispatch sends to oneDNN instead of its slow native kernel;
//!   - libtorch's fused `_add_relu_` for the BasicBlock's end (a CPU-only operator);
//!   - the early concatenation of the first UNet decoder level ([`mod@concat`]);
//!   - [`consistency`]: the AVX2 loops of the point-cloud fusion's geometric test.
//!
//! Each kernel is tested against the libtorch operation it replaces, in its own module.
//! docs/performance.md says what each one buys and how to measure it.
pub mod concat;
pub mod consistency;
mod conv;
pub mod correlate;
pub mod layout;
pub mod winograd;

use tch::{Device, Kind, Tensor};

pub use concat::Join;
pub use conv::ConvGeometry;

/// Which implementation of the network's operations runs: chosen once per network.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernels {
    /// libtorch's operations only (TorchScript export, CUDA, and reference runs on the CPU).
    Reference,
    /// The crate's CPU kernels wherever an input qualifies, libtorch's operations elsewhere.
    FastCpu,
}

impl Kernels {
    /// The default for a network on `device`: [`Kernels::FastCpu`] on the CPU,
    /// [`Kernels::Reference`] anywhere else.
    pub fn for_device(device: Device) -> Self {
        if device == Device::Cpu {
            Kernels::FastCpu
        } else {
            Kernels::Reference
        }
    }

    /// A bias-free (or biased) convolution of `x` `[N, C, (D,) H, W]` with `weight` (PyTorch's
    /// layout), `geometry`'s stride, padding and transposition, followed by `then`.
    pub fn conv(
        self,
        geometry: &ConvGeometry,
        x: &Tensor,
        weight: &Tensor,
        bias: Option<&Tensor>,
        then: Epilogue,
    ) -> Tensor {
        match self {
            Kernels::Reference => self.epilogue(geometry.convolve(x, weight, bias), then),
            Kernels::FastCpu => conv::fast(geometry, x, weight, bias, then),
        }
    }

    /// `then` applied to a convolution's output `out` as its own pass(es).
    pub fn epilogue(self, out: Tensor, then: Epilogue) -> Tensor {
        match then {
            Epilogue::Nothing => out,
            Epilogue::Relu => relu(out),
            Epilogue::AddRelu(residual) => self.add_relu(out, residual),
        }
    }

    /// `relu(a + b)`: in one pass over `a` (libtorch's `_add_relu_`) where it applies and the
    /// kernels are [`Kernels::FastCpu`], as [`add`] then [`relu`] otherwise.
    pub fn add_relu(self, a: Tensor, b: &Tensor) -> Tensor {
        match self {
            Kernels::FastCpu if add_relu_applies(&a, b) => add_relu_in_place(a, b),
            _ => relu(add(a, b)),
        }
    }

    /// The group-wise correlation volume `[B, 8, D, h, w]` (channels-last) of `reference`
    /// `[B, 32, h, w]` and `src` sampled at `grid` `[B, D*h, w, 2]`, by [`correlate::correlate`]
    /// where the inputs qualify and the kernels are [`Kernels::FastCpu`]; `None` tells the caller
    /// to run libtorch's operations.
    pub fn correlate(self, reference: &Tensor, src: &Tensor, grid: &Tensor) -> Option<Tensor> {
        (self == Kernels::FastCpu && correlate::applies(reference, src, grid)).then(|| {
            let threads = tch::get_num_threads().max(1) as usize;
            correlate::correlate(reference, src, grid, threads)
        })
    }

    /// How the first decoder level of a UNet joins its upsampled map to `skip` (see [`Join`]):
    /// in eval with [`Kernels::FastCpu`] a large skip moves into the concatenation buffer at once.
    pub fn decoder_join(self, skip: Tensor, train: bool) -> Join {
        if self == Kernels::FastCpu && !train {
            Join::early_if_large(skip)
        } else {
            Join::deferred(skip)
        }
    }
}

/// What follows a convolution in the same pass over its output.
#[derive(Clone, Copy, Debug)]
pub enum Epilogue<'a> {
    /// Nothing.
    Nothing,
    /// `relu(out)`.
    Relu,
    /// `relu(out + residual)`, `residual` of the output's shape (a BasicBlock's end).
    AddRelu(&'a Tensor),
}

/// ReLU, in place when `x` is a temporary that autograd does not need (eval, no gradient).
pub fn relu(x: Tensor) -> Tensor {
    if x.requires_grad() {
        x.relu()
    } else {
        let mut x = x;
        let _ = x.relu_();
        x
    }
}

/// `a + b`, in place in `a` when autograd needs neither (eval, no gradient); `b` may broadcast
/// onto `a`.
pub fn add(a: Tensor, b: &Tensor) -> Tensor {
    if a.requires_grad() || b.requires_grad() {
        a + b
    } else {
        let mut a = a;
        let _ = a.g_add_(b);
        a
    }
}

/// Whether [`add_relu_in_place`] takes `a` and `b`: float32 CPU tensors of one shape that
/// autograd needs neither of (libtorch's kernel has no other variant).
fn add_relu_applies(a: &Tensor, b: &Tensor) -> bool {
    a.kind() == Kind::Float
        && b.kind() == Kind::Float
        && a.device() == Device::Cpu
        && a.size() == b.size()
        && !(a.requires_grad() || b.requires_grad())
}

/// `relu(a + b)` in place in `a` by libtorch's one-pass `_add_relu_`: the same float32 sum and
/// clamp as the two operations, except that it clamps +inf to the largest float.
fn add_relu_in_place(a: Tensor, b: &Tensor) -> Tensor {
    let mut a = a;
    let _ = a.internal_add_relu_(b);
    a
}

#[cfg(test)]
mod tests {
    use super::*;
    use layout::channels_last;

    /// The one-pass `add_relu` gives the add and the ReLU bit for bit on finite values, and
    /// works in place only without autograd; the reference path gives the same values.
    #[test]
    fn add_relu_equals_add_then_relu() {
        tch::manual_seed(2);
        let opts = (Kind::Float, Device::Cpu);
        let a = channels_last(&Tensor::randn([1, 8, 3, 5, 7], opts));
        let b = Tensor::randn([1, 8, 3, 5, 7], opts);
        let expected = (&a + &b).relu();
        assert!(add_relu_applies(&a, &b));
        assert!(add_relu_in_place(a.copy(), &b).equal(&expected));
        for kernels in [Kernels::FastCpu, Kernels::Reference] {
            assert!(
                kernels.add_relu(a.copy(), &b).equal(&expected),
                "{kernels:?}"
            );
            let leaf = a.copy().set_requires_grad(true);
            let out = kernels.add_relu(leaf.shallow_clone(), &b);
            assert!(out.requires_grad());
            out.sum(Kind::Float).backward();
            let grad = leaf.grad();
            assert!(grad.equal(&(&a + &b).gt(0.0).to_kind(Kind::Float)));
        }
        assert!(!add_relu_applies(
            &a.to_kind(Kind::Double),
            &b.to_kind(Kind::Double)
        ));
        assert!(!add_relu_applies(&a, &b.narrow(4, 0, 1)));
    }

    /// The default kernels: fast on the CPU, libtorch's on CUDA.
    #[test]
    fn kernels_for_device() {
        assert_eq!(Kernels::for_device(Device::Cpu), Kernels::FastCpu);
        assert_eq!(Kernels::for_device(Device::Cuda(1)), Kernels::Reference);
    }
}
