//! The cost volumes of a stage (the official `homography.py` and `model_cas.py`): the source
//! features warped onto the reference's depth hypotheses by a homography, then either correlated
//! with the reference in 8 groups (one pair volume per source view) or, for MVSNet's variance
//! fusion, reduced to their variance over all views.
//!
//! The hypotheses are warped a few at a time, so that the 32-channel warped features (4x the
//! volume) never exist for all hypotheses at once; the result is the same volume.
use tch::{Kind, Tensor};

use super::regularizer::VOLUME_CHANNELS;
use crate::geometry;
use crate::kernels::layout::{channels_last, empty};
use crate::kernels::{add, Kernels};
use crate::traceable::empty_like_sized;

/// Bytes of warped 32-channel features that one `grid_sampler` call produces at most: the
/// product with the reference and the group sums then run on data still in cache.
pub const WARP_CHUNK_BYTES: i64 = 16 << 20;

/// The reference features `[B, 32, h, w]` as `[B, 8, 4, 1, h, w]`: the 8 correlation groups of
/// 4 channels, broadcast over hypotheses. Made once per stage for all source views, always
/// NCHW-contiguous: grid_sampler's warped features are, and the product of a channels-last
/// reference with them would be a strided loop. The values are the same in either layout.
fn reference_groups(reference: &Tensor) -> Tensor {
    let s = reference.size();
    let groups = VOLUME_CHANNELS;
    reference
        .contiguous()
        .reshape([s[0], groups, s[1] / groups, 1, s[2], s[3]])
}

/// A stage's reference features as the two ways of correlating read them: as given
/// (`[B, 32, h, w]`, for the kernels' one-pass correlation) and as `reference_groups`, made on
/// first use (for libtorch's operations).
pub struct ReferenceFeatures<'a> {
    features: &'a Tensor,
    groups: std::cell::OnceCell<Tensor>,
}

impl<'a> ReferenceFeatures<'a> {
    /// The reference features `[B, 32, h, w]` of a stage.
    pub fn new(features: &'a Tensor) -> Self {
        ReferenceFeatures {
            features,
            groups: std::cell::OnceCell::new(),
        }
    }

    /// The features as given.
    pub fn features(&self) -> &Tensor {
        self.features
    }

    fn groups(&self) -> &Tensor {
        self.groups.get_or_init(|| reference_groups(self.features))
    }
}

/// The source features warped to every hypothesis and correlated with the reference in groups.
///
/// `reference`: `[B, 32, h, w]`; `src`: `[B, 32, h, w]` (channels-last in eval: a source pixel's
/// channels are then gathered at once); `grid`: `[B, D*h, w, 2]` from
/// [`geometry::homography_grid`]. Returns `[B, 8, D, h, w]` of `out_kind`, channels-last when
/// `channels_last_out`: per group of 4 channels the sum (not the mean) of reference x warped
/// source. The sampling, the products and the sums run in the kind of `src` (float32 also for
/// bfloat16 inference); only the sums are rounded to `out_kind`.
///
/// Channels-last output comes from [`Kernels::correlate`] where the kernels take the inputs (one
/// pass, the same bits). Otherwise libtorch's operations: the hypotheses are warped a few at a
/// time (at most `chunk_bytes` of warped features, but one hypothesis at least); without
/// gradient the group sums are written straight into the output, with gradient the chunks are
/// concatenated.
pub fn warp_correlate(
    reference: &ReferenceFeatures,
    src: &Tensor,
    grid: &Tensor,
    out_kind: Kind,
    channels_last_out: bool,
    kernels: Kernels,
    chunk_bytes: i64,
) -> Tensor {
    let s = src.size();
    let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
    let d = grid.size()[1] / h;
    let groups = VOLUME_CHANNELS;
    let per_group = c / groups;
    let kind = src.kind();
    if channels_last_out {
        if let Some(volume) = kernels.correlate(reference.features, src, grid) {
            return volume.to_dtype(out_kind, false, false);
        }
    }
    let groups_of_reference = reference.groups();
    // grid_sampler's output is NCHW, so the group sums reduce over an outer axis (vectorised
    // along pixels).
    let chunk = hypotheses_per_chunk(src, d, chunk_bytes);
    let correlate = |d0: i64, out: Option<&Tensor>| {
        let k = chunk.min(d - d0);
        // interpolation 0 = bilinear, padding 0 = zeros, align_corners = false.
        let warped = src
            .grid_sampler(&grid.narrow(1, d0 * h, k * h), 0, 0, false) // [B, 32, k*h, w]
            .view([b, groups, per_group, k, h, w]);
        let product = warped * groups_of_reference;
        reduce_group_channels(&product, GroupReduction::Sum, out.map(|o| (o, d0)), kind)
    };
    let starts = (0..d).step_by(chunk as usize);
    let volume = if src.requires_grad() || reference.features.requires_grad() {
        Tensor::cat(&starts.map(|d0| correlate(d0, None)).collect::<Vec<_>>(), 2)
            .to_dtype(out_kind, false, false)
    } else {
        let out = empty_like_sized(src, &[b, groups, d, h, w], out_kind);
        for d0 in starts {
            let _ = correlate(d0, Some(&out));
        }
        out
    };
    if channels_last_out {
        channels_last(&volume)
    } else {
        volume
    }
}

