//! The run fingerprint: the settings that decide the values of an output folder's maps
//! (checkpoint hash, model config, image size, sources, hypotheses, interval scale, precision,
//! layout, scene). Each run writes it as `fingerprint.json` (`fingerprint.shard-I-of-N.json`)
//! before its first view; a re-run with the same fingerprint resumes, one with another is
//! refused before anything is written, and the tools that read a folder (fusion, evaluation)
//! refuse folders whose fingerprints differ.
use std::io::Read;
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use super::network::Network;
use super::{InferConfig, Shard, SizePlan};
use crate::data::Layout;
use crate::model::{ModelConfig, Precision};
use crate::{Error, Result};

/// What made the maps of an output folder.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Fingerprint {
    /// SHA-256 of the weights file, lower-case hex.
    pub checkpoint_sha256: String,
    /// The weights file as given (shown in messages; only its hash is compared).
    pub checkpoint: PathBuf,
    /// The model config the network was built from.
    pub model: ModelConfig,
    /// How the images were brought to the network size ([`SizePlan`] in words).
    pub image_size: String,
    /// Source views per reference view.
    pub num_src: usize,
    /// Depth hypotheses per stage.
    pub depth_nums: Vec<i64>,
    /// The factor of the cam files' depth interval.
    pub interval_scale: f64,
    /// Hypotheses of cam files that give no number.
    pub max_d: usize,
    /// The network's arithmetic.
    pub precision: Precision,
    /// The scene's folder layout.
    pub layout: Layout,
    /// The scene folder (absolute) or the DTU root.
    pub scene: PathBuf,
    /// The DTU scan.
    pub scan: Option<u32>,
}

impl Fingerprint {
    /// The fingerprint of a run of `cfg` with the network `net` (hashes the checkpoint).
    pub(super) fn of(cfg: &InferConfig, net: &Network) -> Result<Self> {
        let preset = cfg.preset();
        Ok(Fingerprint {
            checkpoint_sha256: sha256_file(&cfg.checkpoint)?,
            checkpoint: cfg.checkpoint.clone(),
            model: net.model_cfg.clone(),
            image_size: describe_size(cfg.size_plan()),
            num_src: cfg.num_src(),
            depth_nums: net.stages.iter().map(|s| s.depth_num).collect(),
            interval_scale: cfg.interval_scale.unwrap_or(preset.interval_scale),
            max_d: cfg.max_d.unwrap_or(preset.max_d),
            precision: cfg.precision,
            layout: cfg.layout,
            scene: std::path::absolute(&cfg.data).map_err(|e| Error::io(&cfg.data, e))?,
            scan: cfg.scan,
        })
    }

    /// The compared settings in order, as (name, value compared, value shown).
    fn settings(&self) -> Vec<(&'static str, String, String)> {
        let same = |name, v: String| (name, v.clone(), v);
        let model = serde_json::to_string(&self.model).unwrap_or_default();
        vec![
            (
                "checkpoint",
                self.checkpoint_sha256.clone(),
                format!(
                    "{} (sha256 {})",
                    self.checkpoint.display(),
                    &self.checkpoint_sha256[..12.min(self.checkpoint_sha256.len())]
                ),
            ),
            same("model config", model),
            same("image size", self.image_size.clone()),
            same("source views", self.num_src.to_string()),
            same(
                "depth hypotheses",
                self.depth_nums
                    .iter()
                    .map(|d| d.to_string())
                    .collect::<Vec<_>>()
                    .join(","),
            ),
            same("interval scale", self.interval_scale.to_string()),
            same("max_d", self.max_d.to_string()),
            same(
                "precision",
                serde_json::to_string(&self.precision)
                    .unwrap_or_default()
                    .trim_matches('"')
                    .to_string(),
            ),
            same(
                "layout",
                serde_json::to_string(&self.layout)
                    .unwrap_or_default()
                    .trim_matches('"')
                    .to_string(),
            ),
            same("scene", self.scene.display().to_string()),
            same(
                "scan",
                self.scan.map_or("none".to_string(), |s| s.to_string()),
            ),
        ]
    }

