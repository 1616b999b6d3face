//! The network of a run: the model config beside the checkpoint, the stages run at test time,
//! and the strictly loaded weights.
use std::path::Path;

use serde::Deserialize;
use tch::Device;

use super::InferConfig;
use crate::model::{Kernels, ModelConfig, Precision, StageSpec, VisMvsNet};
use crate::{Error, Result};

/// The model config beside a checkpoint: `F` with extension `.yaml`, key `model:`.
/// Returns the config and where it came from.
pub fn model_config_for(checkpoint: &Path) -> Result<(ModelConfig, String)> {
    let path = checkpoint.with_extension("yaml");
    if !path.is_file() {
        return Ok((
            ModelConfig::default(),
            format!(
                "default (no {}; the paper's three-stage network)",
                path.display()
            ),
        ));
    }
    #[derive(Deserialize)]
    struct Beside {
        #[serde(default)]
        model: ModelConfig,
        #[serde(default, rename = "data")]
        _data: Option<serde_yaml_ng::Value>,
    }
    let b: Beside = crate::config::load_checked(&path, |b: &Beside| b.model.validate())?;
    Ok((b.model, path.display().to_string()))
}

/// The stages run at test time: the model's, with `depth_nums` (default 64, 32, 16 for three
/// stages, otherwise the model's own).
pub fn test_stages(model: &ModelConfig, depth_nums: Option<&[i64]>) -> Result<Vec<StageSpec>> {
    let nums: Vec<i64> = match depth_nums {
        Some(d) => d.to_vec(),
        None if model.stages.len() == 3 => ModelConfig::test_cascade()
            .iter()
            .map(|s| s.depth_num)
            .collect(),
        None => model.stages.iter().map(|s| s.depth_num).collect(),
    };
    if nums.len() != model.stages.len() {
        return Err(Error::Msg(format!(
            "depth_nums {nums:?}: the network has {} stages",
            model.stages.len()
        )));
    }
    Ok(model
        .stages
        .iter()
        .zip(nums)
        .map(|(s, d)| StageSpec::new(s.feature_scale, d, s.interval_scale))
        .collect())
}

/// The network as a run uses it: inference, and the TorchScript export, which traces exactly
/// this network.
pub struct Network {
    /// Holds the weights `net` reads.
    pub vs: tch::nn::VarStore,
    /// The network.
    pub net: VisMvsNet,
    /// Its config (the `.yaml` beside the checkpoint, or the default).
    pub model_cfg: ModelConfig,
    /// Where `model_cfg` came from (a `.yaml` path, or the default with the reason).
    pub model_source: String,
    /// The stages run at test time ([`test_stages`]).
    pub stages: Vec<StageSpec>,
}

impl Network {
    /// The network of an inference config on `device`, with the device's default kernels.
    pub(super) fn load(cfg: &InferConfig, device: Device) -> Result<Self> {
        Self::load_with(
            &cfg.checkpoint,
            cfg.depth_nums.as_deref(),
            cfg.precision,
            device,
            Kernels::for_device(device),
        )
    }

    /// The config beside `checkpoint` ([`model_config_for`]), the test stages with `depth_nums`
    /// ([`test_stages`]) and the weights (strict), on `device` with `kernels`.
    pub fn load_with(
        checkpoint: &Path,
        depth_nums: Option<&[i64]>,
        precision: Precision,
        device: Device,
        kernels: Kernels,
    ) -> Result<Self> {
        let (model_cfg, model_source) = model_config_for(checkpoint)?;
        let stages = test_stages(&model_cfg, depth_nums)?;
        let mut vs = tch::nn::VarStore::new(device);
        let mut net = VisMvsNet::with_kernels(&vs.root(), &model_cfg, kernels);
        net.set_precision(precision);
        net.check_stages(&stages)?;
        crate::checkpoint::load_weights(&mut vs, checkpoint).map_err(|e| match e {
            // Weights of another cascade are the usual cause: say which config was assumed.
            Error::Checkpoint { path, msg }
                if !model_source.ends_with(".yaml") && msg.starts_with("does not match") =>
            {
                Error::Checkpoint {
                    path,
                    msg: format!("{msg}; the model config is the {model_source}"),
                }
            }
            e => e,
        })?;
        Ok(Network {
            vs,
            net,
            model_cfg,
            model_source,
            stages,
        })
    }

    /// The final depth map's downsampling from the network input.
    pub fn depth_scale(&self) -> i64 {
        self.stages.last().expect("validated").feature_scale
    }
}
