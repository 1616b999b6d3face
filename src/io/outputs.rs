//! The file names of an inference output folder: the official `test.py` names, with the `flow3`
//! of the paper's three-stage network generalised to `flowN` for a network of N stages. Every
//! writer ([`crate::inference`]) and reader (fusion, evaluation, previews, the COLMAP export) takes
//! its names from [`OutputNames`], so a network of any stage count runs end to end.
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crate::{Error, Result};

/// The names of the per-view files in one output folder, for a network of `stages` stages.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct OutputNames {
    out: PathBuf,
    stages: usize,
}

impl OutputNames {
    /// Names in `out` for a network of `stages` stages (`stages >= 1`).
    pub fn new(out: &Path, stages: usize) -> Self {
        OutputNames {
            out: out.to_path_buf(),
            stages,
        }
    }

    /// The names of an existing folder: the stage count N comes from its `cam_%08d_flowN.txt`
    /// files (every view writes one), or, where there is none, from the largest N of its
    /// `%08d_flowN.pfm` depth maps. A folder holding cam files of several stage counts (outputs of
    /// different networks mixed) is an error, and so is one with neither.
    pub fn detect(out: &Path) -> Result<Self> {
        let entries = std::fs::read_dir(out).map_err(|e| Error::io(out, e))?;
        let (mut cams, mut depths) = (BTreeSet::new(), BTreeSet::new());
        for entry in entries {
            let entry = entry.map_err(|e| Error::io(out, e))?;
            let name = entry.file_name();
            let Some(name) = name.to_str() else { continue };
            if let Some(n) = name
                .strip_prefix("cam_")
                .and_then(|r| r.strip_suffix(".txt"))
                .and_then(split_view_stage)
            {
                cams.insert(n.1);
            } else if let Some(n) = name.strip_suffix(".pfm").and_then(split_view_stage) {
                depths.insert(n.1);
            }
        }
        let stages = match (cams.len(), depths.last()) {
            (1, _) => *cams.first().expect("one"),
            (0, Some(&n)) => n,
            (0, None) => {
                return Err(Error::invalid(
                    out,
                    "not an inference output folder: no cam_%08d_flowN.txt or %08d_flowN.pfm file",
                ))
            }
            _ => {
                let found: Vec<String> =
                    cams.iter().map(|n| format!("cam_*_flow{n}.txt")).collect();
                return Err(Error::invalid(
                    out,
                    format!(
                        "holds the outputs of networks with different stage counts ({}): use one folder per network",
                        found.join(", ")
                    ),
                ));
            }
        };
        Ok(OutputNames::new(out, stages))
    }

    /// The folder.
    pub fn dir(&self) -> &Path {
        &self.out
    }
    /// The number of stages N (the `flowN` of the final maps).
    pub fn stages(&self) -> usize {
        self.stages
    }
    /// `%08d.jpg`: the reference image at depth resolution.
    pub fn image(&self, v: usize) -> PathBuf {
        self.out.join(format!("{v:08}.jpg"))
    }
    /// `cam_%08d_flowN.txt`: the camera at depth resolution.
    pub fn cam(&self, v: usize) -> PathBuf {
        self.out.join(format!("cam_{v:08}_flow{}.txt", self.stages))
    }
    /// `%08d_flowN.pfm`: the final depth.
    pub fn depth(&self, v: usize) -> PathBuf {
        self.stage_depth(v, self.stages)
    }
    /// `%08d_flow{stage}.pfm`, stage 1-based: a stage's depth (only the last is written by
    /// `vismvs-infer`; evaluation scores earlier ones where they exist).
    pub fn stage_depth(&self, v: usize, stage: usize) -> PathBuf {
        self.out.join(format!("{v:08}_flow{stage}.pfm"))
    }
    /// `%08d_flow{stage}_prob.pfm`, stage 1-based.
    pub fn prob(&self, v: usize, stage: usize) -> PathBuf {
        self.out.join(format!("{v:08}_flow{stage}_prob.pfm"))
    }
    /// The probability maps of every stage, stage 1 first.
    pub fn probs(&self, v: usize) -> Vec<PathBuf> {
        (1..=self.stages).map(|k| self.prob(v, k)).collect()
    }
    /// `%08d_flowN_uncert_%08d.pfm` (reference id, source id): the last stage's pair
    /// log-uncertainty.
    pub fn uncertainty(&self, v: usize, src: usize) -> PathBuf {
        self.out
            .join(format!("{v:08}_flow{}_uncert_{src:08}.pfm", self.stages))
    }
    /// `%08d_depth.png`.
    pub fn depth_preview(&self, v: usize) -> PathBuf {
        self.out.join(format!("{v:08}_depth.png"))
    }
    /// `%08d_conf.png`.
    pub fn conf_preview(&self, v: usize) -> PathBuf {
        self.out.join(format!("{v:08}_conf.png"))
    }
    /// `%08d.geometric.bin`.
    pub fn colmap(&self, v: usize) -> PathBuf {
        self.out.join(format!("{v:08}.geometric.bin"))
    }