    /// The first setting in which `self` and `other` differ: (name, self's value, other's).
    pub fn first_difference(&self, other: &Fingerprint) -> Option<(&'static str, String, String)> {
        self.settings()
            .into_iter()
            .zip(other.settings())
            .find(|(a, b)| a.1 != b.1)
            .map(|(a, b)| (a.0, a.2, b.2))
    }
}

/// The fingerprint file of a run.
pub fn fingerprint_name(shard: Option<Shard>) -> String {
    match shard {
        None => "fingerprint.json".into(),
        Some(s) => format!("fingerprint.shard-{}-of-{}.json", s.index, s.count),
    }
}

/// The fingerprint files of the folder `dir`, by name (none when `dir` does not exist).
pub fn read_fingerprints(dir: &Path) -> Result<Vec<(PathBuf, Fingerprint)>> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(Vec::new());
    };
    let mut paths = Vec::new();
    for e in entries {
        let p = e.map_err(|e| Error::io(dir, e))?.path();
        let name = p.file_name().and_then(|n| n.to_str()).unwrap_or("");
        if is_record(name, "fingerprint", "json") {
            paths.push(p);
        }
    }
    paths.sort();
    paths
        .into_iter()
        .map(|p| {
            let text = crate::io::read_text(&p)?;
            let f: Fingerprint = serde_json::from_str(&text)
                .map_err(|e| Error::invalid(&p, format!("not a run fingerprint: {e}")))?;
            Ok((p, f))
        })
        .collect()
}

/// The fingerprint of an output folder, for the tools that read one (fusion, evaluation):
/// `None` for a folder without one (made by hand or by an older version); an error naming both
/// files and the first differing setting when the folder mixes the outputs of runs with
/// different settings (e.g. shards run with different checkpoints).
pub fn folder_fingerprint(dir: &Path) -> Result<Option<Fingerprint>> {
    let found = read_fingerprints(dir)?;
    let Some((first_path, first)) = found.first() else {
        return Ok(None);
    };
    for (p, f) in &found[1..] {
        if let Some((name, a, b)) = first.first_difference(f) {
            return Err(Error::invalid(
                dir,
                format!(
                    "mixes the outputs of runs with different settings: {} has {name} {a}, {} has \
                     {b}; re-run inference into a fresh folder (or with --overwrite)",
                    file_name(first_path),
                    file_name(p),
                ),
            ));
        }
    }
    Ok(Some(first.clone()))
}

/// Checks that the run `fp` may write into `dir`: every fingerprint there must equal it, and a
/// folder holding inference outputs must have one. The error is one line naming the first
/// differing setting and what to do.
pub(super) fn check_resume(dir: &Path, fp: &Fingerprint) -> Result<()> {
    let found = read_fingerprints(dir)?;
    for (p, f) in &found {
        if let Some((name, old, new)) = f.first_difference(fp) {
            return Err(Error::invalid(
                dir,
                format!(
                    "holds maps made with {name} {old} ({}), this run has {new}: nothing was \
                     written; run with the same settings to resume, add --overwrite to recompute \
                     every view, or choose another --out",
                    file_name(p)
                ),
            ));
        }
    }
    if found.is_empty() {
        if let Some(name) = output_files(dir)?.first() {
            return Err(Error::invalid(
                dir,
                format!(
                    "holds inference outputs ({name}, ...) but no {}, so their settings are \
                     unknown: nothing was written; add --overwrite to recompute every view, or \
                     choose another --out",
                    fingerprint_name(None)
                ),
            ));
        }
    }
    Ok(())
}

/// Removes every file of `dir` that inference writes (maps, images, cams, records of every
/// shard, fingerprints, leftover temporary files); other files stay. Returns how many went.
pub(super) fn remove_outputs(dir: &Path) -> Result<usize> {
    let names = output_files(dir)?;
    for n in &names {
        let p = dir.join(n);
        std::fs::remove_file(&p).map_err(|e| Error::io(&p, e))?;
    }
    Ok(names.len())
}

