//! The `eval:` section of a config file: what each `vismvs-eval` subcommand scores and how, one
//! subsection per subcommand (`depth`, `points`, `dtu`, `tnt`). Every field has a flag of the
//! same name on its subcommand; a flag replaces the field. Relative paths are relative to the
//! config file's folder.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::benchmark::dtu::{self, DtuEvalConfig};
use crate::benchmark::tnt::{RansacConfig, TntConfig};
use crate::config::relative_to;
use crate::data::Layout;
use crate::metrics::{DepthEvalConfig, PointMetricsConfig};
use crate::{Error, Result};

/// The `eval:` section. Unknown fields are errors; a missing subsection takes its defaults.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct EvalSection {
    /// `vismvs-eval depth`.
    pub depth: DepthJob,
    /// `vismvs-eval points`.
    pub points: PointsJob,
    /// `vismvs-eval dtu`.
    pub dtu: DtuJob,
    /// `vismvs-eval tnt`.
    pub tnt: TntJob,
}

impl EvalSection {
    /// Reads the `eval:` section of the YAML file `path` (other sections belong to other tools
    /// and are not read) and joins its relative paths to the file's folder. A file without an
    /// `eval:` section is an error naming its top-level keys.
    pub fn load(path: &Path) -> Result<Self> {
        let mut s: EvalSection = crate::config::load_section(path, "eval")?;
        let base = path.parent().unwrap_or(Path::new(""));
        let d = &mut s.depth;
        for p in [&mut d.depth, &mut d.data] {
            relative_to(base, p);
        }
        let p = &mut s.points;
        for f in [&mut p.pred, &mut p.gt] {
            relative_to(base, f);
        }
        let t = &mut s.tnt;
        for f in [&mut t.pred, &mut t.dataset_dir] {
            relative_to(base, f);
        }
        relative_to(base, &mut s.dtu.dataset_dir);
        if !s.dtu.pred.is_empty() && Path::new(&s.dtu.pred).is_relative() {
            s.dtu.pred = base.join(&s.dtu.pred).to_string_lossy().into_owned();
        }
        let optional = [
            &mut s.depth.json,
            &mut s.points.error_ply,
            &mut s.points.json,
            &mut s.dtu.json,
            &mut s.tnt.log,
            &mut s.tnt.plot,
            &mut s.tnt.json,
        ];
        for f in optional.into_iter().flatten() {
            relative_to(base, f);
        }
        Ok(s)
    }
}

/// The error of a required field left out: `eval.<sub>: `<field>` is not set (--<flag>)`.
fn not_set(sub: &str, field: &str) -> Error {
    Error::Msg(format!(
        "eval.{sub}: `{field}` is not set (--{})",
        field.replace('_', "-")
    ))
}

/// `eval.depth`: depth maps against a scene's ground truth.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DepthJob {
    /// The inference output folder.
    pub depth: PathBuf,
    /// The scene, read as inference reads it (its folder, or the DTU root with `scan`).
    pub data: PathBuf,
    /// The scene's layout (none: the prediction folder's fingerprint's, else blended).
    pub layout: Option<Layout>,
    /// DTU scan number (none: the fingerprint's).
    pub scan: Option<u32>,
    /// Hypotheses when the scene's cam file gives none (none: the written cam files').
    pub max_d: Option<f64>,
    /// Multiplies the scene's cam file interval (none: the written cam files').
    pub interval_scale: Option<f64>,
    /// Pair uncertainty file names, `{ref}` and `{src}` for the ids (none: the folder's own).
    pub uncert_pattern: Option<String>,
    /// The report as JSON.
    pub json: Option<PathBuf>,
}

impl DepthJob {
    /// The settings of [`crate::metrics::evaluate_depth`]; an error when `depth` or `data` is
    /// not set.
    pub fn config(&self) -> Result<DepthEvalConfig> {
        for (field, p) in [("depth", &self.depth), ("data", &self.data)] {
            if p.as_os_str().is_empty() {
                return Err(not_set("depth", field));
            }
        }
        Ok(DepthEvalConfig {
            layout: self.layout,
            scan: self.scan,
            max_d: self.max_d,
            interval_scale: self.interval_scale,
            uncert_pattern: self.uncert_pattern.clone(),
        })
    }
}

