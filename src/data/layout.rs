//! Folder layouts as data (the official `data/` loaders): where a dataset keeps each view's image,
//! camera, depth map, pair list and occlusion masks.
//!
//! A path is a template relative to the scene folder. Placeholders: `{scene}`, `{view}` (the view
//! id), `{view1}` (id + 1, DTU's 1-based image names), `{src}` (a source view id, for occlusion
//! masks) and `{light}` (DTU's lighting index), each optionally zero-padded as `{view:08}`.
//! Alternatives are separated by `|`: the first that exists is used (`.jpg|.png` images,
//! Tanks and Temples' `cams_s|cams`).
use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::{Error, Result};

/// The dataset families with a preset layout.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Layout {
    /// BlendedMVS (low-res set): `<root>/<scene>/{blended_images,cams,rendered_depth_maps}`.
    #[default]
    Blended,
    /// DTU in the official Vis-MVSNet layout: `Rectified/scanN/rect_VVV_L_r5000.png`, shared
    /// `Cameras/`, `Depths/scanN/depth_map_VVVV.pfm`.
    Dtu,
    /// Tanks and Temples: `<root>/{intermediate,advanced}/<scene>/{images,cams_s or
    /// cams,pair.txt}`.
    Tnt,
    /// The output of colmap2mvsnet: `<root>/{images,cams,pair.txt}`.
    General,
}

/// Tanks and Temples intermediate scenes, in the official `SCAN` index order.
pub const TNT_INTERMEDIATE: [&str; 8] = [
    "Family",
    "Francis",
    "Horse",
    "Lighthouse",
    "M60",
    "Panther",
    "Playground",
    "Train",
];
/// Tanks and Temples advanced scenes.
pub const TNT_ADVANCED: [&str; 6] = [
    "Auditorium",
    "Ballroom",
    "Courtroom",
    "Museum",
    "Palace",
    "Temple",
];
/// The 22 DTU evaluation scans of the official test script (`SCAN` 0-21).
pub const DTU_EVAL_SCANS: [u32; 22] = [
    1, 4, 9, 10, 11, 12, 13, 15, 23, 24, 29, 32, 33, 34, 48, 49, 62, 75, 77, 110, 114, 118,
];

/// Path templates of one layout (see the module docs for the placeholders).
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct LayoutPaths {
    /// The scene folder relative to the dataset root (`"{scene}"`, or `""` when the root is the
    /// scene).
    pub scene_dir: String,
    /// A view's image.
    pub image: String,
    /// A view's camera file.
    pub cam: String,
    /// A view's ground-truth depth map (PFM), if the layout has one.
    pub depth: Option<String>,
    /// The scene's pair list (`pair.txt`, or a `.json` list of source lists as in DTU's
    /// `list/pair.json`).
    pub pair: String,
    /// The mask of a reference pixel being visible in source `{src}` (255 visible, 0 not), if any.
    pub occlusion: Option<String>,
}

impl std::str::FromStr for Layout {
    type Err = Error;
    /// A layout by its config name: `general`, `blended`, `dtu` or `tnt`.
    fn from_str(s: &str) -> Result<Self> {
        crate::config::from_name(s).ok_or_else(|| {
            Error::Msg(format!(
                "layout {s:?}: expected one of general, blended, dtu, tnt"
            ))
        })
    }
}

impl Layout {
    /// The folder layout the official loaders read.
    pub fn paths(self) -> LayoutPaths {
        let s = |x: &str| x.to_string();
        match self {
            Layout::Blended => LayoutPaths {
                scene_dir: s("{scene}"),
                image: s("blended_images/{view:08}.jpg|blended_images/{view:08}.png"),
                cam: s("cams/{view:08}_cam.txt"),
                depth: Some(s("rendered_depth_maps/{view:08}.pfm")),
                pair: s("cams/pair.txt"),
                occlusion: Some(s("occlusion/{view:08}_{src:08}.png")),
            },
            Layout::Dtu => LayoutPaths {
                scene_dir: s(""),
                image: s("Rectified/{scene}/rect_{view1:03}_{light}_r5000.png"),
                cam: s("Cameras/{view:08}_cam.txt"),
                depth: Some(s("Depths/{scene}/depth_map_{view:04}.pfm")),
                pair: s("Cameras/pair.txt"),
                occlusion: None,
            },
            Layout::Tnt => LayoutPaths {
                scene_dir: s("{scene}"),
                image: s("images/{view:08}.jpg|images/{view:08}.png"),
                cam: s("cams_s/{view:08}_cam.txt|cams/{view:08}_cam.txt"),
                depth: None,
                pair: s("pair.txt"),
                occlusion: None,
            },
            Layout::General => LayoutPaths {
                scene_dir: s(""),
                image: s("images/{view:08}.jpg|images/{view:08}.png"),
                cam: s("cams/{view:08}_cam.txt"),
                depth: None,
                pair: s("pair.txt"),
                occlusion: None,
            },
        }
    }
}

