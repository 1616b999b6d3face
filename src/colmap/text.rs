//! COLMAP's text model (`cameras.txt`, `images.txt`, `points3D.txt`), as `colmap model_converter
//! --output_type TXT` writes it and COLMAP 3.8 reads it.
//!
//! Accepted: `#` comment lines and blank lines anywhere in cameras and points3D; in images.txt every
//! image line is followed by exactly one keypoint line (`X Y POINT3D_ID` triples, possibly empty),
//! which COLMAP reads unconditionally, so a blank keypoint line is not skipped.
use std::io::Write;
use std::path::Path;
use std::str::FromStr;

use super::model::{CameraModel, ColmapCamera, ColmapImage, Point2D, Point3D, SparseModel};
use crate::io::{atomic_write, read_text as read_file_text};
use crate::{Error, Result};

/// Reads the three text files of `dir`.
pub fn read_text(dir: &Path) -> Result<SparseModel> {
    let model = SparseModel {
        cameras: read_cameras_text(&dir.join("cameras.txt"))?,
        images: read_images_text(&dir.join("images.txt"))?,
        points: read_points3d_text(&dir.join("points3D.txt"))?,
    };
    Ok(model)
}

/// Writes the three text files into `dir` (atomically, each).
pub fn write_text(model: &SparseModel, dir: &Path) -> Result<()> {
    write_cameras_text(model, &dir.join("cameras.txt"))?;
    write_images_text(model, &dir.join("images.txt"))?;
    write_points3d_text(model, &dir.join("points3D.txt"))
}

/// Whitespace-separated fields of one line, parsed with errors that name the file, line and field.
struct Fields<'a> {
    path: &'a Path,
    line: usize,
    tokens: std::str::SplitWhitespace<'a>,
}

impl<'a> Fields<'a> {
    fn new(path: &'a Path, line: usize, text: &'a str) -> Self {
        Fields {
            path,
            line,
            tokens: text.split_whitespace(),
        }
    }
    fn next<T: FromStr>(&mut self, what: &str) -> Result<T> {
        let token = self
            .tokens
            .next()
            .ok_or_else(|| Error::parse(self.path, self.line, format!("missing {what}")))?;
        token.parse().map_err(|_| {
            Error::parse(
                self.path,
                self.line,
                format!("{what}: cannot parse {token:?}"),
            )
        })
    }
    fn finite(&mut self, what: &str) -> Result<f64> {
        let v: f64 = self.next(what)?;
        if !v.is_finite() {
            return Err(Error::parse(self.path, self.line, format!("{what} is {v}")));
        }
        Ok(v)
    }
    fn rest(&mut self) -> Vec<&'a str> {
        self.tokens.by_ref().collect()
    }
}

/// Content lines (1-based number, trimmed text), skipping blanks and comments.
fn content_lines(text: &str) -> impl Iterator<Item = (usize, &str)> {
    text.lines()
        .enumerate()
        .map(|(i, l)| (i + 1, l.trim()))
        .filter(|(_, l)| !l.is_empty() && !l.starts_with('#'))
}

/// Reads `cameras.txt`: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS[]`.
pub fn read_cameras_text(path: &Path) -> Result<std::collections::BTreeMap<u32, ColmapCamera>> {
    let text = read_file_text(path)?;
    let mut cameras = std::collections::BTreeMap::new();
    for (line, l) in content_lines(&text) {
        let mut f = Fields::new(path, line, l);
        let id: u32 = f.next("CAMERA_ID")?;
        let model_name: String = f.next("MODEL")?;
        let model = CameraModel::from_name(&model_name).ok_or_else(|| {
            Error::parse(path, line, format!("unknown camera model {model_name:?}"))
        })?;
        let width: u64 = f.next("WIDTH")?;
        let height: u64 = f.next("HEIGHT")?;
        let params = f
            .rest()
            .iter()
            .map(|t| t.parse::<f64>().ok().filter(|v| v.is_finite()))
            .collect::<Option<Vec<f64>>>()
            .ok_or_else(|| Error::parse(path, line, "PARAMS: not all finite numbers"))?;
        if params.len() != model.num_params() {
            return Err(Error::parse(
                path,
                line,
                format!(
                    "{} has {} parameters, found {}",
                    model.name(),
                    model.num_params(),
                    params.len()
                ),
            ));
        }
        let camera = ColmapCamera {
            id,
            model,
            width,
            height,
            params,
        };
        if cameras.insert(id, camera).is_some() {
            return Err(Error::parse(
                path,
                line,
                format!("camera {id} listed twice"),
            ));
        }
    }
    Ok(cameras)
}