/// `eval.points`: a cloud against a ground-truth cloud.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PointsJob {
    /// The predicted cloud (PLY).
    pub pred: PathBuf,
    /// The ground-truth cloud (PLY).
    pub gt: PathBuf,
    /// Distance threshold of precision and recall (required).
    pub tau: Option<f64>,
    /// Thinning spacing of accuracy and completeness (none: tau / 2).
    pub thin: Option<f64>,
    /// Outlier cutoff of accuracy and completeness (none: 10 tau).
    pub max_dist: Option<f64>,
    /// The prediction coloured by error (none: `STEM_error.ply` beside `pred`).
    pub error_ply: Option<PathBuf>,
    /// The metrics as JSON.
    pub json: Option<PathBuf>,
}

impl PointsJob {
    /// The settings of [`crate::metrics::evaluate_points`]; an error when `pred`, `gt` or a
    /// positive `tau` is missing.
    pub fn config(&self) -> Result<PointMetricsConfig> {
        for (field, p) in [("pred", &self.pred), ("gt", &self.gt)] {
            if p.as_os_str().is_empty() {
                return Err(not_set("points", field));
            }
        }
        let tau = self.tau.ok_or_else(|| not_set("points", "tau"))?;
        if !(tau.is_finite() && tau > 0.0) {
            return Err(Error::Msg(format!("eval.points: tau {tau} must be > 0")));
        }
        Ok(PointMetricsConfig {
            tau,
            thin: Some(self.thin.unwrap_or(tau / 2.0)),
            max_dist: Some(self.max_dist.unwrap_or(10.0 * tau)),
        })
    }
}

/// Which DTU scans: a number, a list, or a text as the flag takes it (`1,4,9`, `eval`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(untagged)]
pub enum ScanList {
    /// One scan.
    One(u32),
    /// Several scans.
    Many(Vec<u32>),
    /// `eval` (the 22 evaluation scans) or a comma-separated list.
    Text(String),
}

impl Default for ScanList {
    fn default() -> Self {
        ScanList::Text(String::new())
    }
}

impl ScanList {
    /// The scan numbers; an error when none is given or a text is not a list of numbers.
    pub fn scans(&self) -> Result<Vec<u32>> {
        match self {
            ScanList::One(n) => Ok(vec![*n]),
            ScanList::Many(v) if !v.is_empty() => Ok(v.clone()),
            ScanList::Text(t) if !t.trim().is_empty() => dtu::parse_scans(t),
            _ => Err(not_set("dtu", "scan")),
        }
    }
}

/// `eval.dtu`: the DTU benchmark's evaluation (DTUeval-python).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DtuJob {
    /// The prediction's PLY; with several scans a pattern with `{scan}` or `{scan:03}`.
    pub pred: String,
    /// The DTU evaluation folder (Points/, ObsMask/).
    pub dataset_dir: PathBuf,
    /// The scans: `1`, `[1, 4, 9]`, `"1,4,9"` or `eval`.
    pub scan: ScanList,
    /// Down-sampling radius of the prediction (mm).
    pub downsample_density: f64,
    /// Bounding-box margin (mm).
    pub patch_size: f64,
    /// Outlier distance (mm).
    pub max_dist: f64,
    /// Down-sample in a random order drawn from this seed (none: file order).
    pub shuffle_seed: Option<u64>,
    /// The report as JSON.
    pub json: Option<PathBuf>,
}

impl Default for DtuJob {
    fn default() -> Self {
        let d = DtuEvalConfig::default();
        DtuJob {
            pred: String::new(),
            dataset_dir: PathBuf::new(),
            scan: ScanList::default(),
            downsample_density: d.downsample_density,
            patch_size: d.patch_size,
            max_dist: d.max_dist,
            shuffle_seed: d.shuffle_seed,
            json: None,
        }
    }
}

impl DtuJob {
    /// The scans and the settings of [`crate::benchmark::dtu::evaluate_scans`]; an error when a
    /// required field is missing or `pred` names several scans' clouds without `{scan}`.
    pub fn config(&self) -> Result<(Vec<u32>, DtuEvalConfig)> {
        if self.pred.is_empty() {
            return Err(not_set("dtu", "pred"));
        }
        if self.dataset_dir.as_os_str().is_empty() {
            return Err(not_set("dtu", "dataset_dir"));
        }
        let scans = self.scan.scans()?;
        if scans.len() > 1 && !self.pred.contains("{scan") {
            return Err(Error::Msg(format!(
                "eval.dtu: pred {:?}: with {} scans it must name each scan's cloud with {{scan}} \
                 or {{scan:03}}",
                self.pred,
                scans.len()
            )));
        }
        for (name, x) in [
            ("downsample_density", self.downsample_density),
            ("patch_size", self.patch_size),
            ("max_dist", self.max_dist),
        ] {
            if !(x.is_finite() && x > 0.0) {
                return Err(Error::Msg(format!("eval.dtu: {name} {x} must be > 0")));
            }
        }
        Ok((
            scans,
            DtuEvalConfig {
                downsample_density: self.downsample_density,
                patch_size: self.patch_size,
                max_dist: self.max_dist,
                shuffle_seed: self.shuffle_seed,
            },
        ))
    }
}