    /// The view ids that have a final depth map, ascending.
    pub fn views(&self) -> Result<Vec<usize>> {
        let entries = std::fs::read_dir(&self.out).map_err(|e| Error::io(&self.out, e))?;
        let mut ids = Vec::new();
        for entry in entries {
            let entry = entry.map_err(|e| Error::io(&self.out, e))?;
            let name = entry.file_name();
            let Some(name) = name.to_str() else { continue };
            let id = name.strip_suffix(".pfm").and_then(|r| {
                let (id, n) = split_view_stage(r)?;
                (n == self.stages).then_some(id)
            });
            ids.extend(id);
        }
        ids.sort_unstable();
        Ok(ids)
    }
}

/// `XXXXXXXX_flowN` (8 digits, N >= 1) -> (view, N).
fn split_view_stage(s: &str) -> Option<(usize, usize)> {
    let (id, n) = s.split_once("_flow")?;
    let digits = |t: &str| !t.is_empty() && t.bytes().all(|b| b.is_ascii_digit());
    if id.len() != 8 || !digits(id) || !digits(n) || n.len() > 3 {
        return None;
    }
    let n: usize = n.parse().ok()?;
    (n >= 1).then(|| (id.parse().expect("8 digits"), n))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_detection() {
        let dir = tempfile::tempdir().unwrap();
        let one = OutputNames::new(dir.path(), 1);
        assert_eq!(one.depth(7), dir.path().join("00000007_flow1.pfm"));
        assert_eq!(one.cam(7), dir.path().join("cam_00000007_flow1.txt"));
        assert_eq!(
            one.probs(7),
            vec![dir.path().join("00000007_flow1_prob.pfm")]
        );
        assert_eq!(
            OutputNames::new(dir.path(), 3).uncertainty(1, 12),
            dir.path().join("00000001_flow3_uncert_00000012.pfm")
        );
        assert!(OutputNames::detect(dir.path()).is_err(), "an empty folder");
        // Prob maps and uncertainties do not count as depth maps.
        for f in [
            "00000000_flow2_prob.pfm",
            "00000000_flow1_uncert_00000001.pfm",
        ] {
            std::fs::write(dir.path().join(f), b"").unwrap();
        }
        assert!(OutputNames::detect(dir.path()).is_err());
        std::fs::write(one.depth(3), b"").unwrap();
        std::fs::write(one.depth(0), b"").unwrap();
        assert_eq!(OutputNames::detect(dir.path()).unwrap(), one);
        assert_eq!(one.views().unwrap(), vec![0, 3]);
        // Cam files decide over depth names; two stage counts are an error naming both.
        std::fs::write(dir.path().join("00000000_flow3.pfm"), b"").unwrap();
        assert_eq!(OutputNames::detect(dir.path()).unwrap().stages(), 3);
        std::fs::write(one.cam(0), b"").unwrap();
        assert_eq!(OutputNames::detect(dir.path()).unwrap(), one);
        std::fs::write(OutputNames::new(dir.path(), 3).cam(1), b"").unwrap();
        let e = OutputNames::detect(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("cam_*_flow1.txt") && e.contains("cam_*_flow3.txt"),
            "{e}"
        );
    }
}