/// How [`reduce_group_channels`] reduces a group's channels.
#[derive(Clone, Copy)]
enum GroupReduction {
    Sum,
    Mean,
}

/// Reduces `x` `[B, G, C/G, k, h, w]` over each group's channels in `kind`: into hypotheses
/// `d0..d0+k` of `out` `[B, G, D, h, w]` when given (directly when `out` has `kind`, else rounded
/// to its kind), or into a new `[B, G, k, h, w]` tensor.
fn reduce_group_channels(
    x: &Tensor,
    how: GroupReduction,
    out: Option<(&Tensor, i64)>,
    kind: Kind,
) -> Tensor {
    let reduce = |x: &Tensor| match how {
        GroupReduction::Sum => x.sum_dim_intlist(2, false, kind),
        GroupReduction::Mean => x.mean_dim(2, false, kind),
    };
    let Some((out, d0)) = out else {
        return reduce(x);
    };
    let mut slice = out.narrow(2, d0, x.size()[3]);
    if out.kind() == kind {
        match how {
            GroupReduction::Sum => x.sum_intlist_out(&slice, 2, false, kind),
            GroupReduction::Mean => x.mean_out(&slice, 2, false, kind),
        }
    } else {
        slice.copy_(&reduce(x));
        slice
    }
}

/// How many of `d` hypotheses of warped `[B, C, h, w]` features fit in `chunk_bytes` (at least 1).
pub fn hypotheses_per_chunk(features: &Tensor, d: i64, chunk_bytes: i64) -> i64 {
    let slice_bytes = features.numel() as i64 * features.kind().elt_size_in_bytes() as i64;
    (chunk_bytes / slice_bytes.max(1)).clamp(1, d)
}

