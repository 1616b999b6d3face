//! The first decoder level's concatenation `[up, skip]` of a UNet, built early in eval.
//!
//! A decoder level concatenates its upsampled map with the encoder's skip along the channels.
//! For its first (coarsest) level the skip is ready long before the upsampled map: here it is
//! copied into the second half of the concatenation buffer as soon as the bottom is computed,
//! and freed, and the upsampled map is copied into the first half when it is ready. The buffer
//! holds the same values with the same strides as `Tensor::cat` would give (the next
//! convolution's input is the same to the bit) and the copies are the two that the
//! concatenation makes, but the skip, the upsampled map and the buffer are never alive at once:
//! for the 3D regularisers, whose only decoder level this is, one full-resolution volume less
//! at the peak.
use tch::Tensor;

use super::layout::{empty, is_channels_last};

/// The skip size from which the concatenation is built early. For small skips the two copies
/// into halves of a buffer cost more than `Tensor::cat`'s one kernel and save little memory.
const EARLY_CONCAT_BYTES: i64 = 16 << 20;

/// How a decoder level joins its upsampled map to its skip (see the module docs).
pub enum Join {
    /// `Tensor::cat(&[up, skip], 1)` when the upsampled map is ready.
    Deferred(Tensor),
    /// The buffer `[N, 2C, ...]`, the skip already in its second half.
    Early(Tensor),
}

impl Join {
    /// A plain concatenation with `skip` later.
    pub fn deferred(skip: Tensor) -> Self {
        Join::Deferred(skip)
    }

    /// [`Join::Early`] for a skip of at least `EARLY_CONCAT_BYTES` (16 MiB) in a layout a convolution
    /// makes (contiguous or channels-last), [`Join::Deferred`] otherwise.
    pub fn early_if_large(skip: Tensor) -> Self {
        let bytes = skip.numel() as i64 * skip.kind().elt_size_in_bytes() as i64;
        if bytes >= EARLY_CONCAT_BYTES && (skip.is_contiguous() || is_channels_last(&skip)) {
            Join::Early(early_buffer(skip))
        } else {
            Join::Deferred(skip)
        }
    }

    /// The concatenation `[up, skip]` along the channels.
    pub fn join(self, up: Tensor) -> Tensor {
        match self {
            Join::Deferred(skip) => Tensor::cat(&[up, skip], 1),
            Join::Early(buffer) => join_early(buffer, up),
        }
    }
}

/// Moves `skip` `[N, C, ...]` (contiguous or channels-last) into a `[N, 2C, ...]` buffer laid out
/// as the concatenation of two tensors of its layout would be (a decoder level's upsampled map
/// has as many channels as its skip, and the skip's layout: the deconvolution keeps its
/// input's).
fn early_buffer(skip: Tensor) -> Tensor {
    let mut size = skip.size();
    let c = size[1];
    size[1] *= 2;
    let buffer = empty(&size, is_channels_last(&skip), (skip.kind(), skip.device()));
    buffer.narrow(1, c, c).copy_(&skip);
    buffer
}

/// `[up, skip]` in `buffer` (`Tensor::cat` where `up` does not match the buffer's first half in
/// shape, kind or layout).
fn join_early(buffer: Tensor, up: Tensor) -> Tensor {
    let c = buffer.size()[1] / 2;
    let mut first = buffer.narrow(1, 0, c);
    let cl = is_channels_last(&buffer);
    let same_layout = if cl {
        is_channels_last(&up)
    } else {
        up.is_contiguous() && !is_channels_last(&up)
    };
    if up.size() == first.size() && up.kind() == buffer.kind() && same_layout {
        first.copy_(&up);
        buffer
    } else {
        Tensor::cat(&[up, buffer.narrow(1, c, c)], 1)
    }
}

#[cfg(test)]
mod tests {
    use super::super::layout::channels_last;
    use super::*;
    use tch::{Device, Kind};

    /// The early concatenation equals `Tensor::cat` in values and strides, for contiguous and
    /// channels-last maps and volumes, and where the upsampled map's layout differs.
    #[test]
    fn early_concat_equals_cat() {
        tch::manual_seed(3);
        let opts = (Kind::Float, Device::Cpu);
        for size in [vec![1, 8, 6, 10], vec![2, 8, 4, 6, 10]] {
            for cl in [false, true] {
                let make = || {
                    let t = Tensor::randn(&size, opts);
                    if cl {
                        channels_last(&t)
                    } else {
                        t
                    }
                };
                let (up, skip) = (make(), make());
                let want = Tensor::cat(&[up.shallow_clone(), skip.shallow_clone()], 1);
                let got = Join::Early(early_buffer(skip)).join(up);
                assert_eq!(got.size(), want.size());
                assert_eq!(got.stride(), want.stride(), "{size:?}, channels-last {cl}");
                assert!(got.equal(&want));
                // An upsampled map of the other layout falls back to the concatenation.
                let skip = make();
                let other = if cl {
                    Tensor::randn(&size, opts)
                } else {
                    channels_last(&Tensor::randn(&size, opts))
                };
                let want = Tensor::cat(&[other.shallow_clone(), skip.shallow_clone()], 1);
                let got = Join::Early(early_buffer(skip)).join(other);
                assert_eq!(
                    got.stride(),
                    want.stride(),
                    "{size:?}, mixed, channels-last {cl}"
                );
                assert!(got.equal(&want));
            }
        }
    }

    /// Only skips of at least the threshold are joined early.
    #[test]
    fn only_large_skips_are_joined_early() {
        let opts = (Kind::Float, Device::Cpu);
        let small = Tensor::zeros([1, 8, 4, 6, 10], opts);
        assert!(matches!(Join::early_if_large(small), Join::Deferred(_)));
        let large = Tensor::zeros([1, 8, 8, 256, 256], opts); // 16 MiB
        assert!(matches!(Join::early_if_large(large), Join::Early(_)));
    }
}
