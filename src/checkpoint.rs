//! Strict safetensors checkpoints keyed by VarStore path (= the official state_dict key without
//! `module.`). Official `.tar` checkpoints are converted by `scripts/convert_checkpoint.py` first.
use std::collections::HashMap;
use std::io::Write;
use std::path::Path;

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use tch::{Kind, Tensor};

use crate::{Error, Result};

/// PyTorch BatchNorm buffers that tch does not have (they change nothing with a fixed momentum).
const IGNORED_SUFFIX: &str = "num_batches_tracked";

fn checkpoint_err(path: &Path, msg: impl Into<String>) -> Error {
    Error::Checkpoint {
        path: path.to_path_buf(),
        msg: msg.into(),
    }
}

/// The error for a file that does not parse as safetensors: for a PyTorch checkpoint (the
/// official `.tar` files: `torch.save`'s zip archive or legacy pickle), the conversion to run.
fn not_safetensors(path: &Path, bytes: &[u8], e: safetensors::SafeTensorError) -> Error {
    let zip = bytes.starts_with(b"PK\x03\x04");
    // Legacy torch.save: a pickle (protocol 2 or later starts with 0x80 and the protocol).
    let pickle = bytes.len() > 1 && bytes[0] == 0x80 && (2..=5).contains(&bytes[1]);
    let ext = path.extension().and_then(|x| x.to_str()).unwrap_or("");
    let torch_ext = matches!(ext, "tar" | "pth" | "pt" | "ckpt");
    if zip || pickle || torch_ext {
        let out = path.with_extension("safetensors");
        return checkpoint_err(
            path,
            format!(
                "a PyTorch checkpoint (torch.save), not safetensors: convert it once with \
                 `.venv/bin/python scripts/convert_checkpoint.py {} {}` and pass the .safetensors",
                path.display(),
                out.display()
            ),
        );
    }
    checkpoint_err(path, format!("not a safetensors file: {e}"))
}

fn kind_of(dtype: Dtype) -> Option<Kind> {
    Some(match dtype {
        Dtype::F32 => Kind::Float,
        Dtype::F64 => Kind::Double,
        Dtype::F16 => Kind::Half,
        Dtype::BF16 => Kind::BFloat16,
        _ => return None,
    })
}

/// How many names of each kind of mismatch an error lists.
const LISTED: usize = 4;

/// `what: n` and the first [`LISTED`] of `names`, e.g. `missing: 3 (a, b, c)`.
fn summarise(what: &str, names: &[String]) -> Option<String> {
    if names.is_empty() {
        return None;
    }
    let mut shown = names[..names.len().min(LISTED)].join(", ");
    if names.len() > LISTED {
        shown += &format!(", ... {} more", names.len() - LISTED);
    }
    Some(format!("{what}: {} ({shown})", names.len()))
}