/// Reads `images.txt`: `IMAGE_ID QW QX QY QZ TX TY TZ CAMERA_ID NAME`, then a line of
/// `X Y POINT3D_ID` triples (`-1` = no 3D point).
pub fn read_images_text(path: &Path) -> Result<std::collections::BTreeMap<u32, ColmapImage>> {
    let text = read_file_text(path)?;
    let mut images = std::collections::BTreeMap::new();
    let mut lines = text.lines().enumerate().map(|(i, l)| (i + 1, l.trim()));
    while let Some((line, l)) = lines.next() {
        if l.is_empty() || l.starts_with('#') {
            continue;
        }
        let mut f = Fields::new(path, line, l);
        let id: u32 = f.next("IMAGE_ID")?;
        let mut qvec = [0.0; 4];
        for (q, name) in qvec.iter_mut().zip(["QW", "QX", "QY", "QZ"]) {
            *q = f.finite(name)?;
        }
        if qvec.iter().all(|q| *q == 0.0) {
            return Err(Error::parse(path, line, "the quaternion is zero"));
        }
        let mut tvec = [0.0; 3];
        for (t, name) in tvec.iter_mut().zip(["TX", "TY", "TZ"]) {
            *t = f.finite(name)?;
        }
        let camera_id: u32 = f.next("CAMERA_ID")?;
        let name: String = f.next("NAME")?;
        let mut points2d = Vec::new();
        if let Some((pline, pl)) = lines.next() {
            let tokens: Vec<&str> = pl.split_whitespace().collect();
            if tokens.len() % 3 != 0 {
                return Err(Error::parse(
                    path,
                    pline,
                    format!(
                        "keypoints of image {id}: {} numbers, not a multiple of 3 (X Y POINT3D_ID)",
                        tokens.len()
                    ),
                ));
            }
            for (k, t) in tokens.chunks(3).enumerate() {
                let bad =
                    || Error::parse(path, pline, format!("keypoint {k} of image {id}: {t:?}"));
                let x: f64 = t[0].parse().map_err(|_| bad())?;
                let y: f64 = t[1].parse().map_err(|_| bad())?;
                let pid: i64 = t[2].parse().map_err(|_| bad())?;
                if pid < -1 {
                    return Err(bad());
                }
                points2d.push(Point2D {
                    xy: [x, y],
                    point3d_id: (pid >= 0).then_some(pid as u64),
                });
            }
        }
        let image = ColmapImage {
            id,
            qvec,
            tvec,
            camera_id,
            name,
            points2d,
        };
        if images.insert(id, image).is_some() {
            return Err(Error::parse(path, line, format!("image {id} listed twice")));
        }
    }
    Ok(images)
}

/// Reads `points3D.txt`: `POINT3D_ID X Y Z R G B ERROR TRACK[]` with `IMAGE_ID POINT2D_IDX` pairs.
pub fn read_points3d_text(path: &Path) -> Result<std::collections::BTreeMap<u64, Point3D>> {
    let text = read_file_text(path)?;
    let mut points = std::collections::BTreeMap::new();
    for (line, l) in content_lines(&text) {
        let mut f = Fields::new(path, line, l);
        let id: u64 = f.next("POINT3D_ID")?;
        let xyz = [f.finite("X")?, f.finite("Y")?, f.finite("Z")?];
        let rgb = [f.next("R")?, f.next("G")?, f.next("B")?];
        let error: f64 = f.next("ERROR")?;
        let rest = f.rest();
        if rest.len() % 2 != 0 {
            return Err(Error::parse(
                path,
                line,
                "TRACK: odd number of entries (IMAGE_ID POINT2D_IDX pairs)",
            ));
        }
        let track = rest
            .chunks(2)
            .map(|t| Some((t[0].parse().ok()?, t[1].parse().ok()?)))
            .collect::<Option<Vec<(u32, u32)>>>()
            .ok_or_else(|| Error::parse(path, line, "TRACK: not all non-negative integers"))?;
        let point = Point3D {
            id,
            xyz,
            rgb,
            error,
            track,
        };
        if points.insert(id, point).is_some() {
            return Err(Error::parse(path, line, format!("point {id} listed twice")));
        }
    }
    Ok(points)
}

