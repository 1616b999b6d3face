//! One entry point per parser, shared by the cargo-fuzz targets and the fallback driver. Each
//! feeds bytes to a parser and ignores the result: only a panic (or a sanitizer report) is a bug.
use std::path::Path;

use serde::Deserialize;
use vismvsnet::io::{cam, colmap, pair, pfm, ply};

/// The name the parsers put in their errors.
fn origin() -> &'static Path {
    Path::new("fuzz-input")
}

/// PFM, as an image and as a single-channel map.
pub fn pfm(data: &[u8]) {
    if let Ok(p) = pfm::parse_pfm_bytes(data, origin()) {
        assert_eq!(p.data.len(), p.width * p.height * p.channels);
        let _ = pfm::count_non_finite(&p.data);
    }
    let _ = pfm::parse_pfm_map_bytes(data, origin());
}

/// MVSNet camera text.
pub fn cam(data: &[u8]) {
    if let Ok((c, d)) = cam::parse_cam_bytes(data, origin()) {
        // What the reader accepts, the writer writes and the reader reads back identically.
        let text = cam::cam_to_string(&c, &d);
        let back =
            cam::parse_cam_bytes(text.as_bytes(), origin()).expect("re-read a written camera");
        assert_eq!(back, (c, d));
    }
}

/// pair.txt.
pub fn pair(data: &[u8]) {
    if let Ok(p) = pair::parse_pair_bytes(data, origin()) {
        let text = pair::pair_to_string(&p);
        let back =
            pair::parse_pair_bytes(text.as_bytes(), origin()).expect("re-read a written pair list");
        assert_eq!(back, p);
    }
}

/// PLY (ascii and binary).
pub fn ply(data: &[u8]) {
    if let Ok(c) = ply::parse_ply_bytes(data, origin()) {
        let n = c.points.len();
        assert!(c.normals.as_ref().is_none_or(|v| v.len() == n));
        assert!(c.colors.as_ref().is_none_or(|v| v.len() == n));
    }
}

/// COLMAP dense array `.bin`.
pub fn colmap(data: &[u8]) {
    if let Ok(a) = colmap::parse_colmap_array_bytes(data, origin()) {
        assert_eq!(a.data.len(), a.width * a.height * a.channels);
    }
}

/// A config shaped like the real ones: nested sections, enums, lists, options, defaults.
#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
#[allow(dead_code)]
struct FuzzConfig {
    name: String,
    max_d: usize,
    interval_scale: f64,
    stage_depths: Vec<u32>,
    mode: Mode,
    train: Train,
    resume: Option<String>,
}

#[derive(Debug, Deserialize, Default)]
#[serde(rename_all = "snake_case")]
enum Mode {
    #[default]
    Soft,
    Hard,
}

#[derive(Debug, Deserialize, Default)]
#[serde(deny_unknown_fields, default)]
#[allow(dead_code)]
struct Train {
    learning_rate: f64,
    milestones: Vec<f64>,
    seed: u64,
}

/// YAML config text.
pub fn config(data: &[u8]) {
    if let Ok(text) = std::str::from_utf8(data) {
        let _ = vismvsnet::config::from_str::<FuzzConfig>(text, origin());
    }
}

/// Every target, by name.
pub const TARGETS: [(&str, fn(&[u8])); 6] = [
    ("pfm", pfm),
    ("cam", cam),
    ("pair", pair),
    ("ply", ply),
    ("colmap", colmap),
    ("config", config),
];
