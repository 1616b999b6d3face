//! Channels-last memory layout of `[N, C, ...]` tensors: the same shape and values, the channels
//! contiguous in memory (NHWC / NDHWC strides).
use tch::{Device, Kind, Tensor};

/// Whether `x` (`[N, C, ...]`, C > 1) has channels-last strides (channels contiguous).
pub fn is_channels_last(x: &Tensor) -> bool {
    x.dim() >= 4 && x.size()[1] > 1 && x.stride()[1] == 1
}

/// `x` (`[N, C, H, W]` or `[N, C, D, H, W]`) with channels-last strides: the same shape and
/// values, channels contiguous in memory. Free when `x` already is.
pub fn channels_last(x: &Tensor) -> Tensor {
    match x.dim() {
        4 => x.permute([0, 2, 3, 1]).contiguous().permute([0, 3, 1, 2]),
        5 => x
            .permute([0, 2, 3, 4, 1])
            .contiguous()
            .permute([0, 4, 1, 2, 3]),
        _ => x.shallow_clone(),
    }
}

/// An uninitialised `[N, C, ...]` tensor, with channels-last strides when `channels_last`.
pub fn empty(size: &[i64], channels_last: bool, opts: (Kind, Device)) -> Tensor {
    let rank = size.len();
    if !channels_last || rank < 3 {
        return Tensor::empty(size, opts);
    }
    // Stored as [N, ..., C], viewed as [N, C, ...].
    let stored: Vec<i64> = [size[0]]
        .into_iter()
        .chain(size[2..].iter().copied())
        .chain([size[1]])
        .collect();
    let order: Vec<i64> = [0, rank as i64 - 1]
        .into_iter()
        .chain(1..rank as i64 - 1)
        .collect();
    Tensor::empty(stored, opts).permute(order)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `empty` has the requested shape, with the strides `channels_last` gives (or contiguous).
    #[test]
    fn empty_has_the_shape_and_layout_asked_for() {
        let opts = (Kind::Float, Device::Cpu);
        for size in [vec![2, 8, 3, 4], vec![2, 8, 3, 4, 5]] {
            let cl = empty(&size, true, opts);
            assert_eq!(cl.size(), size);
            assert!(is_channels_last(&cl));
            assert_eq!(
                cl.stride(),
                channels_last(&Tensor::zeros(&size, opts)).stride()
            );
            let plain = empty(&size, false, opts);
            assert_eq!(plain.size(), size);
            assert!(plain.is_contiguous() && !is_channels_last(&plain));
        }
    }
}