fn write_cameras_text(model: &SparseModel, path: &Path) -> Result<()> {
    atomic_write(path, |w| {
        writeln!(w, "# Camera list with one line of data per camera:")?;
        writeln!(w, "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]")?;
        writeln!(w, "# Number of cameras: {}", model.cameras.len())?;
        for c in model.cameras.values() {
            write!(w, "{} {} {} {}", c.id, c.model.name(), c.width, c.height)?;
            for p in &c.params {
                write!(w, " {p}")?;
            }
            writeln!(w)?;
        }
        Ok(())
    })
}

fn write_images_text(model: &SparseModel, path: &Path) -> Result<()> {
    if let Some(image) = model
        .images
        .values()
        .find(|i| i.name.split_whitespace().count() != 1)
    {
        return Err(Error::invalid(
            path,
            format!("image {}: the name {:?} cannot be written in the text format (empty or with white space)", image.id, image.name),
        ));
    }
    atomic_write(path, |w| {
        writeln!(w, "# Image list with two lines of data per image:")?;
        writeln!(
            w,
            "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME"
        )?;
        writeln!(w, "#   POINTS2D[] as (X, Y, POINT3D_ID)")?;
        writeln!(w, "# Number of images: {}", model.images.len())?;
        for i in model.images.values() {
            let [qw, qx, qy, qz] = i.qvec;
            let [tx, ty, tz] = i.tvec;
            writeln!(
                w,
                "{} {qw} {qx} {qy} {qz} {tx} {ty} {tz} {} {}",
                i.id, i.camera_id, i.name
            )?;
            let mut first = true;
            for p in &i.points2d {
                if !first {
                    write!(w, " ")?;
                }
                first = false;
                match p.point3d_id {
                    Some(id) => write!(w, "{} {} {id}", p.xy[0], p.xy[1])?,
                    None => write!(w, "{} {} -1", p.xy[0], p.xy[1])?,
                }
            }
            writeln!(w)?;
        }
        Ok(())
    })
}

