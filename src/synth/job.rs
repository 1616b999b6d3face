//! The `synth:` section of a config file: what `vismvs-synth` renders and where. Every field has
//! a flag of the same name; a flag replaces the field.
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use super::{CameraLayout, ImageFormat, SceneConfig};
use crate::config::relative_to;
use crate::{Error, Result};

/// The `synth:` section. Unknown fields are errors; missing ones take the defaults below (the
/// demo's 640x512 scenes).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct SynthJob {
    /// The dataset folder (`scene_%03d` folders, training/validation lists, `synth.json`).
    pub out: PathBuf,
    /// Number of scenes.
    pub scenes: usize,
    /// Views per scene.
    pub views: usize,
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// Base seed; scene k uses seed + k.
    pub seed: u64,
    /// Image format of `blended_images/`.
    pub image_format: ImageFormat,
    /// Depth hypotheses written in the cam files.
    pub depth_num: usize,
    /// Camera arrangements, used in turn (scene k takes the (k mod n)-th).
    pub layout: Vec<CameraLayout>,
    /// Colour rays per pixel along each axis.
    pub supersampling: usize,
    /// Sensor noise standard deviation in 8-bit levels.
    pub noise: f64,
    /// Folder of photographs used as textures beside the procedural ones.
    pub photos: Option<PathBuf>,
    /// The first generator's look (procedural matte textures, one camera response).
    pub plain: bool,
    /// A PNG with one row per scene.
    pub preview: Option<PathBuf>,
}

impl Default for SynthJob {
    fn default() -> Self {
        let s = SceneConfig::default();
        SynthJob {
            out: PathBuf::new(),
            scenes: 1,
            views: s.views,
            width: s.width,
            height: s.height,
            seed: 0,
            image_format: s.image_format,
            depth_num: s.depth_num,
            layout: vec![CameraLayout::Mixed],
            supersampling: s.supersampling,
            noise: s.noise_sigma,
            photos: None,
            plain: false,
            preview: None,
        }
    }
}

impl SynthJob {
    /// Reads the `synth:` section of the YAML file `path` (other sections are not read); its
    /// relative paths are relative to the file's folder. A file without a `synth:` section is
    /// an error naming its top-level keys.
    pub fn load(path: &Path) -> Result<Self> {
        let mut job: SynthJob = crate::config::load_section(path, "synth")?;
        let base = path.parent().unwrap_or(Path::new(""));
        relative_to(base, &mut job.out);
        for p in [&mut job.photos, &mut job.preview].into_iter().flatten() {
            relative_to(base, p);
        }
        Ok(job)
    }

    /// The scene settings of this job (`validate` first).
    pub fn scene_config(&self) -> SceneConfig {
        let base = if self.plain {
            SceneConfig::plain()
        } else {
            SceneConfig::default()
        };
        SceneConfig {
            views: self.views,
            width: self.width,
            height: self.height,
            depth_num: self.depth_num,
            supersampling: self.supersampling,
            noise_sigma: self.noise,
            image_format: self.image_format,
            layout: self.layout[0],
            layout_cycle: if self.layout.len() > 1 {
                self.layout.clone()
            } else {
                Vec::new()
            },
            photo_dir: self.photos.clone(),
            ..base
        }
    }

    /// Checks what serde cannot; the error names the field and its flag.
    pub fn validate(&self) -> Result<()> {
        let bad = |m: String| Err(Error::Msg(format!("synth: {m}")));
        if self.out.as_os_str().is_empty() {
            return bad("`out` is not set (--out)".into());
        }
        if self.layout.is_empty() {
            return bad("`layout` needs at least one layout (--layout)".into());
        }
        for (name, n) in [
            ("scenes", self.scenes),
            ("views", self.views),
            ("width", self.width),
            ("height", self.height),
            ("supersampling", self.supersampling),
        ] {
            if n == 0 {
                return bad(format!("`{name}` must be at least 1"));
            }
        }
        if !(self.noise.is_finite() && self.noise >= 0.0) {
            return bad(format!("noise {} must be >= 0", self.noise));
        }
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_section_gives_the_scene_settings_and_its_paths_resolve_against_the_file() {
        let dir = tempfile::tempdir().unwrap();
        let cfg = dir.path().join("synth.yaml");
        std::fs::write(
            &cfg,
            "synth:\n  out: data/s\n  views: 6\n  layout: [cap, stereo]\n  image_format: png\n  plain: true\n",
        )
        .unwrap();
        let job = SynthJob::load(&cfg).unwrap();
        job.validate().unwrap();
        assert_eq!(job.out, dir.path().join("data/s"));
        let s = job.scene_config();
        assert_eq!(
            (s.views, s.width, s.image_format),
            (6, 640, ImageFormat::Png)
        );
        assert_eq!(
            s.layout_cycle,
            vec![CameraLayout::Cap, CameraLayout::Stereo]
        );
        assert_eq!((s.gloss_probability, s.jpeg_quality), (0.0, [95, 95]));
        // The defaults are the flags' defaults.
        let d = SynthJob::default();
        assert_eq!((d.scenes, d.views, d.width, d.height), (1, 20, 640, 512));
        assert_eq!((d.depth_num, d.supersampling, d.noise), (128, 2, 2.0));
        std::fs::write(&cfg, "synth:\n  layuot: [cap]\n").unwrap();
        let e = SynthJob::load(&cfg).unwrap_err().to_string();
        assert!(e.contains("layuot") && e.contains("line 2"), "{e}");
        let e = SynthJob::default().validate().unwrap_err().to_string();
        assert!(e.contains("`out` is not set (--out)"), "{e}");
    }
}