/// The values a template is filled with.
#[derive(Debug, Clone, Copy, Default)]
pub struct Fill<'a> {
    /// Scene name.
    pub scene: &'a str,
    /// View id.
    pub view: usize,
    /// Source view id (occlusion masks).
    pub src: usize,
    /// DTU light index.
    pub light: usize,
}

/// One parsed piece of a template.
fn expand_one(template: &str, fill: &Fill) -> Result<String> {
    let mut out = String::new();
    let mut rest = template;
    while let Some(open) = rest.find('{') {
        out.push_str(&rest[..open]);
        let close = rest[open..]
            .find('}')
            .map(|c| open + c)
            .ok_or_else(|| Error::Msg(format!("path template {template:?}: unclosed '{{'")))?;
        let spec = &rest[open + 1..close];
        let (name, pad) = match spec.split_once(':') {
            Some((n, p)) => {
                let width: usize = p.trim_start_matches('0').parse().unwrap_or(0);
                if p.is_empty() || !p.bytes().all(|b| b.is_ascii_digit()) {
                    return Err(Error::Msg(format!(
                        "path template {template:?}: bad padding {p:?} (write e.g. {{view:08}})"
                    )));
                }
                (n, width)
            }
            None => (spec, 0),
        };
        let value = match name {
            "scene" => fill.scene.to_string(),
            "view" => fill.view.to_string(),
            "view1" => (fill.view + 1).to_string(),
            "src" => fill.src.to_string(),
            "light" => fill.light.to_string(),
            _ => {
                return Err(Error::Msg(format!(
                    "path template {template:?}: unknown placeholder {{{name}}} \
                     (known: scene, view, view1, src, light)"
                )))
            }
        };
        out.push_str(&format!("{value:0>pad$}"));
        rest = &rest[close + 1..];
    }
    out.push_str(rest);
    Ok(out)
}

/// Checks that a template parses (every placeholder known), so config errors show up at start.
pub fn check_template(template: &str) -> Result<()> {
    for alt in template.split('|') {
        expand_one(alt, &Fill::default())?;
    }
    Ok(())
}

/// Whether a template uses `placeholder` (e.g. `"light"`).
pub fn uses(template: &str, placeholder: &str) -> bool {
    template.contains(&format!("{{{placeholder}}}"))
        || template.contains(&format!("{{{placeholder}:"))
}

/// The candidate paths of a template under `dir`, in order of preference.
pub fn candidates(dir: &Path, template: &str, fill: &Fill) -> Result<Vec<PathBuf>> {
    template
        .split('|')
        .map(|alt| expand_one(alt, fill).map(|p| dir.join(p)))
        .collect()
}

/// The first existing candidate of a template, or an I/O error naming the first one.
pub fn resolve(dir: &Path, template: &str, fill: &Fill) -> Result<PathBuf> {
    let cands = candidates(dir, template, fill)?;
    if let Some(found) = cands.iter().find(|p| p.is_file()) {
        return Ok(found.clone());
    }
    let also: Vec<String> = cands[1..].iter().map(|p| p.display().to_string()).collect();
    let msg = if also.is_empty() {
        "no such file".to_string()
    } else {
        format!("no such file (also looked for {})", also.join(", "))
    };
    Err(Error::io(
        &cands[0],
        std::io::Error::new(std::io::ErrorKind::NotFound, msg),
    ))
}

/// Expands a template to one path (its first alternative), for folders such as the scene folder.
pub fn expand(template: &str, fill: &Fill) -> Result<String> {
    expand_one(template.split('|').next().unwrap_or(""), fill)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn templates_expand_with_padding() {
        let f = Fill {
            scene: "scan9",
            view: 4,
            src: 12,
            light: 3,
        };
        let p = Layout::Dtu.paths();
        assert_eq!(
            expand(&p.image, &f).unwrap(),
            "Rectified/scan9/rect_005_3_r5000.png"
        );
        assert_eq!(
            expand(p.depth.as_ref().unwrap(), &f).unwrap(),
            "Depths/scan9/depth_map_0004.pfm"
        );
        let b = Layout::Blended.paths();
        assert_eq!(
            expand(b.occlusion.as_ref().unwrap(), &f).unwrap(),
            "occlusion/00000004_00000012.png"
        );
        assert!(uses(&p.image, "light"));
        assert!(!uses(&b.image, "light"));
        assert!(check_template("x/{nope}.png").is_err());
        assert!(check_template("x/{view:ab}.png").is_err());
        assert!(check_template("x/{view.png").is_err());
    }
}