/// MVSNet's variance cost volume: the per-channel variance over the reference and all warped
/// source features, averaged within the 8 groups of 4 channels.
///
/// `reference`: `[B, 32, h, w]`; `src_feats`: per source view `[B, 32, h, w]`; `grid(v, d0, k)`:
/// view `v`'s sampling grid `[B, k*h, w, 2]` for hypotheses `d0..d0+k` of `d`. Returns
/// `[B, 8, D, h, w]` of `out_kind` (the moments are summed in the features' kind), channels-last
/// when `channels_last_out`. The hypotheses go a few at a time (`chunk_bytes` of warped features
/// per view), so the 32-channel moments exist for one chunk only; without gradient each chunk's
/// variance is written straight into the output.
pub fn variance_volume(
    reference: &Tensor,
    src_feats: &[Tensor],
    grid: impl Fn(usize, i64, i64) -> Tensor,
    d: i64,
    out_kind: Kind,
    channels_last_out: bool,
    chunk_bytes: i64,
) -> Tensor {
    let s = reference.size();
    let (b, c, h, w) = (s[0], s[1], s[2], s[3]);
    let groups = VOLUME_CHANNELS;
    let kind = reference.kind();
    let n = (src_feats.len() + 1) as f64;
    let chunk = hypotheses_per_chunk(reference, d, chunk_bytes);
    // NCHW like the warped features, so that the sums run vectorised (see reference_groups).
    let reference = reference.contiguous().unsqueeze(2); // [B, 32, 1, h, w]
    let ref_sq = reference.square();
    let grad = reference.requires_grad() || src_feats.iter().any(Tensor::requires_grad);
    let chunk_variance = |d0: i64, out: Option<&Tensor>| {
        let k = chunk.min(d - d0);
        // Σ x and Σ x² from the reference on, one view after the other (the order of the sums
        // does not depend on the chunking).
        let (mut sum, mut sq) = (None::<Tensor>, None::<Tensor>);
        for (v, src) in src_feats.iter().enumerate() {
            let warped = geometry::warp(src, &grid(v, d0, k)); // [B, 32, k, h, w]
            let warped_sq = warped.square();
            sq = Some(match sq {
                Some(sq) => add(sq, &warped_sq),
                None => &ref_sq + warped_sq,
            });
            sum = Some(match sum {
                Some(sum) => add(sum, &warped),
                None => &reference + warped,
            });
        }
        let (sum, sq) = (sum.expect("a source view"), sq.expect("a source view"));
        let mean = sum / n;
        let variance = (sq / n - mean.square()).view([b, groups, c / groups, k, h, w]);
        reduce_group_channels(&variance, GroupReduction::Mean, out.map(|o| (o, d0)), kind)
    };
    let starts = (0..d).step_by(chunk as usize);
    if grad {
        let volume = Tensor::cat(
            &starts
                .map(|d0| chunk_variance(d0, None))
                .collect::<Vec<_>>(),
            2,
        )
        .to_dtype(out_kind, false, false);
        if channels_last_out {
            channels_last(&volume)
        } else {
            volume
        }
    } else {
        let out = empty(
            &[b, groups, d, h, w],
            channels_last_out,
            (out_kind, reference.device()),
        );
        for d0 in starts {
            let _ = chunk_variance(d0, Some(&out));
        }
        out
    }
}

#[cfg(test)]
mod tests {
    use super::super::feature::FEATURE_CHANNELS;
    use super::*;
    use tch::{Device, Kind};

    /// `got` is bfloat16 and equals the float32 `want` rounded once: within half a bfloat16 ulp
    /// (8 significant bits: at most 2^-8 of the value, at the bottom of a binade) plus the float32
    /// noise of the sums (2e-5 of the largest value). Had the sampling or the products run in
    /// bfloat16, sums with cancellation would be off by many ulps.
    fn assert_rounded_once(got: &Tensor, want: &Tensor, what: &str) {
        assert_eq!(got.kind(), Kind::BFloat16, "{what}");
        let err = (got.to_dtype(Kind::Float, false, false) - want).abs();
        let noise = 2e-5 * f64::try_from(want.abs().max()).unwrap();
        let bound = want.abs() * 2f64.powi(-8) + noise;
        let worst = f64::try_from((&err - &bound).max()).unwrap();
        assert!(worst <= 0.0, "{what}: {worst} past half an ulp");
        // Not float32 in disguise: some values did round.
        assert!(
            f64::try_from(err.max()).unwrap() > 1e-4,
            "{what}: nothing rounded"
        );
    }

    /// Chunk sizes for the tests: one chunk, and 2 hypotheses per chunk (5 = 2 + 2 + 1).
    fn chunkings(features: &Tensor) -> [i64; 2] {
        let slice = features.numel() as i64 * 4;
        [WARP_CHUNK_BYTES, 2 * slice + 1]
    }

