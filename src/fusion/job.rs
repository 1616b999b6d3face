//! The `fusion:` section of a config file: what `vismvs-fuse` fuses, where it writes, and the
//! filters ([`FusionConfig`]). Every field has a flag of the same name; a flag replaces the
//! field.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::FusionConfig;
use crate::{Error, Result};

/// Which fusion runs (docs/fusion.md).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FusionMode {
    /// Ours: the official filters and passes with the deliberate differences of docs/fusion.md,
    /// streamed (memory holds a few views, not the cloud).
    #[default]
    Ours,
    /// The official `fusion.py` reproduced: bilinear sampling of re-projected coordinates,
    /// fractional masks, kNN normals; all views in memory, no voxel down-sampling.
    Official,
}

impl FusionMode {
    /// The name configs and flags use (`ours`, `official`).
    pub fn name(self) -> &'static str {
        match self {
            FusionMode::Ours => "ours",
            FusionMode::Official => "official",
        }
    }
}

impl std::str::FromStr for FusionMode {
    type Err = Error;
    fn from_str(s: &str) -> Result<Self> {
        crate::config::from_name(s)
            .ok_or_else(|| Error::Msg(format!("fusion mode {s:?}: expected ours or official")))
    }
}

/// The `fusion:` section. Unknown fields are errors; missing ones take the official values.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct FuseJob {
    /// The inference output folder (`--depth`).
    pub depth: PathBuf,
    /// The pair list: which views are fused and their sources (`--pair`).
    pub pair: PathBuf,
    /// The fused cloud, a binary PLY (`--out`).
    pub out: PathBuf,
    /// Which fusion runs.
    pub mode: FusionMode,
    /// Strict lower bounds of the stage 1, 2, 3 probability maps (N < 3 stages: the last N).
    pub prob_thresholds: [f32; 3],
    /// Consistent source views a pixel needs (the official `vthresh` − 1).
    pub min_consistent: usize,
    /// Best sources of the pair list checked per view.
    pub sources: usize,
    /// Re-projection threshold in depth-map pixels.
    pub pixel_threshold: f64,
    /// Relative depth threshold.
    pub depth_threshold: f64,
    /// Voxel size of an optional down-sampling of the merged cloud.
    pub voxel: Option<f64>,
    /// Folder for per-view masks `%08d_{photo,geo,final}.png`.
    pub masks: Option<PathBuf>,
    /// Depth maps cached in memory between passes.
    pub cache_views: usize,
    /// The summary as JSON.
    pub json: Option<PathBuf>,
}

impl Default for FuseJob {
    fn default() -> Self {
        let f = FusionConfig::default();
        FuseJob {
            depth: PathBuf::new(),
            pair: PathBuf::new(),
            out: PathBuf::new(),
            mode: FusionMode::Ours,
            prob_thresholds: f.prob_thresholds,
            min_consistent: f.min_consistent,
            sources: f.sources,
            pixel_threshold: f.pixel_threshold,
            depth_threshold: f.depth_threshold,
            voxel: f.voxel,
            masks: f.masks_dir,
            cache_views: f.cache_views,
            json: None,
        }
    }
}

impl FuseJob {
    /// Reads the `fusion:` section of the YAML file `path` (other sections belong to other
    /// tools and are not read); its relative paths are relative to the file's folder. A file
    /// without a `fusion:` section is an error naming its top-level keys.
    pub fn load(path: &Path) -> Result<Self> {
        let mut job: FuseJob = crate::config::load_section(path, "fusion")?;
        let base = path.parent().unwrap_or(Path::new(""));
        for p in [&mut job.depth, &mut job.pair, &mut job.out] {
            crate::config::relative_to(base, p);
        }
        for p in [&mut job.masks, &mut job.json].into_iter().flatten() {
            crate::config::relative_to(base, p);
        }
        Ok(job)
    }

    /// Checks what serde cannot; the error names the field and its flag.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Msg(format!("fusion: {m}")));
        for (name, p) in [
            ("depth", &self.depth),
            ("pair", &self.pair),
            ("out", &self.out),
        ] {
            if p.as_os_str().is_empty() {
                return bad(format!("`{name}` is not set (--{name})"));
            }
        }
        if let Some(t) = self.prob_thresholds.iter().find(|t| !t.is_finite()) {
            return bad(format!("prob_thresholds: {t} is not a number"));
        }
        for (name, x) in [
            ("pixel_threshold", self.pixel_threshold),
            ("depth_threshold", self.depth_threshold),
        ] {
            if !(x.is_finite() && x > 0.0) {
                return bad(format!("{name} {x} must be > 0"));
            }
        }
        if self.sources == 0 {
            return bad("sources must be at least 1".into());
        }
        if self.cache_views == 0 {
            return bad("cache_views must be at least 1".into());
        }
        Ok(())
    }

    /// The filters of this job.
    pub fn fusion_config(&self) -> FusionConfig {
        FusionConfig {
            prob_thresholds: self.prob_thresholds,
            min_consistent: self.min_consistent,
            sources: self.sources,
            pixel_threshold: self.pixel_threshold,
            depth_threshold: self.depth_threshold,
            voxel: self.voxel,
            masks_dir: self.masks.clone(),
            cache_views: self.cache_views,
            scratch_dir: None,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_section_reads_its_paths_against_the_file_and_refuses_typos() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("sub/run.yaml");
        std::fs::create_dir_all(cfg.parent().unwrap()).unwrap();
        std::fs::write(
            &cfg,
            "inference: {data: scene}\nfusion:\n  depth: depth\n  pair: /abs/pair.txt\n  out: c.ply\n  prob_thresholds: [0.5, 0.6, 0.7]\n  mode: official\n",
        )
        .unwrap();
        let job = FuseJob::load(&cfg).unwrap();
        assert_eq!(job.depth, dir.path().join("sub/depth"));
        assert_eq!(job.pair, PathBuf::from("/abs/pair.txt"));
        assert_eq!(job.out, dir.path().join("sub/c.ply"));
        assert_eq!(job.prob_thresholds, [0.5, 0.6, 0.7]);
        assert_eq!(job.mode, FusionMode::Official);
        assert_eq!(job.min_consistent, 3);
        job.validate().unwrap();

        std::fs::write(&cfg, "fusion:\n  depth: d\n  min_consitent: 2\n").unwrap();
        let e = FuseJob::load(&cfg).unwrap_err().to_string();
        assert!(
            e.contains("run.yaml") && e.contains("min_consitent") && e.contains("line 3"),
            "{e}"
        );
        std::fs::write(&cfg, "fusoin:\n  depth: d\n").unwrap();
        let e = FuseJob::load(&cfg).unwrap_err().to_string();
        assert!(
            e.contains("no `fusion:` section") && e.contains("fusoin"),
            "{e}"
        );
        std::fs::write(&cfg, "fusion:\n  prob_thresholds: [0.5, 0.6]\n").unwrap();
        let e = FuseJob::load(&cfg).unwrap_err().to_string();
        assert!(e.contains("prob_thresholds") && e.contains("line 2"), "{e}");

        let e = FuseJob::default().validate().unwrap_err().to_string();
        assert!(e.contains("`depth` is not set (--depth)"), "{e}");
    }
}
