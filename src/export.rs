//! TorchScript export of the eval-mode network (`vismvs-export`).
//!
//! tch can save only single-output traces, so the traced function returns one tensor
//! `[1, 1 + n_stages, h, w]`: the last stage's depth, then every stage's prob map upsampled to the
//! last stage's resolution (`h, w` = H/2, W/2 for the standard cascade). Inputs are fixed in shape
//! by the trace: images `[1, N+1, 3, H, W]` (normalised as the official data loaders do, ref first)
//! and cams `[1, N+1, 2, 4, 4]` in the official layout at input resolution.
use std::path::Path;

use tch::{nn, CModule, Device, Kind, Tensor};

use crate::model::{ModelOutput, StageSpec, VisMvsNet};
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

/// Traces `net` (whose variables are in `vs`) in eval mode with `stages` for `shape` and saves
/// TorchScript at `out` (atomically: a temporary file beside it, then a rename). The variables are
/// frozen while tracing (a trace stores them as constants) and unfrozen afterwards. A trace
/// records libtorch operations only, so the network's own fused kernels are off while tracing
/// (libtorch's kernels give the same values) and on again afterwards.
pub fn export_torchscript(
    vs: &mut nn::VarStore,
    net: &mut VisMvsNet,
    stages: &[StageSpec],
    shape: &ExportShape,
    out: &Path,
) -> Result<()> {
    net.check_stages(stages)?;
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
    let (images, cams) = example_inputs(shape);
    vs.freeze();
    let fused = net.fused_kernels();
    net.set_fused_kernels(false);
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
    net.set_fused_kernels(fused);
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