    /// The chunked warp-and-correlate equals warping the whole volume, multiplying and summing
    /// each group of 4 channels, for a batch of 2, with and without gradient, in both layouts
    /// (the channels-last one by the fused pass), in one chunk and in three, and so are its
    /// gradients with respect to both feature maps.
    #[test]
    fn warp_correlate_equals_the_plain_formula() {
        tch::manual_seed(11);
        let (b, c, h, w, d) = (2, FEATURE_CHANNELS, 6, 10, 5);
        let opts = (Kind::Float, Device::Cpu);
        let reference = Tensor::randn([b, c, h, w], opts);
        let src = Tensor::randn([b, c, h, w], opts);
        let grid = Tensor::rand([b, d * h, w, 2], opts) * 2.2 - 1.1;
        let plain = {
            let warped = geometry::warp(&src, &grid); // [B, 32, D, h, w]
            (reference.unsqueeze(2) * warped)
                .view([b, VOLUME_CHANNELS, c / VOLUME_CHANNELS, d, h, w])
                .sum_dim_intlist(2, false, Kind::Float)
        };
        let chunks = chunkings(&src);
        assert_eq!(hypotheses_per_chunk(&src, d, chunks[1]), 2);
        for chunk_bytes in chunks {
            for (cl, kernels) in [
                (false, Kernels::FastCpu),
                (true, Kernels::Reference),
                (true, Kernels::FastCpu),
            ] {
                // Channels-last without gradient with the fast kernels is the one-pass
                // correlation; the others libtorch's operations.
                let reference_cl = if cl {
                    channels_last(&reference)
                } else {
                    reference.shallow_clone()
                };
                let got = tch::no_grad(|| {
                    warp_correlate(
                        &ReferenceFeatures::new(&reference_cl),
                        &channels_last(&src),
                        &grid,
                        Kind::Float,
                        cl,
                        kernels,
                        chunk_bytes,
                    )
                });
                assert_eq!(got.size(), [b, VOLUME_CHANNELS, d, h, w]);
                assert_eq!(got.is_contiguous(), !cl);
                let diff = f64::try_from((&got - &plain).abs().max()).unwrap();
                assert!(
                    diff < 1e-5,
                    "no grad, channels-last {cl}, {kernels:?}, {chunk_bytes} B: {diff}"
                );
                let got = tch::no_grad(|| {
                    warp_correlate(
                        &ReferenceFeatures::new(&reference_cl),
                        &channels_last(&src),
                        &grid,
                        Kind::BFloat16,
                        cl,
                        kernels,
                        chunk_bytes,
                    )
                });
                assert_eq!(got.is_contiguous(), !cl);
                assert_rounded_once(&got, &plain, &format!("{cl}, {chunk_bytes} B"));
            }
        }
        let r = reference.set_requires_grad(true);
        let s = src.set_requires_grad(true);
        let got = warp_correlate(
            &ReferenceFeatures::new(&r),
            &s,
            &grid,
            Kind::Float,
            false,
            Kernels::FastCpu,
            chunks[1],
        );
        let diff = f64::try_from((&got - &plain).abs().max()).unwrap();
        assert!(diff < 1e-5, "with grad: {diff}");
        let weights = Tensor::randn([b, VOLUME_CHANNELS, d, h, w], opts);
        (&got * &weights).sum(Kind::Float).backward();
        // The same gradient through the plain formula, from fresh leaves.
        let r0 = reference.detach().set_requires_grad(true);
        let s0 = src.detach().set_requires_grad(true);
        let plain = (r0.unsqueeze(2) * geometry::warp(&s0, &grid))
            .view([b, VOLUME_CHANNELS, c / VOLUME_CHANNELS, d, h, w])
            .sum_dim_intlist(2, false, Kind::Float);
        (plain * &weights).sum(Kind::Float).backward();
        for (name, t, t0) in [("reference", &r, &r0), ("src", &s, &s0)] {
            let scale = f64::try_from(t0.grad().abs().max()).unwrap();
            let diff = f64::try_from((t.grad() - t0.grad()).abs().max()).unwrap();
            assert!(
                scale > 0.0 && diff < 1e-5 * scale.max(1.0),
                "{name}: {diff} of {scale}"
            );
        }
    }

