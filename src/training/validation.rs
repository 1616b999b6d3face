//! Validation with the official metrics (the official `val.py`) per stage, plus the last stage's
//! pair uncertainty as an occlusion detector (AUROC).
use serde::{Deserialize, Serialize};
use tch::{Device, Kind, Tensor};

use super::Event;
use crate::data::{MvsDataset, Sample};
use crate::io::Map;
use crate::metrics::ErrorPool;
use crate::model::{ModelOutput, StageSpec, VisMvsNet};
use crate::{Error, Result};

/// The official depth metrics (the official `val.py`), in units of the base interval Δ.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthStats {
    /// Mean |depth − gt| / Δ.
    pub l1: f64,
    /// Share of pixels with an error under 1 Δ.
    pub less1: f64,
    /// Share of pixels with an error under 3 Δ.
    pub less3: f64,
}

/// A validation result: per-image means (images without a valid pixel left out), as val.py.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Validation {
    /// Per stage, coarse to fine.
    pub stages: Vec<DepthStats>,
    /// AUROC of the last stage's log-uncertainty S as a detector of occluded source pixels,
    /// pooled over every source and image with occlusion masks (valid GT pixels only).
    pub auroc: Option<f64>,
    /// The last stage's depth, pooled over the valid pixels that every source sees (by the
    /// occlusion masks; None without masks or without such pixels).
    #[serde(default)]
    pub visible: Option<DepthStats>,
    /// The same over the valid pixels that at least one source cannot see.
    #[serde(default)]
    pub occluded: Option<DepthStats>,
    /// Images evaluated.
    pub images: usize,
}

impl Validation {
    /// A Markdown table: one row per stage, the last stage split by visibility, then the AUROC.
    pub fn markdown(&self) -> String {
        let row = |name: &str, st: &DepthStats| {
            format!(
                "| {name} | {:.3} | {:.1} % | {:.1} % |\n",
                st.l1,
                100.0 * st.less1,
                100.0 * st.less3
            )
        };
        let mut s = String::from("| stage | mean L1 (Δ) | < 1 Δ | < 3 Δ |\n|---|---|---|---|\n");
        for (k, st) in self.stages.iter().enumerate() {
            s += &row(&(k + 1).to_string(), st);
        }
        if let Some(v) = &self.visible {
            s += &row("last, pixels every source sees (pooled)", v);
        }
        if let Some(o) = &self.occluded {
            s += &row("last, pixels some source cannot see (pooled)", o);
        }
        let masks = self.visible.is_some() || self.occluded.is_some();
        s += &match (self.auroc, masks) {
            (Some(a), _) => format!(
                "\nOcclusion AUROC of the last stage's S: {a:.3} ({} images)\n",
                self.images
            ),
            (None, true) => format!(
                "\n({} images; no pair uncertainty, no AUROC)\n",
                self.images
            ),
            (None, false) => format!("\n({} images, no occlusion masks)\n", self.images),
        };
        s
    }
}

impl DepthStats {
    /// The pooled figures, None when the pool is empty.
    fn pooled(pool: &ErrorPool) -> Option<Self> {
        let m = pool.metrics();
        (m.valid_pixels > 0).then_some(DepthStats {
            l1: m.l1,
            less1: m.less1,
            less3: m.less3,
        })
    }
}

/// Runs `net` (eval mode, no gradients) on `samples` of `set` (evenly spaced indices; 0 = all)
/// and computes the official metrics per stage with [`crate::metrics::depth_metrics`] (GT
/// bilinearly resized to each stage, as the loss does), and the occlusion AUROC of the last
/// stage's S ([`crate::metrics::auroc`]; occluded = mask 0, masks resized nearest). A sample
/// that cannot be loaded is left out with [`Event::ValidationSampleSkipped`] (with
/// `skip_invalid`; otherwise it is the error).
pub fn validate(
    net: &VisMvsNet,
    stages: &[StageSpec],
    set: &MvsDataset,
    samples: usize,
    device: Device,
    progress: &mut dyn FnMut(Event),
) -> Result<Validation> {
    let n = set.len();
    let take = if samples == 0 { n } else { samples.min(n) };
    let mut tally = Tally::new(stages.len(), set.config().max_d as f64);
    for j in 0..take {
        let index = j * n / take;
        let sample = match set.get(index) {
            Ok(s) => s,
            // As in training: an unusable sample is left out with a warning (strict: an error).
            Err(e) if set.config().skip_invalid => {
                progress(Event::ValidationSampleSkipped {
                    index,
                    reason: &e.to_string(),
                });
                continue;
            }
            Err(e) => return Err(e),
        };
        let Some(gt) = &sample.gt else {
            return Err(Error::Msg(format!(
                "validation: {} view {} has no ground-truth depth",
                sample.meta.scene, sample.meta.ref_id
            )));
        };
        let images = sample.images.unsqueeze(0).to_device(device);
        let cams = sample.cams.unsqueeze(0).to_device(device);
        let gt = gt.unsqueeze(0).to_device(device); // [1, 1, H, W]
        let out = tch::no_grad(|| net.forward_t(&images, &cams, stages, false));
        tally.add(&sample, &out, &gt)?;
    }
    Ok(tally.validation(take))
}