/// The names of the files in `dir` that inference writes, sorted (none when `dir` does not
/// exist).
fn output_files(dir: &Path) -> Result<Vec<String>> {
    let Ok(entries) = std::fs::read_dir(dir) else {
        return Ok(Vec::new());
    };
    let mut names = Vec::new();
    for e in entries {
        let e = e.map_err(|e| Error::io(dir, e))?;
        let name = e.file_name().to_string_lossy().into_owned();
        if e.path().is_file() && is_output_name(&name) {
            names.push(name);
        }
    }
    names.sort();
    Ok(names)
}

/// Whether `name` is a file name inference writes (module docs of [`super`]), or a temporary
/// file of one (`.NAME.tmpPID`, left by a killed run).
pub fn is_output_name(name: &str) -> bool {
    if let Some(inner) = name.strip_prefix('.') {
        if let Some((base, pid)) = inner.rsplit_once(".tmp") {
            if !pid.is_empty() && pid.bytes().all(|b| b.is_ascii_digit()) && is_output_name(base) {
                return true;
            }
        }
    }
    if is_record(name, "summary", "json")
        || is_record(name, "infer", "yaml")
        || is_record(name, "fingerprint", "json")
        || name == ".pair.readable.txt"
    {
        return true;
    }
    let digits8 = |s: &str| s.len() >= 8 && s.as_bytes()[..8].iter().all(u8::is_ascii_digit);
    if let Some(rest) = name.strip_prefix("cam_") {
        return digits8(rest) && rest[8..].starts_with("_flow") && rest.ends_with(".txt");
    }
    if !digits8(name) {
        return false;
    }
    let rest = &name[8..];
    matches!(rest, ".jpg" | "_depth.png" | "_conf.png" | ".geometric.bin")
        || (rest.starts_with("_flow") && rest.ends_with(".pfm"))
}

/// `STEM.EXT` or `STEM.shard-I-of-N.EXT`.
fn is_record(name: &str, stem: &str, ext: &str) -> bool {
    let Some(rest) = name.strip_prefix(stem) else {
        return false;
    };
    let Some(mid) = rest.strip_suffix(ext).and_then(|r| r.strip_suffix('.')) else {
        return false;
    };
    mid.is_empty()
        || mid
            .strip_prefix(".shard-")
            .is_some_and(|s| s.contains("-of-"))
}

/// The size rule in words (the fingerprint's `image_size`).
fn describe_size(plan: SizePlan) -> String {
    match plan {
        SizePlan::Cover(s) => format!("cover {}x{}, centre crop", s.width, s.height),
        SizePlan::Fit { max_dim, pad } => {
            let edge = if pad { "pad" } else { "crop" };
            if max_dim == usize::MAX {
                format!("own size, {edge} to multiples of {}", super::SIZE_MULTIPLE)
            } else {
                format!(
                    "longest side {max_dim}, {edge} to multiples of {}",
                    super::SIZE_MULTIPLE
                )
            }
        }
    }
}

/// SHA-256 of a file, lower-case hex.
fn sha256_file(path: &Path) -> Result<String> {
    let mut f = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f.read(&mut buf).map_err(|e| Error::io(path, e))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

fn file_name(p: &Path) -> String {
    p.file_name().map_or_else(
        || p.display().to_string(),
        |n| n.to_string_lossy().into_owned(),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn output_names_are_recognised_and_others_are_not() {
        for n in [
            "00000003.jpg",
            "cam_00000003_flow3.txt",
            "00000003_flow3.pfm",
            "00000003_flow1_prob.pfm",
            "00000003_flow3_uncert_00000007.pfm",
            "00000003_depth.png",
            "00000003_conf.png",
            "00000003.geometric.bin",
            "summary.json",
            "summary.shard-1-of-4.json",
            "infer.yaml",
            "infer.shard-0-of-2.yaml",
            "fingerprint.json",
            "fingerprint.shard-3-of-4.json",
            ".pair.readable.txt",
            ".00000003_flow3.pfm.tmp1234",
        ] {
            assert!(is_output_name(n), "{n}");
        }
        for n in [
            "notes.txt",
            "fused.ply",
            "0000003.jpg",
            "summary.old.json",
            "infer.yml",
            "00000003_photo.png",
            ".00000003_flow3.pfm.tmp",
            "cams",
        ] {
            assert!(!is_output_name(n), "{n}");
        }
    }
}
