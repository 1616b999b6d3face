//! TorchScript export of the eval-mode network (`vismvs-export`).
//!
//! tch can save only single-output traces, so the traced function returns one tensor
//! `[1, 1 + n_stages, h, w]`: the last stage's depth, then every stage's prob map upsampled to the
//! last stage's resolution (`h, w` = H/2, W/2 for the standard cascade). Inputs are fixed in shape
//! by the trace: images `[1, N+1, 3, H, W]` (normalised as the official data loaders do, ref
//! first) and cams `[1, N+1, 2, 4, 4]` in the official layout at input resolution.
//!
//! The exported network is the one inference runs ([`export_checkpoint`]), on libtorch's
//! operations only, so that the file runs wherever PyTorch runs (CPU or CUDA).
use std::path::Path;

use tch::{CModule, Device, Kind, Tensor};

use crate::inference::Network;
use crate::model::{EvalLayout, Kernels, ModelOutput, Precision};
use crate::{Error, Result};

/// The shape the export is traced for.
#[derive(Clone, Debug, PartialEq)]
pub struct ExportShape {
    /// Source views N.
    pub num_src: i64,
    /// Input height H (multiple of 16).
    pub height: i64,
    /// Input width W (multiple of 16).
    pub width: i64,
}

/// The single export tensor `[B, 1 + n_stages, h, w]` of a forward result: depth, then probs.
pub fn stack_outputs(out: &ModelOutput) -> Tensor {
    let mut parts = vec![out.depth.shallow_clone()];
    parts.extend(out.probs.iter().map(Tensor::shallow_clone));
    Tensor::cat(&parts, 1)
}

/// Example inputs for tracing: unit-variance images and a plausible camera rig (values only
/// steer the trace's example run, not the graph).
fn example_inputs(shape: &ExportShape) -> (Tensor, Tensor) {
    let n = shape.num_src + 1;
    let opts = (Kind::Float, Device::Cpu);
    let images = Tensor::randn([1, n, 3, shape.height, shape.width], opts);
    let (w, h) = (shape.width as f64, shape.height as f64);
    let cams: Vec<Tensor> = (0..n)
        .map(|v| {
            let mut c = [0f32; 32];
            for i in 0..4 {
                c[i * 5] = 1.0; // identity extrinsic
            }
            c[3] = -0.05 * v as f32; // baseline along x
            c[16] = w as f32;
            c[18] = (w / 2.0) as f32;
            c[21] = w as f32;
            c[22] = (h / 2.0) as f32;
            c[26] = 1.0;
            c[28..32].copy_from_slice(&[2.0, 0.02, 256.0, 7.1]);
            Tensor::from_slice(&c).view([2, 4, 4])
        })
        .collect();
    (images, Tensor::stack(&cams, 0).unsqueeze(0).to_kind(opts.0))
}

/// Builds the network of `checkpoint` exactly as inference does ([`Network::load_with`]: the
/// `.yaml` beside it, the test cascade unless `depth_nums` says otherwise, float32) with
/// libtorch's operations only ([`Kernels::Reference`]) on `device`, and exports it to `out` with
/// [`export_torchscript`]. Returns the network.
pub fn export_checkpoint(
    checkpoint: &Path,
    depth_nums: Option<&[i64]>,
    device: Device,
    shape: &ExportShape,
    out: &Path,
) -> Result<Network> {
    let mut network = Network::load_with(
        checkpoint,
        depth_nums,
        Precision::Fp32,
        device,
        Kernels::Reference,
    )?;
    export_torchscript(&mut network, shape, out)?;
    Ok(network)
}

/// Traces `network` in eval mode with its stages for `shape` on its device and saves
/// TorchScript at `out` (atomically: a temporary file beside it, then a rename).
///
/// The network must run on [`Kernels::Reference`] (a trace records libtorch's operations, and
/// the file must run on any device PyTorch supports); it is traced in the official NCHW layout
/// ([`EvalLayout::Contiguous`]), restored afterwards. The variables are frozen while tracing (a
/// trace stores them as constants) and unfrozen afterwards.
pub fn export_torchscript(network: &mut Network, shape: &ExportShape, out: &Path) -> Result<()> {
    if network.net.kernels() != Kernels::Reference {
        return Err(Error::Msg(
            "export: the network must be built with Kernels::Reference (libtorch's operations \
             only), as export_checkpoint does"
                .into(),
        ));
    }
    network.net.check_stages(&network.stages)?;
    if shape.num_src < 1
        || shape.height % 16 != 0
        || shape.width % 16 != 0
        || shape.height <= 0
        || shape.width <= 0
    {
        return Err(Error::Msg(format!(
            "export: need num_src >= 1 and H, W positive multiples of 16, got {shape:?}"
        )));
    }
    let device = network.vs.device();
    let (images, cams) = example_inputs(shape);
    let (images, cams) = (images.to_device(device), cams.to_device(device));
    let Network {
        vs, net, stages, ..
    } = network;
    let layout = net.eval_layout();
    net.set_eval_layout(EvalLayout::Contiguous);
    vs.freeze();
    let module = tch::no_grad(|| {
        CModule::create_by_tracing("VisMvsNet", "forward", &[images, cams], &mut |inputs| {
            vec![stack_outputs(
                &net.forward_t(&inputs[0], &inputs[1], stages, false),
            )]
        })
    });
    // The trace's constants share storage and flags with the variables: save before unfreezing.
    let saved = module
        .map_err(Error::from)
        .and_then(|m| save_atomically(&m, out));
    vs.unfreeze();
    net.set_eval_layout(layout);
    saved
}

fn save_atomically(module: &CModule, out: &Path) -> Result<()> {
    let name = out
        .file_name()
        .ok_or_else(|| Error::invalid(out, "not a file path"))?;
    let mut tmp_name = std::ffi::OsString::from(".");
    tmp_name.push(name);
    tmp_name.push(format!(".tmp{}", std::process::id()));
    let tmp = out.with_file_name(tmp_name);
    let saved = module
        .save(&tmp)
        .map_err(Error::from)
        .and_then(|()| std::fs::rename(&tmp, out).map_err(|e| Error::io(out, e)));
    if saved.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    saved
}