/// Sums over the validation images: the metrics per stage, and the last stage's S with the
/// occlusion label of each valid GT pixel.
struct Tally {
    max_d: f64,
    /// Per stage: sums of (l1, less1, less3) over the images with a valid pixel.
    sums: Vec<[f64; 3]>,
    counts: Vec<usize>,
    scores: Vec<f32>,
    occluded: Vec<bool>,
    /// The last stage's errors at the pixels every source sees, and at the others.
    visible_pool: ErrorPool,
    occluded_pool: ErrorPool,
}

impl Tally {
    fn new(stages: usize, max_d: f64) -> Self {
        Tally {
            max_d,
            sums: vec![[0f64; 3]; stages],
            counts: vec![0usize; stages],
            scores: Vec::new(),
            occluded: Vec::new(),
            visible_pool: ErrorPool::default(),
            occluded_pool: ErrorPool::default(),
        }
    }

    /// Adds one sample: the network's output `out` and the GT depth `gt` `[1, 1, H, W]`.
    fn add(&mut self, sample: &Sample, out: &ModelOutput, gt: &Tensor) -> Result<()> {
        let d_min = sample.cams.double_value(&[0, 1, 3, 0]);
        let interval = sample.cams.double_value(&[0, 1, 3, 1]);
        // The last stage's maps stay for the visibility split and the AUROC.
        let mut last = None;
        for (s, stage) in out.stages.iter().enumerate() {
            let size = stage.depth.size();
            let depth = Map::from_tensor(&stage.depth)?;
            let gt_k =
                Map::from_tensor(&gt.upsample_bilinear2d([size[2], size[3]], false, None, None))?;
            let m = crate::metrics::depth_metrics(&depth, &gt_k, d_min, interval, self.max_d)?;
            if m.l1.is_finite() {
                self.sums[s][0] += m.l1;
                self.sums[s][1] += m.less1;
                self.sums[s][2] += m.less3;
                self.counts[s] += 1;
            }
            last = Some((size, depth, gt_k));
        }
        let (Some(occ), Some((size, depth, gt_k))) = (&sample.occlusion, last) else {
            return Ok(());
        };
        let pairs = &out.stages.last().expect("at least one stage").pairs;
        let valid = crate::metrics::valid_depths(d_min, interval, self.max_d);
        // [n_src, 1, h, w] at the stage size: 1 where the source sees the reference pixel.
        let masks = occ
            .to_kind(Kind::Float)
            .upsample_nearest2d([size[2], size[3]], None, None);
        let masks: Vec<Map> = (0..masks.size()[0])
            .map(|v| Map::from_tensor(&masks.get(v)))
            .collect::<Result<_>>()?;
        let [vis, occ] =
            crate::metrics::visibility_split(&depth, &gt_k, &masks, d_min, interval, self.max_d)?;
        self.visible_pool.merge(&vis);
        self.occluded_pool.merge(&occ);
        for (pair, mask) in pairs.iter().zip(&masks) {
            let s_map = Map::from_tensor(&pair.log_uncertainty)?;
            for ((&g, &vis), &s) in gt_k.iter().zip(mask.iter()).zip(s_map.iter()) {
                if valid.contains(&(g as f64)) {
                    self.scores.push(s);
                    self.occluded.push(vis < 0.5);
                }
            }
        }
        Ok(())
    }

    /// The per-image means and the AUROC, over `images` images.
    fn validation(&self, images: usize) -> Validation {
        let stages = self
            .sums
            .iter()
            .zip(&self.counts)
            .map(|(s, &c)| {
                let c = c as f64;
                DepthStats {
                    l1: s[0] / c,
                    less1: s[1] / c,
                    less3: s[2] / c,
                }
            })
            .collect();
        Validation {
            stages,
            auroc: crate::metrics::auroc(&self.scores, &self.occluded),
            visible: DepthStats::pooled(&self.visible_pool),
            occluded: DepthStats::pooled(&self.occluded_pool),
            images,
        }
    }
}