/// Loads every variable of `vs` from the safetensors file `path`, strictly: missing,
/// unexpected, mis-shaped or non-float tensors are an [`Error::Checkpoint`] giving their counts
/// and the first few names of each. A trainer's optimiser-state file
/// (`step_N.state.safetensors`) is refused in one line saying so. `*.num_batches_tracked`
/// entries are accepted and ignored. Values are converted to each variable's kind.
pub fn load_weights(vs: &mut tch::nn::VarStore, path: &Path) -> Result<()> {
    let bytes = crate::io::read_bytes(path)?;
    let file = SafeTensors::deserialize(&bytes).map_err(|e| not_safetensors(path, &bytes, e))?;
    let mut vars = vs.variables();
    let mut names: Vec<String> = file.names().into_iter().cloned().collect();
    names.sort();
    // The trainer's optimiser state holds only `adam.{m,v,step}.<name>` tensors.
    if !names.is_empty() && names.iter().all(|n| n.starts_with("adam.")) {
        return Err(checkpoint_err(
            path,
            "a training-state file (Adam moments), not weights: pass the step_N.safetensors beside it",
        ));
    }
    let (mut unexpected, mut misshaped, mut not_float) = (Vec::new(), Vec::new(), Vec::new());
    let mut loaded: HashMap<String, (Tensor, Tensor)> = HashMap::new();
    for name in names {
        let view = file
            .tensor(&name)
            .map_err(|e| checkpoint_err(path, format!("{name}: {e}")))?;
        let Some(var) = vars.remove(&name) else {
            if !name.ends_with(IGNORED_SUFFIX) {
                unexpected.push(name);
            }
            continue;
        };
        let shape: Vec<i64> = view.shape().iter().map(|&d| d as i64).collect();
        if shape != var.size() {
            misshaped.push(format!(
                "{name} {shape:?}, the model needs {:?}",
                var.size()
            ));
            continue;
        }
        let Some(kind) = kind_of(view.dtype()) else {
            not_float.push(format!("{name} {:?}", view.dtype()));
            continue;
        };
        let value = Tensor::f_from_data_size(view.data(), &shape, kind)
            .map_err(|e| checkpoint_err(path, format!("{name}: {e}")))?;
        loaded.insert(name, (var, value));
    }
    let mut missing: Vec<String> = vars.into_keys().collect();
    missing.sort();
    let problems: Vec<String> = [
        summarise("missing", &missing),
        summarise("unexpected", &unexpected),
        summarise("of another shape", &misshaped),
        summarise("not float", &not_float),
    ]
    .into_iter()
    .flatten()
    .collect();
    if !problems.is_empty() {
        return Err(checkpoint_err(
            path,
            format!(
                "does not match the model ({} tensors in the file, {} in the model): {}",
                file.len(),
                vs.len(),
                problems.join("; ")
            ),
        ));
    }
    tch::no_grad(|| -> Result<()> {
        for (mut var, value) in loaded.into_values() {
            let value = value.to_kind(var.kind()).to_device(var.device());
            var.f_copy_(&value)?;
        }
        Ok(())
    })
}

/// Saves every variable of `vs` (float32, CPU) as safetensors at `path`, atomically.
pub fn save_weights(vs: &tch::nn::VarStore, path: &Path) -> Result<()> {
    let vars: Vec<(String, Tensor)> = vs
        .variables()
        .into_iter()
        .map(|(name, t)| (name, t.detach().to_kind(Kind::Float)))
        .collect();
    save_tensors(path, &vars)
}

/// Saves named tensors as safetensors at `path`, atomically, on the CPU: int64 tensors as I64,
/// every other kind as F32. The one safetensors writer (weights, training state).
pub fn save_tensors(path: &Path, tensors: &[(String, Tensor)]) -> Result<()> {
    let err = |msg: String| checkpoint_err(path, msg);
    let mut data = Vec::with_capacity(tensors.len());
    for (name, t) in tensors {
        let t = t.to_device(tch::Device::Cpu).contiguous();
        let (dtype, bytes): (Dtype, Vec<u8>) = match t.kind() {
            Kind::Int64 => (
                Dtype::I64,
                Vec::<i64>::try_from(t.view([-1]))?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            ),
            _ => (
                Dtype::F32,
                Vec::<f32>::try_from(t.to_kind(Kind::Float).view([-1]))?
                    .iter()
                    .flat_map(|v| v.to_le_bytes())
                    .collect(),
            ),
        };
        let shape: Vec<usize> = t.size().iter().map(|&d| d as usize).collect();
        data.push((name.clone(), dtype, shape, bytes));
    }
    let views = data
        .iter()
        .map(|(name, dtype, shape, bytes)| {
            TensorView::new(*dtype, shape.clone(), bytes)
                .map(|v| (name.clone(), v))
                .map_err(|e| err(format!("{name}: {e}")))
        })
        .collect::<Result<Vec<_>>>()?;
    let encoded =
        safetensors::serialize(views, &None).map_err(|e| err(format!("serialising: {e}")))?;
    crate::io::atomic_write(path, |w| w.write_all(&encoded))
}