    /// The chunked variance volume equals MVSNet's formula on whole volumes (biased variance
    /// over the reference and the warped sources, then the mean within each group of 4 channels),
    /// with and without gradient, in both layouts, in one chunk and in three, and so are its
    /// gradients with respect to every feature map.
    #[test]
    fn variance_volume_equals_the_plain_formula() {
        tch::manual_seed(12);
        let (b, c, h, w, d, views) = (2, FEATURE_CHANNELS, 6, 10, 5, 3);
        let opts = (Kind::Float, Device::Cpu);
        let reference = Tensor::randn([b, c, h, w], opts);
        let srcs: Vec<Tensor> = (0..views)
            .map(|_| Tensor::randn([b, c, h, w], opts))
            .collect();
        let grids: Vec<Tensor> = (0..views)
            .map(|_| Tensor::rand([b, d * h, w, 2], opts) * 2.2 - 1.1)
            .collect();
        let grid = |v: usize, d0: i64, k: i64| grids[v].narrow(1, d0 * h, k * h);
        let plain = |reference: &Tensor, srcs: &[Tensor]| {
            let mut all = vec![reference.unsqueeze(2).expand([b, c, d, h, w], false)];
            all.extend(srcs.iter().zip(&grids).map(|(s, g)| geometry::warp(s, g)));
            Tensor::stack(&all, 0)
                .var_correction(Some([0].as_slice()), 0, false) // [B, 32, D, h, w]
                .view([b, VOLUME_CHANNELS, c / VOLUME_CHANNELS, d, h, w])
                .mean_dim(2, false, Kind::Float)
        };
        let want = plain(&reference, &srcs);
        let scale = f64::try_from(want.abs().max()).unwrap();
        let chunks = chunkings(&reference);
        for chunk_bytes in chunks {
            for cl in [false, true] {
                let srcs_cl: Vec<Tensor> = srcs.iter().map(channels_last).collect();
                let run = |kind| {
                    tch::no_grad(|| {
                        variance_volume(
                            &channels_last(&reference),
                            &srcs_cl,
                            grid,
                            d,
                            kind,
                            cl,
                            chunk_bytes,
                        )
                    })
                };
                let got = run(Kind::Float);
                assert_eq!(got.size(), [b, VOLUME_CHANNELS, d, h, w]);
                assert_eq!(got.is_contiguous(), !cl);
                let diff = f64::try_from((&got - &want).abs().max()).unwrap();
                assert!(
                    diff < 1e-5 * scale,
                    "no grad, channels-last {cl}, {chunk_bytes} B: {diff} of {scale}"
                );
                let got = run(Kind::BFloat16);
                assert_eq!(got.is_contiguous(), !cl);
                assert_rounded_once(&got, &want, &format!("variance, {cl}, {chunk_bytes} B"));
            }
        }
        let leaves = |t: &Tensor| t.detach().set_requires_grad(true);
        let (r, ss): (Tensor, Vec<Tensor>) =
            (leaves(&reference), srcs.iter().map(leaves).collect());
        let got = variance_volume(&r, &ss, grid, d, Kind::Float, false, chunks[1]);
        let diff = f64::try_from((&got - &want).abs().max()).unwrap();
        assert!(diff < 1e-5 * scale, "with grad: {diff} of {scale}");
        let weights = Tensor::randn([b, VOLUME_CHANNELS, d, h, w], opts);
        (&got * &weights).sum(Kind::Float).backward();
        let (r0, ss0): (Tensor, Vec<Tensor>) =
            (leaves(&reference), srcs.iter().map(leaves).collect());
        (plain(&r0, &ss0) * &weights).sum(Kind::Float).backward();
        for (i, (t, t0)) in std::iter::once((&r, &r0))
            .chain(ss.iter().zip(&ss0))
            .enumerate()
        {
            let scale = f64::try_from(t0.grad().abs().max()).unwrap();
            let diff = f64::try_from((t.grad() - t0.grad()).abs().max()).unwrap();
            assert!(
                scale > 0.0 && diff < 1e-5 * scale.max(1.0),
                "feature map {i}: {diff} of {scale}"
            );
        }
    }
}