/// `eval.tnt`: the Tanks and Temples toolbox's evaluation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct TntJob {
    /// The reconstruction (PLY).
    pub pred: PathBuf,
    /// The folder with SCENE.ply, SCENE.json, SCENE_trans.txt, SCENE_COLMAP_SfM.log.
    pub dataset_dir: PathBuf,
    /// The scene as the toolbox spells it (Barn, ..., Truck).
    pub scene: String,
    /// The threshold in metres (none: the scene's official one).
    pub tau: Option<f64>,
    /// The reconstruction's camera trajectory (none: already in the GT frame).
    pub log: Option<PathBuf>,
    /// Refine the initial alignment by ICP (`--no-refine` turns it off).
    pub refine: bool,
    /// Seed of the trajectory alignment's RANSAC.
    pub seed: u64,
    /// The curves' PNG (none: beside `pred`, named as the toolbox names it).
    pub plot: Option<PathBuf>,
    /// The report as JSON.
    pub json: Option<PathBuf>,
}

impl Default for TntJob {
    fn default() -> Self {
        TntJob {
            pred: PathBuf::new(),
            dataset_dir: PathBuf::new(),
            scene: String::new(),
            tau: None,
            log: None,
            refine: true,
            seed: 0,
            plot: None,
            json: None,
        }
    }
}

impl TntJob {
    /// The settings of [`crate::benchmark::tnt::evaluate_scene`]; an error when a required field
    /// is missing.
    pub fn config(&self) -> Result<TntConfig> {
        for (field, p) in [("pred", &self.pred), ("dataset_dir", &self.dataset_dir)] {
            if p.as_os_str().is_empty() {
                return Err(not_set("tnt", field));
            }
        }
        if self.scene.is_empty() {
            return Err(not_set("tnt", "scene"));
        }
        Ok(TntConfig {
            tau: self.tau,
            log: self.log.clone(),
            no_refine: !self.refine,
            ransac: RansacConfig {
                seed: self.seed,
                ..RansacConfig::default()
            },
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn subsections_resolve_paths_against_the_file_and_name_missing_fields() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("run.yaml");
        std::fs::write(
            &cfg,
            "fusion: {out: c.ply}\neval:\n  depth: {depth: d, data: /abs/scene, layout: dtu, scan: 1}\n  \
             dtu: {pred: 'clouds/mvs{scan:03}.ply', dataset_dir: gt, scan: [1, 4]}\n  \
             tnt: {pred: c.ply, dataset_dir: gt, scene: Barn, refine: false}\n",
        )
        .unwrap();
        let s = EvalSection::load(&cfg).unwrap();
        assert_eq!(s.depth.depth, dir.path().join("d"));
        assert_eq!(s.depth.data, PathBuf::from("/abs/scene"));
        let d = s.depth.config().unwrap();
        assert_eq!((d.layout, d.scan), (Some(Layout::Dtu), Some(1)));
        let (scans, dtu) = s.dtu.config().unwrap();
        assert_eq!(scans, vec![1, 4]);
        assert_eq!(dtu, DtuEvalConfig::default());
        assert_eq!(
            s.dtu.pred,
            dir.path().join("clouds/mvs{scan:03}.ply").to_string_lossy()
        );
        assert!(s.tnt.config().unwrap().no_refine);
        // Left out: the error names the subsection, the field and the flag.
        let e = s.points.config().unwrap_err().to_string();
        assert_eq!(e, "eval.points: `pred` is not set (--pred)");
        let e = DtuJob {
            pred: "a.ply".into(),
            dataset_dir: "gt".into(),
            ..DtuJob::default()
        }
        .config()
        .unwrap_err()
        .to_string();
        assert!(e.contains("`scan` is not set (--scan)"), "{e}");
        assert_eq!(
            ScanList::Text("eval".into()).scans().unwrap().len(),
            crate::data::layout::DTU_EVAL_SCANS.len()
        );

        std::fs::write(&cfg, "eval:\n  depth:\n    depht: d\n").unwrap();
        let e = EvalSection::load(&cfg).unwrap_err().to_string();
        assert!(e.contains("depht") && e.contains("line 3"), "{e}");
    }
}
