//! What a run reports: per-view results, `summary.json` (`summary.shard-I-of-N.json` for a
//! shard) and `infer.yaml`, the resolved settings with the model config.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use tch::Device;

use super::network::Network;
use super::{InferConfig, Shard};
use crate::model::{ModelConfig, Precision, StageSpec};
use crate::{Error, Result};

/// A view that could not be processed.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FailedView {
    /// Reference view id.
    pub view: usize,
    /// Why, naming the file where one is at fault.
    pub reason: String,
}

/// A view computed in this run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DoneView {
    /// Reference view id.
    pub view: usize,
    /// Source view ids used.
    pub sources: Vec<usize>,
    /// Wall time: loading, network, writing.
    pub seconds: f64,
}

/// What a run did (written as `summary.json`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Reference views selected for this run (after `views` and `shard`).
    pub views_total: usize,
    /// Views complete after this run: computed in it, or found complete (made by an earlier run
    /// with the same [`super::Fingerprint`]).
    pub views_done: usize,
    /// Views computed in this run.
    #[serde(default)]
    pub views_computed: usize,
    /// Views whose outputs already existed.
    pub views_skipped_existing: usize,
    /// Views that failed, with the reason.
    pub views_failed: Vec<FailedView>,
    /// Mean wall time of the views in `views` (null when none).
    pub seconds_per_view: Option<f64>,
    /// Peak resident memory of the process.
    pub peak_rss_bytes: u64,
    /// How the reference images were resized and cropped or padded (one line per distinct plan).
    pub geometry: Vec<String>,
    /// The weights.
    pub checkpoint: PathBuf,
    /// Where the model config came from.
    pub model_config: String,
    /// The stages run (depth numbers and interval scales).
    pub stages: Vec<StageSpec>,
    /// `cpu` or `cuda`.
    pub device: String,
    /// libtorch threads.
    pub threads: usize,
    /// The network's precision.
    #[serde(default)]
    pub precision: Precision,
    /// The shard, if any.
    pub shard: Option<Shard>,
    /// Per view computed in this run, or in an earlier run of the same folder and shard whose
    /// summary recorded it, by view id.
    pub views: Vec<DoneView>,
    /// Fewer sources than asked, dropped unreadable sources, non-finite outputs.
    pub warnings: Vec<String>,
}

/// The summary file name of a run.
pub fn summary_name(shard: Option<Shard>) -> String {
    match shard {
        None => "summary.json".into(),
        Some(s) => format!("summary.shard-{}-of-{}.json", s.index, s.count),
    }
}

/// What the views of a run came to, gathered as they finish.
#[derive(Default)]
pub(super) struct Outcome {
    /// Views selected (listed in the pair file or not).
    pub views_total: usize,
    /// Views found complete.
    pub skipped_existing: usize,
    pub done: Vec<DoneView>,
    /// The records of the views found complete, from the previous summary.
    pub earlier: Vec<DoneView>,
    pub failed: Vec<FailedView>,
    /// The distinct resize plans seen.
    pub geometry: Vec<String>,
    pub warnings: Vec<String>,
}

impl Outcome {
    /// The summary of a run on `device` that came to this.
    pub fn summary(self, cfg: &InferConfig, net: &Network, device: Device) -> Summary {
        let computed = self.done.len();
        let mut views = self.earlier;
        views.extend(self.done);
        views.sort_by_key(|d| d.view);
        let seconds_per_view = (!views.is_empty())
            .then(|| views.iter().map(|d| d.seconds).sum::<f64>() / views.len() as f64);
        Summary {
            views_total: self.views_total,
            views_done: computed + self.skipped_existing,
            views_computed: computed,
            views_skipped_existing: self.skipped_existing,
            views_failed: self.failed,
            seconds_per_view,
            peak_rss_bytes: crate::runtime::peak_rss_bytes(),
            geometry: self.geometry,
            checkpoint: cfg.checkpoint.clone(),
            model_config: net.model_source.clone(),
            stages: net.stages.clone(),
            device: match device {
                Device::Cpu => "cpu".into(),
                d => format!("{d:?}").to_lowercase(),
            },
            threads: tch::get_num_threads() as usize,
            precision: cfg.precision,
            shard: cfg.shard,
            views,
            warnings: self.warnings,
        }
    }
}

/// The records of the `complete` views in the summary an earlier run of this shard left in
/// `out` (none when there is no summary or it does not parse).
pub(super) fn earlier_views(out: &Path, shard: Option<Shard>, complete: &[usize]) -> Vec<DoneView> {
    let Ok(text) = std::fs::read_to_string(out.join(summary_name(shard))) else {
        return Vec::new();
    };
    let Ok(prev) = serde_json::from_str::<Summary>(&text) else {
        return Vec::new();
    };
    let wanted: std::collections::HashSet<usize> = complete.iter().copied().collect();
    prev.views
        .into_iter()
        .filter(|d| wanted.contains(&d.view))
        .collect()
}

/// The settings a run used, saved beside its outputs.
#[derive(Serialize)]
struct Resolved<'a> {
    inference: &'a InferConfig,
    model: &'a ModelConfig,
    stages: &'a [StageSpec],
}

/// Writes `infer.yaml` (`infer.shard-I-of-N.yaml`) and the summary into `out`.
pub(super) fn write(out: &Path, cfg: &InferConfig, net: &Network, summary: &Summary) -> Result<()> {
    let resolved = Resolved {
        inference: cfg,
        model: &net.model_cfg,
        stages: &net.stages,
    };
    let cfg_name = match cfg.shard {
        None => "infer.yaml".to_string(),
        Some(s) => format!("infer.shard-{}-of-{}.yaml", s.index, s.count),
    };
    crate::config::save(&out.join(cfg_name), &resolved)?;
    let json =
        serde_json::to_string_pretty(summary).map_err(|e| Error::Msg(format!("summary: {e}")))?;
    crate::io::atomic_write(&out.join(summary_name(cfg.shard)), |w| {
        std::io::Write::write_all(w, json.as_bytes())
    })
}