fn write_points3d_text(model: &SparseModel, path: &Path) -> Result<()> {
    atomic_write(path, |w| {
        writeln!(w, "# 3D point list with one line of data per point:")?;
        writeln!(
            w,
            "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)"
        )?;
        writeln!(w, "# Number of points: {}", model.points.len())?;
        for p in model.points.values() {
            let [x, y, z] = p.xyz;
            let [r, g, b] = p.rgb;
            write!(w, "{} {x} {y} {z} {r} {g} {b} {}", p.id, p.error)?;
            for (image_id, idx) in &p.track {
                write!(w, " {image_id} {idx}")?;
            }
            writeln!(w)?;
        }
        Ok(())
    })
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;

    /// A hand-written model in the exact shape `colmap model_converter --output_type TXT` writes,
    /// with non-contiguous ids, a blank keypoint line and comment lines.
    pub(crate) const CAMERAS: &str = "# Camera list with one line of data per camera:\n\
        #   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n\
        # Number of cameras: 2\n\
        1 PINHOLE 640 480 500 510 320 240\n\
        7 SIMPLE_PINHOLE 320 240 250 160 120\n";
    pub(crate) const IMAGES: &str = "# Image list with two lines of data per image:\n\
        #   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n\
        #   POINTS2D[] as (X, Y, POINT3D_ID)\n\
        # Number of images: 3, mean observations per image: 1\n\
        3 1 0 0 0 0 0 0 1 a.jpg\n\
        100.5 200.25 12 5 5 -1\n\
        10 0.9238795325112867 0 0.3826834323650898 0 -1 0 0.5 7 b.png\n\
        \n\
        11 1 0 0 0 0.5 0 0 1 c.jpg\n\
        1 2 12\n";
    pub(crate) const POINTS: &str = "# 3D point list with one line of data per point:\n\
        #   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n\
        # Number of points: 1, mean track length: 2\n\
        12 0.25 -0.5 4 255 128 0 0.75 3 0 11 0\n";

    fn write_model(dir: &Path) {
        std::fs::write(dir.join("cameras.txt"), CAMERAS).unwrap();
        std::fs::write(dir.join("images.txt"), IMAGES).unwrap();
        std::fs::write(dir.join("points3D.txt"), POINTS).unwrap();
    }

    #[test]
    fn reads_a_hand_written_model() {
        let dir = tempfile::tempdir().unwrap();
        write_model(dir.path());
        let m = read_text(dir.path()).unwrap();
        m.validate(dir.path()).unwrap();
        assert_eq!(m.cameras.keys().copied().collect::<Vec<_>>(), [1, 7]);
        assert_eq!(m.cameras[&7].model, CameraModel::SimplePinhole);
        assert_eq!(m.cameras[&1].params, [500.0, 510.0, 320.0, 240.0]);
        assert_eq!(m.images.keys().copied().collect::<Vec<_>>(), [3, 10, 11]);
        let a = &m.images[&3];
        assert_eq!(a.points2d.len(), 2);
        assert_eq!(a.points2d[0].xy, [100.5, 200.25]);
        assert_eq!(a.points2d[0].point3d_id, Some(12));
        assert_eq!(a.points2d[1].point3d_id, None);
        assert!(m.images[&10].points2d.is_empty(), "blank keypoint line");
        assert_eq!(m.images[&10].name, "b.png");
        assert_eq!(m.images[&10].camera_id, 7);
        assert_eq!(m.points[&12].track, [(3, 0), (11, 0)]);
        assert_eq!(m.points[&12].rgb, [255, 128, 0]);
    }

    #[test]
    fn text_writer_round_trips() {
        let dir = tempfile::tempdir().unwrap();
        write_model(dir.path());
        let m = read_text(dir.path()).unwrap();
        let out = dir.path().join("out");
        m.write(&out, crate::colmap::ModelFormat::Text).unwrap();
        assert_eq!(read_text(&out).unwrap(), m);
    }

    #[test]
    fn errors_name_file_and_line() {
        let dir = tempfile::tempdir().unwrap();
        write_model(dir.path());
        std::fs::write(
            dir.path().join("cameras.txt"),
            "# c\n1 PINHOLE 640 480 500 510 320\n",
        )
        .unwrap();
        let e = read_text(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("cameras.txt:2:") && e.contains("4 parameters"),
            "{e}"
        );
        std::fs::write(dir.path().join("cameras.txt"), "1 FISH 640 480 1\n").unwrap();
        let e = read_text(dir.path()).unwrap_err().to_string();
        assert!(e.contains("cameras.txt:1:") && e.contains("FISH"), "{e}");
        write_model(dir.path());
        std::fs::write(
            dir.path().join("images.txt"),
            "3 1 0 0 0 0 0 0 1 a.jpg\n1 2\n",
        )
        .unwrap();
        let e = read_text(dir.path()).unwrap_err().to_string();
        assert!(
            e.contains("images.txt:2:") && e.contains("multiple of 3"),
            "{e}"
        );
        std::fs::write(dir.path().join("images.txt"), "3 1 0 0 0 0 x 0 1 a.jpg\n\n").unwrap();
        let e = read_text(dir.path()).unwrap_err().to_string();
        assert!(e.contains("images.txt:1:") && e.contains("TY"), "{e}");
    }

    #[test]
    fn a_camera_id_without_a_camera_is_an_error() {
        let dir = tempfile::tempdir().unwrap();
        write_model(dir.path());
        std::fs::write(
            dir.path().join("cameras.txt"),
            "1 PINHOLE 640 480 500 510 320 240\n",
        )
        .unwrap();
        let m = read_text(dir.path()).unwrap();
        let e = m.validate(dir.path()).unwrap_err().to_string();
        assert!(e.contains("image 10 (b.png) refers to camera 7"), "{e}");
    }
}
