//! Tensors made from another tensor, so that a TorchScript trace holds no device constant.
//!
//! A trace records `Tensor::arange(n, (kind, device))` or `Tensor::empty(size, (kind, device))`
//! with the device of the example run as a constant: the file would then make those tensors on
//! that device wherever it runs. The `*_like` operations take the device (and the kind) from
//! their input instead, so these helpers derive every new tensor from one the network already
//! has. For the same reason the network converts kinds with `to_dtype` (recorded without a
//! device), not tch's `to_kind` (recorded with the tensor's device).
use tch::{Kind, Tensor};

/// One element of `like` viewed as `[1, 1, ...]` of `rank` axes (`like` must not be empty).
fn one_element(like: &Tensor, rank: usize) -> Tensor {
    like.reshape([-1])
        .narrow(0, 0, 1)
        .view(vec![1i64; rank].as_slice())
}

/// `0, 1, ..., n - 1` `[n]` of `like`'s kind and device (exact integers below 2^24 in float32).
pub fn arange_like(like: &Tensor, n: i64) -> Tensor {
    let ones = one_element(like, 1).expand([n], false).ones_like();
    ones.cumsum(0, like.kind()) - 1.0
}

/// `n` ones `[n]` of `like`'s kind and device.
pub fn ones_like_sized(like: &Tensor, n: i64) -> Tensor {
    one_element(like, 1).expand([n], false).ones_like()
}

/// An uninitialised contiguous tensor of `size` with `like`'s device and `kind`.
pub fn empty_like_sized(like: &Tensor, size: &[i64], kind: Kind) -> Tensor {
    let like = if like.kind() == kind {
        like.shallow_clone()
    } else {
        one_element(like, 1).to_kind(kind)
    };
    one_element(&like, size.len())
        .expand(size, false)
        .empty_like()
        .contiguous()
}

#[cfg(test)]
mod tests {
    use super::*;
    use tch::Device;

    /// The helpers give `arange`, `ones` and `empty` of the asked shape, kind and device.
    #[test]
    fn like_tensors_equal_the_direct_ones() {
        let opts = (Kind::Float, Device::Cpu);
        let like = Tensor::randn([2, 3], opts);
        for n in [1, 5, 64] {
            assert!(arange_like(&like, n).equal(&Tensor::arange(n, opts)), "{n}");
            assert!(ones_like_sized(&like, n).equal(&Tensor::ones([n], opts)));
        }
        let e = empty_like_sized(&like, &[2, 8, 4, 5, 6], Kind::BFloat16);
        assert_eq!(e.size(), [2, 8, 4, 5, 6]);
        assert_eq!(e.kind(), Kind::BFloat16);
        assert!(e.is_contiguous());
        let e = empty_like_sized(&like, &[3, 2], Kind::Float);
        assert!(e.is_contiguous() && e.size() == [3, 2]);
    }
}
