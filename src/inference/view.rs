//! One reference view: checks, the network under no-grad, the maps on the CPU, the files; a
//! failure (error or panic) is the view's, not the run's.
use tch::{Device, Tensor};

use super::network::Network;
use super::outputs::{write_view, OutputNames, ViewMaps};
use super::{InferConfig, SIZE_MULTIPLE};
use crate::data::{Geometry, Sample};
use crate::io::Map;
use crate::{Error, Result};

/// What one view produced besides its files.
pub(super) struct ViewResult {
    /// Source view ids used.
    pub sources: Vec<usize>,
    /// How the reference image was brought to the network size ([`describe`]).
    pub geometry: String,
    /// Fewer sources than asked, non-finite depths.
    pub warnings: Vec<String>,
}

/// Loads sample `load()`, runs the network and writes the view's files; a panic becomes the
/// view's error.
pub(super) fn attempt(
    load: impl FnOnce() -> Result<Sample>,
    net: &Network,
    device: Device,
    names: &OutputNames,
    cfg: &InferConfig,
) -> Result<ViewResult> {
    let attempt = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        infer_view(net, load()?, device, names, cfg)
    }));
    attempt.unwrap_or_else(|payload| {
        Err(Error::Msg(format!(
            "internal error: {}",
            panic_message(&*payload)
        )))
    })
}

/// Runs the network on one sample and writes its files (the depth map last).
fn infer_view(
    net: &Network,
    sample: Sample,
    device: Device,
    names: &OutputNames,
    cfg: &InferConfig,
) -> Result<ViewResult> {
    let meta = &sample.meta;
    let mut warnings = Vec::new();
    if meta.fewer_sources {
        warnings.push(format!(
            "{} source view(s) instead of {}",
            meta.source_ids.len(),
            cfg.num_src()
        ));
    }
    let size = meta.geometry.size();
    if size.width % SIZE_MULTIPLE != 0 || size.height % SIZE_MULTIPLE != 0 {
        return Err(Error::invalid(
            &meta.image_path,
            format!(
                "network input {}x{} is not a multiple of {SIZE_MULTIPLE}",
                size.width, size.height
            ),
        ));
    }
    // The reference image is written beside the depth map; the block of all images goes to the
    // network, which frees it after the feature net.
    let ref_image = sample.ref_image().copy(); // [3, H, W]
    let maps = run_network(
        net,
        sample.images,
        &sample.cams,
        device,
        cfg.write_uncertainty,
    )?;
    // The pool's kept pages would otherwise stay resident while the outputs are written and
    // the next view is read; faulting them in once per view is cheap beside the reuse within
    // the view (docs/performance.md, the pool of resident pages).
    crate::runtime::large_blocks::release_kept();
    let bad = crate::io::count_non_finite(maps.depth.as_slice());
    if bad > 0 {
        warnings.push(format!("{bad} non-finite depth value(s)"));
    }
    write_view(names, cfg, meta, &ref_image, &maps, net.depth_scale())?;
    Ok(ViewResult {
        sources: meta.source_ids.clone(),
        geometry: describe(&meta.geometry),
        warnings,
    })
}

/// The network's maps of one sample (`images` `[V+1, 3, H, W]`, taken and freed after the
/// feature net; `cams` `[V+1, 2, 4, 4]`), on the CPU; nothing of the network's output is kept.
fn run_network(
    net: &Network,
    images: Tensor,
    cams: &Tensor,
    device: Device,
    with_uncertainty: bool,
) -> Result<ViewMaps> {
    let output = tch::no_grad(|| {
        let batch = images.unsqueeze(0).to_device(device); // [1, V+1, 3, H, W]
        drop(images);
        let cams = cams.unsqueeze(0).to_device(device); // [1, V+1, 2, 4, 4]
        net.net.forward_owned_t(batch, &cams, &net.stages, false)
    });
    let depth = Map::from_tensor(&output.depth)?;
    let probs = output
        .probs
        .iter()
        .map(Map::from_tensor)
        .collect::<Result<_>>()?;
    let uncertainties = match output.stages.last() {
        Some(last) if with_uncertainty => last
            .pairs
            .iter()
            .map(|p| Map::from_tensor(&p.log_uncertainty))
            .collect::<Result<_>>()?,
        _ => Vec::new(),
    };
    Ok(ViewMaps {
        depth,
        probs,
        uncertainties,
    })
}

/// A line saying how the reference image was brought to the network size.
fn describe(g: &Geometry) -> String {
    let w = &g.window;
    let how = if g.padded {
        "padded with zeros"
    } else if (w.width, w.height) == (g.resized.width, g.resized.height) {
        "no crop"
    } else {
        "centre-cropped"
    };
    format!(
        "{}x{} resized to {}x{}, window {}x{} at ({}, {}): {how}",
        g.original.width,
        g.original.height,
        g.resized.width,
        g.resized.height,
        w.width,
        w.height,
        w.x0,
        w.y0
    )
}

fn panic_message(payload: &(dyn std::any::Any + Send)) -> String {
    if let Some(s) = payload.downcast_ref::<&str>() {
        s.to_string()
    } else if let Some(s) = payload.downcast_ref::<String>() {
        s.clone()
    } else {
        "panic".into()
    }
}
