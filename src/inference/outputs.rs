//! The files of one reference view (module docs of [`super`]), each written atomically and the
//! depth map last, so that a view whose files all exist is complete.
use std::path::PathBuf;

use tch::Tensor;

use super::InferConfig;
use crate::data::{SampleMeta, Size};
use crate::io::{ColmapArray, Map};
use crate::viz::{colorize, ColorMap};
use crate::Result;

pub use crate::io::OutputNames;

impl OutputNames {
    /// Every file the settings ask for, the depth map last (it is written last).
    pub fn required(&self, cfg: &InferConfig, v: usize, sources: &[usize]) -> Vec<PathBuf> {
        let mut files = vec![self.image(v), self.cam(v)];
        files.extend(self.probs(v));
        if cfg.write_uncertainty {
            files.extend(sources.iter().map(|&s| self.uncertainty(v, s)));
        }
        if cfg.previews {
            files.push(self.depth_preview(v));
            files.push(self.conf_preview(v));
        }
        if cfg.colmap {
            files.push(self.colmap(v));
        }
        files.push(self.depth(v));
        files
    }
}

/// What the network made of one view, on the CPU, at depth resolution.
pub(super) struct ViewMaps {
    /// The final depth.
    pub depth: Map,
    /// Every stage's probability, coarse to fine, upsampled to depth resolution.
    pub probs: Vec<Map>,
    /// The last stage's log-uncertainty S per source (empty without `write_uncertainty`).
    pub uncertainties: Vec<Map>,
}

/// Writes the files of a reference view (`ref_image` `[3, H, W]`, as the network took it): image
/// and camera at depth resolution (the intrinsics divided by `depth_scale`), probabilities,
/// uncertainties, previews, COLMAP depth, then the depth map.
pub(super) fn write_view(
    names: &OutputNames,
    cfg: &InferConfig,
    meta: &SampleMeta,
    ref_image: &Tensor,
    maps: &ViewMaps,
    depth_scale: i64,
) -> Result<()> {
    let id = meta.ref_id;
    let depth = &maps.depth;
    let depth_size = Size::new(depth.width(), depth.height());
    let ref_small = crate::data::transform::resize_bilinear(ref_image, depth_size);
    crate::io::write_rgb(&names.image(id), &crate::io::network_to_rgb(&ref_small)?)?;
    let (cam, range) = &meta.cameras[0];
    let s = 1.0 / depth_scale as f64;
    crate::io::write_cam(&names.cam(id), &cam.scaled(s, s), range)?;
    for (k, p) in maps.probs.iter().enumerate() {
        crate::io::write_pfm_map(&names.prob(id, k + 1), p)?;
    }
    for (u, &src) in maps.uncertainties.iter().zip(&meta.source_ids) {
        crate::io::write_pfm_map(&names.uncertainty(id, src), u)?;
    }
    if cfg.previews {
        let lo = range.start;
        let hi = range
            .max
            .unwrap_or(range.start + range.interval * (range.num_or(256) - 1.0));
        let img = colorize(depth, lo, hi, ColorMap::Viridis, |v| v > 0.0, [0, 0, 0]);
        crate::io::write_rgb(&names.depth_preview(id), &img)?;
        let conf = maps.probs.last().expect("at least one stage");
        let img = colorize(conf, 0.0, 1.0, ColorMap::Magma, |_| true, [0, 0, 0]);
        crate::io::write_rgb(&names.conf_preview(id), &img)?;
    }
    if cfg.colmap {
        crate::io::write_colmap_array(&names.colmap(id), &ColmapArray::from_map(depth))?;
    }
    crate::io::write_pfm_map(&names.depth(id), depth)
}
